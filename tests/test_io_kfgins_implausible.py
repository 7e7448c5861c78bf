"""KF-GINS IMU lines beyond the reader's plausibility limit (io/kfgins.py ``_implausible``): an
increment above 10 rad or 10 m/s in one step is no IMU's. One such line (a corrupted digit), or two in a
row, that is an isolated spike (insgps_cli/spikes.py's detector on the increments) is repaired from its
neighbours with one warning line; the file is read. Many such lines, or one that is not isolated, refuse
the file with one line naming it and the line. The repair keeps the record's integrated specific force
(the sum of dv, against the generator's values); dropping the line would lose the interval's g dt."""

from __future__ import annotations

import numpy as np
import pytest
from test_cli import run
from test_io_text import SOW0, write_kfgins
from test_source_text import _falls_back

from insgps_cli.errors import LogError
from insgps_cli.io import kfgins, read_log
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate
from insgps_cli.sim.trajectory import scenario

IMU = "IMU-A15.txt"


@pytest.fixture(scope="module")
def sim():
    """30 s circle at 200 Hz (6001 lines: at most 6 implausible ones are repaired)."""
    return generate(scenario("circle", duration=30.0), imu_rate=200.0, imu_spec=sensors.get_preset("tactical"),
                    preset_name="tactical", gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                    mag_spec=None, seed=4)


def _damaged(tmp_path, sim, edits: dict, name="ds"):
    """The dataset with ``edits`` {line index (0-based row): {column (1-6): value}} in its IMU file."""
    d = write_kfgins(tmp_path / name, sim)
    p = d / IMU
    lines = p.read_text().split("\n")
    for k, cols in edits.items():
        f = lines[k].split()
        for j, v in cols.items():
            f[j] = repr(float(v))
        lines[k] = " ".join(f)
    p.write_text("\n".join(lines))
    return d


@pytest.mark.parametrize("row,col", [(3000, 4), (3001, 2), (0, 6), (6000, 5)],
                         ids=["dv x", "dtheta y", "first line dv z", "last line dv y"])
def test_one_implausible_line_is_repaired(tmp_path, sim, row, col):
    clean = read_log(write_kfgins(tmp_path / "clean", sim))
    d = _damaged(tmp_path, sim, {row: {col: 48.9}})
    before = (d / IMU).read_bytes()
    log = read_log(d)
    w = [x for x in log.meta["warnings"] if "beyond 10 rad or 10 m/s" in x]
    assert len(w) == 1 and "\n" not in w[0] and IMU in w[0] and f"line {row + 1}," in w[0] and "48.9" in w[0], w
    name, ax = ("dtheta", col - 1) if col <= 3 else ("dv", col - 4)
    x, ref = getattr(log.imu, name), getattr(clean.imu, name)
    # the repaired value: the mean of its as-read neighbours (the one neighbour at an end)
    nb = [ref[i, ax] for i in (row - 1, row + 1) if 0 <= i < len(ref)]
    assert x[row, ax] == np.mean(nb) if len(nb) == 2 else x[row, ax] == nb[0]
    # nothing else changed, the rates follow the repaired increment
    mask = np.ones(x.shape, bool)
    mask[row, ax] = False
    assert np.array_equal(x[mask], ref[mask])
    for other in ("dtheta", "dv") if name == "dv" else ("dv",):
        if other != name:
            assert np.array_equal(getattr(log.imu, other), getattr(clean.imu, other))
    rate = log.imu.accel if name == "dv" else log.imu.gyro
    dt = np.diff(clean.imu.t)[row - 1] if row else np.median(np.diff(clean.imu.t))
    assert rate[row, ax] == pytest.approx(x[row, ax] / dt, rel=1e-9)
    # the integrated specific force / rotation against the generator's: the repair is off by the
    # interval's change (|true - mean of neighbours|), a dropped line would miss the whole interval
    true = getattr(sim.imu, name)
    err = abs(np.sum(x[:, ax]) - np.sum(true[:, ax]))
    assert err <= np.abs(np.diff(true[:, ax])).max() + 1e-15
    assert (d / IMU).read_bytes() == before                  # the file is never rewritten


def test_dropping_the_line_would_lose_the_interval(tmp_path, sim):
    """The argument for repairing: the same line dropped misses its g dt of specific force (4.9 cm/s
    in the vertical of a level 5 ms interval) and halves the next row's accelerometer."""
    d = write_kfgins(tmp_path / "drop", sim)
    p = d / IMU
    lines = p.read_text().split("\n")
    p.write_text("\n".join(lines[:3000] + lines[3001:]))
    drop = read_log(d).imu
    true = sim.imu
    dz = abs(np.sum(drop.dv[:, 2]) - np.sum(true.dv[:, 2]))
    assert dz > 0.8 * abs(true.dv[3000, 2]) and abs(true.dv[3000, 2]) > 0.04
    rep = read_log(_damaged(tmp_path, sim, {3000: {6: 48.9}})).imu
    assert abs(np.sum(rep.dv[:, 2]) - np.sum(true.dv[:, 2])) < 0.01 * dz
    assert drop.accel[3000, 2] == pytest.approx(0.5 * true.accel[3001, 2], rel=0.05)


def test_replay_of_a_repaired_line_is_the_clean_replay(tmp_path, sim):
    """The CLI: exit 0, the one warning line on stderr, the error figures of the clean dataset."""
    clean = write_kfgins(tmp_path / "clean", sim)
    d = _damaged(tmp_path, sim, {3000: {4: 48.9}})
    outs = []
    for p in (clean, d):
        rc, out, err = run("replay", str(p), "-e", "ekf-closed", "--no-recording", cwd=tmp_path)
        assert rc == 0, err
        outs.append((out, err))
    fig = [next(ln for ln in o.splitlines() if "horizontal position RMS" in ln) for o, _e in outs]
    assert fig[0] == fig[1]
    w = [ln for ln in outs[1][1].splitlines() if "beyond 10 rad or 10 m/s" in ln]
    assert len(w) == 1 and "line 3001" in w[0] and "Traceback" not in outs[1][1]


def test_streamed_read_gives_way_to_the_whole_read(tmp_path, sim):
    """The streamed KF-GINS scan does not repair: it gives way, and the source is the whole read's."""
    d = _damaged(tmp_path, sim, {3000: {4: 48.9}})
    w = _falls_back(d)
    assert any("beyond 10 rad or 10 m/s" in x for x in w), w


def test_many_implausible_lines_refuse_the_file(tmp_path, sim):
    n = len(sim.imu.t)
    allowed = min(kfgins.MAX_REPAIRED, n // kfgins.REPAIR_PER)
    assert allowed == 6
    ok = _damaged(tmp_path, sim, {1000 + 500 * k: {4: 48.9} for k in range(allowed)}, "ok")
    assert f"{allowed} lines with an increment" in " ".join(read_log(ok).meta["warnings"])
    d = _damaged(tmp_path, sim, {1000 + 500 * k: {4: 48.9} for k in range(allowed + 1)}, "many")
    before = (d / IMU).read_bytes()
    with pytest.raises(LogError) as e:
        read_log(d)
    msg = str(e.value)
    assert "\n" not in msg and IMU in msg and "line 1001" in msg and f"on {allowed + 1} lines" in msg, msg
    rc, out, err = run("replay", str(d), "-e", "ekf-closed", "--no-recording", "-o", str(tmp_path / "x.rrd"),
                       cwd=tmp_path)
    assert rc != 0 and "Traceback" not in err and len([ln for ln in err.splitlines() if ln.strip()]) == 1, err
    assert "line 1001" in err and not (tmp_path / "x.rrd").exists()
    assert (d / IMU).read_bytes() == before


def test_two_implausible_lines_in_a_row_are_repaired(tmp_path, sim):
    """Two corrupted lines in a row (a damaged block across a line end): each replaced by the line
    between the pair's outer neighbours (spikes.py's pairs, beyond the 50 g pair floor)."""
    clean = read_log(write_kfgins(tmp_path / "clean", sim)).imu
    log = read_log(_damaged(tmp_path, sim, {3000: {4: 48.9}, 3001: {4: 23.0}}))
    w = [x for x in log.meta["warnings"] if "beyond 10 rad or 10 m/s" in x]
    assert len(w) == 1 and "2 lines" in w[0] and "line 3001," in w[0], w
    p, q = clean.dv[2999, 0], clean.dv[3002, 0]
    assert log.imu.dv[3000, 0] == pytest.approx(p + (q - p) / 3, abs=1e-15)
    assert log.imu.dv[3001, 0] == pytest.approx(p + 2 * (q - p) / 3, abs=1e-15)
    mask = np.ones(clean.dv.shape, bool)
    mask[3000:3002, 0] = False
    assert np.array_equal(log.imu.dv[mask], clean.dv[mask])
    err = abs(np.sum(log.imu.dv[:, 0]) - np.sum(sim.imu.dv[:, 0]))
    assert err <= 2 * np.abs(np.diff(sim.imu.dv[:, 0])).max()


@pytest.mark.parametrize("edits,line", [({3000: {4: 48.9}, 3001: {4: 47.0}, 3002: {4: 46.0}}, 3001),   # 3 in a row
                                        ({k: {4: 30.0 + k % 7} for k in range(100, 6001)}, 101)])   # rates
def test_implausible_lines_that_are_not_isolated_refuse_the_file(tmp_path, sim, edits, line):
    d = _damaged(tmp_path, sim, edits)
    with pytest.raises(LogError) as e:
        read_log(d)
    msg = str(e.value)
    assert "\n" not in msg and IMU in msg and f"line {line}" in msg and "not a KF-GINS IMU file" in msg, msg


def test_binary_record_is_repaired(tmp_path, sim):
    """The awesome-gins .bin form: the same repair, the warning names the record."""
    d = write_kfgins(tmp_path / "bin", sim)
    rows = np.column_stack([SOW0 + sim.imu.t, sim.imu.dtheta, sim.imu.dv]).astype("<f8")
    rows[2000, 5] = 55.0
    (d / IMU).unlink()
    (d / "IMU.bin").write_bytes(rows.tobytes())
    sow, dth, dv, w = kfgins.read_imu_file(d / "IMU.bin")
    assert len(w) == 1 and "record 2000" in w[0]
    assert dv[2000, 1] == 0.5 * (sim.imu.dv[1999, 1] + sim.imu.dv[2001, 1])
