"""KF-GINS datasets laid out as their users lay them out: the YAML's relative paths resolved against
the YAML's folder (a dataset copied flat with its YAML, KF-GINS's own repository layout, the current
folder last), a folder holding the YAML read through it, a missing file named in one line."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from insgps_cli.errors import LogError
from insgps_cli.io import read_log
from test_io_text import SOW0, write_kfgins

YAML = ("# KF-GINS configuration file\nimupath: \"./dataset/IMU-A15.txt\"\ngnsspath: \"./dataset/GNSS-RTK.txt\"\n"
        "outputpath: \"./dataset\"\nimudatalen: 7\nimudatarate: 100\nstarttime: {start}\nendtime: -1\n"
        "imunoise:\n  arw: [0.003, 0.003, 0.003]\nantlever:  [ 0.136, -0.301, -0.184 ]\n")


@pytest.fixture(scope="module")
def sim_log():
    import dataclasses

    from insgps_cli.sim import gnss, sensors
    from insgps_cli.sim.generate import generate
    from insgps_cli.sim.trajectory import scenario

    gps = dataclasses.replace(gnss.get_gps_preset("realistic"), lever_arm=(0.136, -0.301, -0.184))   # the YAML's
    return generate(scenario("circle", duration=30.0), imu_rate=100, imu_spec=sensors.get_preset("tactical"),
                    preset_name="tactical", gps_spec=gps, gps_preset="realistic", mag_spec=None, seed=5)


def _flat(folder, sim_log, start=SOW0 + 2.0):
    """The KF-GINS example copied flat: data files and the YAML (paths still ./dataset/...) in one folder."""
    write_kfgins(folder, sim_log)
    (folder / "kf-gins.yaml").write_text(YAML.format(start=start))
    return folder


def test_flat_copy_resolves_beside_the_yaml(tmp_path, sim_log, monkeypatch):
    ds = _flat(tmp_path / "copy", sim_log)
    monkeypatch.chdir(tmp_path)            # ./dataset/ does not exist here
    for log_arg in (ds / "kf-gins.yaml", ds):          # the YAML, or the folder holding it
        log = read_log(log_arg)
        assert log.meta["lever_arm"] == [0.136, -0.301, -0.184]          # read through the YAML
        assert log.t0_ns == int(round((SOW0 + 2.0) * 1e9))               # its starttime applied
        assert len(log.imu.t) == int(np.sum(sim_log.imu.t >= 2.0 - 1e-9))
        assert log.truth is not None
        notes = [c for c in log.meta["conversions"] if c.startswith("KF-GINS YAML: imupath")]
        assert notes and "beside the YAML" in notes[0] and str(ds / "IMU-A15.txt") in notes[0]


def test_kfgins_repository_layouts(tmp_path, sim_log, monkeypatch):
    monkeypatch.chdir(tmp_path)
    root = tmp_path / "KF-GINS"
    write_kfgins(root / "dataset", sim_log)
    (root / "config").mkdir()
    (root / "config" / "kf-gins.yaml").write_text(YAML.format(start=-1))      # config/ beside dataset/
    (root / "dataset" / "kf-gins.yaml").write_text(YAML.format(start=-1))     # and the YAML inside dataset/
    for y in (root / "config" / "kf-gins.yaml", root / "dataset" / "kf-gins.yaml"):
        log = read_log(y)
        assert len(log.imu.t) == len(sim_log.imu.t)
        assert str(root / "dataset" / "IMU-A15.txt") in " ".join(log.meta["conversions"])


def test_current_folder_only_last(tmp_path, sim_log, monkeypatch):
    # the data only where KF-GINS itself would look: relative to the current folder
    write_kfgins(tmp_path / "run" / "dataset", sim_log)
    (tmp_path / "cfg").mkdir()
    y = tmp_path / "cfg" / "deep" / "kf-gins.yaml"
    y.parent.mkdir()
    y.write_text(YAML.format(start=-1))
    monkeypatch.chdir(tmp_path / "run")
    log = read_log(y)
    assert "relative to the current folder" in " ".join(log.meta["conversions"])
    # a file beside the YAML wins over the current folder's
    other = write_kfgins(y.parent, sim_log, names=("IMU-A15.txt", "GNSS-RTK.txt", "truth.nav"))
    lines = (other / "IMU-A15.txt").read_text().splitlines()[:1000]
    (other / "IMU-A15.txt").write_text("\n".join(lines) + "\n")
    log = read_log(y)
    assert len(log.imu.t) == 1000 and "beside the YAML" in " ".join(log.meta["conversions"])


def test_missing_imu_file_is_named_in_one_line(tmp_path, sim_log):
    ds = _flat(tmp_path / "noimu", sim_log)
    (ds / "IMU-A15.txt").unlink()
    with pytest.raises(LogError) as e:
        read_log(ds)
    msg = str(e.value)
    assert "imupath" in msg and "IMU-A15.txt" in msg and "no such file" in msg and "\n" not in msg
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "replay", str(ds), "--no-recording"], cwd=tmp_path,
                       capture_output=True, text=True)
    err = p.stderr.strip().splitlines()
    assert p.returncode != 0 and len(err) == 1 and "IMU-A15.txt" in err[0] and "imupath" in err[0], p.stderr
    assert "unrecognised" not in p.stderr and "Traceback" not in p.stderr


def test_yaml_pointing_elsewhere_falls_back_to_the_folder_content(tmp_path, sim_log):
    ds = write_kfgins(tmp_path / "ds", sim_log)
    (ds / "kf-gins.yaml").write_text(YAML.format(start=-1).replace("IMU-A15.txt", "other-imu.txt"))
    log = read_log(ds)
    assert len(log.imu.t) == len(sim_log.imu.t) and "lever_arm" not in log.meta
    assert any("other-imu.txt" in w and "found by content" in w for w in log.meta["warnings"])
    (ds / "second.yaml").write_text(YAML.format(start=-1))
    with pytest.raises(LogError, match="several KF-GINS YAML files"):
        read_log(ds)


def test_flat_copy_replays_end_to_end(tmp_path, sim_log):
    ds = _flat(tmp_path / "flat", sim_log)
    (tmp_path / "elsewhere").mkdir()
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "replay", str(ds / "kf-gins.yaml"), "-e", "ekf-closed",
                        "--no-recording", "--summary-json", "s.json"], cwd=tmp_path / "elsewhere", capture_output=True,
                       text=True)
    assert p.returncode == 0, p.stderr
    assert "lever arm [0.136, -0.301, -0.184] m" in p.stdout and "== ekf-closed" in p.stdout
    import json

    s = json.loads((tmp_path / "elsewhere" / "s.json").read_text())
    e = s["estimators"][0]
    # a working filter against the .nav truth: within the GPS's own horizontal noise (2 m, 2 m sigma)
    assert 0 < e["errors"]["position_m"]["horizontal"]["rms"] < np.hypot(2.0, 2.0)
