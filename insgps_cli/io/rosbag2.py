"""rosbag2 folders (``ros2 bag record -s mcap``): ``metadata.yaml`` + ``NAME_0.mcap``, ``NAME_1.mcap``...

A bag split by size or duration (``--max-bag-size``, ``--max-bag-duration``) is one recording
in several MCAP files. :func:`read` reads it as one :class:`~insgps_cli.log.Log`:

* the file order is the one of ``metadata.yaml`` (``files`` with their starting times, else
  ``relative_file_paths``); a listed file that is missing is an error (the bag is incomplete:
  its messages would be a hole in every stream), a ``.mcap`` file in the folder that the
  metadata does not list is a warning (ignored);
* each file is read by the MCAP reader (the registered ``mcap`` reader of :mod:`insgps_cli.io`,
  with the same options: ``--imu-frame``, topics, ``--time``); the pieces are put on the first
  file's time origin and merged in time order (messages near a split can be stamped slightly out
  of the file order);
* a file whose message count differs from the one ``metadata.yaml`` states, or whose start is
  not where the metadata says, gets a warning; starting times that go backwards in the listed
  order are an error (the metadata does not describe these files);
* ``storage_identifier`` must be ``mcap`` (sqlite3 bags: ``ros2 bag convert`` them); bags with
  file compression (``.mcap.zstd``) are refused with the ``ros2 bag decompress`` hint.

:func:`write_rosbag2` writes a log as such a folder (our MCAP writer per piece, split in time,
and the ``metadata.yaml`` ``ros2 bag record`` writes): the tests' split bags.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ..errors import LogError, OutputError
from ..log import Gps, Imu, Log, Mag, Truth

METADATA = "metadata.yaml"


def sniff(path: Path) -> bool:
    return path.is_dir() and (path / METADATA).is_file()


def _load_metadata(folder: Path) -> dict:
    import yaml

    mp = folder / METADATA
    try:
        doc = yaml.safe_load(mp.read_text(encoding="utf-8-sig"))
    except (OSError, UnicodeDecodeError) as e:
        raise LogError(mp, None, f"cannot read: {e}") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        rec = f"line {mark.line + 1}" if mark is not None else None
        raise LogError(mp, rec, f"not valid YAML: {getattr(e, 'problem', None) or e}") from None
    info = doc.get("rosbag2_bagfile_information") if isinstance(doc, dict) else None
    if not isinstance(info, dict):
        raise LogError(mp, None, "no 'rosbag2_bagfile_information' mapping: not a rosbag2 metadata file")
    return info


def _ns(d, key):
    """metadata 'starting_time: {nanoseconds_since_epoch: N}' / 'duration: {nanoseconds: N}'."""
    v = d.get(key) if isinstance(d, dict) else None
    if isinstance(v, dict):
        v = v.get("nanoseconds_since_epoch", v.get("nanoseconds"))
    try:
        return int(v) if v is not None else None
    except (TypeError, ValueError):
        return None


def bag_files(folder: Path, info: dict) -> tuple[list[dict], list[str]]:
    """[{path, starting_ns, duration_ns, message_count}] in the metadata's order, and warnings."""
    mp = folder / METADATA
    storage = str(info.get("storage_identifier") or "")
    if storage and storage != "mcap":
        raise LogError(mp, "storage_identifier", f"storage {storage!r}: only MCAP bags are read (convert with "
                       "`ros2 bag convert -i BAG -o out.yaml` and storage_id: mcap)")
    if str(info.get("compression_mode") or "").lower() == "file":
        raise LogError(mp, "compression_mode", "file-compressed bag: decompress it first (`ros2 bag decompress`)")
    files = []
    if isinstance(info.get("files"), list) and info["files"]:
        for k, f in enumerate(info["files"]):
            if not isinstance(f, dict) or not f.get("path"):
                raise LogError(mp, f"files[{k}]", "a file entry without 'path'")
            files.append({"path": str(f["path"]), "starting_ns": _ns(f, "starting_time"),
                          "duration_ns": _ns(f, "duration"), "message_count": f.get("message_count")})
        listed = [str(p) for p in info.get("relative_file_paths") or []]
        if listed and listed != [f["path"] for f in files]:
            raise LogError(mp, "relative_file_paths", f"lists {listed} but 'files' lists "
                           f"{[f['path'] for f in files]}: the metadata contradicts itself")
    else:
        listed = info.get("relative_file_paths")
        if not isinstance(listed, list) or not listed:
            raise LogError(mp, "relative_file_paths", "no files listed")
        files = [{"path": str(p), "starting_ns": None, "duration_ns": None, "message_count": None} for p in listed]
    for f in files:
        if f["path"].endswith((".zstd", ".zst")):
            raise LogError(mp, None, f"{f['path']}: a compressed bag file; decompress the bag first "
                           "(`ros2 bag decompress`)")
    starts = [f["starting_ns"] for f in files]
    for k in range(1, len(files)):
        if starts[k] is not None and starts[k - 1] is not None and starts[k] < starts[k - 1]:
            raise LogError(mp, f"files[{k}]", f"{files[k]['path']} starts before {files[k - 1]['path']} "
                           "(starting_time): the listed order is not the recording's")
    missing = [f["path"] for f in files if not (folder / f["path"]).is_file()]
    if missing:
        raise LogError(folder, None, f"the bag is incomplete: {', '.join(missing)} listed in {METADATA} "
                       f"{'is' if len(missing) == 1 else 'are'} missing ({len(files) - len(missing)} of {len(files)} "
                       "files present); restore the file(s), or remove them from relative_file_paths and files")
    warnings = []
    names = {Path(f["path"]).name for f in files}
    extra = sorted(p.name for p in folder.iterdir() if p.is_file() and p.suffix.lower() == ".mcap"
                   and p.name not in names)
    if extra:
        warnings.append(f"{', '.join(extra)}: in the bag folder but not listed in {METADATA}: ignored")
    return files, warnings


def _mcap_reader():
    from . import readers

    for r in readers():
        if r.name == "mcap":
            return r
    raise RuntimeError("the MCAP reader is not registered")


def _message_count(path: Path):
    """Messages the file's summary says it holds (None when it has no statistics)."""
    try:
        from mcap.reader import make_reader

        with open(path, "rb") as f:
            s = make_reader(f).get_summary()
        return None if s is None or s.statistics is None else int(s.statistics.message_count)
    except Exception:  # noqa: BLE001 - a damaged summary: the reader says what it can read
        return None


def read(path, **options) -> Log:
    reader = _mcap_reader()
    opts = {k: v for k, v in options.items() if v is not None}
    return read_pieces(Path(path), lambda p: reader.read(p, **opts))


def read_pieces(folder: Path, read_one) -> Log:
    """The bag's files read by ``read_one(path) -> Log`` in the metadata's order, checked against the
    metadata (warnings) and merged (:func:`merge`). The streamed read (source_bag.py) passes a
    ``read_one`` that scans a file into the source's temporary files and returns its Log with the IMU
    and truth cut to their first and last row (all that is used of them here)."""
    info = _load_metadata(folder)
    files, warnings = bag_files(folder, info)
    pieces = []
    for f in files:
        p = folder / f["path"]
        try:
            lg = read_one(p)
        except LogError as e:
            raise LogError(p, getattr(e, "record", None),
                           f"{str(e).split(': ', 1)[-1]} (file {files.index(f) + 1} of {len(files)} of the bag "
                           f"{folder})") from None
        pieces.append((f, p, lg))
        mc = f.get("message_count")
        have = _message_count(p)
        if isinstance(mc, int) and have is not None and have != mc:
            warnings.append(f"{f['path']}: {have} messages in the file, {mc} in {METADATA}")
        if f["starting_ns"] is not None and lg.time_base == "unix" and len(lg.imu.t):
            first = lg.t0_ns + int(round(float(lg.imu.t[0]) * 1e9))
            if abs(first - f["starting_ns"]) > 10 * 10 ** 9 + (f["duration_ns"] or 0):
                warnings.append(f"{f['path']}: its first IMU message is {(first - f['starting_ns']) / 1e9:+.1f} s from "
                                f"the starting_time in {METADATA}")
    return merge(folder, pieces, warnings, info)


def _cat(objs, n_list, fields, cls):
    """Concatenate dataclass rows; an optional array missing in some pieces is NaN there (or None
    when missing everywhere)."""
    kw = {}
    for name, shape in fields:
        vals = [getattr(o, name) for o in objs]
        if all(v is None for v in vals):
            kw[name] = None
            continue
        kw[name] = np.concatenate([np.asarray(v, float) if v is not None else np.full((n,) + shape, np.nan)
                                   for v, n in zip(vals, n_list)], axis=0)
    return kw


def _merge_stream(objs, offsets, cls, fields):
    objs2 = [(o, off) for o, off in zip(objs, offsets) if o is not None and len(o.t)]
    if not objs2:
        return None
    os_ = [o for o, _ in objs2]
    t = np.concatenate([np.asarray(o.t, float) + off for o, off in objs2])
    kw = _cat(os_, [len(o.t) for o in os_], fields, cls)
    order = np.argsort(t, kind="stable")
    kw = {k: (v[order] if v is not None else None) for k, v in kw.items()}
    extra = {}
    if cls is Imu:
        samplings = {o.sampling for o in os_}
        extra["sampling"] = os_[0].sampling
        if len(samplings) > 1:
            extra["sampling"] = "instantaneous"
    return cls(t=t[order], **kw, **extra)


IMU_FIELDS = [("gyro", (3,)), ("accel", (3,)), ("dtheta", (3,)), ("dv", (3,))]
GPS_FIELDS = [("lat", ()), ("lon", ()), ("h", ()), ("pos_cov", (3, 3)), ("vel", (3,)), ("vel_cov", (3, 3))]
MAG_FIELDS = [("field", (3,))]
TRUTH_FIELDS = [("lat", ()), ("lon", ()), ("h", ()), ("vel", (3,)), ("quat", (4,)), ("bias_accel", (3,)),
                ("bias_gyro", (3,))]


def merge(folder: Path, pieces, warnings, info=None) -> Log:
    """The pieces' Logs as one: times on the first piece's origin, rows merged in time order."""
    bases = {lg.time_base for _f, _p, lg in pieces}
    if len(bases) > 1:
        raise LogError(folder, None, f"the bag's files have different time bases ({', '.join(sorted(bases))})")
    t0 = pieces[0][2].t0_ns
    offsets = [(lg.t0_ns - t0) / 1e9 for _f, _p, lg in pieces]
    logs = [lg for _f, _p, lg in pieces]
    imu_pieces = [lg.imu for lg in logs]
    if any(i.dtheta is None for i in imu_pieces):
        imu_pieces = [dataclasses.replace(i, dtheta=None, dv=None) for i in imu_pieces]
    imu = _merge_stream(imu_pieces, offsets, Imu, IMU_FIELDS)
    gps = _merge_stream([lg.gps for lg in logs], offsets, Gps, GPS_FIELDS)
    mag = _merge_stream([lg.mag for lg in logs], offsets, Mag, MAG_FIELDS)
    truth = _merge_stream([lg.truth for lg in logs], offsets, Truth, TRUTH_FIELDS)
    meta = dict(logs[0].meta)
    meta["format"] = "rosbag2"
    # streams: per topic, counts summed and spans on the common origin
    merged: dict = {}
    order = []
    for (f, _p, lg), off in zip(pieces, offsets):
        for s in lg.meta.get("streams") or []:
            if not isinstance(s, dict):
                continue
            key = (s.get("source"), s.get("schema"))
            row = merged.get(key)
            tf = None if s.get("t_first") is None else float(s["t_first"]) + off
            tl = None if s.get("t_last") is None else float(s["t_last"]) + off
            if row is None:
                row = merged[key] = dict(s, t_first=tf, t_last=tl, count=int(s.get("count") or 0))
                order.append(key)
            else:
                row["count"] += int(s.get("count") or 0)
                if tf is not None:
                    row["t_first"] = tf if row["t_first"] is None else min(row["t_first"], tf)
                if tl is not None:
                    row["t_last"] = tl if row["t_last"] is None else max(row["t_last"], tl)
    meta["streams"] = [merged[k] for k in order]
    w = list(warnings)
    conv = []
    for f, _p, lg in pieces:
        for x in lg.meta.get("warnings") or []:
            w.append(f"{f['path']}: {x}")
        for c in lg.meta.get("conversions") or []:
            if c not in conv:
                conv.append(c)
    meta["conversions"] = conv
    if w:
        meta["warnings"] = w
    else:
        meta.pop("warnings", None)
    meta["rosbag2"] = {"files": [f["path"] for f, _p, _lg in pieces],
                       "storage": str((info or {}).get("storage_identifier") or "mcap")}
    return Log(imu=imu, gps=gps, mag=mag, truth=truth, t0_ns=t0, time_base=logs[0].time_base, meta=meta)


# ------------------------------------------------------------------------------------------------ writer
def _piece(log: Log, a: float, b: float, last: bool) -> Log:
    def cut(obj):
        if obj is None or not len(obj.t):
            return obj
        m = (obj.t >= a) & ((obj.t <= b) if last else (obj.t < b))
        n = len(obj.t)
        kw = {fl.name: getattr(obj, fl.name)[m] for fl in dataclasses.fields(obj)
              if isinstance(getattr(obj, fl.name), np.ndarray) and getattr(obj, fl.name).shape[:1] == (n,)}
        return dataclasses.replace(obj, **kw)

    return log.with_(imu=cut(log.imu), gps=cut(log.gps), mag=cut(log.mag), truth=cut(log.truth))


def write_rosbag2(log: Log, folder, n_files: int = 3, name: str | None = None, force: bool = False,
                  pieces: list | None = None) -> Path:
    """Write ``log`` as a rosbag2 folder of ``n_files`` MCAP files of equal duration and the
    ``metadata.yaml`` of ``ros2 bag record`` (version 5), atomically. ``pieces``: the Logs of the
    files instead (the tests' bags whose files overlap in time or have their own time origins)."""
    from mcap.reader import make_reader

    from .atomic import atomic_output
    from .mcap_log import write_mcap

    folder = Path(folder)
    name = name or folder.name or "bag"
    t = log.imu.t
    edges = np.linspace(float(t[0]), float(t[-1]), n_files + 1)
    if pieces is not None:
        n_files = len(pieces)
    with atomic_output(folder, force, directory=True) as tmp:
        entries, topics, total = [], {}, 0
        t_start = t_end = None
        for k in range(n_files):
            p = tmp / f"{name}_{k}.mcap"
            write_mcap(pieces[k] if pieces is not None else _piece(log, edges[k], edges[k + 1], k == n_files - 1), p,
                       force=True)
            with open(p, "rb") as fh:
                s = make_reader(fh).get_summary()
            st = s.statistics
            count = int(st.message_count)
            total += count
            a, b = int(st.message_start_time), int(st.message_end_time)
            t_start = a if t_start is None else min(t_start, a)
            t_end = b if t_end is None else max(t_end, b)
            for cid, n in st.channel_message_counts.items():
                ch = s.channels[cid]
                sch = s.schemas.get(ch.schema_id)
                key = ch.topic
                tt = topics.setdefault(key, {"type": sch.name if sch else "", "enc": ch.message_encoding, "n": 0})
                tt["n"] += int(n)
            entries.append((p.name, a, b - a, count))
        lines = ["rosbag2_bagfile_information:", "  version: 5", "  storage_identifier: mcap",
                 "  duration:", f"    nanoseconds: {t_end - t_start}", "  starting_time:",
                 f"    nanoseconds_since_epoch: {t_start}", f"  message_count: {total}",
                 "  topics_with_message_count:"]
        for topic, tt in topics.items():
            lines += ["    - topic_metadata:", f"        name: {topic}", f"        type: {tt['type']}",
                      f"        serialization_format: {tt['enc']}", '        offered_qos_profiles: ""',
                      f"      message_count: {tt['n']}"]
        lines += ['  compression_format: ""', '  compression_mode: ""', "  relative_file_paths:"]
        lines += [f"    - {e[0]}" for e in entries]
        lines += ["  files:"]
        for fn, a, d, c in entries:
            lines += [f"    - path: {fn}", "      starting_time:", f"        nanoseconds_since_epoch: {a}",
                      "      duration:", f"        nanoseconds: {d}", f"      message_count: {c}"]
        (tmp / METADATA).write_text("\n".join(lines) + "\n", encoding="utf-8")
    if not folder.is_dir():
        raise OutputError(f"{folder}: not written")
    return folder
