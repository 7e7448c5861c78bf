"""Foxglove LocationFix in JSON and in protobuf (fields found in the channel's own FileDescriptorSet)."""

from __future__ import annotations

import json
import struct

import numpy as np

from .decoder import _Decoder
from .roles import S_LOCFIX


def _num(v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError("not a number")
    return float(v)


class _LocationFixJsonDecoder(_Decoder):
    """``foxglove.LocationFix`` as JSON."""

    def decode_mat(self, mat):
        k = len(mat)
        ok = np.zeros(k, bool)
        st = np.zeros(k, np.int64)
        lat, lon, alt = np.full(k, np.nan), np.full(k, np.nan), np.full(k, np.nan)
        cov = np.full((k, 9), np.nan)
        ctype = np.zeros(k, np.uint8)
        vel = np.full((k, 3), np.nan)
        rows = [r.tobytes() for r in mat]
        try:
            objs = json.loads(b"[" + b",".join(rows) + b"]")
        except ValueError:
            objs = []
            for r in rows:
                try:
                    objs.append(json.loads(r))
                except ValueError:
                    objs.append(None)
        frames = self.strings.setdefault("frame_id", set())
        for i, o in enumerate(objs):
            try:
                if not isinstance(o, dict):
                    raise ValueError("not a JSON object")
                lat[i], lon[i], alt[i] = _num(o["latitude"]), _num(o["longitude"]), _num(o["altitude"])
                ts = o.get("timestamp")
                if isinstance(ts, dict):
                    ns = ts.get("nsec", ts.get("nanosec", 0))
                    st[i] = int(_num(ts.get("sec", 0))) * 1_000_000_000 + int(_num(ns))
                c = o.get("position_covariance")
                if isinstance(c, list) and len(c) == 9:
                    cov[i] = [_num(x) if x is not None else np.nan for x in c]
                t = o.get("position_covariance_type", 0)
                ctype[i] = int(t) if isinstance(t, int) and 0 <= t < 256 else 255
                v = o.get("velocity")
                if isinstance(v, dict):
                    vel[i] = [_num(v[a]) for a in "xyz"]
                if len(frames) < 8 and isinstance(o.get("frame_id"), str):
                    frames.add(o["frame_id"])
                ok[i] = True
            except (KeyError, ValueError, TypeError, OverflowError) as e:
                self.bad_why = self.bad_why or f"{type(e).__name__}: {e}"
        return ok, {"stamp": st, "latitude": lat, "longitude": lon, "altitude": alt, "position_covariance": cov,
                    "position_covariance_type": ctype, "velocity": vel}


def _varint(b: bytes, i: int) -> tuple[int, int]:
    """A protobuf base-128 varint at ``b[i]``: (value, index after it)."""
    v = shift = 0
    while True:
        if i >= len(b) or shift > 63:
            raise ValueError("truncated or overlong varint")
        c = b[i]
        i += 1
        v |= (c & 0x7F) << shift
        if c < 0x80:
            return v, i
        shift += 7


def _pb_fields(b: bytes):
    """The top-level fields of one protobuf message: (field number, wire type, value) with value an
    int (varint), or the bytes of a fixed64 / fixed32 / length-delimited field."""
    i, n = 0, len(b)
    while i < n:
        key, i = _varint(b, i)
        f, wt = key >> 3, key & 7
        if wt == 0:
            v, i = _varint(b, i)
        elif wt in (1, 5):
            w = 8 if wt == 1 else 4
            v, i = b[i:i + w], i + w
        elif wt == 2:
            ln, i = _varint(b, i)
            v, i = b[i:i + ln], i + ln
        else:
            raise ValueError(f"field {f}: unsupported wire type {wt}")
        if i > n or f == 0:
            raise ValueError(f"field {f} overruns the message" if f else "field number 0")
        yield f, wt, v


#: field numbers of foxglove/schemas LocationFix.proto (used when the schema's descriptor is unreadable)
_LOCFIX_FIELDS = {"latitude": 1, "longitude": 2, "altitude": 3, "position_covariance": 4,
                  "position_covariance_type": 5, "timestamp": 6, "frame_id": 7}


def _pb_message_fields(fds: bytes, full_name: str) -> dict[str, int] | None:
    """Field name -> number of the message ``full_name`` (e.g. "foxglove.LocationFix") in a
    serialized google.protobuf.FileDescriptorSet (an MCAP protobuf schema's data: file = 1;
    FileDescriptorProto package = 2, message_type = 4; DescriptorProto name = 1, field = 2,
    nested_type = 3; FieldDescriptorProto name = 1, number = 3). None when absent or unreadable."""

    def find(msgs, prefix):
        for m in msgs:
            name, fields, nested = None, {}, []
            for h, wt, v in _pb_fields(m):
                if h == 1 and wt == 2:
                    name = v.decode()
                elif h == 2 and wt == 2:
                    fname = num = None
                    for i, wt2, u in _pb_fields(v):
                        if i == 1 and wt2 == 2:
                            fname = u.decode()
                        elif i == 3 and wt2 == 0:
                            num = u
                    if fname and num:
                        fields[fname] = num
                elif h == 3 and wt == 2:
                    nested.append(v)
            full = f"{prefix}.{name}" if prefix else name
            if full == full_name:
                return fields
            got = find(nested, full)
            if got is not None:
                return got
        return None

    try:
        for f, wt, fdp in _pb_fields(bytes(fds)):
            if f != 1 or wt != 2:
                continue
            pkg, msgs = "", []
            for g, wt2, v in _pb_fields(fdp):
                if g == 2 and wt2 == 2:
                    pkg = v.decode()
                elif g == 4 and wt2 == 2:
                    msgs.append(v)
            got = find(msgs, pkg)
            if got is not None:
                return got
    except (ValueError, UnicodeError):
        return None
    return None


class _LocationFixProtobufDecoder(_Decoder):
    """``foxglove.LocationFix`` as protobuf (as the Foxglove SDK logs it). Fields are found by name
    through the schema's own descriptor (the schema has changed between versions: field 11 is
    ``velocity``, a foxglove.Vector3 in ENU, in some and ``heading_variance`` in others), and by the
    numbers of LocationFix.proto when the descriptor is unreadable. Absent fields take proto3's
    defaults (0, no covariance); heading, colour and metadata are not used."""

    def __init__(self, name, schema, topic):
        super().__init__(name, schema, topic)
        data = schema.data if schema is not None else b""
        fields = _pb_message_fields(data, S_LOCFIX) or _LOCFIX_FIELDS
        self.by_num = {v: k for k, v in fields.items()}
        vec = _pb_message_fields(data, "foxglove.Vector3") or {"x": 1, "y": 2, "z": 3}
        self.vec = [vec.get(a) for a in "xyz"]

    def decode_mat(self, mat):
        k = len(mat)
        ok = np.zeros(k, bool)
        st = np.zeros(k, np.int64)
        geo = {"latitude": np.zeros(k), "longitude": np.zeros(k), "altitude": np.zeros(k)}
        cov = np.full((k, 9), np.nan)
        ctype = np.zeros(k, np.uint8)
        vel = np.full((k, 3), np.nan)
        frames = self.strings.setdefault("frame_id", set())
        f64 = struct.Struct("<d").unpack
        for i in range(k):
            try:
                c: list[float] = []
                for f, wt, v in _pb_fields(mat[i].tobytes()):
                    name = self.by_num.get(f)
                    if name is None:
                        continue
                    if name in geo and wt == 1:
                        geo[name][i] = f64(v)[0]
                    elif name == "position_covariance" and wt == 2:
                        if len(v) % 8:
                            raise ValueError("position_covariance is not a whole number of doubles")
                        c.extend(np.frombuffer(v, "<f8").tolist())
                    elif name == "position_covariance" and wt == 1:
                        c.append(f64(v)[0])
                    elif name == "position_covariance_type" and wt == 0:
                        ctype[i] = v if v < 256 else 255
                    elif name == "timestamp" and wt == 2:
                        sec = ns = 0
                        for g, wt2, u in _pb_fields(v):
                            if g == 1 and wt2 == 0:
                                sec = u - (1 << 64) if u >= 1 << 63 else u
                            elif g == 2 and wt2 == 0:
                                ns = u - (1 << 64) if u >= 1 << 63 else u
                        st[i] = sec * 1_000_000_000 + ns
                    elif name == "frame_id" and wt == 2:
                        if len(frames) < 8:
                            frames.add(v.decode("utf-8", "replace"))
                    elif name == "velocity" and wt == 2:
                        xyz = [0.0, 0.0, 0.0]
                        for g, wt2, u in _pb_fields(v):
                            if wt2 == 1 and g in self.vec:
                                xyz[self.vec.index(g)] = f64(u)[0]
                        vel[i] = xyz
                    elif name in _LOCFIX_FIELDS or name == "velocity":
                        raise ValueError(f"{name} (field {f}) has wire type {wt}, not the one its schema gives")
                if len(c) == 9:
                    cov[i] = c
                elif c:
                    raise ValueError(f"position_covariance has {len(c)} values, not 9")
                ok[i] = True
            except (ValueError, struct.error) as e:
                self.bad_why = self.bad_why or f"protobuf: {e}"
        return ok, {"stamp": st, **geo, "position_covariance": cov, "position_covariance_type": ctype,
                    "velocity": vel}
