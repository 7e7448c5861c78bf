"""Atomic creation of output files and folders.

``with atomic_output(path, force) as tmp:`` yields a temporary path in the same folder as ``path``;
write the file (or create the folder) at ``tmp``. On a clean exit ``tmp`` is renamed to ``path``
(replacing an existing one only with ``force``); on any exception ``tmp`` is removed and ``path``
is left untouched.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from ..errors import OutputError


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        try:
            p.unlink()
        except FileNotFoundError:
            pass


@contextmanager
def atomic_output(path, force: bool = False, *, directory: bool = False) -> Iterator[Path]:
    """Yield a temporary sibling path of ``path`` to write into; rename into place on success.

    ``directory=True``: the temporary path is an (empty) folder that the caller fills, for
    folder outputs such as CSV logs. Otherwise it is a path that does not exist yet; the caller
    creates the file. Raises OutputError when ``path`` exists and ``force`` is false, or when the
    parent folder does not exist.
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if path.exists() and not force:
        raise OutputError(f"{path} exists; use --force to overwrite")
    if not parent.is_dir():
        raise OutputError(f"output folder {parent} does not exist")
    prefix = f".{path.name}.tmp-"
    try:
        if directory:
            tmp = Path(tempfile.mkdtemp(prefix=prefix, dir=parent))
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o777 & ~umask)   # mkdtemp makes 0700; a normal folder follows the umask
        else:
            fd, name = tempfile.mkstemp(prefix=prefix, dir=parent)
            os.close(fd)
            tmp = Path(name)
            tmp.unlink()
    except OSError as e:
        raise OutputError(f"cannot write to {parent}: {e.strerror or e}") from None
    try:
        yield tmp
        if not tmp.exists():
            raise OutputError(f"{path}: nothing was written")
        old = None
        if path.exists() or path.is_symlink():
            if path.is_dir() and not path.is_symlink():
                # a folder cannot be replaced by rename(): move it aside first, delete after
                old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old-", dir=parent))
                old.rmdir()
                os.replace(path, old)
            elif tmp.is_dir():
                path.unlink()
        try:
            os.replace(tmp, path)
        except OSError as e:
            if old is not None:
                os.replace(old, path)
            raise OutputError(f"cannot create {path}: {e.strerror or e}") from None
        if old is not None:
            _remove(old)
    except BaseException:
        _remove(tmp)
        raise
