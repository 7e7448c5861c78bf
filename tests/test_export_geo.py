"""KML, GPX and RTKLIB .pos exports (insgps_cli/export_geo.py): read back by independent readers
(gpxpy for GPX, the XML parser and the KML 2.2 namespace for KML, the project's RTKLIB reader,
written against RTKLIB's solution.c and real rtklibexplorer files, for .pos), times checked
against hand-computed UTC/GPST instants."""

from __future__ import annotations

import datetime as dt
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from click.testing import CliRunner

from insgps_cli import export as ex
from insgps_cli import export_geo as eg
from insgps_cli.errors import UsageError
from insgps_cli.timebase import gps_ns_from_calendar

from test_export import _make_log, _run  # noqa: E402  (the same small circle and EKF run)

KML_NS = {"k": "http://www.opengis.net/kml/2.2"}
# 2025-08-28 17:30:39 GPST = 17:30:21 UTC (GPST - UTC = 18 s since 2017)
T0_GPS = gps_ns_from_calendar(2025, 8, 28, 17, 30, 39.0)


@pytest.fixture(scope="module")
def runs():
    log = _make_log(duration=8.0)
    res = _run(log, "ekf-closed")
    return log, res


def test_epochs_at_most_rate():
    t = np.arange(0, 3.0, 0.02)          # 50 Hz
    k = eg.epochs(t, 10.0)
    assert k[0] == 0 and k[-1] == len(t) - 1
    assert np.all(np.diff(t[k[:-1]]) > 0.099)
    assert len(k) == 31                  # 30 bins + the last epoch


def test_gpx_read_by_gpxpy(runs, tmp_path):
    gpxpy = pytest.importorskip("gpxpy")
    log, res = runs
    p = eg.write_geo(res, log.with_(t0_ns=T0_GPS, time_base="gps"), tmp_path, "gpx")
    g = gpxpy.parse(p.read_text())
    pts = g.tracks[0].segments[0].points
    k = eg.epochs(res.t)
    assert len(pts) == len(k)
    lat = np.array([q.latitude for q in pts])
    lon = np.array([q.longitude for q in pts])
    ele = np.array([q.elevation for q in pts])
    np.testing.assert_allclose(lat, np.degrees(res.lat[k]), atol=1e-9)
    np.testing.assert_allclose(lon, np.degrees(res.lon[k]), atol=1e-9)
    np.testing.assert_allclose(ele, res.h[k], atol=1e-3)
    # UTC = GPST - 18 s
    assert pts[0].time.replace(tzinfo=None) == dt.datetime(2025, 8, 28, 17, 30, 21)
    dts = np.array([(q.time - pts[0].time).total_seconds() for q in pts])
    np.testing.assert_allclose(dts, res.t[k] - res.t[0], atol=1e-3)


def test_gpx_relative_has_no_time(runs, tmp_path):
    gpxpy = pytest.importorskip("gpxpy")
    log, res = runs
    g = gpxpy.parse(eg.write_geo(res, log, tmp_path, "gpx").read_text())
    assert all(q.time is None for q in g.tracks[0].segments[0].points)


def test_kml_is_kml22(runs, tmp_path):
    log, res = runs
    p = eg.write_geo(res, log.with_(t0_ns=1_756_402_221 * 10**9, time_base="unix"), tmp_path, "kml")
    root = ET.parse(p).getroot()
    assert root.tag == "{http://www.opengis.net/kml/2.2}kml"
    pm = root.find("k:Document/k:Placemark", KML_NS)
    txt = pm.find("k:LineString/k:coordinates", KML_NS).text.split()
    xyz = np.array([[float(v) for v in c.split(",")] for c in txt])
    k = eg.epochs(res.t)
    np.testing.assert_allclose(xyz[:, 0], np.degrees(res.lon[k]), atol=1e-9)     # lon,lat,alt order
    np.testing.assert_allclose(xyz[:, 1], np.degrees(res.lat[k]), atol=1e-9)
    np.testing.assert_allclose(xyz[:, 2], res.h[k], atol=1e-3)
    assert pm.find("k:TimeSpan/k:begin", KML_NS).text == "2025-08-28T17:30:21.000Z"


def test_pos_read_back_by_rtklib_reader(runs, tmp_path):
    from insgps_cli.io.rtklib_pos import read_pos

    log, res = runs
    p = eg.write_geo(res, log.with_(t0_ns=T0_GPS, time_base="gps"), tmp_path, "pos")
    first = [ln for ln in p.read_text().splitlines() if not ln.startswith("%")][0]
    assert first.startswith("2025/08/28 17:30:39.000 ")
    gps, t0, tb, q = read_pos(p, quality=(7,))
    assert tb == "gps" and set(q.tolist()) == {7}
    k = eg.epochs(res.t)
    t_abs = (t0 + np.rint(gps.t * 1e9).astype(np.int64) - T0_GPS) / 1e9
    np.testing.assert_allclose(t_abs, res.t[k], atol=6e-4)         # 1 ms decimals
    np.testing.assert_allclose(gps.lat, res.lat[k], atol=1e-9 * np.pi / 180 * 1.01)
    np.testing.assert_allclose(gps.lon, res.lon[k], atol=1e-9 * np.pi / 180 * 1.01)
    np.testing.assert_allclose(gps.h, res.h[k], atol=1e-4)
    np.testing.assert_allclose(gps.vel, res.vel[k], atol=1e-5)              # NEU written, NED read
    np.testing.assert_allclose(np.sqrt(np.diagonal(gps.pos_cov, axis1=1, axis2=2)), res.sigma[k, :3],
                               atol=1e-4)
    # the default quality (fix, float) refuses a dead-reckoning solution
    with pytest.raises(Exception):
        read_pos(p)


def test_pos_relative_is_week_tow(runs, tmp_path):
    from insgps_cli.io.rtklib_pos import read_pos

    log, res = runs
    p = eg.write_geo(res, log, tmp_path, "pos")
    assert "week 0 is not a GPS week" in p.read_text()
    gps, t0, tb, _ = read_pos(p, quality=(7,))
    np.testing.assert_allclose((t0 + gps.t * 1e9) / 1e9, res.t[eg.epochs(res.t)], atol=6e-4)


def test_export_format_list():
    assert ex.extensions("parquet,kml,gpx,pos") == (".parquet", ".kml", ".gpx", ".pos")
    assert ex.extensions("both,csv") == (".csv", ".parquet")
    with pytest.raises(UsageError, match="'shp' is not one of"):
        ex.extensions("kml,shp")


def test_replay_exports_tracks(tmp_path):
    from insgps_cli.cli import main
    from insgps_cli.io import write_log

    write_log(_make_log(duration=6.0), tmp_path / "log.mcap")
    r = CliRunner()
    args = ["replay", str(tmp_path / "log.mcap"), "-e", "ekf-closed", "--no-recording", "--export",
            str(tmp_path / "out"), "--export-format", "kml,gpx,pos"]
    res = r.invoke(main, args)
    assert res.exit_code == 0, res.output
    for e in ("kml", "gpx", "pos"):
        assert (tmp_path / "out" / f"ekf-closed.{e}").is_file()
    assert not (tmp_path / "out" / "ekf-closed.parquet").exists()
    res = r.invoke(main, args[:-1] + ["kml,nope"])
    assert res.exit_code == 2 and "'nope' is not one of" in res.stderr
