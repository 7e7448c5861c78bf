"""The streamed read of an MCAP file (issue 22): pass 1 of :class:`insgps_cli.source.McapSource`.

The file is scanned once, as :func:`insgps_cli.io.mcap.read_mcap` scans it (the same container walk,
channel selection and per-block decoders), but the IMU, truth and magnetometer blocks are not
accumulated as decoded columns: each block is converted to canonical form as it arrives (time
relative to t0, FLU -> FRD, lat/lon deg -> rad: the conversions of :mod:`.assemble`, elementwise, so
the numbers are those of the whole read); the IMU and truth blocks are handed to ``on_imu`` /
``on_truth`` (the source checks and spills them), the magnetometer is written into arrays sized by
the summary's count (it is wanted whole by the checks). The GPS fixes, GPS velocity and odometer
are assembled whole, by the same code as the whole read (:func:`.assemble._assemble`), which also
writes the warnings, conversions and stream list; it is given the first and last row of each
streamed channel in place of all of them (they are all it uses: the time span, the first stamp for
t0).

Only the plain case streams: a file with an intact summary (counts, channels, schemas), one IMU
channel (sensor_msgs/msg/Imu), at most one truth channel of our own CDR schema and one magnetometer
channel, stamps strictly increasing on each and no unset (zero) stamp, nothing damaged or skipped. Anything else raises
:class:`NotStreamable` (before or after the scan) and the caller reads the file whole
(:func:`read_mcap`), so the behaviour on odd files is that of the whole read.
"""

from __future__ import annotations

import mmap
from pathlib import Path
from typing import Callable

import numpy as np

from ...errors import LogError
from ...log import Imu, Log, Mag, Truth
from .assemble import _assemble, _Info, _options, classify, select
from .channels import _DecodedChannels, make_decoder
from .container import _read_summary, _Scan
from .decoder import _concat, _Irregular
from .records import _MAGIC
from .roles import S_IMU, S_MAG, S_TRUTH_CDR


class NotStreamable(Exception):
    """The file is not the plain case the streamed read handles: read it whole."""


class _StreamedChannels(_DecodedChannels):
    """The scan's sink: the blocks of the streamed channels go to their handler as they are decoded
    (only their first and last row are kept, for the assembly's time span); the others are kept."""

    def __init__(self, factory, handlers: dict[int, Callable[[dict], None]]):
        super().__init__(factory)
        self.handlers = handlers
        self.ends: dict[int, list] = {}          # cid -> [first row, last row, rows seen, keys]

    def put(self, cid, cols: dict) -> None:
        h = self.handlers.get(cid)
        if h is None:
            super().put(cid, cols)
            return
        n = len(cols.get("log_time", ())) if cols else 0
        if not n:
            return
        e = self.ends.get(cid)
        if e is not None and set(cols) != e[3]:
            raise NotStreamable("the decoded fields differ between blocks")
        h(cols)
        last = {k: np.array(v[-1:]) for k, v in cols.items()}
        if e is None:
            self.ends[cid] = [{k: np.array(v[:1]) for k, v in cols.items()}, last, n, set(cols)]
        else:
            e[1] = last
            e[2] += n

    def result(self, cid) -> dict:
        if cid not in self.handlers:
            return super().result(cid)
        self.flush()
        e = self.ends.pop(cid, None)
        if e is None:
            return {}
        return e[0] if e[2] == 1 else _concat([e[0], e[1]])


class _Stamps:
    """The stamps of one streamed channel: strictly increasing across blocks, none unset."""

    def __init__(self, use_log: bool):
        self.use_log, self.last = use_log, None

    def __call__(self, cols) -> np.ndarray:
        lt = np.asarray(cols["log_time"], np.int64)
        if self.use_log:
            t = lt
        else:
            st = np.asarray(cols["stamp"], np.int64)
            if ((st <= 0) & (lt != st)).any():
                raise NotStreamable("a header stamp is unset")
            t = st
        if (len(t) > 1 and not (t[1:] > t[:-1]).all()) or (self.last is not None and t[0] <= self.last):
            raise NotStreamable("stamps not strictly increasing")
        self.last = int(t[-1])
        return t


def stream_mcap(path, on_imu: Callable[[Imu], None], on_truth: Callable[[Truth], None], imu_frame=None, topics=None,
                time=None, labels_out: dict | None = None, on_start: Callable[[dict], None] | None = None) -> Log:
    """Scan ``path`` once: every IMU block (canonical Imu, consecutive rows in order) to ``on_imu``,
    every truth block to ``on_truth``; returns the Log of the whole read with its IMU and truth cut
    to their first and last row (meta, warnings, GPS, magnetometer, odometer: the whole read's).
    ``on_start({role: topic}, {role: message count})`` is called before the first block with the
    chosen topics and the summary's counts of their messages. Raises
    :class:`NotStreamable` when the file is not the plain case (the caller reads it whole); errors
    of the file are left to the whole read (they raise NotStreamable too)."""
    frd, topics, use_log = _options(imu_frame, topics, time)
    path = Path(path)
    try:
        f = open(path, "rb")
    except OSError:
        raise NotStreamable("cannot open") from None
    with f:
        if f.read(8) != _MAGIC:
            raise NotStreamable("not an MCAP file")
        size = f.seek(0, 2)
        try:
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except (OSError, ValueError):
            raise NotStreamable("cannot map") from None
        try:
            return _stream(path, mm, size, frd, topics, use_log, on_imu, on_truth, on_start, labels_out)
        except NotStreamable:
            raise
        except Exception as e:  # noqa: BLE001 - the whole read reports what is wrong with the file
            raise NotStreamable(f"{type(e).__name__}: {e}") from None
        finally:
            try:
                mm.close()
            except BufferError:
                pass


def _stream(path, mm, size, frd, topics, use_log, on_imu, on_truth, on_start, labels_out) -> Log:
    summary = _read_summary(mm, size)
    if not (summary.complete and summary.counts is not None):
        raise NotStreamable("no intact summary")
    infos0: dict[int, _Info] = {}
    for cid, ch in summary.channels.items():
        i = classify(ch, summary.schemas.get(ch.schema_id))
        i.count = summary.counts.get(cid, 0)
        infos0[cid] = i
    pre, _ = select(path, infos0, topics)
    pre_ids = {c for v in pre.values() for c in v}
    imu_ids, truth_ids, mag_ids = pre.get("imu") or [], pre.get("truth") or [], pre.get("mag") or []
    if len(imu_ids) != 1 or infos0[imu_ids[0]].name != S_IMU or len(truth_ids) > 1 or (
            truth_ids and infos0[truth_ids[0]].name != S_TRUTH_CDR) or len(mag_ids) > 1 or (
            mag_ids and infos0[mag_ids[0]].name != S_MAG):
        raise NotStreamable("not one IMU channel and at most one truth and magnetometer channel")
    chosen_topics = {r: infos0[v[0]].topic for r, v in pre.items() if v}
    flip = np.array([1.0, 1.0, 1.0]) if frd else np.array([1.0, -1.0, -1.0])
    st: dict = {"t0": None, "sampling": None}

    def want(ch, sc) -> bool:                 # read_mcap's choice
        if ch.id in summary.channels:
            return ch.id in pre_ids
        i = classify(ch, sc)
        if not i.decodable:
            return False
        return any(i.topic == t for t in topics.values()) or (i.role is not None and i.role not in topics)

    def factory(cid):
        ch = scan.channels[cid]
        sc = scan.schemas.get(ch.schema_id) if ch.schema_id else None
        dec = make_decoder(classify(ch, sc).name, sc, ch.topic, ch.message_encoding)
        if cid in handlers:
            dec.hashes = False        # stamps strictly increasing (else NotStreamable): no duplicates to find
        return dec

    def t0_of(t_ns):
        if st["t0"] is None:
            md = scan.metadata.get("insgps", {})
            st["t0"] = int(md["t0_ns"]) if "t0_ns" in md else int(t_ns[0])
            ch0 = scan.channels.get(imu_ids[0])
            st["sampling"] = md.get("imu_sampling") or (ch0.metadata.get("sampling") if ch0 else None) \
                or "instantaneous"
            if on_start is not None:
                on_start(chosen_topics, {r: int(infos0[v[0]].count or 0) for r, v in pre.items() if v})
        return st["t0"]

    imu_stamps, truth_stamps = _Stamps(use_log), _Stamps(use_log)

    def imu_block(cols):
        t_ns = imu_stamps(cols)
        t0 = t0_of(t_ns)
        gyro = np.asarray(cols["angular_velocity"], float) * flip
        accel = np.asarray(cols["linear_acceleration"], float) * flip
        on_imu(Imu(t=(t_ns - t0) / 1e9, gyro=gyro, accel=accel, sampling=st["sampling"]))

    bias_seen: dict = {}

    def truth_block(cols):
        if st["t0"] is None:
            raise NotStreamable("truth before the first IMU message")
        t_ns = truth_stamps(cols)
        f = lambda k: np.ascontiguousarray(cols[k], dtype=float)     # noqa: E731
        b = {}
        for k in ("bias_accel", "bias_gyro"):
            v = f(k)
            has = not np.isnan(v).all()
            if k not in bias_seen:
                bias_seen[k] = has
            elif has and not bias_seen[k]:
                raise NotStreamable("a truth bias absent from the first block appears later")
            b[k] = v if bias_seen[k] else None
        on_truth(Truth(t=(t_ns - st["t0"]) / 1e9, lat=np.radians(f("latitude")), lon=np.radians(f("longitude")),
                       h=f("altitude"), vel=f("velocity_ned"), quat=f("orientation"), bias_accel=b["bias_accel"],
                       bias_gyro=b["bias_gyro"]))

    # the magnetometer (100 Hz in our logs): converted as it comes into arrays sized by the summary's
    # count, instead of its decoded columns (stamps, hashes, log times: 48 B a sample) and their copies
    mag_n = infos0[mag_ids[0]].count if mag_ids else 0
    mag_st = {"t": np.empty(mag_n), "field": np.empty((mag_n, 3)), "n": 0}
    mag_stamps = _Stamps(use_log)

    def mag_block(cols):
        if st["t0"] is None:
            raise NotStreamable("magnetometer before the first IMU message")
        t_ns = mag_stamps(cols)
        k, m = mag_st["n"], len(t_ns)
        if k + m > mag_n:
            raise NotStreamable("more magnetometer messages than the summary counts")
        mag_st["t"][k:k + m] = (t_ns - st["t0"]) / 1e9
        mag_st["field"][k:k + m] = np.asarray(cols["magnetic_field"], float) * flip
        mag_st["n"] = k + m

    handlers = {imu_ids[0]: imu_block}
    if truth_ids:
        handlers[truth_ids[0]] = truth_block
    if mag_ids:
        handlers[mag_ids[0]] = mag_block
    sink = _StreamedChannels(factory, handlers)
    try:
        scan = _Scan(mm, size, summary, sink, want)
        try:
            scan.run()
        except _Irregular:
            raise NotStreamable("irregular payloads") from None
        scan.record = None
        if scan.stop is not None or scan.bad_chunks or scan.crc_note or scan.unchunked or set(scan.channels) - set(
                summary.channels):
            raise NotStreamable("the file is damaged, truncated or has messages outside chunks")
        try:
            log = _assemble(path, scan, summary, sink, sink.decoders, frd, topics, use_log)
        except LogError:
            raise NotStreamable("the whole read raises") from None
        if st["t0"] is None or log.t0_ns != st["t0"] or log.imu.sampling != st["sampling"]:
            raise NotStreamable("t0 or the IMU sampling known only after the first IMU block")
        if labels_out is not None:
            labels_out.update(chosen_topics)
        if log.mag is not None:
            k = mag_st["n"]
            if k != mag_n:
                raise NotStreamable("fewer magnetometer messages than the summary counts")
            log = log.with_(mag=Mag(t=mag_st["t"], field=mag_st["field"]))
        return log
    finally:
        # the closures above and the scan refer to each other (factory -> scan -> sink -> factory, the
        # handlers -> mag_st): a cycle only the cyclic collector frees, so without this the magnetometer's
        # arrays (32 B a sample: 44 MB at 4 h of 100 Hz) stayed resident for the whole replay
        sink.handlers = {}
        sink.factory = None
