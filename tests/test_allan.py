"""`insgps allan`: the overlapping Allan variance against the cluster-average definition computed by
hand, white noise against its closed form, the fit against exact model curves, and the whole
command on generated static logs against the generator's own noise parameters."""

from __future__ import annotations

import math
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from insgps_cli import allan, config
from insgps_cli.datasheet import gm_allan_variance, gm_peak

DEG_H = math.pi / 180 / 3600
DEG_SQRT_H = math.pi / 180 / 60
MG = 9.80665e-3


def _avar_by_definition(y, m):
    """IEEE 952's overlapping Allan variance from cluster averages of the rate y (no integral)."""
    n = len(y)
    avg = np.array([y[k:k + m].mean() for k in range(n - m + 1)])
    d = avg[m:] - avg[:-m]
    return 0.5 * np.mean(d ** 2)


def test_overlapping_avar_matches_the_cluster_average_definition():
    rng = np.random.default_rng(3)
    y = rng.standard_normal((2000, 2)) + np.array([5.0, -2.0])   # a constant rate must not matter
    y[:, 1] += np.cumsum(rng.standard_normal(2000)) * 0.05
    tau0 = 0.02
    m = np.array([1, 2, 7, 50, 333, 999])
    got = allan.overlapping_avar(y * tau0, m, tau0)
    for i, mi in enumerate(m):
        for j in range(2):
            assert got[i, j] == pytest.approx(_avar_by_definition(y[:, j], mi), rel=1e-9), (mi, j)
    with pytest.raises(ValueError):
        allan.overlapping_avar(y[:, 0] * tau0, np.array([1000]), tau0)


def test_white_noise_follows_q_over_tau():
    rng = np.random.default_rng(11)
    q, tau0, n = 4e-6, 0.01, 400_000            # PSD [u^2/s]: per-sample sigma sqrt(q / tau0)
    y = rng.standard_normal(n) * math.sqrt(q / tau0)
    m = np.array([1, 10, 100, 1000])
    got = allan.overlapping_avar(y * tau0, m, tau0)
    edf = allan.edf_white(n, m)
    for g, mi, e in zip(got, m, edf):
        assert g == pytest.approx(q / (mi * tau0), rel=4.0 * math.sqrt(2.0 / e)), mi


def test_cluster_sizes_are_log_spaced_and_bounded():
    m = allan.cluster_sizes(720_001, 10)
    assert m[0] == 1 and m[-1] <= 720_000 // 4 and np.all(np.diff(m) > 0)
    ratio = np.diff(np.log10(m[m >= 20]))
    assert np.allclose(ratio, 0.1, atol=0.03)


@pytest.mark.parametrize("q2,n2,s2,tc,k2", [
    (0.0, 1e-8, 1e-10, 300.0, 0.0),            # white + GM (the generator's model)
    (1e-10, 1e-8, 1e-9, 50.0, 1e-12),          # all four terms, each visible on a 2 h curve
    (0.0, 1e-8, 0.0, math.inf, 1e-14),         # white + random walk, no GM
])
def test_fit_recovers_exact_model_curves(q2, n2, s2, tc, k2):
    tau = 0.01 * allan.cluster_sizes(720_001, 10)
    curve = allan.model_avar(tau, (q2, n2, s2, k2), tc)
    fit = allan.fit_noise_model(tau, curve, allan.edf_white(720_001, tau / 0.01))
    assert fit.white ** 2 == pytest.approx(n2, rel=1e-3)
    assert fit.coef[0] == pytest.approx(q2, rel=1e-2, abs=1e-3 * n2 * 0.01)
    if s2 > 0:
        assert fit.gm_sigma ** 2 == pytest.approx(s2, rel=1e-2)
        assert fit.tc == pytest.approx(tc, rel=1e-2)
        assert fit.gm_resolved
        assert fit.bias_instability == pytest.approx(gm_peak()[1] * math.sqrt(s2), rel=1e-2)
    if k2 > 0 and s2 == 0:
        # a pure random walk: either K itself or a GM beyond the curve with the same 2 sigma^2/Tc
        k_equiv = fit.coef[3] + (2.0 * fit.coef[2] / fit.tc if fit.coef[2] > 0 else 0.0)
        assert k_equiv == pytest.approx(k2, rel=0.05)
        assert not fit.gm_resolved
    assert np.allclose(fit.avar(tau), curve, rtol=1e-2)


def _gm_avar_decimal(tau, sigma, tc):
    """The GM Allan variance (formats/sensors.md) in 60-digit decimal arithmetic: no cancellation."""
    from decimal import Decimal, localcontext

    with localcontext() as c:
        c.prec = 60
        x = Decimal(tau) / Decimal(tc)
        v = Decimal(sigma) ** 2 * (2 / x) * (1 - (3 - 4 * (-x).exp() + (-2 * x).exp()) / (2 * x))
        return float(v)


def test_gm_basis_against_the_closed_form_in_high_precision():
    for tau in (1e-3, 0.029, 0.031, 0.5, 29.9, 30.1, 568.0, 5000.0):     # both sides of the series' switch (30 s)
        got = allan.model_avar(np.array([tau]), (0, 0, 4.0, 0), 300.0)[0]
        assert got == pytest.approx(_gm_avar_decimal(tau, 2.0, 300.0), rel=1e-12), tau
        if tau > 1.0:   # where the datasheet module's double-precision form has not cancelled yet
            assert got == pytest.approx(gm_allan_variance(tau, 2.0, 300.0), rel=1e-9)


def _static_log(duration, sensors_path=None, preset="consumer", seed=1):
    from insgps_cli.sim.setup import build_generation

    return build_generation("static", preset=preset, sensors_path=sensors_path, duration=duration,
                            no_mag=True).generate(seed)


def test_two_hour_static_log_recovers_the_generator_noise(tmp_path):
    """Issue 20: on a generated 2 h static log, ARW/VRW within 10 % and the bias instability within 30 %
    (per axis). The consumer preset with Tc = 60 s: 120 correlation times in the log, so the one
    realisation's own spread of the GM sigma is ~7 %; with the preset's 300 s it is ~15 % per axis
    (bench/bench_allan.py measures that case over seeds)."""
    sens = tmp_path / "s.toml"
    sens.write_text('[imu]\npreset = "consumer"\n[imu.gyro]\nbias_tau = 60.0\n[imu.accel]\nbias_tau = 60.0\n')
    log = _static_log(7200.0, str(sens))
    spec = log.meta["imu_error_spec"]
    res, notes = allan.analyse_log(log)
    sv = allan.sheet_values(res)
    ratio = gm_peak()[1]
    for i in range(3):
        assert sv["gyro"]["arw"][i] == pytest.approx(spec["gyro_arw"], rel=0.10)
        assert sv["accel"]["vrw"][i] == pytest.approx(spec["accel_vrw"], rel=0.10)
        # bias_instability is the GM's Allan peak: the generator's key is the GM sigma
        assert sv["gyro"]["bias_instability"][i] / ratio == pytest.approx(spec["gyro_bias_instability"], rel=0.30)
        assert sv["accel"]["bias_instability"][i] / ratio == pytest.approx(spec["accel_bias_instability"], rel=0.30)
        assert res.gyro_fit[i].gm_resolved and res.accel_fit[i].gm_resolved
        assert res.gyro_fit[i].tc == pytest.approx(60.0, rel=0.5)
    # the [imu] keys: through the datasheet conversion, a random walk of PSD 2 sigma^2 / Tc
    imu = allan.allan_tuning(res)["imu"]
    config.validate({"imu": imu})
    assert "gyro_turn_on_bias" not in imu and imu["gyro_bias_tau"] == math.inf
    f = res.gyro_fit[0]
    want = math.sqrt(2 * f.gm_sigma ** 2 / f.tc) / (DEG_H / 60.0)
    assert imu["gyro_bias_rw"][0] == pytest.approx(want, rel=1e-6)
    assert imu["arw"][0] == pytest.approx(f.white / DEG_SQRT_H, rel=1e-9)


def test_uniform_increments_resample_a_gap_without_changing_the_integral():
    rng = np.random.default_rng(5)
    n, dt = 1000, 0.01
    t = np.arange(1, n + 1) * dt
    inc = rng.standard_normal((n, 3)) * 1e-3 + 1e-3
    keep = np.ones(n, dtype=bool)
    keep[500:503] = False                      # three samples lost: one 0.04 s step
    t2, i2 = t[keep], inc[keep].copy()
    i2[np.searchsorted(t2, t[503])] += inc[500:503].sum(axis=0)   # the IMU's increment covers the gap
    g, a, tau0, gaps = allan.uniform_increments(t2, i2, i2)
    assert tau0 == pytest.approx(dt) and gaps == (1, pytest.approx(0.04))
    assert len(g) == n and np.allclose(g.sum(axis=0), inc.sum(axis=0), rtol=1e-12)
    assert np.allclose(g[:500], inc[:500], atol=1e-15)


def _write(log, path):
    from insgps_cli.io import write_log

    write_log(log, str(path))
    return str(path)


def _insgps(*args):
    return subprocess.run([sys.executable, "-m", "insgps_cli.cli", *args], capture_output=True, text=True)


def test_command_writes_keys_replay_takes_and_a_recording(tmp_path):
    log = _write(_static_log(900.0, preset="tactical"), tmp_path / "static")
    p = _insgps("allan", log, "-o", str(tmp_path / "imu.toml"), "-r", str(tmp_path / "allan.rrd"))
    assert p.returncode == 0, p.stderr
    assert "gyro    x" in p.stdout and "wrote" in p.stdout and "maximum likelihood" in p.stdout
    doc = tomllib.loads((tmp_path / "imu.toml").read_text())
    config.validate(doc)
    assert doc["imu"]["arw"][0] == pytest.approx(0.1, rel=0.1)
    assert doc["imu"]["vrw"][2] == pytest.approx(0.05, rel=0.1)
    # tactical Tc = 3600 s is far beyond 900 s: no GM peak is claimed, at most a random walk
    assert "deg/h/sqrt(h)" in p.stdout or "m/s/h/sqrt(h)" in p.stdout or "beyond" in p.stderr
    assert doc["imu"]["gyro_bias_tau"] == math.inf
    assert (tmp_path / "allan.rrd").stat().st_size > 1000
    # outputs are not overwritten without --force
    p = _insgps("allan", log, "-o", str(tmp_path / "imu.toml"))
    assert p.returncode != 0 and "--force" in p.stderr and "Traceback" not in p.stderr
    # the keys are usable by replay
    p = _insgps("replay", log, "--config", str(tmp_path / "imu.toml"), "--print-config")
    assert p.returncode == 0, p.stderr


def test_command_refuses_a_moving_log_and_a_short_span(tmp_path):
    from insgps_cli.sim.setup import build_generation

    log = _write(build_generation("circle", duration=120.0, no_mag=True).generate(1), tmp_path / "circle")
    p = _insgps("allan", log)
    assert p.returncode == 3 and "not static" in p.stderr and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    p = _insgps("allan", log, "--end", "0.3")
    assert p.returncode == 3 and "at least 64" in p.stderr
