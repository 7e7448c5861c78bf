"""[gps] velocity_delay (insgps_cli/gnss_model.py): the lag of a receiver's velocity behind its fix
stamps, measured from the fixes alone and undone by interpolation, against trajectories whose velocity
is known in closed form (independent of the code: the positions and the velocities are written from
the same formulas, the velocity rows as the mean over the epoch interval, as RTKLIB's are)."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from insgps_cli import config as cfgmod
from insgps_cli import earth
from insgps_cli.errors import ConfigError
from insgps_cli.gnss_model import estimate_velocity_delay, retime_velocity
from insgps_cli.log import Gps

LAT0, LON0, H0 = math.radians(40.0), math.radians(-105.0), 1600.0
STEP = 0.25


def _traj(t):
    """NED position and velocity of a car on a 40 m circle at 8 m/s with a slow speed change."""
    w = 0.2 + 0.05 * np.sin(0.05 * t)                  # rad/s
    phase = 0.2 * t - (0.05 / 0.05) * np.cos(0.05 * t)  # integral of w
    r = 40.0
    pos = np.stack([r * np.sin(phase), r * (1.0 - np.cos(phase)), 0.3 * np.sin(0.1 * t)], axis=1)
    vel = np.stack([r * w * np.cos(phase), r * w * np.sin(phase), 0.03 * np.cos(0.1 * t)], axis=1)
    return pos, vel


def _gps(t, vel_rows, pos_noise=0.0, seed=0):
    pos, _ = _traj(t)
    pos = pos + np.random.default_rng(seed).standard_normal(pos.shape) * pos_noise
    rm, rn = earth.radii(np.full(len(t), LAT0))
    lat = LAT0 + pos[:, 0] / (rm + H0)
    lon = LON0 + pos[:, 1] / ((rn + H0) * math.cos(LAT0))
    cov = np.broadcast_to(np.diag([0.01, 0.01, 0.02]) ** 2, (len(t), 3, 3)).copy()
    vcov = np.broadcast_to(np.eye(3) * 0.04 ** 2, (len(t), 3, 3)).copy()
    return Gps(t=t, lat=lat, lon=lon, h=H0 - pos[:, 2], pos_cov=cov, vel=vel_rows, vel_cov=vcov)


def _interval_mean_rows(t):
    """RTKLIB's velocity rows: the mean velocity over (T - STEP, T], i.e. (p(T) - p(T - STEP)) / STEP."""
    p1, _ = _traj(t)
    p0, _ = _traj(t - STEP)
    return (p1 - p0) / STEP


def test_the_delay_of_interval_mean_velocities_is_half_the_step():
    t = np.arange(0.0, 300.0, STEP)
    g = _gps(t, _interval_mean_rows(t), pos_noise=0.005)
    e = estimate_velocity_delay(g)
    assert e.delay == pytest.approx(STEP / 2, abs=0.004)
    assert e.statistic > 100 and np.all(e.rms < e.rms0)
    # undone: the retimed velocity is the velocity at the stamp, to O(step^2) (an interval mean is v at its
    # middle plus v''·step²/24), 20x closer than the rows
    _, v_true = _traj(t)
    g2 = retime_velocity(g, STEP / 2)
    inner = slice(1, -1)
    err_rows = np.sqrt(np.mean((g.vel[inner] - v_true[inner]) ** 2))
    err_new = np.sqrt(np.mean((g2.vel[inner] - v_true[inner]) ** 2))
    assert err_new < err_rows / 20, (err_new, err_rows)
    # the positions and stamps are untouched
    assert np.array_equal(g2.t, g.t) and np.array_equal(g2.lat, g.lat) and np.array_equal(g2.pos_cov, g.pos_cov)


def test_an_instantaneous_velocity_keeps_delay_zero():
    """Velocities at their stamps (a simulator's, with noise): the best delay is not significant."""
    t = np.arange(0.0, 300.0, 1.0)
    _, v = _traj(t)
    g = _gps(t, v + np.random.default_rng(3).standard_normal(v.shape) * 0.05, pos_noise=0.5, seed=4)
    e = estimate_velocity_delay(g)
    assert e.delay == 0.0 and e.statistic <= 10.83
    assert retime_velocity(g, 0.0) is g


def test_retiming_keeps_to_each_run_of_fixes():
    """Constant acceleration within each run (different in each): the interval mean is exactly v(T - step/2),
    so linear interpolation, and the extrapolation at a run's last fix, give v(T) exactly; across the gap
    it would not. A fix alone in its run keeps its row."""
    t = np.concatenate([np.arange(0.0, 5.0, STEP), np.arange(20.0, 23.0, STEP), [40.0]])
    acc = np.where(t < 10.0, 1.0, np.where(t < 30.0, -2.0, 0.5))[:, None] * np.array([1.0, 0.5, 0.0])
    v_true = acc * (t[:, None] - np.where(t < 10.0, 0.0, 20.0)[:, None]) + np.array([5.0, 0.0, 0.0])
    rows = v_true - acc * STEP / 2
    g = Gps(t=t, lat=np.full(len(t), LAT0), lon=np.full(len(t), LON0), h=np.full(len(t), H0), vel=rows,
            vel_cov=np.broadcast_to(np.eye(3) * 0.01, (len(t), 3, 3)).copy())
    g2 = retime_velocity(g, STEP / 2)
    assert np.allclose(g2.vel[:-1], v_true[:-1], atol=1e-12)
    assert np.array_equal(g2.vel[-1], rows[-1])
    # covariance: interpolation between two rows keeps it (weights 1/2, 1/2), the extrapolation at a run's
    # end takes |1 - w| + |w| = 2 of it
    last0 = int(np.flatnonzero(t < 10.0)[-1])
    assert np.allclose(g2.vel_cov[1], g.vel_cov[1]) and np.allclose(g2.vel_cov[last0], 2.0 * g.vel_cov[last0])


def test_config_key():
    doc = cfgmod.resolve("default", {"gps": {"velocity_delay": 0.125}}, None, None)[0]
    assert cfgmod.to_si(doc).velocity_delay == 0.125
    assert cfgmod.to_si(cfgmod.resolve("default", {}, None, None)[0]).velocity_delay == 0.0
    with pytest.raises(ConfigError, match="velocity_delay"):
        cfgmod.validate({"gps": {"velocity_delay": 2.0}})


def _replay_nis(path, conf, tmp_path, *extra):
    js = tmp_path / "s.json"
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "replay", path, "--config", str(conf), "-e",
                        "ekf-closed", "--no-recording", "--summary-json", str(js), "--force", *extra],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    return json.loads(js.read_text())["estimators"][0]["nis"]


def test_replay_uses_the_retimed_velocity(tmp_path):
    """`replay --config` with velocity_delay d is the replay of the same log whose velocities were retimed
    before it was written (delay 0), and differs from the log as it is; with outages it runs (the retiming
    after the cut) and differs too."""
    from insgps_cli.io import write_log
    from insgps_cli.sim.setup import build_generation

    log = build_generation("circle", preset="consumer", duration=120.0, no_mag=True).generate(2).with_(truth=None)
    path, path_r = str(tmp_path / "c"), str(tmp_path / "r")
    write_log(log, path)
    write_log(log.with_(gps=retime_velocity(log.gps, 0.3)), path_r)
    c0, c3 = tmp_path / "d0.toml", tmp_path / "d3.toml"
    c0.write_text("[gps]\nvelocity_delay = 0.0\n")
    c3.write_text("[gps]\nvelocity_delay = 0.3\n")
    a, b, c = _replay_nis(path, c3, tmp_path), _replay_nis(path_r, c0, tmp_path), _replay_nis(path, c0, tmp_path)
    assert a == b and a["mean"] != c["mean"]
    a = _replay_nis(path, c3, tmp_path, "--gnss-outage", "40:10:40")
    c = _replay_nis(path, c0, tmp_path, "--gnss-outage", "40:10:40")
    assert a["mean"] != c["mean"]
