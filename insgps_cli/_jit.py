"""Numba for the numeric kernels, each written once (private).

Every kernel is one plain Python function over floats and preallocated numpy arrays, in the style
numba compiles (``math``, loops, tuples; no objects). Two decorators say how it is used:

* :func:`kernel`: a function called by other kernels. It stays the plain function (callable from
  Python, no numba import); once numba is loaded it is registered with
  ``numba.extending.register_jitable``, so the compiled entry points that call it compile it in.
* :func:`entry`: a function called from Python (the per-sample loops, the metrics passes):
  ``numba.njit(cache=True, error_model="numpy")`` when numba is importable, else the plain function.
  :func:`pure` gives the same function uncompiled (``INSGPS_NO_JIT=1``, debugging): with every
  callee a :func:`kernel`, it runs as plain Python from top to bottom. There is no second copy.

Numba's cache is keyed by default on the source file of the compiled function only, so an edit to
a module it calls into (earth.py, rotation.py, error_model.py) left the cache
returning the old numbers. :class:`ProjectSourcesLocator` (put first in numba's list of cache
locators when this module loads numba) stamps the cache of every function defined in this package
with a digest of its module's source and of every module of this package that module imports at
its top level, transitively (read from the source with ``ast``): an edit to any of them makes the
cache index stale, and the kernel is compiled again. The cache files stay where numba puts them
(``NUMBA_CACHE_DIR`` or ``__pycache__``). ``NUMBA_CACHE_LOCATOR_CLASSES``, when set, overrides
numba's list and with it this locator.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import os
from pathlib import Path

_PKG_DIR = Path(__file__).resolve().parent
_PKG = __name__.rpartition(".")[0]
#: jit options of every kernel and entry point
OPTIONS = {"error_model": "numpy"}
#: and of the kernels only: numba compiles each kernel on its own before linking it into its callers,
#: by default with the wrappers that let Python (CPython wrapper) and C (cfunc wrapper) call it; a
#: kernel is only ever called from compiled code, so neither is built (part of the first run's compile)
KERNEL_OPTIONS = {**OPTIONS, "no_cpython_wrapper": True, "no_cfunc_wrapper": True}

_pending: list = []        # kernels defined before numba was loaded
_numba = None              # the numba module once loaded (None: not yet, False: not importable)


def _load_numba():
    global _numba
    if _numba is None:
        try:
            import numba
            from numba.extending import register_jitable
        except ImportError:
            _numba = False
            return _numba
        _install_locator()
        for fn in _pending:
            register_jitable(**KERNEL_OPTIONS)(fn)
        _pending.clear()
        _numba = numba
    return _numba


def kernel(fn):
    """Mark ``fn`` as a kernel compiled into the entry points that call it (it stays plain Python)."""
    if _numba:
        from numba.extending import register_jitable

        register_jitable(**KERNEL_OPTIONS)(fn)
    else:
        _pending.append(fn)
    fn._insgps_kernel = True
    return fn


class _Entry:
    """An entry point: compiled with numba at its first call (numba is imported then, not when the
    module defining it is imported); ``py_func`` is the plain function, ``stats`` numba's counts."""

    def __init__(self, fn, opts):
        self.py_func = fn
        self._opts = opts
        self._disp = None
        functools.update_wrapper(self, fn)

    def dispatcher(self):
        """The numba dispatcher (created on first use), or the plain function without numba."""
        if self._disp is None:
            nb = _load_numba()
            self._disp = nb.njit(cache=True, no_cfunc_wrapper=True, **OPTIONS, **self._opts)(self.py_func) if nb \
                else self.py_func
        return self._disp

    def __call__(self, *args):
        d = self._disp
        return (d if d is not None else self.dispatcher())(*args)

    @property
    def stats(self):
        """numba's compile statistics (cache hits and misses); None before the first call."""
        return getattr(self._disp, "stats", None)


def entry(fn=None, **opts):
    """An entry point called from Python: compiled (and cached) with numba when it is importable,
    at its first call."""
    def wrap(f):
        return _Entry(f, opts)
    return wrap if fn is None else wrap(fn)


def njit(*args, **opts):
    """``numba.njit`` with this package's cache locator installed (numba must be importable)."""
    nb = _load_numba()
    if not nb:
        raise ImportError("numba is not installed")
    return nb.njit(*args, **opts)


def pure(fn):
    """The plain Python function of an entry point (itself when it was not compiled)."""
    return getattr(fn, "py_func", fn)


def kernel_compiler_available() -> bool:
    """True when numba is importable (it is then loaded, with the cache locator installed)."""
    return bool(_load_numba())


def disabled() -> bool:
    """True when INSGPS_NO_JIT asks for the plain Python path."""
    return os.environ.get("INSGPS_NO_JIT", "") not in ("", "0")


# --- the cache keyed on every source a kernel depends on -------------------------------------------
def _module_name(path: Path) -> str:
    rel = path.relative_to(_PKG_DIR).with_suffix("")
    parts = [_PKG, *rel.parts]
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _module_file(name: str) -> Path | None:
    parts = name.split(".")
    if parts[0] != _PKG:
        return None
    base = _PKG_DIR.joinpath(*parts[1:])
    for p in (base / "__init__.py", base.with_suffix(".py")):
        if p.is_file():
            return p
    return None


def _top_level(body):
    """The statements run at import: the module body and the bodies of its top-level if/try blocks."""
    for node in body:
        yield node
        if isinstance(node, ast.If):
            yield from _top_level(node.body)
            yield from _top_level(node.orelse)
        elif isinstance(node, ast.Try):
            for b in (node.body, node.orelse, node.finalbody, *(h.body for h in node.handlers)):
                yield from _top_level(b)


def _imported_files(path: Path) -> set[Path]:
    """Files of this package imported at the top level of the module at ``path`` (parsed once per
    version of the file: every compiled entry point asks for the closure of its module when numba
    loads its cache, and the modules share most of their imports)."""
    st = path.stat()
    return set(_imported_files_of(path, st.st_mtime_ns, st.st_size))


@functools.lru_cache(maxsize=None)
def _imported_files_of(path: Path, _mtime_ns: int, _size: int) -> frozenset[Path]:
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in _top_level(ast.parse(path.read_bytes(), str(path)).body):
        if isinstance(node, ast.Import):
            mods = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            mods = [mod] + [f"{mod}.{a.name}" for a in node.names]   # `from . import earth`: a module
        else:
            continue
        for m in mods:
            # importing a.b.c runs a/__init__.py and a/b/__init__.py too
            parts = m.split(".")
            for i in range(1, len(parts) + 1):
                f = _module_file(".".join(parts[:i]))
                if f is not None:
                    out.add(f)
    return frozenset(out)


def source_closure(path) -> list[Path]:
    """``path`` and every file of this package it imports at its top level, transitively (sorted)."""
    start = Path(path).resolve()
    seen, todo = set(), [start]
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.add(p)
        todo.extend(_imported_files(p) - seen)
    return sorted(seen)


@functools.lru_cache(maxsize=None)
def _digest(path: str, stamp) -> str:
    h = hashlib.sha256()
    for p in source_closure(path):
        h.update(str(p.relative_to(_PKG_DIR)).encode() + b"\0" + hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


def sources_digest(path) -> str:
    """sha256 over the contents of :func:`source_closure` (recomputed when any of them changes)."""
    files = source_closure(path)
    stamp = tuple((str(p), p.stat().st_mtime_ns, p.stat().st_size) for p in files)
    return _digest(str(Path(path).resolve()), stamp)


def _in_package(py_file) -> bool:
    try:
        Path(py_file).resolve().relative_to(_PKG_DIR)
    except (ValueError, OSError):
        return False
    return str(py_file).endswith(".py")


def _install_locator():
    from numba.core import caching

    impl = getattr(caching, "CacheImpl", None) or caching._CacheImpl
    base = getattr(caching, "_CacheLocator")
    global ProjectSourcesLocator

    class ProjectSourcesLocator(base):
        """numba's own locator for the cache's place, with :func:`sources_digest` as its stamp."""

        def __init__(self, inner, py_file):
            self._inner = inner
            self._py_file = py_file

        def ensure_cache_path(self):
            self._inner.ensure_cache_path()

        def get_cache_path(self):
            return self._inner.get_cache_path()

        def get_disambiguator(self):
            return self._inner.get_disambiguator()

        def get_source_stamp(self):
            return ("insgps sources", sources_digest(self._py_file))

        @classmethod
        def from_function(cls, py_func, py_file):
            if not _in_package(py_file):
                return None
            for other in impl._locator_classes:
                if other is cls or getattr(other, "__name__", "") == cls.__name__:
                    continue
                inner = other.from_function(py_func, py_file)
                if inner is not None:
                    return cls(inner, py_file)
            return None

    impl._locator_classes.insert(0, ProjectSourcesLocator)


ProjectSourcesLocator = None   # the class, once numba is loaded (see _install_locator)
