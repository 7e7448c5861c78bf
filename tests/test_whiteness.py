"""The whiteness test of the GNSS innovations (statistics.innovation_whiteness): its level under
white innovations, its estimate of a known autocorrelation, the pairs it leaves out, the band of
the mean NIS that allows for correlated fixes, and the replay summary of a generated log (whose
GNSS noise is white and whose filter is the consistent physical tuning)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from insgps_cli.estimators.base import Innovations
from insgps_cli.statistics import gps_summary, innovation_whiteness


def _inn(z, t=None, s=None, accepted=None):
    """Innovations whose normalised components are z (M, 6); S_ii random (the test normalises)."""
    m = len(z)
    rng = np.random.default_rng(7)
    s = rng.uniform(0.01, 4.0, (m, 6)) if s is None else s
    nu = z * np.sqrt(s)
    nis = np.nansum(z ** 2, axis=1)           # diagonal S: the NIS is the sum of the z^2
    t = np.arange(m, dtype=float) if t is None else t
    acc = np.ones(m, bool) if accepted is None else accepted
    return Innovations(t=t, nu=nu, s_diag=s, nis=nis, dof=np.full(m, 6.0), accepted=acc, reanchor=np.zeros(m, np.int64))


def _ar1(rng, m, phi):
    e = rng.standard_normal((m, 6))
    z = np.empty_like(e)
    z[0] = e[0]
    for k in range(1, m):
        z[k] = phi * z[k - 1] + np.sqrt(1 - phi * phi) * e[k]
    return z


def test_level_under_white_innovations():
    """White innovations pass at the family-wise 95 % level: 400 runs of 300 fixes, the fraction
    judged white is 0.95 within 3.5 binomial sigma (the Bonferroni bound is conservative by at
    most ~0.1 %); the estimates have the N(0, 1/n) spread of the theory."""
    rng = np.random.default_rng(1)
    white, rhos = [], []
    for _ in range(400):
        w = innovation_whiteness(_inn(rng.standard_normal((300, 6))), np.ones(300, bool))
        white.append(w["white"])
        rhos.extend(w["lag1"].values())
    frac = np.mean(white)
    assert abs(frac - 0.95) <= 3.5 * np.sqrt(0.95 * 0.05 / 400), frac
    assert abs(np.std(rhos) * np.sqrt(299) - 1.0) < 0.05
    assert abs(np.mean(rhos)) < 3.0 / np.sqrt(299 * len(rhos))


def test_known_autocorrelation_is_estimated_and_refused():
    rng = np.random.default_rng(2)
    z = _ar1(rng, 2000, 0.5)
    w = innovation_whiteness(_inn(z), np.ones(2000, bool))
    assert not w["white"]
    for k, r in w["lag1"].items():
        assert abs(r - 0.5) < 4.0 / np.sqrt(2000), (k, r)
        assert w["pairs"][k] == 1999
    # the correlated band is wider than the white one and n_eff < n: an AR(1) NIS with phi^2 = 0.25
    # has tau = (1 + 0.25) / (1 - 0.25) = 1.67, n_eff ~ 1200
    s = gps_summary(_inn(z), {})
    assert 800 < w["nis_effective_fixes"] < 1700
    lo, hi = w["band_correlated"]
    assert lo < s["nis"]["band_time_mean"][0] and hi > s["nis"]["band_time_mean"][1]


def test_correlated_band_keeps_its_power_for_a_mean_far_from_the_dof():
    """White innovations with S too large (z scaled by 0.7: mean NIS ~2.9 for dof 6) are refused by
    the correlated band as by the white one: n_eff is that of the series about its own mean (~n),
    not inflated by the distance of the mean from the dof (about 6 it would be ~2 and the band
    [0.4, 24])."""
    rng = np.random.default_rng(4)
    z = 0.7 * rng.standard_normal((1500, 6))
    w = innovation_whiteness(_inn(z), np.ones(1500, bool))
    assert w["white"] and w["nis_effective_fixes"] > 750
    assert not w["inside_correlated"] and w["band_correlated"][0] > 5.0


def test_pairs_across_gaps_and_rejections_are_left_out():
    """A pair with a rejected fix, or across an outage, is not a lag-1 pair: innovations that flip
    sign across every such break stay white; counted, the breaks would make them look correlated."""
    rng = np.random.default_rng(3)
    m = 600
    z = rng.standard_normal((m, 6))
    t = np.arange(m, dtype=float)
    t[300:] += 60.0                            # an outage of 60 s after fix 299
    acc = np.ones(m, bool)
    acc[100] = acc[450] = False                # two rejected fixes
    w = innovation_whiteness(_inn(z, t=t, accepted=acc), acc)
    assert set(w["pairs"].values()) == {m - 1 - 1 - 2 * 2}    # the outage pair, 2 pairs per rejected fix
    # absent components (NaN, e.g. no velocity) are not tested
    z2 = z.copy()
    z2[:, 3:] = np.nan
    w2 = innovation_whiteness(_inn(z2, t=t, accepted=acc), acc)
    assert set(w2["lag1"]) == {"pos_n", "pos_e", "pos_d"}
    assert innovation_whiteness(_inn(z[:15]), np.ones(15, bool)) is None      # too few pairs


@pytest.fixture(scope="module")
def circle(tmp_path_factory):
    from click.testing import CliRunner

    from insgps_cli.cli import main

    d = tmp_path_factory.mktemp("white")
    log, sj = d / "c.mcap", d / "s.json"
    r = CliRunner().invoke(main, ["generate", "circle", "--duration", "400", "-o", str(log)], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(main, ["replay", str(log), "-e", "ekf-closed", "--no-recording", "--summary-json", str(sj)],
                           catch_exceptions=False)
    assert r.exit_code == 0, r.output
    return r.output, json.loads(sj.read_text())


def test_replay_of_a_generated_log_has_white_innovations(circle):
    out, s = circle
    w = s["estimators"][0]["nis"]["whiteness"]
    assert w["white"], w
    assert set(w["lag1"]) == {"pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d"}
    assert "innovations white" in out
