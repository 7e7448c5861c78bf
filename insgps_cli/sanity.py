"""Load-time sanity checks of a canonical Log (being written: see issue 4)."""

from __future__ import annotations

from .log import Log


def check_log(log: Log, path) -> tuple[Log, list[str]]:
    """(log, warning lines); raises LogError when the result would be meaningless."""
    return log, [str(w) for w in log.meta.get("warnings", [])]
