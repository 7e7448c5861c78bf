"""The KF-GINS Table 2 outage statistic (metrics.window_drift, metrics.kfgins_table2) against tables
computed by hand."""

import math

import numpy as np
import pytest

from insgps_cli.metrics import kfgins_table2, window_drift


def _series():
    # 1 s epochs 0..11; two outage windows [2, 5) and [7, 10): epochs 2, 3, 4 and 7, 8, 9
    t = np.arange(12.0)
    pos = np.zeros((12, 3))
    att = np.zeros((12, 3))
    pos[2] = [0.3, -0.4, 0.1]       # horizontal 0.5
    pos[3] = [-3.0, 4.0, -0.2]      # horizontal 5, 3-D sqrt(25.04)
    pos[4] = [1.0, 0.0, 2.0]        # height 2: its own maximum, at another epoch than the horizontal one
    pos[5] = [100.0, 100.0, 100.0]  # the first returning fix (t = b): not part of the window
    pos[7] = [0.0, -1.0, 0.0]
    pos[8] = [0.6, 0.8, -1.0]       # horizontal 1, 3-D sqrt(2)
    pos[9] = [np.nan, 0.0, 0.0]     # a non-finite epoch is left out
    att[3] = np.radians([0.1, -0.2, 0.3])
    att[4] = np.radians([-0.4, 0.0, -0.1])
    att[8] = np.radians([0.0, 0.05, -1.5])
    return t, pos, att


def test_window_maxima_by_hand():
    t, pos, att = _series()
    rows = window_drift(t, pos, [(2.0, 5.0), (7.0, 10.0)], att)
    assert len(rows) == 2
    a, b = rows
    assert a["epochs"] == 3 and b["epochs"] == 2
    assert a["max_north"] == pytest.approx(3.0) and a["max_east"] == pytest.approx(4.0)
    assert a["max_horizontal"] == pytest.approx(5.0) and a["max_height"] == pytest.approx(2.0)
    assert a["max_3d"] == pytest.approx(math.sqrt(25.04))
    assert a["final_horizontal"] == pytest.approx(1.0)
    assert (a["max_roll"], a["max_pitch"], a["max_yaw"]) == pytest.approx((0.4, 0.2, 0.3))
    assert b["max_north"] == pytest.approx(0.6) and b["max_east"] == pytest.approx(1.0)
    assert b["max_horizontal"] == pytest.approx(1.0) and b["max_height"] == pytest.approx(1.0)
    assert b["max_3d"] == pytest.approx(math.sqrt(2.0))
    assert (b["max_roll"], b["max_pitch"], b["max_yaw"]) == pytest.approx((0.0, 0.05, 1.5))


def test_table2_by_hand():
    t, pos, att = _series()
    tab = kfgins_table2(window_drift(t, pos, [(2.0, 5.0), (7.0, 10.0)], att))
    # RMS over the two outages of each axis's maximum
    assert tab["outages"] == 2
    assert tab["north_m"] == pytest.approx(math.sqrt((9.0 + 0.36) / 2))
    assert tab["east_m"] == pytest.approx(math.sqrt((16.0 + 1.0) / 2))
    assert tab["horizontal_m"] == pytest.approx(math.sqrt((25.0 + 1.0) / 2))        # sqrt(13)
    assert tab["height_m"] == pytest.approx(math.sqrt((4.0 + 1.0) / 2))             # sqrt(2.5)
    assert tab["3d_m"] == pytest.approx(math.sqrt(13.0 + 2.5))                      # hypot of the two RMS
    assert tab["rms_max_3d_norm_m"] == pytest.approx(math.sqrt((25.04 + 2.0) / 2))  # a different number
    assert tab["rms_max_3d_norm_m"] < tab["3d_m"]
    assert tab["roll_deg"] == pytest.approx(math.sqrt(0.16 / 2))
    assert tab["pitch_deg"] == pytest.approx(math.sqrt((0.04 + 0.0025) / 2))
    assert tab["yaw_deg"] == pytest.approx(math.sqrt((0.09 + 2.25) / 2))


def test_the_published_3d_column():
    # KF-GINS paper, Table 2: horizontal 0.647 m and height 0.587 m give 3D 0.874 m
    rows = [{"max_north": 0.5, "max_east": 0.4, "max_horizontal": h, "max_height": v, "max_3d": math.hypot(h, v)}
            for h, v in ((0.647, 0.587),) * 3]
    tab = kfgins_table2(rows)
    assert round(tab["horizontal_m"], 3) == 0.647 and round(tab["height_m"], 3) == 0.587
    assert round(tab["3d_m"], 3) == 0.874
    assert tab["roll_deg"] is None          # no attitude reference: no attitude columns
    # two different outages: the RMS is of the maxima, 3D is still hypot of the per-axis RMS
    rows = [{"max_north": 0, "max_east": 0, "max_horizontal": 0.5, "max_height": 0.7, "max_3d": 0.8},
            {"max_north": 0, "max_east": 0, "max_horizontal": math.sqrt(2 * 0.647 ** 2 - 0.25),
             "max_height": math.sqrt(2 * 0.587 ** 2 - 0.49), "max_3d": 0.9}]
    tab = kfgins_table2(rows)
    assert tab["horizontal_m"] == pytest.approx(0.647) and tab["height_m"] == pytest.approx(0.587)
    assert round(tab["3d_m"], 3) == 0.874


def test_empty_and_skipped_windows():
    t, pos, att = _series()
    assert window_drift(t, pos, [(20.0, 25.0)], att) == []      # no epoch inside
    assert kfgins_table2([]) == {"outages": 0, "cut_short": 0}
    pos2 = pos.copy()
    pos2[2:5] = np.nan
    rows = window_drift(t, pos2, [(2.0, 5.0), (7.0, 10.0)])
    assert [r["start"] for r in rows] == [7.0] and "max_roll" not in rows[0]


def test_montecarlo_pools_the_outages_of_every_run():
    """montecarlo --outage: the Table 2 statistic over the outages of all runs, equal to the one
    computed by hand from each run's own maxima against its truth."""
    from insgps_cli import metrics, montecarlo as mc
    from insgps_cli.sim.setup import build_generation

    setup = build_generation("circle", preset="tactical", duration=40.0, imu_rate=25.0, no_mag=True,
                             outages=((10.0, 8.0), (25.0, 8.0)))
    spec = mc.CampaignSpec(setup=setup, estimators=("ekf-closed",), base_seed=3, init_error="none")
    assert mc.outage_windows_of(spec) == [(10.0, 18.0), (25.0, 33.0)]
    results = mc.run_campaign(spec, 2, workers=1)
    summary, _ = mc.aggregate(spec, results)
    t2 = summary["estimators"][0]["outages"]
    assert t2["outages"] == 4
    # by hand: rerun each seed, errors against its truth, max per window, RMS over the 4 windows
    from insgps_cli.estimators import get
    from insgps_cli.estimators.init import initial_state

    maxima = []
    for seed in (3, 4):
        log = setup.generate(seed)
        cfg, _, _ = mc.resolve_config(spec, log)
        res = get("ekf-closed")(log, cfg, initial_state(log, cfg, "truth"), "ekf-closed")
        es = metrics.error_series(res, log.truth)
        for a, b in ((10.0, 18.0), (25.0, 33.0)):
            m = (es.t >= a) & (es.t < b)
            maxima.append((np.hypot(es.pos[m, 0], es.pos[m, 1]).max(), np.abs(es.pos[m, 2]).max(),
                           np.degrees(np.abs(es.att[m, 2]).max())))
    mx = np.array(maxima)
    rms = np.sqrt(np.mean(mx ** 2, axis=0))
    assert t2["horizontal_m"] == pytest.approx(rms[0], rel=1e-9)
    assert t2["height_m"] == pytest.approx(rms[1], rel=1e-9)
    assert t2["yaw_deg"] == pytest.approx(rms[2], rel=1e-9)
    assert t2["3d_m"] == pytest.approx(math.hypot(rms[0], rms[1]), rel=1e-9)
