import numpy as np

from insgps_cli.log import Gps, Imu, Log
from insgps_cli.outages import outage_windows, remove_gps


def test_windows_repeat_and_clip():
    assert outage_windows(10, 5, None, 100) == [(10, 15)]
    assert outage_windows(10, 5, 30, 75) == [(10, 15), (40, 45), (70, 75)]
    assert outage_windows(200, 5, None, 100) == []


def test_remove_gps_keeps_the_held_back_fixes():
    t = np.arange(0.0, 20.0)
    g = Gps(t=t, lat=t * 1e-6, lon=t * 2e-6, h=t, pos_cov=np.tile(np.eye(3), (20, 1, 1)), vel=np.zeros((20, 3)))
    log = Log(imu=Imu(t=t, gyro=np.zeros((20, 3)), accel=np.zeros((20, 3))), gps=g)
    out, held = remove_gps(log, [(5.0, 8.0), (15.0, 16.0)])
    np.testing.assert_array_equal(held.t, [5, 6, 7, 15])
    np.testing.assert_array_equal(out.gps.t, [t_ for t_ in t if t_ not in (5, 6, 7, 15)])
    assert out.gps.pos_cov.shape == (16, 3, 3) and out.meta["gnss_outage"]["removed_fixes"] == 4
    assert log.gps is g and len(g.t) == 20      # the input log is untouched
