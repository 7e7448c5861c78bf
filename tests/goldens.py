"""The golden fixtures: logs made by our own `insgps generate`, and what `insgps replay` makes of them.

`python tests/make_goldens.py` regenerates everything here on purpose; the tests in
tests/test_golden.py compare against it with per-field tolerances.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "fixtures"
GOLDEN = FIXTURES / "golden"

# name -> (generate arguments, replay arguments)
CASES = {
    "circle_tactical": (["circle", "--duration", "60", "--preset", "tactical", "--seed", "1", "--mag-rate", "10"],
                        ["-e", "ekf-closed", "-e", "ekf-open", "-e", "ins"]),
    "circle_thesis": (["circle", "--duration", "60", "--preset", "thesis", "--seed", "2", "--no-mag"],
                      ["--preset", "thesis", "-e", "ekf-closed", "-e", "ekf-open"]),
    "figure8_consumer_csv": (["figure8", "--duration", "40", "--preset", "consumer", "--seed", "3",
                              "--imu-rate", "50", "--no-mag", "--lever-arm", "0.5,0.2,-0.3"],
                             ["-e", "ekf-closed", "--gnss-outage", "15:10"]),
}


def log_path(name: str) -> Path:
    return FIXTURES / (f"{name}" if name.endswith("_csv") else f"{name}.mcap")


# decoded recording series kept in the golden (entity suffixes), decimated further to keep files small
SERIES = ("/position/north", "/error/ekf-closed/position", "/error/ekf-closed/attitude",
          "/bias/accel/x", "/innovation/ekf-closed/nis")
SERIES_STRIDE = 25

# per-field tolerances for the summary comparison: relative and absolute
RTOL = 1e-6
ATOL = 1e-9


# --- regenerated fixture logs compared by value -------------------------------------------------------
# The generator is deterministic, but not to the last bit across machines (numpy/libm builds differ in
# the last ulp: up to 7e-15 on positions of ~36 m). Everything that is not a float (MCAP header,
# schemas, channels, message counts, stamps, frame ids, CSV headers, strings) must be equal; a float
# may differ from the committed one by LOG_RTOL times (its own magnitude + the largest magnitude of its
# field, e.g. `/imu/data.angular_velocity.x` or `imu.csv:gyro_x`), so a value near zero is judged on
# its field's scale. Measured here against fixtures written elsewhere: the largest difference is 0.11 %
# of its tolerance; a 1e-9 (even 1e-11) relative change of one IMU sample or another seed fails
# (tests/test_golden.py).
LOG_RTOL = 1e-12


def _leaves(obj, key, path):
    """(field key, path, value) of every leaf of a decoded ROS 2 message or a JSON value; the field
    key drops list indices so that the elements of one array share a scale."""
    if hasattr(obj, "__slots__") and hasattr(obj, "_type"):        # mcap_ros2 dynamic message
        for k in obj.__slots__:
            if not k.startswith("_"):
                yield from _leaves(getattr(obj, k), f"{key}.{k}", f"{path}.{k}")
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from _leaves(v, f"{key}.{k}", f"{path}.{k}")
    elif isinstance(obj, (list, tuple)):
        yield "len", f"{path}.len", len(obj)
        for i, x in enumerate(obj):
            yield from _leaves(x, key, f"{path}[{i}]")
    else:
        yield key, path, obj


def _json_or_text(text):
    try:
        return json.loads(text) if text[:1] in "{[" else text
    except ValueError:
        return text


def _mcap_leaves(path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        s = r.get_summary()
        h = r.get_header()
        yield "header", "header", (h.profile, h.library)
        for x in sorted(s.schemas.values(), key=lambda x: x.name):
            yield "schema", f"schema {x.name}", (x.name, x.encoding, x.data)
        for c in sorted(s.channels.values(), key=lambda c: c.topic):
            yield "channel", f"channel {c.topic}", (c.topic, c.message_encoding, s.schemas[c.schema_id].name,
                                                     sorted(c.metadata.items()))
        yield "counts", "counts", sorted((s.channels[i].topic, n) for i, n in s.statistics.channel_message_counts.items())
        for a in r.iter_attachments():
            yield "attachment", f"attachment {a.name}", (a.name, a.media_type, a.data)
        for m in r.iter_metadata():
            for k, v in sorted(m.metadata.items()):
                yield from _leaves(_json_or_text(v), f"metadata {m.name}.{k}", f"metadata {m.name}.{k}")
        for i, (_, ch, m, msg) in enumerate(r.iter_decoded_messages()):
            where = f"message {i} ({ch.topic})"
            yield "message", where, (ch.topic, m.log_time, m.publish_time)
            yield from _leaves(msg, ch.topic, where)


def _csv_folder_leaves(folder):
    import csv

    names = sorted(p.name for p in Path(folder).iterdir())
    yield "files", "files", names
    for n in names:
        p = Path(folder) / n
        if n.endswith(".json"):
            yield from _leaves(json.loads(p.read_text(encoding="utf-8")), n, n)
            continue
        with open(p, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
        yield "header", f"{n} header", rows[0] if rows else None
        for i, row in enumerate(rows[1:], start=2):
            yield "len", f"{n} line {i}", len(row)
            for col, cell in zip(rows[0], row):
                try:
                    v = float(cell)
                except ValueError:
                    v = cell
                yield f"{n}:{col}", f"{n} line {i} {col}", v


def log_leaves(path) -> list:
    """Every value of a fixture log (an MCAP file or a CSV folder) in file order, as (field, where, value)."""
    return list(_csv_folder_leaves(path) if Path(path).is_dir() else _mcap_leaves(path))


def compare_logs(got, want, rtol=LOG_RTOL) -> float:
    """Assert that two fixture logs hold the same values (floats within ``rtol`` as described at
    LOG_RTOL); returns the largest float difference as a fraction of its bound (0 when identical)."""
    a, b = log_leaves(got), log_leaves(want)
    assert len(a) == len(b), f"{got}: {len(a)} values against {len(b)} in {want}"
    pairs, scale = [], {}
    for (ka, wa, va), (kb, wb, vb) in zip(a, b):
        assert (ka, wa) == (kb, wb), f"{got}: {wa} where {want} has {wb}"
        if isinstance(vb, float) and isinstance(va, float):
            pairs.append((kb, wb, va, vb))
            if math.isfinite(vb):
                scale[kb] = max(scale.get(kb, 0.0), abs(vb))
        else:
            assert va == vb, f"{got}: {wb} is {va!r}, {want} has {vb!r}"
    worst = 0.0
    for k, w, va, vb in pairs:
        if va == vb or (math.isnan(va) and math.isnan(vb)):
            continue
        bound = rtol * (abs(vb) + scale.get(k, 0.0))
        frac = abs(va - vb) / bound if bound > 0 else math.inf
        assert frac <= 1.0, f"{got}: {w} is {va!r}, {want} has {vb!r} (tolerance {bound:.3g})"
        worst = max(worst, frac)
    return worst
