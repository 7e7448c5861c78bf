"""Log readers and writers, chosen by path.

Readers register with :func:`register_reader` (name, sniff(path) -> bool, read(path, **options)
-> Log); a new input format is one module plus one ``register_reader`` call. :func:`read_log`
tries the sniffers in registration order. :func:`write_log` chooses the writer by the path:
``.mcap`` -> MCAP file; a path ending in ``/``, without a suffix or ending in ``.csv`` -> CSV
folder.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from ..errors import LogError, OutputError, UsageError
from ..log import Log


@dataclass(frozen=True)
class Reader:
    name: str
    sniff: Callable[[Path], bool]
    read: Callable[..., Log]
    options: tuple[str, ...] = ()     # keyword options read() accepts (see READER_OPTIONS)


#: reader options and the command-line flags that set them (for "does not apply" messages)
READER_OPTIONS = {
    "imu_frame": "--imu-frame",        # "flu" | "frd": the frame the source's IMU axes are in
    "topics": "--imu-topic/--gps-topic/--vel-topic/--mag-topic/--truth-topic",  # {role: topic}
    "time": "--time",                  # "header" | "log": which MCAP time to use
    "mapping": "--mapping",            # path of a TOML column mapping (formats/mapping.md)
    "gps_quality": "--gps-quality",    # tuple of accepted solution quality flags (RTKLIB Q)
}


_READERS: list[Reader] = []


def register_reader(name: str, sniff: Callable[[Path], bool], read: Callable[..., Log],
                    options: tuple[str, ...] = ()) -> None:
    """Add (or replace, by name) an input format. ``sniff(path)`` must be cheap and never raise;
    ``options`` names the keyword options of :data:`READER_OPTIONS` that ``read`` accepts."""
    global _READERS
    _READERS = [r for r in _READERS if r.name != name] + [Reader(name, sniff, read, tuple(options))]


def readers() -> list[Reader]:
    return list(_READERS)


def _call(r: Reader, path: Path, options: dict) -> Log:
    for k, v in options.items():
        if k not in r.options:
            flag = READER_OPTIONS.get(k, k)
            raise UsageError(f"{flag} does not apply to {r.name} logs ({path})")
    return r.read(path, **options).with_(path=str(path))     # Log.name: what later messages call it


def choose_reader(path, options: dict) -> tuple[Reader, dict]:
    """(the reader :func:`read_log` uses for ``path``, the options it passes it): the same errors
    (no such file, unknown or unrecognised format, an option the reader does not accept)."""
    path = Path(path)
    options = {k: v for k, v in options.items() if v is not None}
    forced = options.pop("format", None)
    if forced is None and "mapping" in options:
        forced = "mapped"          # a column mapping names its own reader (formats/mapping.md)
    if not path.exists():
        raise LogError(path, None, "no such file or folder")
    chosen = None
    if forced is not None:
        chosen = next((r for r in _READERS if r.name == forced), None)
        if chosen is None:
            raise UsageError(f"unknown input format {forced!r} (known: {', '.join(r.name for r in _READERS)})")
    else:
        for r in _READERS:
            try:
                ok = r.sniff(path)
            except (OSError, ValueError, TypeError):
                ok = False
            if ok:
                chosen = r
                break
    if chosen is None:
        raise LogError(path, None, f"unrecognised log format (known: {', '.join(r.name for r in _READERS)}); for a "
                       "CSV or text log give --mapping FILE.toml (formats/mapping.md)")
    for k in options:
        if k not in chosen.options:
            raise UsageError(f"{READER_OPTIONS.get(k, k)} does not apply to {chosen.name} logs ({path})")
    return chosen, options


def read_log(path, **options) -> Log:
    """Read any supported log. ``format=NAME`` forces a reader; options whose value is None are
    dropped, and an option the chosen reader does not accept is a UsageError."""
    r, options = choose_reader(path, options)
    return _call(r, Path(path), options)


def output_kind(path) -> str:
    """'mcap' or 'csv' for an output path (see module docstring)."""
    s = str(path)
    p = Path(s)
    if s.endswith(("/", "\\")) or p.suffix == "" or p.suffix.lower() == ".csv":
        return "csv"
    if p.suffix.lower() == ".mcap":
        return "mcap"
    raise OutputError(f"{path}: unknown output format {p.suffix!r} (use .mcap, or a folder for CSV)")


def write_log(log: Log, path, force: bool = False) -> Path:
    """Write ``log`` atomically as MCAP or as a CSV folder (chosen by :func:`output_kind`)."""
    kind = output_kind(path)
    if kind == "mcap":
        from .mcap_log import write_mcap
        return write_mcap(log, path, force=force)
    from .csv_log import write_csv
    return write_csv(log, Path(str(path).rstrip("/\\") or "."), force=force)


def _sniff_mcap(path: Path) -> bool:
    if path.is_dir():
        return False
    if path.suffix.lower() == ".mcap":
        return True
    with open(path, "rb") as f:
        return f.read(8) == b"\x89MCAP0\r\n"


def _sniff_csv(path: Path) -> bool:
    return path.is_dir() and (path / "imu.csv").is_file()


def _read_mcap(path, **options):
    from .mcap import read_mcap
    return read_mcap(path, **options)


def _read_csv(path, **options):
    from .csv_log import read_csv
    return read_csv(path, **options)


register_reader("mcap", _sniff_mcap, _read_mcap, ("imu_frame", "topics", "time"))
register_reader("csv", _sniff_csv, _read_csv)


def _sniff_rosbag2(path: Path) -> bool:
    from .rosbag2 import sniff
    return sniff(path)


def _read_rosbag2(path, **options):
    from .rosbag2 import read
    return read(path, **options)


# a rosbag2 folder (metadata.yaml + NAME_k.mcap): one log of its MCAP files, read by the MCAP reader
register_reader("rosbag2", _sniff_rosbag2, _read_rosbag2, ("imu_frame", "topics", "time"))


def file_sha256(path) -> str:
    """SHA-256 of a log file, or of a log folder's files in name order (the recording's provenance)."""
    import hashlib

    h = hashlib.sha256()
    p = Path(path)
    files = sorted(f for f in p.iterdir() if f.is_file()) if p.is_dir() else [p]
    # 8 MiB blocks read into one buffer: few GIL acquisitions (replay runs this in a thread beside
    # compiled kernels that hold the GIL), and no mapping of the file that would count in the RSS
    buf = bytearray(8 << 20)
    view = memoryview(buf)
    for f in files:
        with open(f, "rb", buffering=0) as fh:
            while n := fh.readinto(buf):
                h.update(view[:n])
    return h.hexdigest()


def _sniff_rtklib_pos(path: Path) -> bool:
    from .rtklib_pos import sniff
    return sniff(path)


def _read_rtklib_pos(path, **options):
    from .rtklib_pos import read
    return read(path, **options)


def _sniff_kfgins(path: Path) -> bool:
    from .kfgins import sniff
    return sniff(path)


def _read_kfgins(path, **options):
    from .kfgins import read
    return read(path, **options)


def _sniff_mapped(path: Path) -> bool:
    from .mapped import sniff
    return sniff(path)


def _read_mapped(path, **options):
    from .mapped import read
    return read(path, **options)


register_reader("rtklib-pos", _sniff_rtklib_pos, _read_rtklib_pos, ("gps_quality",))
register_reader("kfgins", _sniff_kfgins, _read_kfgins)
register_reader("mapped", _sniff_mapped, _read_mapped, ("mapping", "imu_frame", "gps_quality"))
