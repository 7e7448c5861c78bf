"""Assembly of a :class:`insgps_cli.log.Log`: channel selection, time order and duplicates, the read itself (read_mcap) and its warnings, fix covariances, velocity attached to fixes, truth."""

from __future__ import annotations

import json
import mmap
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ...errors import InsgpsError, LogError, UsageError
from ...log import Gps, Imu, Log, Mag, Odometer, Truth
from .channels import _DecodedChannels, make_decoder, _RawChannels
from .container import _read_summary, _Scan, _Summary
from .decoder import _concat, _Decoder, _Irregular
from .frames import cov_ned_to_enu, ned_to_enu
from .records import Channel, _MAGIC, _OP_CHUNK, Schema
from .roles import (CDR_SCHEMAS, ODOM_SCHEMAS, ROLE_FLAG, ROLE_NAME, ROLE_OF, ROLES, S_IMU, S_LOCFIX, S_TRUTH,
                    S_TRUTH_CDR)


# =================================================================================================
# Channel selection
# =================================================================================================
def canonical_name(name: str, encoding: str) -> str:
    """``sensor_msgs/Imu`` on a cdr channel -> ``sensor_msgs/msg/Imu``."""
    m = re.fullmatch(r"(\w+)/(\w+)", name)
    if m and encoding == "cdr":
        return f"{m.group(1)}/msg/{m.group(2)}"
    m = re.fullmatch(r"(\w+)::msg::(\w+)", name)
    if m:
        return f"{m.group(1)}/msg/{m.group(2)}"
    return name


@dataclass
class _Info:
    cid: int
    topic: str
    schema: str | None         # schema name as in the file
    name: str | None           # canonical schema name
    role: str | None           # role the schema can play
    decodable: bool
    why: str | None            # why a channel of a known schema cannot be decoded
    count: int | None = None


def classify(ch: Channel, sc: Schema | None) -> _Info:
    if sc is None:
        why = None if ch.schema_id == 0 else f"its schema record (id {ch.schema_id}) is missing"
        return _Info(ch.id, ch.topic, None, None, None, False, why)
    name = canonical_name(sc.name, ch.message_encoding)
    role = ROLE_OF.get(name)
    if name in ODOM_SCHEMAS and (getattr(ch, "metadata", None) or {}).get("role") == "odometer":
        role = "odom"
    info = _Info(ch.id, ch.topic, sc.name, name, role, False, None)
    if role is None:
        return info
    enc = ch.message_encoding
    if name in CDR_SCHEMAS:
        if enc == "cdr" and sc.encoding in ("ros2msg", "ros2idl", "omgidl", ""):
            info.decodable = True
        elif enc == "ros1":
            info.why = "ROS 1 messages (ros1) are not supported"
        else:
            info.why = f"message encoding {enc!r} / schema encoding {sc.encoding!r} not supported (expected cdr)"
    elif enc == "json":
        info.decodable = True
    elif enc == "protobuf" and name == S_LOCFIX and sc.encoding == "protobuf":
        info.decodable = True
    elif enc == "protobuf":
        info.why = (f"protobuf {name} messages are not supported (foxglove.LocationFix is); "
                    "write sensor_msgs/msg/NavSatFix or foxglove.LocationFix")
    else:
        info.why = f"message encoding {enc!r} not supported (expected json)"
    return info


def _is_command_topic(topic: str) -> bool:
    return "cmd" in topic.lower()


def _listing(infos: list[_Info], limit: int = 20) -> str:
    """Channels as `topic (schema) N msgs, ...` (at most ``limit``, those of known roles first)."""
    if not infos:
        return "none"
    shown = infos if len(infos) <= limit else sorted(infos, key=lambda i: i.role is None)[:limit]
    out = []
    for i in shown:
        c = "" if i.count is None else f" {i.count} msg{'' if i.count == 1 else 's'}"
        out.append(f"{i.topic} ({i.schema or 'no schema'}){c}")
    if len(infos) > limit:
        out.append(f"... ({len(infos) - limit} more)")
    return ", ".join(out)


def select(path, infos: dict[int, _Info], topics: dict[str, str]) -> tuple[dict[str, list[int]], dict[int, str]]:
    """role -> channel ids (one topic; several channels when they share it), and notes per
    channel id. Raises UsageError on an ambiguous automatic choice or a bad ``topics`` entry."""
    chosen: dict[str, list[int]] = {}
    notes: dict[int, str] = {}
    allinfo = sorted(infos.values(), key=lambda i: i.cid)
    named = {t for t in topics.values() if t.lower() != "none"}
    for role in ROLES:
        flag = ROLE_FLAG[role]
        want = topics.get(role)
        if want is not None:
            if want.lower() == "none" and role != "imu":
                chosen[role] = []
                continue
            hits = [i for i in allinfo if i.topic == want]
            if not hits:
                raise UsageError(f"{path}: {flag} {want}: no such topic; topics: {_listing(allinfo)}")
            good = [i for i in hits if (i.name in ODOM_SCHEMAS if role == "odom" else i.role == role)]
            if not good:
                acc = ", ".join(ODOM_SCHEMAS) if role == "odom" else ", ".join(s for s, r in ROLE_OF.items() if r == role)
                raise UsageError(f"{path}: {flag} {want}: its schema is {hits[0].schema or 'none'}, not one of "
                                 f"{acc}; topics: {_listing(allinfo)}")
            dec = [i for i in good if i.decodable]
            if not dec:
                raise LogError(path, f"topic {want}", f"cannot be decoded: {good[0].why}")
            chosen[role] = [i.cid for i in dec]
            continue
        # a topic named for another role (--odom-topic /odom) is not also taken automatically here
        cands = [i for i in allinfo if i.role == role and i.count != 0 and i.topic not in named]
        usable = []
        for i in cands:
            if not i.decodable:
                notes[i.cid] = f"not used: {i.why}"
            elif role == "vel" and _is_command_topic(i.topic):
                notes[i.cid] = f"not used: looks like a command topic ({flag} {i.topic} to use it)"
            else:
                usable.append(i)
        by_topic: dict[tuple, list[_Info]] = {}
        for i in usable:
            by_topic.setdefault((i.topic, i.name), []).append(i)
        if len(by_topic) > 1:
            first = [v[0] for v in by_topic.values()]
            for v in by_topic.values():
                v[0].count = sum(i.count or 0 for i in v) if all(i.count is not None for i in v) else None
            alt = f" (or {flag} none)" if role != "imu" else ""
            raise UsageError(f"{path}: {len(first)} {ROLE_NAME[role]} topics found: {_listing(first)}; "
                             f"choose one with {flag} TOPIC{alt}")
        chosen[role] = [i.cid for v in by_topic.values() for i in v]
    return chosen, notes


# =================================================================================================
# Time order, duplicates
# =================================================================================================
def order(cols: dict, use_log: bool) -> tuple[np.ndarray, dict, dict]:
    """(time ns sorted, columns in that order with duplicates removed, counts {'zero', 'dup',
    'conflict'}). Time = header stamp (the log time where the stamp is unset, see below) or the
    log time."""
    lt = cols.pop("log_time")
    st = cols.pop("stamp")
    h = cols.pop("hash")
    counts = {"zero": 0, "dup": 0, "conflict": 0}
    if use_log:
        t = lt.astype(np.int64)
    else:
        t = st.astype(np.int64)
        zero = (st <= 0) & (lt != st)
        if zero.any():
            # a stamp <= 0 is "unset" (and takes the log time) when no stamp is set at all, or when
            # the others are epoch times (> 1 day) on the log time's clock; among relative or
            # simulation-time stamps, 0 is a real time
            rest = ~(st <= 0)
            day = 86_400 * 10 ** 9
            if not rest.any() or (st[rest].min() > day and np.median(np.abs(st[rest] - lt[rest])) < day):
                counts["zero"] = int(zero.sum())
                t = np.where(zero, lt, st).astype(np.int64)
    n = len(t)
    if n > 1 and not (t[1:] >= t[:-1]).all():
        o = np.argsort(t, kind="stable")
        t, h = t[o], h[o]
        cols = {k: v[o] for k, v in cols.items()}
    if n > 1:
        same = t[1:] == t[:-1]
        if same.any():
            first = np.concatenate([[True], ~same])
            start = np.maximum.accumulate(np.where(first, np.arange(n), 0))
            drop = ~first
            exact = drop & (h == h[start])
            counts["dup"] = int(exact.sum())
            counts["conflict"] = int((drop & ~exact).sum())
            t = t[first]
            cols = {k: v[first] for k, v in cols.items()}
    return t, cols, counts


# =================================================================================================
# Reading
# =================================================================================================
def _options(imu_frame, topics, time) -> tuple[bool, dict, bool]:
    if imu_frame is not None and str(imu_frame).lower() not in ("flu", "frd"):
        raise UsageError(f"--imu-frame must be flu or frd, not {imu_frame!r}")
    if time is not None and time not in ("header", "log"):
        raise UsageError(f"--time must be header or log, not {time!r}")
    topics = dict(topics or {})
    for k, v in topics.items():
        if k not in ROLES:
            raise UsageError(f"unknown topic role {k!r} (roles: {', '.join(ROLES)})")
        if not isinstance(v, str) or not v:
            raise UsageError(f"{ROLE_FLAG[k]}: a topic name is required")
    if topics.get("imu", "").lower() == "none":
        raise UsageError("--imu-topic none: the IMU is required")
    return imu_frame is not None and str(imu_frame).lower() == "frd", topics, time == "log"


def read_mcap(path, imu_frame=None, topics=None, time=None) -> Log:
    """Read an MCAP file into a :class:`Log` (NED/FRD, SI, lat/lon rad, t relative to t0_ns);
    see the module docstring. Options: ``imu_frame`` ("flu" default | "frd"), ``topics``
    ({role: topic}, roles imu gps vel mag truth; "none" = do not use), ``time`` ("header" | "log")."""
    frd, topics, use_log = _options(imu_frame, topics, time)
    path = Path(path)
    try:
        f = open(path, "rb")
    except OSError as e:
        raise LogError(path, None, f"cannot open: {e.strerror or e}") from None
    with f:
        head = f.read(8)
        if len(head) == 0:
            raise LogError(path, None, "empty file (not an MCAP file)")
        if head != _MAGIC:
            raise LogError(path, None, "not an MCAP file (bad magic)")
        size = f.seek(0, 2)
        if size < 9:
            raise LogError(path, None, "MCAP file ends after its magic (no records)")
        try:
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except (OSError, ValueError) as e:
            raise LogError(path, None, f"cannot map the file: {e}") from None
        try:
            return _read(path, mm, size, frd, topics, use_log)
        except InsgpsError:
            raise
        except MemoryError:
            raise LogError(path, None, "not enough memory to read the file") from None
        except Exception as e:  # noqa: BLE001 - never a traceback for bad input
            raise LogError(path, None, f"cannot read: {type(e).__name__}: {e}") from None
        finally:
            try:
                mm.close()
            except BufferError:      # a numpy view still alive: released with it
                pass


def _read(path, mm, size, frd, topics, use_log) -> Log:
    summary = _read_summary(mm, size)
    infos0: dict[int, _Info] = {}
    pre = None
    if summary.complete and summary.counts is not None:
        for cid, ch in summary.channels.items():
            i = classify(ch, summary.schemas.get(ch.schema_id))
            i.count = summary.counts.get(cid, 0)
            infos0[cid] = i
        pre, _ = select(path, infos0, topics)           # ambiguity / bad topic: fail before decoding
        pre_ids = {c for v in pre.values() for c in v}

    def want(ch: Channel, sc: Schema | None) -> bool:
        if pre is not None and ch.id in summary.channels:
            return ch.id in pre_ids
        i = classify(ch, sc)
        if not i.decodable:
            return False
        return any(i.topic == t for t in topics.values()) or (i.role is not None and i.role not in topics)

    def factory(cid: int) -> _Decoder:
        ch = scan.channels[cid]
        sc = scan.schemas.get(ch.schema_id) if ch.schema_id else None
        return make_decoder(classify(ch, sc).name, sc, ch.topic, ch.message_encoding)

    sink: _DecodedChannels = _DecodedChannels(factory)
    scan = _Scan(mm, size, summary, sink, want)
    try:
        scan.run()
    except _Irregular:
        sink = _RawChannels(factory)
        scan = _Scan(mm, size, summary, sink, want)
        scan.run()
    scan.record = None
    try:
        return _assemble(path, scan, summary, sink, sink.decoders, frd, topics, use_log)
    except InsgpsError:
        raise
    except (ValueError, KeyError, IndexError, TypeError, AttributeError) as e:
        raise LogError(path, scan.record, f"cannot convert: {type(e).__name__}: {e}") from None


def _bad_chunk_warning(scan: _Scan) -> str | None:
    """One line about the damaged chunks skipped (reading went on after each)."""
    bad = scan.bad_chunks
    if not bad:
        return None
    lost: dict[int, int] = {}
    for b in bad:
        for cid, k in b["lost"].items():
            lost[cid] = lost.get(cid, 0) + k
    spans = [b["t_span"] for b in bad if b["t_span"] is not None]

    def topic(cid):
        ch = scan.channels.get(cid)
        return ch.topic if ch is not None else f"channel {cid}"

    what = ", ".join(f"{b['chunk']} at byte {b['pos']} ({b['why']})" for b in bad[:3]) + (
        f" and {len(bad) - 3} more" if len(bad) > 3 else "")
    some = "at least " if any(not b["lost"] for b in bad) else ""       # a chunk whose index is unreadable too
    held = (f"{some}{sum(lost.values())} messages (" + ", ".join(f"{topic(c)} {k}" for c, k in sorted(lost.items()))
            + ")") if lost else ("their messages" if len(bad) > 1 else "its messages")
    span = f", {sum(spans):.3f} s of log time" if spans else ""
    return (f"MCAP file damaged: {len(bad)} chunk{'s' if len(bad) > 1 else ''} skipped, {held}{span} missing: "
            f"chunk{'s' if len(bad) > 1 else ''} {what}; the {scan.n_chunks} other chunks were read")


def _stop_warning(scan: _Scan, summary: _Summary, size: int) -> str | None:
    """One line about a damaged/truncated/unfinished file (None: nothing to say)."""
    n = sum(scan.counts.values())
    kept = f"kept {n} messages" + (f" from {scan.n_chunks} complete chunks" if scan.n_chunks else "")
    st = scan.stop
    if st is None:
        # after skipped chunks (_bad_chunk_warning) the data section was read to its end, not in full
        if scan.data_end and not summary.footer:
            return ("MCAP file truncated after its data section (summary or footer incomplete): "
                    + (f"the data section was read to its end, {n} messages" if scan.bad_chunks else
                       f"all {n} messages were read"))
        if scan.data_end and summary.problem:
            return (f"MCAP summary section damaged ({summary.problem}); the data section "
                    + ("was read to its end" if scan.bad_chunks else "is complete and was read in full"))
        if scan.crc_note and not scan.bad_chunks:      # a skipped chunk already explains it
            extra = (" (messages outside chunks have no CRC of their own: they may be corrupted)"
                     if scan.unchunked else " (every chunk CRC was valid)")
            return f"MCAP file damaged: {scan.crc_note}{extra}"
        return None
    lost = size - scan.end_pos
    if st["kind"] == "unfinished":
        return (f"MCAP file ends without its data-end record and summary (truncated at a record boundary, "
                f"or the writer did not finish): {kept}")
    if st["kind"] == "truncated":
        what = "an incomplete chunk" if st.get("op") == _OP_CHUNK else "an incomplete record"
        span = "" if st.get("t_span") is None else f" holding {st['t_span']:.3f} s of log time"
        return (f"MCAP file truncated (no summary or footer): {kept}; the last {lost} bytes "
                f"({what}{span}) were lost")
    return (f"MCAP file damaged or truncated: {st['why']}; {kept} read before it; the remaining "
            f"{lost} bytes were not read")


def _assemble(path, scan: _Scan, summary: _Summary, sink, decoders, frd, topics, use_log) -> Log:
    warnings: list[str] = []
    for w in (_bad_chunk_warning(scan), _stop_warning(scan, summary, scan.size)):
        if w:
            warnings.append(w)
    complete = scan.stop is None and not scan.bad_chunks
    infos: dict[int, _Info] = {}
    for cid, ch in scan.channels.items():
        i = classify(ch, scan.schemas.get(ch.schema_id) if ch.schema_id else None)
        if complete and summary.counts is not None and cid in summary.counts:
            i.count = int(summary.counts[cid])
        else:
            i.count = scan.counts.get(cid, 0)
        infos[cid] = i
    for cid in scan.counts:
        if cid not in infos:
            infos[cid] = _Info(cid, f"channel {cid}", None, None, None, False, "no channel record", scan.counts[cid])
    chosen, notes = select(path, infos, topics)
    for i in sorted(infos.values(), key=lambda i: i.cid):
        if i.role is not None and not i.decodable and i.count != 0 and i.why:
            ch = scan.channels.get(i.cid)
            enc = f", {ch.message_encoding}" if ch is not None else ""
            warnings.append(f"topic {i.topic} ({i.schema}{enc}) not used: {i.why}")

    md = scan.metadata.get("insgps", {})
    meta: dict[str, Any] = {}
    try:
        if md.get("meta"):
            meta.update(json.loads(md["meta"]))
        for k in ("scenario", "preset"):
            if k in md:
                meta[k] = md[k]
        for k in ("seed", "lever_arm"):
            if k in md:
                meta[k] = json.loads(md[k])
        t0_md = int(md["t0_ns"]) if "t0_ns" in md else None
    except (ValueError, TypeError) as e:
        raise LogError(path, "metadata 'insgps'", f"bad value: {e}") from None
    for k in ("conversions", "warnings", "streams", "format"):
        meta.pop(k, None)          # they described an earlier read
    conversions: list[str] = []
    stream_info: dict[int, dict] = {}

    def columns(role) -> tuple[list[int], dict, _Decoder | None]:
        cids = chosen.get(role) or []
        parts = [sink.result(c) for c in cids]
        decs = [decoders.get(c) for c in cids]
        dec = next((d for d in decs if d is not None), None)
        for d in decs:
            if d is not None and d.bad:
                warnings.append(f"{d.bad} {ROLE_NAME[role]} messages on {d.topic} could not be decoded and were "
                                f"dropped ({d.bad_why})")
        return cids, _concat(parts), dec

    def timed(role, cols, topic):
        t, cols, c = order(cols, use_log)
        what = ROLE_NAME[role]
        if c["zero"]:
            warnings.append(f"{c['zero']} {what} messages on {topic} have header.stamp 0: their log time was used")
        if c["dup"]:
            warnings.append(f"{c['dup']} exact duplicate {what} messages on {topic} dropped")
        if c["conflict"]:
            warnings.append(f"{c['conflict']} {what} messages on {topic} repeat an earlier time stamp with different "
                            f"content: the first was kept, the others dropped")
        return t, cols, c

    # ---- IMU ----
    imu_ids, cols, imu_dec = columns("imu")
    if not imu_ids:
        raise LogError(path, None, f"no IMU channel ({S_IMU}) found; channels: "
                       f"{_listing(sorted(infos.values(), key=lambda i: i.cid))}"
                       + (f" ({warnings[0]})" if warnings else ""))
    imu_topic = infos[imu_ids[0]].topic
    record = scan.record = f"topic {imu_topic}"
    n_imu_read = len(cols.get("log_time", ()))
    if n_imu_read == 0:
        why = (f"; {imu_dec.bad} could not be decoded ({imu_dec.bad_why})" if imu_dec is not None and imu_dec.bad
               else "")
        raise LogError(path, record, "no IMU messages could be read" + why + (f" ({warnings[0]})" if warnings else ""))
    t_imu, cols, _c = timed("imu", cols, imu_topic)
    t0 = t0_md if t0_md is not None else int(t_imu[0])
    time_base = md.get("time_base") or ("unix" if t_imu[0] > 10 ** 17 else "relative")
    ch0 = scan.channels.get(imu_ids[0])
    sampling = md.get("imu_sampling") or (ch0.metadata.get("sampling") if ch0 else None) or "instantaneous"
    if sampling not in ("instantaneous", "average"):
        raise LogError(path, "metadata 'insgps'", f"bad imu_sampling {sampling!r}")

    def rel(ns):
        return (np.asarray(ns, np.int64) - t0) / 1e9

    flip = np.array([1.0, 1.0, 1.0]) if frd else np.array([1.0, -1.0, -1.0])
    gyro, accel = cols.pop("angular_velocity"), cols.pop("linear_acceleration")   # arrays of our own
    if not frd:
        gyro *= flip
        accel *= flip
    cols = None
    imu = Imu(t=rel(t_imu), gyro=gyro, accel=accel, sampling=sampling)
    frame = "FRD (--imu-frame frd)" if frd else "FLU -> FRD"
    conversions.append(f"IMU {imu_topic}: " + ("axes taken as FRD (--imu-frame frd), no flip" if frd else
                                                "body FLU -> FRD (x, -y, -z) (ROS REP-103/145)"))
    for c in imu_ids:
        stream_info[c] = {"role": "imu", "frame": frame, "units": "rad/s, m/s^2", "t": t_imu}
    span = (t_imu[0], t_imu[-1])

    def overlap_check(role, t, topic):
        if len(t) and (t[-1] < span[0] or t[0] > span[1]):
            warnings.append(f"{ROLE_NAME[role]} times on {topic} ({rel(t[0]):.3f} .. {rel(t[-1]):.3f} s) do not "
                            f"overlap the IMU's ({rel(span[0]):.3f} .. {rel(span[1]):.3f} s): different clocks? "
                            f"(--time log uses the recording time)")

    # ---- GPS ----
    gps = None
    gps_t = None
    fix_ids, cols, fix_dec = columns("gps")
    if fix_ids and len(cols.get("log_time", ())):
        topic = infos[fix_ids[0]].topic
        record = scan.record = f"topic {topic}"
        t, cols, _c = timed("gps", cols, topic)
        keep = np.ones(len(t), bool)
        if "status" in cols:
            nofix = cols["status"] < 0
            if nofix.any():
                meta["gps_dropped_no_fix"] = int(nofix.sum())
                warnings.append(f"{int(nofix.sum())} NavSatFix messages on {topic} with status < 0 (no fix) dropped")
            keep &= ~nofix
        bad = keep & ~(np.isfinite(cols["latitude"]) & np.isfinite(cols["longitude"]) & np.isfinite(cols["altitude"])
                       & (np.abs(cols["latitude"]) <= 90) & (np.abs(cols["longitude"]) <= 360))
        if bad.any():
            warnings.append(f"{int(bad.sum())} GPS fixes on {topic} without a valid latitude/longitude/altitude "
                            f"dropped")
            keep &= ~bad
        if not keep.all():
            t = t[keep]
            cols = {k: v[keep] for k, v in cols.items()}
        m = len(t)
        if m:
            pos_cov, cnote = _fix_covariance(cols["position_covariance"], cols["position_covariance_type"])
            if cnote:
                warnings.append(f"GPS {topic}: {cnote}")
            vel = vel_cov = None
            vconv = None
            if "velocity" in cols and np.isfinite(cols["velocity"]).all(axis=1).any():
                vel = ned_to_enu(cols["velocity"])
                vel_cov = np.full((m, 3, 3), np.nan)
                vconv = f"GPS velocity from {topic} (LocationFix.velocity): ENU -> NED"
            gps_t = t
            gps = Gps(t=rel(t), lat=np.radians(cols["latitude"]), lon=np.radians(cols["longitude"]),
                      h=np.asarray(cols["altitude"], float), pos_cov=pos_cov, vel=vel, vel_cov=vel_cov)
            conversions.append(f"GPS {topic}: lat/lon deg -> rad; position covariance ENU -> NED")
            if vconv:
                conversions.append(vconv)
            overlap_check("gps", t, topic)
        cols = None                          # the decoded columns: converted into gps
        for c in fix_ids:
            stream_info[c] = {"role": "gps", "frame": "ENU -> NED (covariance)", "units": "deg, m, m^2", "t": t}
            if not m:
                stream_info[c].update(role=None, note="not used: no valid fix")

    # ---- GPS velocity ----
    vel_ids, vcols, _vd = columns("vel")
    if vel_ids and len(vcols.get("log_time", ())):
        topic = infos[vel_ids[0]].topic
        record = scan.record = f"topic {topic}"
        vt, vcols, _c = timed("vel", vcols, topic)
        for c in vel_ids:
            stream_info[c] = {"role": "vel", "frame": "ENU -> NED", "units": "m/s", "t": vt}
        if gps is None:
            warnings.append(f"GPS velocity on {topic} not used: no GPS fixes to attach it to")
            for c in vel_ids:
                stream_info[c]["role"] = None
                stream_info[c]["note"] = "not used: no GPS fixes"
        else:
            v = ned_to_enu(vcols["linear"])
            if "linear_covariance" in vcols:
                cv = cov_ned_to_enu(vcols["linear_covariance"].reshape(-1, 3, 3))
                unknown = ~np.isfinite(cv).all(axis=(1, 2)) | (np.diagonal(cv, axis1=1, axis2=2) <= 0).any(axis=1)
                cv[unknown] = np.nan
            else:
                cv = np.full((len(vt), 3, 3), np.nan)
            vcols = None                     # the decoded columns: converted into v, cv
            vel, vel_cov, unmatched, max_off = _attach(gps_t, vt, v, cv)
            v = cv = None
            gps = Gps(t=gps.t, lat=gps.lat, lon=gps.lon, h=gps.h, pos_cov=gps.pos_cov, vel=vel, vel_cov=vel_cov)
            conversions.append(f"GPS velocity {topic}: ENU -> NED, attached to the nearest fix within half the GPS "
                               f"period (largest offset {max_off * 1e3:.1f} ms)")
            if unmatched:
                warnings.append(f"{unmatched} GPS velocity messages on {topic} have no fix within half the GPS "
                                f"period and were not used")

    # ---- magnetometer ----
    mag = None
    mag_ids, mcols, _md = columns("mag")
    if mag_ids and len(mcols.get("log_time", ())):
        topic = infos[mag_ids[0]].topic
        record = scan.record = f"topic {topic}"
        mt, mcols, _c = timed("mag", mcols, topic)
        mag = Mag(t=rel(mt), field=mcols["magnetic_field"] * flip)
        conversions.append(f"magnetometer {topic}: " + ("axes taken as FRD, no flip" if frd else "FLU -> FRD"))
        overlap_check("mag", mt, topic)
        for c in mag_ids:
            stream_info[c] = {"role": "mag", "frame": frame, "units": "T", "t": mt}

    # ---- truth ----
    truth = None
    tr_ids, tcols, tdec = columns("truth")
    if tr_ids and len(tcols.get("log_time", ())):
        topic = infos[tr_ids[0]].topic
        record = scan.record = f"topic {topic}"
        tt, tcols, _c = timed("truth", tcols, topic)
        sinfo = {"role": "truth", "units": None, "t": tt}
        try:
            if infos[tr_ids[0]].name == S_TRUTH:
                truth = _truth_json(tcols, tt, rel, path, record)
                sinfo.update(frame="NED/FRD", units="deg, m, m/s")
            elif infos[tr_ids[0]].name == S_TRUTH_CDR:
                truth = _truth_cdr(tcols, tt, rel)
                sinfo.update(frame="NED/FRD", units="deg, m, m/s")
            else:
                truth, tconv, twarn, tframe = _truth_odometry(tcols, tt, rel, tdec, gps, gps_t, topic)
                if tconv:
                    conversions.append(tconv)
                warnings.extend(twarn)
                sinfo.update(frame=tframe, units="m, m/s")
                if truth is None:
                    sinfo.update(role=None, note="not used (see warnings)")
        except LogError:
            raise
        except (ValueError, KeyError, IndexError, TypeError) as e:
            raise LogError(path, record, f"cannot convert the truth: {type(e).__name__}: {e}") from None
        if truth is not None:
            overlap_check("truth", tt, topic)
        for c in tr_ids:
            stream_info[c] = sinfo

    # ---- odometer ----
    odo = None
    od_ids, ocols, _od = columns("odom")
    if od_ids and len(ocols.get("log_time", ())):
        topic = infos[od_ids[0]].topic
        record = scan.record = f"topic {topic}"
        ot, ocols, _c = timed("odom", ocols, topic)
        odo = Odometer(t=rel(ot), speed=np.asarray(ocols["linear"], float)[:, 0].copy())
        conversions.append(f"odometer {topic} ({infos[od_ids[0]].schema}): speed = twist linear.x (body frame, "
                           "x forward in FLU and FRD)")
        overlap_check("odom", ot, topic)
        for c in od_ids:
            stream_info[c] = {"role": "odometer", "frame": "body x (forward)", "units": "m/s", "t": ot}

    conversions.append("time: MCAP log time (--time log)" if use_log else
                       "time: header.stamp (MCAP log time where the stamp is 0)")
    # ---- streams ----
    streams = []
    for cid in sorted(infos):
        i = infos[cid]
        s = stream_info.get(cid)
        note = notes.get(cid) or (f"not used: {i.why}" if i.why and s is None else None)
        dec = decoders.get(cid)
        if dec is not None and dec.notes:
            note = "; ".join(([note] if note else []) + dec.notes)
        if s is not None:
            t = s["t"]
            tf, tl = (float(rel(t[0])), float(rel(t[-1]))) if len(t) else (None, None)
            if s.get("note"):
                note = s["note"]
        else:
            tf = float(rel(scan.lt_min[cid])) if cid in scan.lt_min else None
            tl = float(rel(scan.lt_max[cid])) if cid in scan.lt_max else None
            if i.role is not None and note is None and i.decodable and i.count:
                note = "not used (another topic was chosen)"
        frames = sorted(dec.strings.get("frame_id", ())) if dec is not None else []
        fr = (s or {}).get("frame")
        if frames and s is not None:
            more = ", ..." if len(frames) > 3 else ""
            fr = f"{fr}; frame_id {', '.join(repr(x) for x in frames[:3])}{more}" if fr else \
                f"frame_id {', '.join(repr(x) for x in frames[:3])}{more}"
        streams.append({"source": i.topic, "schema": i.schema, "count": int(i.count or 0),
                        "role": (s or {}).get("role"), "frame": fr, "units": (s or {}).get("units"),
                        "t_first": tf, "t_last": tl, "note": note})
    meta["format"] = "mcap"
    meta["conversions"] = conversions
    meta["streams"] = streams
    if warnings:
        meta["warnings"] = warnings
    return Log(imu=imu, gps=gps, mag=mag, truth=truth, t0_ns=t0, time_base=time_base, meta=meta, odometer=odo)


def _fix_covariance(cov9: np.ndarray, ctype: np.ndarray) -> tuple[np.ndarray | None, str | None]:
    """NavSatFix/LocationFix covariance (ENU, row-major) -> (M, 3, 3) NED with NaN where unknown
    (type 0, unknown type, non-finite, or a non-positive variance); None when no row is known."""
    m = len(cov9)
    pc = cov_ned_to_enu(np.asarray(cov9, float).reshape(m, 3, 3))
    ctype = np.asarray(ctype)
    diag = ctype == 2
    if diag.any():
        d = np.diagonal(pc[diag], axis1=1, axis2=2)
        pc[diag] = d[:, :, None] * np.eye(3)
    known = (ctype >= 1) & (ctype <= 3)
    # all zero (or NaN) with a type: unknown; a negative variance or a matrix that is not positive
    # definite is kept for the validation stage to refuse (gps-cov-invalid), not read as unknown
    valid = np.isfinite(pc).all(axis=(1, 2)) & ~(pc == 0).all(axis=(1, 2))
    badk = known & ~valid
    odd = (ctype > 3)
    pc[~(known & valid)] = np.nan
    notes = []
    if badk.any():
        notes.append(f"{int(badk.sum())} fixes with a covariance type but no usable covariance (NaN or "
                     f"all zero): treated as unknown")
    if odd.any():
        notes.append(f"{int(odd.sum())} fixes with an unknown position_covariance_type: treated as unknown")
    note = "; ".join(notes) or None
    if not (known & valid).any():
        return None, note
    return pc, note


def _attach(fix_t, vt, v, cv):
    """Velocity rows attached to the nearest fix within half the median GPS period (one per fix,
    the nearest). Returns (vel (M,3), vel_cov (M,3,3), unmatched count, largest offset s)."""
    m = len(fix_t)
    vel = np.full((m, 3), np.nan)
    vel_cov = np.full((m, 3, 3), np.nan)
    if m == 0 or len(vt) == 0:
        return vel, vel_cov, len(vt), 0.0
    d = np.diff(fix_t)
    d = d[d > 0]
    tol = float(np.median(d)) / 2 if len(d) else 0.5e9
    j = np.clip(np.searchsorted(fix_t, vt), 0, m - 1)
    jm = np.clip(j - 1, 0, m - 1)
    dj = np.abs(fix_t[j] - vt)
    djm = np.abs(fix_t[jm] - vt)
    pick = np.where(djm < dj, jm, j)
    off = np.minimum(dj, djm)
    hit = (off < tol) | (off == 0)
    idx = np.flatnonzero(hit)
    o = idx[np.lexsort((off[idx], pick[idx]))]          # by fix, nearest first
    first = np.concatenate([[True], pick[o][1:] != pick[o][:-1]]) if len(o) else np.zeros(0, bool)
    use = o[first]
    vel[pick[use]] = v[use]
    vel_cov[pick[use]] = cv[use]
    return vel, vel_cov, int(len(vt) - len(use)), float(off[use].max() / 1e9) if len(use) else 0.0


def _truth_json(cols, t, rel, path, record) -> Truth:
    def c(*p):                              # (columns are released as they are used)
        if p not in cols:
            raise LogError(path, record, f"truth field {'.'.join(p)} missing")
        return np.asarray(cols.pop(p), dtype=float)
    d = {"lat": c("latitude"), "lon": c("longitude"), "h": c("altitude"),
         "vel": np.column_stack([c("velocity_ned", k) for k in ("north", "east", "down")]),
         "quat": np.column_stack([c("orientation", k) for k in "wxyz"])}
    for name in ("bias_accel", "bias_gyro"):
        if all((name, k) in cols for k in "xyz"):
            d[name] = np.column_stack([c(name, k) for k in "xyz"])
    cols.clear()
    np.radians(d["lat"], out=d["lat"])
    np.radians(d["lon"], out=d["lon"])
    return Truth(t=rel(t), lat=d["lat"], lon=d["lon"], h=d["h"], vel=d["vel"],
                 quat=d["quat"], bias_accel=d.get("bias_accel"), bias_gyro=d.get("bias_gyro"))


def _truth_cdr(cols, t, rel) -> Truth:
    """insgps_msgs/msg/Truth columns -> Truth (lat/lon deg -> rad; a bias that is NaN in every
    message is absent)."""
    f = lambda k: np.ascontiguousarray(cols.pop(k), dtype=float)     # noqa: E731
    lat, lon, h = f("latitude"), f("longitude"), f("altitude")
    vel, quat = f("velocity_ned"), f("orientation")
    b = {k: f(k) for k in ("bias_accel", "bias_gyro")}
    cols.clear()
    b = {k: (None if np.isnan(v).all() else v) for k, v in b.items()}
    np.radians(lat, out=lat)
    np.radians(lon, out=lon)
    return Truth(t=rel(t), lat=lat, lon=lon, h=h, vel=vel, quat=quat, bias_accel=b["bias_accel"],
                 bias_gyro=b["bias_gyro"])


_T = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])   # ENU <-> NED
_F = np.diag([1.0, -1.0, -1.0])                                      # FLU <-> FRD


def _truth_odometry(cols, t, rel, dec, gps, gps_t, topic):
    """nav_msgs/Odometry -> Truth. Returns (truth or None, conversion line, warnings, frame text)."""
    from ...earth import dcm_ned_to_ecef, ecef_to_geodetic, geodetic_to_local_ned, local_ned_to_geodetic
    from ...rotation import dcm_to_quat, quat_to_dcm

    warns = []
    frames = sorted(dec.strings.get("frame_id", ())) if dec is not None else []
    childs = sorted(dec.strings.get("child_frame_id", ())) if dec is not None else []
    parent = frames[0] if frames else ""
    child = childs[0] if childs else ""
    if len(frames) > 1 or len(childs) > 1:
        warns.append(f"truth {topic}: several frame ids ({', '.join(frames)} / {', '.join(childs)}); "
                     f"all messages are read as {parent!r} -> {child!r}")
    q = np.asarray(cols["orientation"], float)                         # x, y, z, w
    nq = np.linalg.norm(q, axis=1)
    good = np.isfinite(q).all(axis=1) & (nq > 1e-6) & np.isfinite(cols["position"]).all(axis=1)
    if not good.all():
        warns.append(f"truth {topic}: {int((~good).sum())} messages without a valid pose dropped")
    t = t[good]
    if not len(t):
        return None, None, warns + [f"truth {topic} not used: no valid pose"], None
    q = q[good] / nq[good, None]
    pos = np.asarray(cols["position"], float)[good]
    v_child = np.asarray(cols["linear"], float)[good]
    r = quat_to_dcm(q[:, [3, 0, 1, 2]])                                  # C_child^parent
    child_frd = child.lower().endswith("frd")
    fb = np.eye(3) if child_frd else _F
    pl = parent.lower()
    ecef = pl in ("earth", "ecef") or "ecef" in pl
    local_ned = (pl == "ned" or pl.endswith("_ned")) and not ecef
    cname = "FRD" if child_frd else "FLU"
    if ecef:
        lat, lon, h = ecef_to_geodetic(pos)
        cbn = np.swapaxes(dcm_ned_to_ecef(lat, lon), -1, -2) @ r @ fb
        conv = (f"truth {topic} (nav_msgs/Odometry): position ECEF ({parent!r}) -> geodetic; orientation "
                f"{child!r} ({cname}) in ECEF -> q_b^n FRD -> NED; twist ({child!r} frame) -> NED")
        tframe = f"ECEF -> geodetic, {cname} -> FRD"
    else:
        if gps is None or gps_t is None or not len(gps_t):
            return None, None, warns + [f"truth {topic} not used: its positions are in the local frame {parent!r} "
                                        f"and there is no GPS fix to place that frame's origin"], None
        inside = np.flatnonzero((gps_t >= t[0]) & (gps_t <= t[-1]))
        if not len(inside):
            return None, None, warns + [f"truth {topic} not used: its positions are in the local frame {parent!r} "
                                        f"and no GPS fix falls in its time span to place that frame's origin"], None
        k = int(inside[0])
        tg = gps_t[k]
        p_at = np.array([np.interp(tg, t, pos[:, a]) for a in range(3)])
        tn = np.eye(3) if local_ned else _T
        ned = pos @ tn.T
        p_ned = tn @ p_at
        g = (float(gps.lat[k]), float(gps.lon[k]), float(gps.h[k]))
        lat0, lon0, h0 = local_ned_to_geodetic(-p_ned, *g)
        for _ in range(3):            # the local axes at the origin, not at the fix
            resid = geodetic_to_local_ned(*g, lat0, lon0, h0) - p_ned
            lat0, lon0, h0 = local_ned_to_geodetic(resid, lat0, lon0, h0)
        lat0, lon0, h0 = float(lat0), float(lon0), float(h0)
        lat, lon, h = local_ned_to_geodetic(ned, lat0, lon0, h0)
        cbn = tn @ r @ fb
        axes = "NED" if local_ned else "ENU"
        warns.append(f"truth {topic}: positions are in the local frame {parent!r}, assumed {axes}-aligned; its "
                     f"origin was placed so that the odometry matches the GPS fix at t = {rel(tg):.3f} s "
                     f"(lat {np.degrees(lat0):.7f}, lon {np.degrees(lon0):.7f}, h {h0:.2f} m; antenna lever arm "
                     f"ignored)")
        conv = (f"truth {topic} (nav_msgs/Odometry): local {axes} frame {parent!r} -> geodetic (origin from GPS); "
                f"orientation {child!r} ({cname}) -> q_b^n FRD -> NED; twist ({child!r} frame) -> NED")
        tframe = f"local {axes} -> geodetic, {cname} -> FRD"
    vel = np.einsum("nij,nj->ni", cbn, v_child @ fb.T)
    quat = dcm_to_quat(cbn)
    return (Truth(t=rel(t), lat=np.asarray(lat, float), lon=np.asarray(lon, float), h=np.asarray(h, float), vel=vel,
                  quat=quat), conv, warns, tframe)
