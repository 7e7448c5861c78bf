"""User-facing error types. The CLI turns them into one line on stderr and an exit code."""

from __future__ import annotations

import re

EXIT_USAGE = 2      # a bad option, configuration, mapping or output path (the same in every command)
EXIT_DATA = 3       # an input log that cannot be read or whose result would be meaningless

_NUMPY_REPR = re.compile(r"np\.(?:float|int|uint|bool_?)\d*\(([^()]*)\)")


def plain(text: str) -> str:
    """A message with numpy scalar reprs (``np.float64(38.0)``, numpy >= 2) printed as plain numbers."""
    return _NUMPY_REPR.sub(r"\1", str(text))


class InsgpsError(Exception):
    """Base of every error meant for the user (never shown with a traceback)."""

    exit_code = EXIT_USAGE


class UsageError(InsgpsError):
    """Bad option, bad scenario/preset name, bad configuration value."""

    exit_code = EXIT_USAGE


class ConfigError(UsageError):
    """A configuration or profile file with a bad key or value."""

    def __init__(self, path, key, message):
        self.path, self.key = str(path) if path is not None else None, key
        where = f"{self.path}: " if self.path else ""
        keypart = f"key '{key}': " if key else ""
        super().__init__(f"{where}{keypart}{message}")


class LogError(InsgpsError):
    """Unreadable or invalid data in an input log: names the file, the record and what is wrong."""

    exit_code = EXIT_DATA

    def __init__(self, path, record, message):
        self.path, self.record = str(path), record
        rec = f" ({record})" if record not in (None, "") else ""
        super().__init__(f"{self.path}{rec}: {message}")


class OutputError(UsageError):
    """An output path that cannot be written (missing folder, existing file without --force)."""
