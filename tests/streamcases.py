"""Cases and comparisons shared by the chunk-by-chunk tests (test_stream, test_rts_stream,
test_validate_stream, test_aiding_stream): one copy of the gate-recovery log, of the nested-value
comparison and of the replay's report that keeps what it is told."""

from __future__ import annotations

import math

import numpy as np
import pytest

from insgps_cli import config
from insgps_cli.estimators.init import initial_state
from insgps_cli.outages import remove_gps
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate, physical_tuning
from insgps_cli.sim.trajectory import scenario


def gate_recovery_case():
    """(log, cfg, init, k80): a consumer figure-8 with 4 Hz cm-level fixes, an outage 50-80 s and a
    deliberately overconfident IMU tuning (noise x0.1), so that the returning fixes are rejected and
    the filter re-anchors; k80 is the IMU row between the first returning fixes (for a chunk boundary)."""
    sig = (0.02, 0.02, 0.04)
    lg = generate(scenario("figure8", duration=100.0), imu_rate=100.0, imu_spec=sensors.get_preset("consumer"),
                  preset_name="consumer", gps_spec=gnss.GpsSpec(rate=4.0, sigma_pos=sig, sigma_vel=(0.02,) * 3),
                  gps_preset="", mag_spec=None, seed=3)
    lg, _ = remove_gps(lg, [(50.0, 80.0)])
    phys = physical_tuning(lg.meta, lg.imu)
    phys["gps"] = {**phys["gps"], "sigma_pos": list(sig), "sigma_vel": [0.02] * 3}
    doc, _ = config.resolve(None, {}, None, phys)
    for k in ("arw", "vrw", "gyro_bias_rw", "accel_bias_rw"):
        doc["imu"][k] *= 0.1
    cfg = config.to_si(doc)
    init = initial_state(lg, cfg, "truth")
    return lg, cfg, init, int(np.searchsorted(lg.imu.t, 80.1))


def assert_close_tree(a, b, rel, abs_, path=""):
    """Nested dicts/lists equal, floats to rel/abs_ (NaN equals NaN), everything else exactly."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), (path, a, b)
        for k in a:
            assert_close_tree(a[k], b[k], rel, abs_, f"{path}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_close_tree(x, y, rel, abs_, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=rel, abs=abs_), (path, a, b)
    else:
        assert a == b, (path, a, b)


def drop_times(x):
    """A replay summary without its timing fields (wall times, the timing block, the spilled bytes):
    what two runs of the same replay must agree on."""
    if isinstance(x, dict):
        return {k: drop_times(v) for k, v in x.items() if not (k.endswith("_s") or k in ("timing", "spilled_bytes"))}
    if isinstance(x, list):
        return [drop_times(v) for v in x]
    return x


def assert_same_replay(a, b):
    """Two replays (tests' _replay: summary, export, warnings, report lines, recorded series) equal:
    the summary to the bit, every recorded series' times and values (NaN where NaN)."""
    import json

    import numpy as np

    assert json.dumps(a[0], sort_keys=True) == json.dumps(b[0], sort_keys=True)
    assert a[1] == b[1] and a[2] == b[2] and a[3] == b[3]
    sa, sb = a[4], b[4]
    assert sorted(sa) == sorted(sb)
    for k in sa:
        assert np.array_equal(np.asarray(sa[k][0]), np.asarray(sb[k][0])), k
        assert np.array_equal(np.asarray(sa[k][1]), np.asarray(sb[k][1]), equal_nan=True), k


class ListReport:
    """A pipeline.Report keeping the lines, warnings and summaries (in-process replays)."""

    def __init__(self):
        self.lines, self.warnings = [], []

    def line(self, text):
        self.lines.append(text)

    def warning(self, text):
        self.warnings.append(text)

    def config(self, toml_text):
        pass

    def summaries(self, summaries):
        self.s = summaries

    def pooled(self, passes):
        pass

    def progress(self, name):
        return None
