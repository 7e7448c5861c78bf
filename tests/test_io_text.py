"""Text readers: RTKLIB .pos, KF-GINS / i2Nav text, generic CSV through a TOML mapping.

Every input is written here, in tmp_path; nothing depends on ../shared/data."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from insgps_cli.earth import dcm_ned_to_ecef, geodetic_to_ecef
from insgps_cli.errors import ConfigError, InsgpsError, LogError, UsageError
from insgps_cli.io import read_log
from insgps_cli.io.kfgins import read_nav
from insgps_cli.io.rtklib_pos import parse_pos, read_pos
from insgps_cli.rotation import quat_to_dcm
from insgps_cli.timebase import (GPS_EPOCH_UNIX_S, NS, WEEK_S, gps_ns_from_calendar, gps_ns_from_week_sow,
                                 unix_ns_from_calendar)

G0 = 9.80665
LAT, LON, H = 40.0966268, -105.1474483, 1601.474

# ENU covariance with known off-diagonals: ne = -1e-4, eu = 4e-4, nu = -2.25e-4 (m^2)
SDN, SDE, SDU = 0.02, 0.03, 0.05
C_NE, C_EU, C_NU = -1.0e-4, 4.0e-4, -2.25e-4


def ssq(c):
    """RTKLIB's sign(c) * sqrt(|c|)."""
    return math.copysign(math.sqrt(abs(c)), c)


def p_ned_expected():
    # build the ENU matrix and rotate it with T (NED = T ENU), independently of the reader's formula
    p_enu = np.array([[SDE ** 2, C_NE, C_EU], [C_NE, SDN ** 2, C_NU], [C_EU, C_NU, SDU ** 2]])
    t = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]])
    return t @ p_enu @ t.T


LLH_HEADER = ("%  GPST                  latitude(deg) longitude(deg)  height(m)   Q  ns   sdn(m)   sde(m)   sdu(m)  "
              "sdne(m)  sdeu(m)  sdun(m) age(s)  ratio    vn(m/s)    ve(m/s)    vu(m/s)      sdvn     sdve     sdvu    "
              "sdvne    sdveu    sdvun")


def _sd_fields(scale=1.0):
    return (f"{SDN * scale:.7f} {SDE * scale:.7f} {SDU * scale:.7f} {ssq(C_NE * scale ** 2):.7f} "
            f"{ssq(C_EU * scale ** 2):.7f} {ssq(C_NU * scale ** 2):.7f}")


def write_pos(path, times, q=None, header=LLH_HEADER, system="GPST", extra_header=(), pos_fields=None):
    lines = list(extra_header) + [header.replace("GPST", system)]
    for i, t in enumerate(times):
        qq = 1 if q is None else q[i]
        pf = pos_fields or f"{LAT:.9f} {LON:.9f} {H + i * 0.01:.4f}"
        lines.append(f"{t} {pf} {qq:3d} 21 {_sd_fields()}   0.00    0.0 "
                     f"1.00000 2.00000 0.50000 {_sd_fields(0.5)}")
    path.write_text("\n".join(lines) + "\n")
    return path


# --- RTKLIB .pos ---------------------------------------------------------------------------------
def test_pos_gpst_date_time_covariance_and_velocity(tmp_path):
    p = write_pos(tmp_path / "a.pos", ["2025/07/08 19:34:18.499", "2025/07/08 19:34:18.749"])
    gps, t0, base, q = read_pos(p)
    assert base == "gps"
    assert t0 == gps_ns_from_calendar(2025, 7, 8, 19, 34, 18.499)
    np.testing.assert_allclose(gps.t, [0.0, 0.25], atol=1e-12)
    np.testing.assert_allclose(np.degrees(gps.lat), LAT, atol=1e-12)
    np.testing.assert_allclose(np.degrees(gps.lon), LON, atol=1e-12)
    np.testing.assert_allclose(gps.h, [H, H + 0.01])
    np.testing.assert_allclose(gps.pos_cov[0], p_ned_expected(), rtol=1e-6, atol=1e-12)
    # signed-sqrt off-diagonals: N-E negative, E-D = -(E-U) negative, N-D = -(N-U) positive
    assert gps.pos_cov[0, 0, 1] < 0 and gps.pos_cov[0, 1, 2] < 0 and gps.pos_cov[0, 0, 2] > 0
    np.testing.assert_allclose(gps.vel[0], [1.0, 2.0, -0.5])            # N-E-Up -> NED
    np.testing.assert_allclose(gps.vel_cov[0], p_ned_expected() * 0.25, rtol=1e-5, atol=1e-12)
    assert list(q) == [1, 1]


def test_pos_utc_jst_and_week_tow(tmp_path):
    times = ["2025/07/08 19:34:18.499"]
    _g, t0, base, _q = read_pos(write_pos(tmp_path / "u.pos", times, system="UTC "))
    assert base == "unix" and t0 == unix_ns_from_calendar(2025, 7, 8, 19, 34, 18.499)
    _g, t0j, base, _q = read_pos(write_pos(tmp_path / "j.pos", times, system="JST "))
    assert base == "unix" and t0j == t0 - 9 * 3600 * NS
    g, t0w, base, _q = read_pos(write_pos(tmp_path / "w.pos", ["2373 243258.499", "2373 243258.999"]))
    assert base == "gps" and t0w == gps_ns_from_week_sow(2373, 243258.499)
    np.testing.assert_allclose(g.t, [0, 0.5])


def test_pos_dms(tmp_path):
    hdr = LLH_HEADER.replace("latitude(deg) longitude(deg)", "latitude(d'\") longitude(d'\")")
    pf = "  40 06 00.00000  -105 12 00.00000  1600.0000"
    g, *_ = read_pos(write_pos(tmp_path / "d.pos", ["2025/07/08 19:34:18.499"], header=hdr, pos_fields=pf))
    np.testing.assert_allclose(np.degrees([g.lat[0], g.lon[0]]), [40.1, -105.2], atol=1e-12)
    # a negative value under one degree keeps its sign ('-0 30 00')
    pf = "  -0 30 00.00000  0 15 00.00000  10.0000"
    g, *_ = read_pos(write_pos(tmp_path / "d2.pos", ["2025/07/08 19:34:18.499"], header=hdr, pos_fields=pf))
    np.testing.assert_allclose(np.degrees([g.lat[0], g.lon[0]]), [-0.5, 0.25], atol=1e-12)


def test_pos_ecef_position_covariance_velocity(tmp_path):
    lat, lon, h = math.radians(LAT), math.radians(LON), H
    xyz = geodetic_to_ecef(lat, lon, h)
    c = dcm_ned_to_ecef(lat, lon)
    p_n = p_ned_expected()
    p_e = c @ p_n @ c.T
    v_n = np.array([1.0, 2.0, -0.5])
    v_e = c @ v_n
    sd = [math.sqrt(p_e[0, 0]), math.sqrt(p_e[1, 1]), math.sqrt(p_e[2, 2]), ssq(p_e[0, 1]), ssq(p_e[1, 2]), ssq(p_e[2, 0])]
    hdr = ("%  GPST                      x-ecef(m)      y-ecef(m)      z-ecef(m)   Q  ns   sdx(m)   sdy(m)   sdz(m)  "
           "sdxy(m)  sdyz(m)  sdzx(m) age(s)  ratio    vx(m/s)    vy(m/s)    vz(m/s)      sdvx     sdvy     sdvz    "
           "sdvxy    sdvyz    sdvzx")
    sdt = " ".join(f"{x:.9f}" for x in sd)
    line = (f"2025/07/08 19:34:18.499 {xyz[0]:.6f} {xyz[1]:.6f} {xyz[2]:.6f} 1 20 {sdt} 0.0 0.0 "
            f"{v_e[0]:.9f} {v_e[1]:.9f} {v_e[2]:.9f} {sdt}")
    p = tmp_path / "x.pos"
    p.write_text(hdr + "\n" + line + "\n")
    g, _t0, base, _q = read_pos(p)
    assert base == "gps"
    np.testing.assert_allclose([g.lat[0], g.lon[0]], [lat, lon], atol=1e-10)
    np.testing.assert_allclose(g.h[0], h, atol=1e-4)
    np.testing.assert_allclose(g.pos_cov[0], p_n, atol=1e-9)
    np.testing.assert_allclose(g.vel[0], v_n, atol=1e-8)
    np.testing.assert_allclose(g.vel_cov[0], p_n, atol=1e-9)


def test_pos_quality_selection(tmp_path):
    times = [f"2025/07/08 19:34:{18 + i}.000" for i in range(6)]
    p = write_pos(tmp_path / "q.pos", times, q=[1, 2, 5, 1, 5, 2])
    gps, _t0, _b, q = read_pos(p)
    assert list(q) == [1, 2, 1, 2] and len(gps.t) == 4
    np.testing.assert_allclose(gps.t, [0, 1, 3, 5])
    pf = parse_pos(p)
    assert any("2 fixes dropped" in w and "Q=5 single: 2" in w for w in pf.warnings)
    gps, t0, _b, q = read_pos(p, quality=(5,))
    assert list(q) == [5, 5] and t0 == gps_ns_from_calendar(2025, 7, 8, 19, 34, 20.0)
    with pytest.raises(LogError, match=r"no fixes with Q in \{4\}"):
        read_pos(p, quality=[4])


def test_pos_without_velocity_or_header_and_zero_sd(tmp_path):
    p = tmp_path / "n.pos"
    p.write_text("2025/07/08 19:34:18.499 40.1 -105.2 1600.0 1 20 0.0 0.0 0.0 0.0 0.0 0.0 0.0 0.0\n"
                 "2025/07/08 19:34:18.749 40.1 -105.2 1600.0 1 20 0.01 0.01 0.02 0.0 0.0 0.0 0.0 0.0\n")
    pf = parse_pos(p)
    assert pf.gps.vel is None and pf.gps.vel_cov is None
    assert np.isnan(pf.gps.pos_cov[0]).all() and np.allclose(np.diag(pf.gps.pos_cov[1]), [1e-4, 1e-4, 4e-4])
    assert any("zero or missing std devs" in w for w in pf.warnings)


def test_pos_errors(tmp_path):
    p = tmp_path / "b.pos"
    p.write_text("%  GPST e-baseline(m) n-baseline(m) u-baseline(m) Q ns\n2025/07/08 19:34:18.499 1 2 3 1 5\n")
    with pytest.raises(LogError, match="base position"):
        read_pos(p)
    p = write_pos(tmp_path / "c.pos", ["2025/07/08 19:34:18.499", "2025/07/08 19:34:18.749"])
    text = p.read_text().splitlines()
    text[2] = text[2].replace("40.096626800", "4O.096626800")
    p.write_text("\n".join(text) + "\n")
    with pytest.raises(LogError, match=r"c\.pos \(line 3\): column lat: '4O\.096626800' is not a number"):
        read_pos(p)
    text[2] = " ".join(text[2].split()[:-2])
    p.write_text("\n".join(text) + "\n")
    with pytest.raises(LogError, match=r"line 3\): expected 24 fields"):
        read_pos(p)
    p = write_pos(tmp_path / "r.pos", ["2025/07/08 19:34:19.000", "2025/07/08 19:34:18.000"])
    with pytest.raises(LogError, match=r"line 3\): fix: time goes backwards"):
        read_pos(p)
    p = write_pos(tmp_path / "t.pos", ["2025/13/08 19:34:19.000"])
    with pytest.raises(LogError, match=r"line 2\): bad date"):
        read_pos(p)


def test_pos_alone_is_not_a_log(tmp_path):
    p = write_pos(tmp_path / "alone.pos", ["2025/07/08 19:34:18.499"])
    with pytest.raises(LogError, match="holds no IMU data; use a mapping"):
        read_log(p)
    with pytest.raises(UsageError, match="--imu-frame does not apply to rtklib-pos"):
        read_log(p, imu_frame="frd")


# --- KF-GINS -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sim_log():
    from insgps_cli.sim import gnss, sensors
    from insgps_cli.sim.generate import generate
    from insgps_cli.sim.trajectory import scenario

    return generate(scenario("circle", duration=20.0), imu_rate=100, imu_spec=sensors.get_preset("tactical"),
                    preset_name="tactical", gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                    mag_spec=None, seed=3)


SOW0 = 456300.0


def write_kfgins(folder, log, gnss13=False, week=2200, names=("IMU-A15.txt", "GNSS-RTK.txt", "truth.nav")):
    folder.mkdir(parents=True, exist_ok=True)
    imu = log.imu
    rows = np.column_stack([SOW0 + imu.t, imu.dtheta, imu.dv])
    (folder / names[0]).write_text("\n".join(" ".join(repr(float(x)) for x in r) for r in rows) + "\n")
    g = log.gps
    sig = np.sqrt(np.stack([g.pos_cov[:, i, i] for i in range(3)], axis=1))
    cols = [SOW0 + g.t, np.degrees(g.lat), np.degrees(g.lon), g.h, sig]
    if gnss13:
        vs = np.sqrt(np.stack([g.vel_cov[:, i, i] for i in range(3)], axis=1))
        cols += [g.vel, vs]
    rows = np.column_stack(cols)
    (folder / names[1]).write_text("\n".join("  ".join(repr(float(x)) for x in r) for r in rows) + "\n")
    tr = log.truth
    rpy = Rotation.from_quat(np.column_stack([tr.quat[:, 1:], tr.quat[:, :1]])).as_euler("ZYX", degrees=True)[:, ::-1]
    rows = np.column_stack([np.full(len(tr.t), week), SOW0 + tr.t, np.degrees(tr.lat), np.degrees(tr.lon), tr.h, tr.vel,
                            rpy])
    (folder / names[2]).write_text("\n".join(" ".join(repr(float(x)) for x in r) for r in rows) + "\n")
    return folder


def test_kfgins_folder_round_trip(tmp_path, sim_log):
    folder = write_kfgins(tmp_path / "ds", sim_log, names=("a.txt", "b.txt", "c.nav"))   # content, not names
    log = read_log(folder)
    assert log.meta["format"] == "kfgins" and log.time_base == "gps_sow"
    assert log.t0_ns == int(round((SOW0 + sim_log.imu.t[0]) * 1e9))
    imu, ref = log.imu, sim_log.imu
    np.testing.assert_array_equal(imu.dtheta, ref.dtheta)
    np.testing.assert_array_equal(imu.dv, ref.dv)
    np.testing.assert_allclose(imu.t, ref.t - ref.t[0], atol=1e-9)
    assert imu.sampling == "average"
    dt = np.diff(ref.t)
    np.testing.assert_allclose(imu.gyro[1:], ref.dtheta[1:] / dt[:, None], rtol=1e-6, atol=1e-12)
    g = log.gps
    np.testing.assert_allclose(g.t, sim_log.gps.t - ref.t[0], atol=1e-9)
    np.testing.assert_allclose(g.lat, sim_log.gps.lat, atol=1e-15)
    np.testing.assert_allclose(np.diagonal(g.pos_cov, axis1=1, axis2=2), np.diagonal(sim_log.gps.pos_cov, axis1=1, axis2=2),
                               rtol=1e-9)
    assert g.vel is None
    tr, rt = log.truth, sim_log.truth
    np.testing.assert_allclose(tr.t, rt.t - ref.t[0], atol=1e-9)
    np.testing.assert_allclose(tr.vel, rt.vel)
    # attitude: the same rotation (quaternion sign free)
    err = np.einsum("nij,nik->njk", quat_to_dcm(tr.quat), quat_to_dcm(rt.quat))
    ang = np.arccos(np.clip((np.trace(err, axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert ang.max() < 1e-7          # arccos resolution near 0
    roles = {s["role"] for s in log.meta["streams"]}
    assert {"imu", "gps", "truth"} <= roles


def test_kfgins_gnss13_and_nav_time_bases(tmp_path, sim_log):
    folder = write_kfgins(tmp_path / "ds13", sim_log, gnss13=True, week=2200)
    log = read_log(folder)
    np.testing.assert_allclose(log.gps.vel, sim_log.gps.vel)
    np.testing.assert_allclose(np.diagonal(log.gps.vel_cov, axis1=1, axis2=2),
                               np.diagonal(sim_log.gps.vel_cov, axis1=1, axis2=2), rtol=1e-9)
    tr, t0, base = read_nav(folder / "truth.nav")
    assert base == "gps" and t0 == 2200 * WEEK_S * NS + int(round((SOW0 + sim_log.truth.t[0]) * 1e9))
    nav0 = write_kfgins(tmp_path / "w0", sim_log, week=0)
    tr, t0, base = read_nav(nav0 / "truth.nav")
    assert base == "gps_sow" and t0 == int(round((SOW0 + sim_log.truth.t[0]) * 1e9))


def test_kfgins_yaml(tmp_path, sim_log):
    root = tmp_path / "KF-GINS"
    write_kfgins(root / "dataset", sim_log)
    y = root / "dataset" / "kf-gins.yaml"
    y.write_text("# KF-GINS configuration file\nimupath: \"./dataset/IMU-A15.txt\"   # comment\n"
                 "gnsspath: './dataset/GNSS-RTK.txt'\noutputpath: \"./dataset\"\nimudatalen: 7\n"
                 f"starttime: {SOW0 + 5.0}\nendtime: -1\ninitpos: [ 30.44, 114.47, 20.9 ]\n"
                 "imunoise:\n  arw: [0.003, 0.003, 0.003]\nantlever:  [ 0.136, -0.301, -0.184 ]\n")
    log = read_log(y)
    assert log.meta["lever_arm"] == [0.136, -0.301, -0.184]
    assert log.t0_ns == int(round((SOW0 + 5.0) * 1e9))
    assert len(log.imu.t) == int(np.sum(sim_log.imu.t >= 5.0 - 1e-9))
    assert log.truth is not None


def test_kfgins_errors(tmp_path, sim_log):
    folder = write_kfgins(tmp_path / "two", sim_log)
    (folder / "second-imu.txt").write_text((folder / "IMU-A15.txt").read_text())
    (folder / "imu-b.txt").write_text((folder / "IMU-A15.txt").read_text())
    with pytest.raises(LogError, match="several KF-GINS IMU files"):
        read_log(folder, format="kfgins")
    folder = write_kfgins(tmp_path / "neg", sim_log)
    text = (folder / "GNSS-RTK.txt").read_text().splitlines()
    f = text[3].split()
    f[4] = "-" + f[4]
    text[3] = " ".join(f)
    (folder / "GNSS-RTK.txt").write_text("\n".join(text) + "\n")
    with pytest.raises(LogError, match=r"GNSS-RTK\.txt \(line 4\): negative position std dev"):
        read_log(folder, format="kfgins")
    folder = write_kfgins(tmp_path / "cols", sim_log)
    text = (folder / "IMU-A15.txt").read_text().splitlines()
    text[9] = text[9] + " 1.0 2.0"
    (folder / "IMU-A15.txt").write_text("\n".join(text) + "\n")
    with pytest.raises(LogError, match=r"IMU-A15\.txt \(line 10\): expected 7 columns"):
        read_log(folder, format="kfgins")


def test_kfgins_binary_imu(tmp_path, sim_log):
    folder = write_kfgins(tmp_path / "bin", sim_log)
    imu = sim_log.imu
    rows = np.column_stack([SOW0 + imu.t, imu.dtheta, imu.dv]).astype("<f8")
    (folder / "IMU-A15.txt").unlink()
    (folder / "ADIS16465.bin").write_bytes(rows.tobytes())
    log = read_log(folder)
    np.testing.assert_array_equal(log.imu.dv, imu.dv)
    (folder / "ADIS16465.bin").write_bytes(rows.tobytes()[:-3])
    with pytest.raises(LogError, match="not a KF-GINS dataset|56-byte"):
        read_log(folder, format="kfgins")


# --- mapped CSV ---------------------------------------------------------------------------------
def body_signals(n=200, seed=0):
    rng = np.random.default_rng(seed)
    f = np.array([0.3, -0.2, -9.8]) + rng.normal(0, 0.5, (n, 3))
    w = rng.normal(0, 0.3, (n, 3))
    return f, w


def write_csv(path, cols, header=None, delim=","):
    lines = [delim.join(header)] if header else []
    arr = np.column_stack(cols)
    lines += [delim.join(repr(float(x)) for x in r) for r in arr]
    path.write_text("\n".join(lines) + "\n")


def test_mapped_units_flu_ms_time(tmp_path):
    f, w = body_signals()
    n = len(f)
    flu = np.diag([1.0, -1.0, -1.0])
    t_ms = 5000.0 + 10.0 * np.arange(n)
    write_csv(tmp_path / "imu.csv", [t_ms, (f @ flu) / G0, np.degrees(w @ flu)],
              header=["time_ms", "ax", "ay", "az", "gx", "gy", "gz"])
    (tmp_path / "m.toml").write_text("""
[imu]
file = "imu.csv"
frame = "FLU"
[imu.columns]
accel = ["ax", "ay", "az"]
gyro = ["gx", "gy", "gz"]
[imu.units]
accel = "g"
gyro = "deg/s"
[imu.time]
column = "time_ms"
unit = "ms"
base = "relative"
""")
    log = read_log(tmp_path, mapping=tmp_path / "m.toml")
    np.testing.assert_allclose(log.imu.accel, f, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(log.imu.gyro, w, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(log.imu.t, 0.01 * np.arange(n), atol=1e-9)
    assert log.time_base == "relative" and log.t0_ns == 5 * NS
    assert log.imu.sampling == "instantaneous"
    assert "IMU FLU -> FRD" in log.meta["conversions"]
    assert any("g -> m/s^2" in c for c in log.meta["conversions"])
    # --imu-frame overrides the mapping's frame
    log2 = read_log(tmp_path, mapping=tmp_path / "m.toml", imu_frame="frd")
    np.testing.assert_allclose(log2.imu.accel, f @ flu, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("conv", ["groves", "zyx", "matrix"])
def test_mapped_rotation(tmp_path, conv):
    f, w = body_signals()
    e = [12.0, -6.79, 185.35]
    # scipy reference: zyx = Rz(yaw) Ry(pitch) Rx(roll); groves = its transpose (Euler_to_CTM)
    r_zyx = Rotation.from_euler("ZYX", e[::-1], degrees=True).as_matrix()
    c = r_zyx.T if conv == "groves" else r_zyx
    sensor = f @ c            # v_body = C v_sensor  ->  v_sensor = C^T v_body (row form: v C)
    gsensor = w @ c
    write_csv(tmp_path / "imu.csv", [np.arange(len(f)) * 0.01, sensor, gsensor])
    rot = (f"{{ matrix = {[list(map(float, r)) for r in c]} }}" if conv == "matrix"
           else f"{{ euler_deg = {e}, convention = \"{conv}\" }}")
    (tmp_path / "m.toml").write_text(f"""
[imu]
file = "imu.csv"
rotation = {rot}
[imu.columns]
accel = [1, 2, 3]
gyro = [4, 5, 6]
[imu.units]
accel = "m/s^2"
gyro = "rad/s"
[imu.time]
column = 0
base = "relative"
""")
    log = read_log(tmp_path, mapping=tmp_path / "m.toml")
    np.testing.assert_allclose(log.imu.accel, f, atol=1e-9)
    np.testing.assert_allclose(log.imu.gyro, w, atol=1e-9)


def test_groves_drive_rotation_maps_resting_sensor_to_frd(tmp_path):
    # the rtklibexplorer drive: at rest the sensor reads ~(0.118, 0.031, 1.005) g (z up)
    write_csv(tmp_path / "imu.csv", [[0.118] * 3, [0.031] * 3, [1.005] * 3, [0.0] * 3, [0.0] * 3, [0.0] * 3,
                                     [0.0, 10.0, 20.0]])
    (tmp_path / "m.toml").write_text("""
[imu]
file = "imu.csv"
rotation = { euler_deg = [180.0, -6.79, 185.35], convention = "groves" }
columns = { accel = [0, 1, 2], gyro = [3, 4, 5] }
units = { accel = "g", gyro = "deg/s" }
time = { column = 6, unit = "ms", base = "relative" }
""")
    a = read_log(tmp_path, mapping=tmp_path / "m.toml").imu.accel[0]
    assert abs(a[0]) < 0.05 and abs(a[1]) < 0.25 and -10.0 < a[2] < -9.7


def write_tag(path, t_int, sec, ticks):
    head = b"TIMETAG RTKLIB demo5".ljust(60, b"\0")
    body = struct.pack("<IId", 0x43826DBC, t_int, sec) + b"".join(struct.pack("<II", k, 100 * i) for i, k in enumerate(ticks))
    path.write_bytes(head + body)


def test_mapped_rtklib_tag_time_axis(tmp_path):
    n = 101
    ticks = 261906 + 10 * np.arange(n) + np.r_[0, np.zeros(n - 2), 1]    # the last tick is 1 ms late
    write_csv(tmp_path / "imu.csv", [np.full(n, 0.1), np.zeros(n), np.full(n, 1.0), np.zeros((n, 3)), ticks])
    t_int, sec = 1752003261, 0.854
    write_tag(tmp_path / "imu.csv.tag", t_int, sec, [0, 500, 2000])     # last tick: 2.000 s over 1.001 s of ticks
    (tmp_path / "m.toml").write_text("""
[imu]
file = "imu.csv"
frame = "FLU"
columns = { accel = [0, 1, 2], gyro = [3, 4, 5] }
units = { accel = "g", gyro = "deg/s" }
[imu.time]
column = 6
base = "rtklib_tag"
offset = -0.125
""")
    log = read_log(tmp_path, mapping=tmp_path / "m.toml")
    assert log.time_base == "gps"
    assert log.t0_ns == (t_int - GPS_EPOCH_UNIX_S) * NS + 854_000_000 - 125_000_000
    # the author's formula: ts = start + (t_ms - t_ms[0]) * (end - start) / (t_ms[-1] - t_ms[0])
    expect = (ticks - ticks[0]) * 2.0 / (ticks[-1] - ticks[0])
    np.testing.assert_allclose(log.imu.t, expect, atol=1e-12)
    assert any(".tag" in c for c in log.meta["conversions"])
    assert any("factor" in w for w in log.meta["warnings"])       # 2 s of tag over 1 s of ticks is flagged
    # a broken tag file is one clean error naming it
    (tmp_path / "imu.csv.tag").write_bytes(b"TIMETAG" + b"\0" * 20)
    with pytest.raises(LogError, match=r"imu\.csv\.tag \(header\): not an RTKLIB time-tag file"):
        read_log(tmp_path, mapping=tmp_path / "m.toml")


def test_mapped_week_sow_gps_csv_enu_and_mag(tmp_path):
    n = 50
    t = 403575.0 + 0.02 * np.arange(n)
    f, w = body_signals(n)
    mag = np.tile([2e-5, 1e-6, 4e-5], (n, 1))
    write_csv(tmp_path / "imu.csv", [np.full(n, 2303), t, f, w, mag * 1e4],
              header=["week", "tow [s]", "fx", "fy", "fz", "wx", "wy", "wz", "mx", "my", "mz"])
    tg = 403575.1 + 0.2 * np.arange(5)
    v_enu = np.tile([2.0, 1.0, 0.5], (5, 1))
    write_csv(tmp_path / "gnss.csv", [np.full(5, 2303), tg, np.full(5, 48.78), np.full(5, 9.17), np.full(5, 327.0),
                                      v_enu, np.tile([1.0, 2.0, 3.0], (5, 1)), np.full(5, 4.0)],
              header=["wk", "sow", "lat", "lon", "alt", "ve", "vn", "vu", "se", "sn", "su", "fix"])
    (tmp_path / "m.toml").write_text("""
version = 1
[imu]
file = "imu.csv"
frame = "FRD"
columns = { accel = ["fx", "fy", "fz"], gyro = ["wx", "wy", "wz"] }
units = { accel = "m/s^2", gyro = "rad/s" }
time = { column = "tow", week = "week", base = "gps" }
[mag]
columns = { field = ["mx", "my", "mz"] }
units = { field = "gauss" }
[gps]
file = "gnss.csv"
frame = "ENU"
lever_arm = [0.1, 0.0, -0.2]
quality = [4]
columns = { lat = "lat", lon = "lon", h = "alt", vel = ["ve", "vn", "vu"], sigma_pos = ["se", "sn", "su"], quality = "fix" }
time = { column = "sow", week = "wk", base = "gps" }
""")
    log = read_log(tmp_path, mapping=tmp_path / "m.toml")
    assert log.time_base == "gps" and log.t0_ns == gps_ns_from_week_sow(2303, 403575.0)
    np.testing.assert_allclose(log.gps.t, 0.1 + 0.2 * np.arange(5), atol=1e-9)
    np.testing.assert_allclose(log.gps.vel[0], [1.0, 2.0, -0.5])
    np.testing.assert_allclose(np.diag(log.gps.pos_cov[0]), [4.0, 1.0, 9.0])
    np.testing.assert_allclose(log.mag.field, mag)
    assert log.meta["lever_arm"] == [0.1, 0.0, -0.2]
    assert {s["role"] for s in log.meta["streams"]} >= {"imu", "gps", "mag"}
    with pytest.raises(LogError, match=r"no rows with quality in \[1\]"):
        read_log(tmp_path, mapping=tmp_path / "m.toml", gps_quality=(1,))


def test_mapped_rtklib_pos_gps_unix_imu_and_mapping_as_log(tmp_path):
    write_pos(tmp_path / "sol.pos", ["2025/07/08 19:34:18.000", "2025/07/08 19:34:19.000"])
    n = 30
    t_unix = (gps_ns_from_calendar(2025, 7, 8, 19, 34, 18.0) / 1e9 + GPS_EPOCH_UNIX_S) - 18 + 0.1 * np.arange(n)
    f, w = body_signals(n)
    write_csv(tmp_path / "imu.txt", [t_unix, f, w], delim=" ")
    mp = tmp_path / "drive.toml"
    mp.write_text("""
[imu]
file = "imu.txt"
delimiter = "whitespace"
frame = "FRD"
columns = { accel = [1, 2, 3], gyro = [4, 5, 6] }
units = { accel = "m/s^2", gyro = "rad/s" }
time = { column = 0, base = "unix" }
[gps]
format = "rtklib-pos"
file = "sol.pos"
lever_arm = [0.0, -0.05, 0.0]
""")
    log = read_log(mp)                     # the mapping TOML is LOG itself
    assert log.meta["format"] == "mapped" and log.time_base == "gps"     # unix + gps -> gps (18 leap seconds)
    np.testing.assert_allclose(log.gps.t[0], 0.0, atol=1e-6)
    np.testing.assert_allclose(log.gps.vel[0], [1, 2, -0.5])
    assert log.meta["lever_arm"] == [0.0, -0.05, 0.0]
    assert any("rtklib-pos" == s["schema"] for s in log.meta["streams"])


def test_mapped_data_file_as_log_and_truth(tmp_path):
    n = 20
    f, w = body_signals(n)
    rpy = np.tile([1.0, -2.0, 30.0], (n, 1))
    write_csv(tmp_path / "all.csv", [np.arange(n) * 0.1, f, w, np.full(n, 47.0), np.full(n, 8.0), np.full(n, 400.0),
                                     np.zeros((n, 3)), rpy], header=[f"c{i}" for i in range(16)])
    (tmp_path / "m.toml").write_text("""
[imu]
header = true
frame = "FRD"
columns = { accel = [1, 2, 3], gyro = [4, 5, 6] }
units = { accel = "m/s^2", gyro = "rad/s" }
time = { column = 0, base = "relative" }
[truth]
frame = "NED"
columns = { lat = 7, lon = 8, h = 9, vel = [10, 11, 12], euler = [13, 14, 15] }
units = { euler = "deg" }
""")
    log = read_log(tmp_path / "all.csv", mapping=tmp_path / "m.toml")
    ref = Rotation.from_euler("ZYX", [30.0, -2.0, 1.0], degrees=True).as_matrix()
    np.testing.assert_allclose(quat_to_dcm(log.truth.quat[0]), ref, atol=1e-12)
    np.testing.assert_allclose(np.degrees(log.truth.lat), 47.0)


def _imu_mapping(extra="", imu=None):
    imu = imu or """
[imu]
file = "imu.csv"
frame = "FRD"
columns = { accel = [1, 2, 3], gyro = [4, 5, 6] }
units = { accel = "m/s^2", gyro = "rad/s" }
time = { column = 0, base = "relative" }
"""
    return imu + extra


@pytest.mark.parametrize("toml,key,msg", [
    (_imu_mapping("bogus = 1\n"), "imu.bogus", "unknown key"),
    ("nonsense = 1\n" + _imu_mapping(), "nonsense", "unknown key"),
    (_imu_mapping().replace('"rad/s"', '"rad/sec"'), "imu.units.gyro", "unknown unit 'rad/sec'"),
    (_imu_mapping().replace(', gyro = "rad/s"', ""), "imu.units.gyro", "required"),
    (_imu_mapping().replace('"FRD"', '"FRU"'), "imu.frame", "left-handed"),
    (_imu_mapping().replace('"FRD"', '"XYZ"'), "imu.frame", "unknown frame"),
    (_imu_mapping().replace('gyro = [4, 5, 6]', 'gyro = [4, 5]'), "imu.columns.gyro", "needs 3 columns"),
    (_imu_mapping().replace('"relative"', '"local"'), "imu.time.base", "one of unix"),
    (_imu_mapping().replace('frame = "FRD"\n', ""), "imu.frame", "required"),
    (_imu_mapping().replace('frame = "FRD"', 'frame = "FRD"\nrotation = { euler_deg = [1, 2, 3] }'),
     "imu.rotation.convention", "required: groves or zyx"),
    (_imu_mapping('[gps]\nfile = "imu.csv"\ncolumns = { lat = 1, lon = 2 }\ntime = { column = 0, base = "relative" }\n'),
     "gps.columns", "needs lat, lon and h"),
    (_imu_mapping('[gps]\nformat = "rtklib-pos"\nfile = "x.pos"\ndelimiter = ","\n'), "gps.delimiter", "unknown key"),
])
def test_mapped_config_errors(tmp_path, toml, key, msg):
    write_csv(tmp_path / "imu.csv", [np.arange(5.0), np.zeros((5, 6))])
    mp = tmp_path / "bad.toml"
    mp.write_text(toml)
    with pytest.raises(ConfigError) as e:
        read_log(tmp_path, mapping=mp)
    s = str(e.value)
    assert s.startswith(str(mp)) and f"key '{key}'" in s and msg in s, s
    assert "\n" not in s


def test_mapped_missing_named_column(tmp_path):
    write_csv(tmp_path / "imu.csv", [np.arange(5.0), np.zeros((5, 6))], header=["t", "a", "b", "c", "d", "e", "f"])
    mp = tmp_path / "m.toml"
    mp.write_text(_imu_mapping().replace("accel = [1, 2, 3]", 'accel = ["a", "b", "cc"]'))
    with pytest.raises(ConfigError, match=r"key 'imu.columns.accel': column 'cc' is not in the header of imu\.csv"):
        read_log(tmp_path, mapping=mp)


def test_mapped_bad_rows(tmp_path):
    rows = np.column_stack([np.arange(10.0) * 0.1, np.zeros((10, 6))])
    text = ["t,ax,ay,az,gx,gy,gz"] + [",".join(repr(float(x)) for x in r) for r in rows]
    text[4] = text[4].replace("0.0", "zero", 1)           # line 5: not a number
    (tmp_path / "imu.csv").write_text("\n".join(text) + "\n")
    mp = tmp_path / "m.toml"
    mp.write_text(_imu_mapping().replace('frame = "FRD"', 'frame = "FRD"\nheader = true'))
    with pytest.raises(LogError, match=r"imu\.csv \(line 5\): column 'ax': 'zero' is not a number"):
        read_log(tmp_path, mapping=mp)
    mp.write_text(_imu_mapping().replace('frame = "FRD"', 'frame = "FRD"\nheader = true\non_bad_row = "drop"'))
    log = read_log(tmp_path, mapping=mp)
    assert len(log.imu.t) == 9 and any("1 unreadable [imu] lines dropped (line 5" in w for w in log.meta["warnings"])
    # empty fields: the row is dropped and counted
    text[4] = "0.3,,0.0,0.0,0.0,0.0,0.0"
    (tmp_path / "imu.csv").write_text("\n".join(text) + "\n")
    mp.write_text(_imu_mapping().replace('frame = "FRD"', 'frame = "FRD"\nheader = true'))
    log = read_log(tmp_path, mapping=mp)
    assert len(log.imu.t) == 9 and any("1 [imu] rows with empty or non-finite" in w for w in log.meta["warnings"])
    # most rows empty: an error
    (tmp_path / "imu.csv").write_text(text[0] + "\n" + "\n".join(f"{i},,,,,," for i in range(8)) + "\n" + text[9] + "\n")
    with pytest.raises(LogError, match="8 of 9 rows have empty or non-finite"):
        read_log(tmp_path, mapping=mp)
    # a header line read as data: the error says so
    (tmp_path / "imu.csv").write_text("\n".join(text[:4]) + "\n")
    mp.write_text(_imu_mapping())
    with pytest.raises(LogError, match=r"line 1\).*is it a header line\?"):
        read_log(tmp_path, mapping=mp)
    # time going backwards
    (tmp_path / "imu.csv").write_text("0.0,0,0,0,0,0,0\n0.2,0,0,0,0,0,0\n0.1,0,0,0,0,0,0\n")
    with pytest.raises(LogError, match=r"line 3\): \[imu\]: time goes backwards"):
        read_log(tmp_path, mapping=mp)


def test_mapped_usage_errors(tmp_path):
    write_csv(tmp_path / "imu.csv", [np.arange(5.0), np.zeros((5, 6))])
    mp = tmp_path / "m.toml"
    mp.write_text(_imu_mapping())
    with pytest.raises(UsageError, match="--gps-quality does not apply"):
        read_log(tmp_path, mapping=mp, gps_quality=(1,))
    with pytest.raises(UsageError, match="no such file"):
        read_log(tmp_path, mapping=tmp_path / "missing.toml")
    mp.write_text("[imu\nfile = 1")
    with pytest.raises(ConfigError, match="invalid TOML"):
        read_log(tmp_path, mapping=mp)


def test_mapped_increments_dt_column(tmp_path):
    n = 40
    f, w = body_signals(n)
    dt = np.full(n, 0.02)
    write_csv(tmp_path / "imu.csv", [0.02 * np.arange(n), np.degrees(w * 0.02), f * 0.02, dt])
    mp = tmp_path / "m.toml"
    mp.write_text("""
[imu]
file = "imu.csv"
frame = "FRD"
columns = { dtheta = [1, 2, 3], dv = [4, 5, 6], dt = 7 }
units = { dtheta = "deg", dv = "m/s" }
time = { column = 0, base = "gps_sow" }
""")
    log = read_log(tmp_path, mapping=mp)
    assert log.imu.sampling == "average" and log.time_base == "gps_sow"
    np.testing.assert_allclose(log.imu.dtheta, w * 0.02, atol=1e-15)
    np.testing.assert_allclose(log.imu.gyro, w, atol=1e-12)
    np.testing.assert_allclose(log.imu.accel, f, atol=1e-12)


def test_sniffing_mapping_and_errors_are_insgps(tmp_path):
    write_csv(tmp_path / "imu.csv", [np.arange(5.0), np.zeros((5, 6))])
    mp = tmp_path / "m.toml"
    mp.write_text(_imu_mapping())
    assert read_log(mp).meta["format"] == "mapped"
    other = tmp_path / "other.toml"
    other.write_text("[imu]\narw = 1\n")       # a tuning file is not a mapping
    with pytest.raises(InsgpsError):
        read_log(other)


def test_example_mappings_are_valid():
    """formats/examples/*.toml: the mappings validate (no data needed), the tuning file is a valid config."""
    from pathlib import Path

    from insgps_cli import config
    from insgps_cli.io.mapped import load_mapping

    ex = Path(__file__).resolve().parents[1] / "formats" / "examples"
    mappings = sorted(p for p in ex.glob("*.toml") if not p.stem.endswith("-tuning"))
    assert {p.stem for p in mappings} >= {"rtklibexplorer-drive", "rtklibexplorer-walk", "instinct-vn310e"}
    for p in mappings:
        m = load_mapping(p)
        assert "imu" in m.streams and "gps" in m.streams
    drive = load_mapping(ex / "rtklibexplorer-drive.toml")
    assert drive.streams["imu"].time["offset"] == -0.125
    assert drive.streams["gps"].tab["lever_arm"] == [0.0, -0.05, 0.0]
    for p in ex.glob("*-tuning.toml"):
        config.validate(config.load_toml(p), p)


def test_unit_aliases():
    from insgps_cli.io.mapped import _unit_factor

    f = _unit_factor
    assert f("m", "k", "mag", "µT") == f("m", "k", "mag", "uT") == f("m", "k", "mag", "μT") == 1e-6
    assert f("m", "k", "mag", "Gauss") == f("m", "k", "mag", "gauss") == 1e-4
    assert f("m", "k", "accel", "g") == G0 and f("m", "k", "accel", "mg") == pytest.approx(G0 * 1e-3)
    assert f("m", "k", "rate", "DEG/S") == pytest.approx(math.pi / 180)
    with pytest.raises(ConfigError, match="unknown unit 'G'"):
        f("m", "k", "accel", "G")         # G is gauss, not g


# ------------------------------------------------------------------------------------------------
# reference mappings ([truth] and/or [gps], no [imu]): read_reference_streams
def _ref_files(folder, n=30):
    """truth.csv (Unix time, 10 Hz, from 2 s after the first fix) and gps.csv (GPS week + seconds, 1 Hz)."""
    from insgps_cli.timebase import unix_to_gps_ns, week_sow_from_gps_ns

    u0 = unix_ns_from_calendar(2024, 3, 1, 12, 0, 0.0) // NS
    tu = u0 + 2.0 + 0.1 * np.arange(n)
    rpy = np.column_stack([np.full(n, 1.0), np.full(n, -2.0), np.linspace(10, 40, n)])
    write_csv(folder / "truth.csv", [tu, np.full(n, 47.0), np.full(n, 8.0), np.full(n, 400.0), np.zeros((n, 3)), rpy],
              header=["unix", "lat", "lon", "h", "vn", "ve", "vd", "roll", "pitch", "yaw"])
    g0 = unix_to_gps_ns(u0 * NS)
    week, sow0 = week_sow_from_gps_ns(g0)
    m = 6
    write_csv(folder / "gps.csv", [np.full(m, week), sow0 + np.arange(m), np.full(m, 47.0), np.full(m, 8.0),
                                   np.full(m, 401.0), np.full(m, 1.5), np.full(m, 3.0)],
              header=["week", "sow", "lat", "lon", "h", "sh", "sv"])
    return g0


_REF_MAP = """
[truth]
{tfile}frame = "NED"
columns = {{ lat = "lat", lon = "lon", h = "h", vel = ["vn", "ve", "vd"], euler = ["roll", "pitch", "yaw"] }}
units = {{ euler = "deg" }}
time = {{ column = "unix", base = "unix" }}
[gps]
{gfile}columns = {{ lat = "lat", lon = "lon", h = "h", sigma_pos = ["sh", "sv"] }}
time = {{ column = "sow", week = "week", base = "gps" }}
"""


def test_reference_streams_time_origin_bases_and_files(tmp_path):
    from insgps_cli.io.mapped import read_reference_streams

    g0 = _ref_files(tmp_path)
    mp = tmp_path / "ref.toml"
    mp.write_text(_REF_MAP.format(tfile='file = "truth.csv"\n', gfile='file = "gps.csv"\n'))
    for log in (tmp_path, mp):            # LOG a folder, or the mapping itself
        truth, gps, t0, tb, meta = read_reference_streams(log, mp)
        assert tb == "gps" and t0 == g0                   # the first epoch of the streams read: the first fix
        np.testing.assert_allclose(gps.t, np.arange(6.0), atol=1e-9)
        np.testing.assert_allclose(truth.t, 2.0 + 0.1 * np.arange(30), atol=1e-6)   # unix -> GPST (leap seconds)
        np.testing.assert_allclose(np.degrees(truth.lat), 47.0)
        ref = Rotation.from_euler("ZYX", [10.0, -2.0, 1.0], degrees=True).as_matrix()
        np.testing.assert_allclose(quat_to_dcm(truth.quat[0]), ref, atol=1e-12)
        np.testing.assert_allclose(np.sqrt(np.diagonal(gps.pos_cov[0])), [1.5, 1.5, 3.0])
        assert meta["truth_has"] == {"velocity": True, "attitude": True} and meta["format"] == "mapped"
        assert any("time bases" in c and "-> gps" in c for c in meta["conversions"])
        assert {s["role"] for s in meta["streams"]} >= {"truth", "gps"}
    # LOG a data file: a stream without file reads it (each with its own time)
    mp.write_text(_REF_MAP.format(tfile="", gfile='file = "gps.csv"\n'))
    truth, gps, t0, tb, meta = read_reference_streams(tmp_path / "truth.csv", mp)
    assert len(truth.t) == 30 and len(gps.t) == 6 and t0 == g0
    # ... but not when LOG is a folder or the mapping
    with pytest.raises(ConfigError, match=r"key 'truth.file': required when LOG is a folder or the mapping itself"):
        read_reference_streams(tmp_path, mp)
    # position only: attitude and velocity NaN, and meta says so
    mp.write_text('[truth]\nfile = "truth.csv"\ncolumns = { lat = 1, lon = 2, h = 3 }\nheader = true\n'
                  'time = { column = 0, base = "unix" }\n')
    truth, gps, t0, tb, meta = read_reference_streams(tmp_path, mp)
    assert gps is None and tb == "unix" and np.isnan(truth.quat).all() and np.isnan(truth.vel).all()
    assert meta["truth_has"] == {"velocity": False, "attitude": False} and truth.t[0] == 0.0
    assert t0 == (unix_ns_from_calendar(2024, 3, 1, 12, 0, 0.0) // NS + 2) * NS
    # but read_log (a log for replay) still needs an [imu]
    with pytest.raises(ConfigError, match=r"key 'imu': missing: a mapping needs an \[imu\] table"):
        read_log(tmp_path, mapping=mp)


def test_reference_streams_with_imu_table_and_rtklib_pos(tmp_path):
    """With [imu], a stream without file shares the IMU's file, layout and time; the IMU itself is not read.
    A [gps] from an RTKLIB .pos file works alone too."""
    from insgps_cli.io.mapped import read_reference_streams

    n = 20
    write_csv(tmp_path / "all.csv", [np.arange(n) * 0.1, np.full((n, 6), np.nan), np.full(n, 47.0), np.full(n, 8.0),
                                     np.full(n, 400.0)], header=[f"c{i}" for i in range(10)])
    (tmp_path / "m.toml").write_text(_imu_mapping("""
[truth]
columns = { lat = 7, lon = 8, h = 9 }
""", imu=_imu_mapping().replace('file = "imu.csv"', 'file = "all.csv"\nheader = true')))
    truth, gps, t0, tb, meta = read_reference_streams(tmp_path, tmp_path / "m.toml")
    assert len(truth.t) == n and tb == "relative" and t0 == 0 and meta["not_read"] == ["imu"]
    with pytest.raises(LogError, match=r"\[imu\]: 20 of 20 rows have empty or non-finite values"):
        read_log(tmp_path, mapping=tmp_path / "m.toml")      # the replay reader does read the (empty) IMU
    # an RTKLIB .pos [gps] alone, with a time offset
    write_pos(tmp_path / "sol.pos", [f"2025/07/08 19:34:{18 + k:02d}.000" for k in range(5)])
    first = gps_ns_from_calendar(2025, 7, 8, 19, 34, 18.0)
    (tmp_path / "p.toml").write_text('[gps]\nformat = "rtklib-pos"\nfile = "sol.pos"\ntime = { offset = 0.5 }\n')
    truth, gps, t0, tb, meta = read_reference_streams(tmp_path / "p.toml", tmp_path / "p.toml")
    assert truth is None and tb == "gps" and len(gps.t) == 5
    assert t0 == first + NS // 2 and gps.t[0] == 0.0 and meta["format"] == "mapped"
    np.testing.assert_allclose(gps.t, np.arange(5.0), atol=1e-9)


@pytest.mark.parametrize("toml,exc,msg", [
    ('[mag]\nfile = "truth.csv"\ncolumns = { field = [1, 2, 3] }\nunits = { field = "uT" }\n'
     'time = { column = 0, base = "unix" }\n', ConfigError, "needs a [truth] or a [gps] table"),
    ('[truth]\nfile = "truth.csv"\ncolumns = { lat = "lat", lon = "lon", h = "h" }\n', ConfigError,
     "key 'truth.time': missing: [truth] reads truth.csv, and the mapping has no [imu]"),
    ('[truth]\nfile = "truth.csv"\nbogus = 1\ncolumns = { lat = "lat", lon = "lon", h = "h" }\n', ConfigError,
     "key 'truth.bogus': unknown key"),
    ('[truth]\nfile = "truth.csv"\nframe = "NED"\ncolumns = { lat = "lat", lon = "lon", h = "h", euler = ["roll", '
     '"pitch", "yaw"] }\nunits = { euler = "degrees" }\ntime = { column = "unix", base = "unix" }\n', ConfigError,
     "key 'truth.units.euler': unknown unit 'degrees'"),
    ('[truth]\nfile = "truth.csv"\ncolumns = { lat = "lat", lon = "lon", h = "height" }\n'
     'time = { column = "unix", base = "unix" }\n', ConfigError, "key 'truth.columns.h': column 'height' is not in"),
    ('[truth]\nfile = "missing.csv"\ncolumns = { lat = "lat", lon = "lon", h = "h" }\n'
     'time = { column = "unix", base = "unix" }\n', LogError, "missing.csv: no such file"),
    ('[gps]\nfile = "gps.csv"\ncolumns = { lat = "lat", lon = "lon", h = "h" }\ntime = { column = "sow", base = '
     '"relative" }\n[truth]\nfile = "truth.csv"\ncolumns = { lat = "lat", lon = "lon", h = "h" }\n'
     'time = { column = "unix", base = "unix" }\n', ConfigError, "cannot be put on the same scale as the [truth]"),
])
def test_reference_streams_errors(tmp_path, toml, exc, msg):
    from insgps_cli.io.mapped import read_reference_streams

    _ref_files(tmp_path)
    mp = tmp_path / "bad.toml"
    mp.write_text(toml)
    with pytest.raises(exc) as e:
        read_reference_streams(tmp_path, mp)
    s = str(e.value)
    assert msg in s and "\n" not in s, s
    assert s.startswith(str(mp) if exc is ConfigError else str(tmp_path)), s


def test_reference_streams_bad_data_line(tmp_path):
    from insgps_cli.io.mapped import read_reference_streams

    _ref_files(tmp_path)
    lines = (tmp_path / "truth.csv").read_text().splitlines()
    lines[4] = lines[4].replace("47.0", "north", 1)
    (tmp_path / "truth.csv").write_text("\n".join(lines) + "\n")
    mp = tmp_path / "m.toml"
    mp.write_text('[truth]\nfile = "truth.csv"\ncolumns = { lat = "lat", lon = "lon", h = "h" }\n'
                  'time = { column = "unix", base = "unix" }\n')
    with pytest.raises(LogError, match=r"truth\.csv \(line 5\): column 'lat': 'north' is not a number"):
        read_reference_streams(tmp_path, mp)
    mp.write_text(mp.read_text().replace('[truth]\n', '[truth]\non_bad_row = "drop"\n'))
    truth, _g, _t0, _tb, meta = read_reference_streams(tmp_path, mp)
    assert len(truth.t) == 29 and any("1 unreadable [truth] lines dropped" in w for w in meta["warnings"])
    # latitude in the wrong unit
    mp.write_text(mp.read_text().replace("[truth]\n", '[truth]\nunits = { lat = "rad" }\n'))
    with pytest.raises(LogError, match=r"truth\.csv \(line 2\): \[truth\] latitude/longitude out of range"):
        read_reference_streams(tmp_path, mp)


def test_numeric_block_equals_float_of_each_field(tmp_path):
    """The vectorised block parse gives float() of every field (any spacing, tabs, CRLF, blank
    lines, commas with blanks, shortest/17-digit/exponent forms), with the file's line numbers;
    anything but plain numbers is left to the per-line path (None)."""
    from insgps_cli.io import text_common as tc

    pytest.importorskip("pyarrow")
    rng = np.random.default_rng(7)
    x = rng.normal(size=(300, 7)) * 10.0 ** rng.integers(-12, 12, size=(300, 7))
    forms = [repr, lambda v: f"{v:.17g}", lambda v: f"{v:.9f}", lambda v: f"{v:+.16e}", lambda v: f"{v:E}"]
    for k, (seps, eol) in enumerate([(" ", "\n"), ("   ", "\r\n"), ("\t", "\n"), (" \t ", "\n"), (",", "\n"),
                                     (" , ", "\r\n")]):
        rows, want, lines = [], [], []
        for i, r in enumerate(x.tolist()):
            f = forms[(i + k) % len(forms)]
            txt = [f(v) for v in r]
            rows.append(("  " if i % 7 == 0 and "," not in seps else "") + seps.join(txt) + (" " if i % 5 == 0 and
                        "," not in seps else ""))
            want.append([float(t) for t in txt])
            if i % 11 == 3:
                rows.append("")                   # blank lines are skipped, line numbers keep counting
        p = tmp_path / f"f{k}.txt"
        p.write_bytes(eol.join(rows).encode() + (eol.encode() if k % 2 else b""))
        data, ln = tc.numeric_block(p)
        np.testing.assert_array_equal(data, np.array(want))
        text_lines = [j + 1 for j, r in enumerate(rows) if r.strip()]
        np.testing.assert_array_equal(ln, text_lines)
    for bad in (b"1 2 3\n4 5\n", b"1 2 x\n", b"1 2 3\n# note\n", b"1 NA 3\n", b"1 1_0 3\n", b"1,,3\n", b"\n \n",
                b'"1" 2 3\n', b"1 2 3\n4 5 6 7\n", "1 2 \u00b5\n".encode()):
        p = tmp_path / "bad.txt"
        p.write_bytes(bad)
        assert tc.numeric_block(p) is None, bad


def test_kfgins_yaml_initial_state_and_imu_noise_are_read(tmp_path, sim_log):
    """A KF-GINS YAML's initpos/initvel/initatt, their std and imunoise become the replay's tuning
    ([init] explicit state = the default initialisation, [imu] noise), not the truth (issue 16 §3)."""
    import json

    from click.testing import CliRunner

    from insgps_cli import rotation
    from insgps_cli.cli import main

    root = tmp_path / "KF-GINS"
    write_kfgins(root / "dataset", sim_log)
    tr = sim_log.truth
    k = int(np.searchsorted(tr.t, 5.0 - 1e-9))
    lat, lon = math.degrees(tr.lat[k]) + 1e-5, math.degrees(tr.lon[k]) - 2e-5     # ~1 m and ~2 m off the truth
    r, p, yw = (float(x) for x in np.degrees(rotation.quat_to_euler(tr.quat[k])))
    lat, lon = float(lat), float(lon)
    y = root / "dataset" / "kf-gins.yaml"
    y.write_text("imupath: \"./dataset/IMU-A15.txt\"\ngnsspath: \"./dataset/GNSS-RTK.txt\"\n"
                 f"starttime: {SOW0 + 5.0}\nendtime: -1\n"
                 f"initpos: [ {lat!r}, {lon!r}, {float(tr.h[k]) + 0.5!r} ]\n"
                 f"initvel: [ {float(tr.vel[k][0])!r}, {float(tr.vel[k][1])!r}, {float(tr.vel[k][2])!r} ]\n"
                 f"initatt: [ {r!r}, {p!r}, {yw + 0.3!r} ]\n"
                 "initgyrbias: [ 1, 2, 3 ]    # [deg/h]\ninitaccbias: [ 100, 0, 0 ]  # [mGal]\n"
                 "initposstd: [ 0.5, 0.6, 0.7 ]\ninitvelstd: [ 0.05, 0.05, 0.06 ]\ninitattstd: [ 0.2, 0.2, 0.5 ]\n"
                 "#initbgstd: [ 1, 1, 1 ]\ninitbastd: [ 50, 50, 50 ]       # [mGal]\n"
                 "imunoise:\n  arw: [0.003, 0.003, 0.004]          # [deg/sqrt(hr)]\n  vrw: [0.03, 0.03, 0.05]\n"
                 "  gbstd: [0.027, 0.027, 0.027]        # [deg/hr]\n  abstd: [15.0, 15.0, 15.0]     # [mGal]\n"
                 "  gsstd: [300.0, 300.0, 300.0]\n  corrtime: 4.0                    # [hr]\n"
                 "antlever:  [ 0.136, -0.301, -0.184 ]\n")
    log = read_log(y)
    t = log.meta["tuning"]
    assert t["init"]["latitude"] == lat and t["init"]["attitude"][2] == yw + 0.3
    assert t["init"]["sigma_pos"] == [0.5, 0.6, 0.7]
    assert t["imu"]["arw"] == [0.003, 0.003, 0.004] and t["imu"]["vrw"] == [0.03, 0.03, 0.05]
    assert t["imu"]["accel_bias_instability"] == pytest.approx([0.015] * 3)     # 15 mGal = 0.015 mg
    assert t["imu"]["gyro_bias_tau"] == 4 * 3600.0
    # P0 of the bias: hypot(turn-on, instability) = initbastd (50 mGal); initbgstd absent -> gbstd
    assert math.hypot(t["imu"]["accel_turn_on_bias"][0], 0.015) == pytest.approx(0.05)
    assert t["imu"]["gyro_turn_on_bias"] == [0.0, 0.0, 0.0]
    assert t["imu"]["accel_bias_init"] == pytest.approx([0.1, 0.0, 0.0]) and t["imu"]["gyro_bias_init"] == [1, 2, 3]
    cfg_out = tmp_path / "cfg.toml"
    r1 = CliRunner().invoke(main, ["replay", str(y), "--print-config"], catch_exceptions=False)
    assert r1.exit_code == 0, r1.output
    cfg_out.write_text(r1.stdout)
    import tomllib

    doc = tomllib.loads(r1.stdout)
    assert doc["imu"]["arw"] == [0.003, 0.003, 0.004] and doc["init"]["height"] == tr.h[k] + 0.5
    sj = tmp_path / "s.json"
    r2 = CliRunner().invoke(main, ["replay", str(y), "-e", "ins", "--no-recording", "--summary-json", str(sj)],
                            catch_exceptions=False)
    assert r2.exit_code == 0, r2.output
    s = json.loads(sj.read_text())
    assert s["init"] == "config", s["init_note"]
    assert "kf-gins.yaml" in r2.output and "initpos" in r2.output
    # the INS starts at the YAML's state, not the truth's: its first position error is the offset given
    assert f"lat {lat:.7f}" in s["init_note"] and f"h {float(tr.h[k]) + 0.5:.3f} m" in s["init_note"]
    assert "sigma position [0.5, 0.6, 0.7] m" in s["init_note"]
    # a --config file overrides the YAML key by key
    (tmp_path / "over.toml").write_text("[init]\nsigma_pos = [2.0, 2.0, 2.0]\n")
    r3 = CliRunner().invoke(main, ["replay", str(y), "--config", str(tmp_path / "over.toml"), "--print-config"],
                            catch_exceptions=False)
    doc3 = tomllib.loads(r3.stdout)
    assert doc3["init"]["sigma_pos"] == [2.0, 2.0, 2.0] and doc3["init"]["latitude"] == lat
