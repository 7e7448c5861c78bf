"""Read stage (source.open_source: the read + the load-time checks) of long mapped text logs in the
formats of the two real examples that were read whole before (issue 22, "text readers parse in
vectorised blocks"), streamed against the whole read (INSGPS_READ_WHOLE=1), each measurement in a
fresh process (bench/_measure.py's wrapper: peak RSS of that process alone), rounds interleaved:

* "drive (.tag)": the rtklibexplorer drive's raw IMU file (formats/examples/rtklibexplorer-drive.toml):
  no header, a cut first and last line (skip_rows / skip_footer), accel [g] and gyro [deg/s] in the
  sensor's axes, a millisecond tick spread over an RTKLIB ``.tag`` file's span; GNSS as a CSV on GPST;
* "VN-310E (mag in the IMU file)": the INSTINCT VN-310E file (formats/examples/instinct-vn310e.toml):
  a header of 40 named columns, GPS week + seconds of week, increments over a dt column, the
  magnetometer in the same file (its [mag] has no file of its own).

The logs are our generator's (circle, tactical IMU, 1 Hz GNSS) written in those layouts; kept in
``--work`` for reuse.

    python bench/bench_read_mapped.py [--durations 3600 14400] [--rate 100] [--rounds 2] [--work DIR]

Prints per kind, duration and path the wall time and peak RSS of each round, then the medians and the
growth of peak RSS from the shortest to the longest log (O(log) vs O(block)), with the load average
beside each measurement (the host is shared: compare within a run).
"""

from __future__ import annotations

import argparse
import os
import statistics
import struct
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = str(Path(__file__).resolve().parent.parent)
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, ROOT)
from _measure import host_speed  # noqa: E402
from bench_read_sources import measure  # noqa: E402

G0 = 9.80665
START_GPST_1970 = 1_751_996_061.854          # the drive's tag start (GPST counted like Unix seconds)

DRIVE_MAPPING = """version = 1
name = "generated, in the rtklibexplorer drive's raw IMU layout (bench_read_mapped)"
[imu]
file = "imu.csv"
delimiter = ","
header = false
skip_rows = 1
skip_footer = 1
sampling = "instantaneous"
rotation = { euler_deg = [180.0, 0.0, 180.0], convention = "groves" }
columns = { accel = [0, 1, 2], gyro = [3, 4, 5] }
units = { accel = "g", gyro = "deg/s" }
time = { column = 6, unit = "ms", base = "rtklib_tag", tag = "imu.csv.tag", offset = -0.125 }
[gps]
file = "gps.csv"
frame = "NED"
columns = { lat = "lat", lon = "lon", h = "h", vel = ["vn", "ve", "vd"] }
time = { column = "t", base = "gpst_1970" }
"""

VN_MAPPING = """version = 1
name = "generated, in the INSTINCT VN-310E layout (bench_read_mapped)"
[imu]
file = "imu.csv"
header = true
frame = "FRD"
columns = { dtheta = ["IMU::DeltaTheta::X [deg]", "IMU::DeltaTheta::Y [deg]", "IMU::DeltaTheta::Z [deg]"], dv = ["IMU::DeltaVel::X [m/s]", "IMU::DeltaVel::Y [m/s]", "IMU::DeltaVel::Z [m/s]"], dt = "IMU::DeltaTime [s]" }
units = { dtheta = "deg", dv = "m/s", dt = "s" }
time = { column = "GpsTow [s]", week = "Time::GpsWeek", base = "gps" }
[mag]
columns = { field = ["IMU::Mag::X [Gauss]", "IMU::Mag::Y [Gauss]", "IMU::Mag::Z [Gauss]"] }
units = { field = "gauss" }
[gps]
file = "gps.csv"
frame = "NED"
columns = { lat = "lat", lon = "lon", h = "h", vel = ["vn", "ve", "vd"] }
time = { column = "sow", week = "week", base = "gps" }
"""


def _write_csv(path: Path, cols: list, header: str | None = None, pre: bytes = b"", post: bytes = b"") -> None:
    """Columns as text, every float as its shortest repr (pyarrow's writer), no quotes."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    tbl = pa.table({f"c{j}": np.ascontiguousarray(c) for j, c in enumerate(cols)})
    with open(path, "wb") as f:
        f.write(pre)
        if header:
            f.write(header.encode() + b"\n")
        pacsv.write_csv(tbl, f, pacsv.WriteOptions(include_header=False, quoting_style="none"))
        f.write(post)


def _gps(log, path: Path, week_sow: bool) -> None:
    g = log.gps
    if week_sow:
        _write_csv(path, [np.full(len(g.t), 2303), 403_575.25 + g.t, np.degrees(g.lat), np.degrees(g.lon), g.h,
                          *g.vel.T], "week,sow,lat,lon,h,vn,ve,vd")
    else:
        _write_csv(path, [START_GPST_1970 - 0.125 + g.t, np.degrees(g.lat), np.degrees(g.lon), g.h, *g.vel.T],
                   "t,lat,lon,h,vn,ve,vd")


def write_drive(log, d: Path) -> None:
    d.mkdir(parents=True, exist_ok=True)
    i = log.imu
    flip = np.array([-1.0, 1.0, -1.0])                       # body FRD -> the [180, 0, 180] sensor axes
    ticks = 261_906 + np.round(i.t * 1000.0).astype(np.int64)
    _write_csv(d / "imu.csv", [*(i.accel * flip / G0).T, *(np.degrees(i.gyro) * flip).T, ticks],
               pre=b"9,0.031,1.005,-0.6\n", post=b"0.118,0.03")
    hdr = b"TIMETAG RTKLIB demo5".ljust(60, b" ")
    span = int(ticks[-1] - ticks[0])
    (d / "imu.csv.tag").write_bytes(hdr + struct.pack("<IId", 1000, int(START_GPST_1970), START_GPST_1970 % 1)
                                    + struct.pack("<II", 0, 0) + struct.pack("<II", span, 1))
    _gps(log, d / "gps.csv", False)
    (d / "mapping.toml").write_text(DRIVE_MAPPING)


VN_COLS = ["Time [s]", "GpsCycle", "GpsWeek", "GpsTow [s]", "Time::TimeStartup [ns]", "Time::GpsTow [ns]",
           "Time::GpsWeek", "Time::TimeStatus::timeOk", "Time::TimeStatus::dateOk", "Time::TimeStatus::utcTimeValid",
           "IMU::UncompMag::X [Gauss]", "IMU::UncompMag::Y [Gauss]", "IMU::UncompMag::Z [Gauss]",
           "IMU::UncompAccel::X [m/s^2]", "IMU::UncompAccel::Y [m/s^2]", "IMU::UncompAccel::Z [m/s^2]",
           "IMU::UncompGyro::X [rad/s]", "IMU::UncompGyro::Y [rad/s]", "IMU::UncompGyro::Z [rad/s]",
           "IMU::Temp [Celsius]", "IMU::Pres [kPa]", "IMU::DeltaTime [s]", "IMU::DeltaTheta::X [deg]",
           "IMU::DeltaTheta::Y [deg]", "IMU::DeltaTheta::Z [deg]", "IMU::DeltaVel::X [m/s]", "IMU::DeltaVel::Y [m/s]",
           "IMU::DeltaVel::Z [m/s]", "IMU::Mag::X [Gauss]", "IMU::Mag::Y [Gauss]", "IMU::Mag::Z [Gauss]",
           "IMU::Accel::X [m/s^2]", "IMU::Accel::Y [m/s^2]", "IMU::Accel::Z [m/s^2]", "IMU::AngularRate::X",
           "IMU::AngularRate::Y [rad/s]", "IMU::AngularRate::Z [rad/s]", "Att::YawPitchRoll::Y [deg]",
           "Att::YawPitchRoll::P [deg]", "Att::YawPitchRoll::R [deg]"]


def write_vn(log, d: Path) -> None:
    d.mkdir(parents=True, exist_ok=True)
    i, n = log.imu, len(log.imu.t)
    dt = np.diff(i.t, prepend=i.t[0] - i.dt_nominal)
    sow = 403_575.25 + i.t
    mag = np.asarray(log.mag.field) * 1e4
    mag = np.array([np.interp(i.t, log.mag.t, mag[:, k]) for k in range(3)])
    one = np.ones(n)
    cols = [i.t, 2 * one, 255 * one, sow, 1e9 * i.t + 2.14e14, np.round(sow * 1e9), 2303 * one, one, one, one,
            *mag, *i.accel.T, *i.gyro.T, 34.86 * one, 97.82 * one, dt, *(np.degrees(i.gyro) * dt[:, None]).T,
            *(i.accel * dt[:, None]).T, *mag, *i.accel.T, *i.gyro.T, 0.1 * one, -0.2 * one, 45.0 * one]
    assert len(cols) == len(VN_COLS)
    _write_csv(d / "imu.csv", cols, ",".join(VN_COLS))
    _gps(log, d / "gps.csv", True)
    (d / "mapping.toml").write_text(VN_MAPPING)


def make_logs(work: Path, duration: float, rate: float) -> dict:
    """{(kind, duration): (folder, read options)} of one duration."""
    from insgps_cli.sim import gnss, sensors
    from insgps_cli.sim.generate import generate
    from insgps_cli.sim.trajectory import scenario

    kinds = {"drive (.tag)": ("drive", write_drive), "VN-310E (mag in the IMU file)": ("vn", write_vn)}
    out, log = {}, None
    for kind, (tag, write) in kinds.items():
        d = work / f"{tag}_{int(duration)}s_{int(rate)}hz"
        if not (d / "mapping.toml").is_file():
            if log is None:
                t = time.perf_counter()
                log = generate(scenario("circle", duration=duration), imu_rate=rate,
                               imu_spec=sensors.get_preset("tactical"), preset_name="tactical",
                               gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                               mag_spec=gnss.MagSpec(rate=rate / 2, noise=(1e-7,) * 3), seed=5)
                print(f"generated {duration:.0f} s at {rate:.0f} Hz in {time.perf_counter() - t:.1f} s", flush=True)
            write(log, d)
            mb = sum(f.stat().st_size for f in d.iterdir()) / 1e6
            print(f"wrote {d.name} ({mb:.0f} MB of text)", flush=True)
        out[(kind, duration)] = (str(d), {"mapping": str(d / "mapping.toml")})
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--durations", type=float, nargs="+", default=[3600.0, 14400.0])
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--work", default=None, help="folder for the generated logs (kept; default: a temporary one)")
    a = ap.parse_args()
    print(f"machine: {os.cpu_count()} cores; host speed: a pure-Python loop of 2e7 additions takes "
          f"{host_speed():.2f} s; load average {os.getloadavg()[0]:.1f}")
    tmp = None
    if a.work is None:
        tmp = tempfile.TemporaryDirectory()
        work = Path(tmp.name)
    else:
        work = Path(a.work)
        work.mkdir(parents=True, exist_ok=True)
    logs = {}
    for dur in a.durations:
        logs.update(make_logs(work, dur, a.rate))
    res: dict = {(k, w): [] for k in logs for w in ("whole", "streamed")}
    for r in range(a.rounds):
        for key, (path, opts) in logs.items():
            for label in (("whole", "streamed") if r % 2 == 0 else ("streamed", "whole")):
                m = measure(path, opts, label == "whole")
                res[(key, label)].append(m)
                print(f"round {r + 1} {key[0]:30s} {key[1]:6.0f} s {label:8s}: {m[0]:7.2f} s  {m[1]:6.0f} MB peak  "
                      f"({m[2]}, {m[3]} IMU samples; load {m[4]:.1f})", flush=True)
    print(f"\nread stage at {a.rate:.0f} Hz, medians of {a.rounds} rounds (fresh process each):")
    med = {}
    for key in logs:
        s, w = res[(key, "streamed")], res[(key, "whole")]
        ms, mw = statistics.median(x[1] for x in s), statistics.median(x[1] for x in w)
        ts, tw = statistics.median(x[0] for x in s), statistics.median(x[0] for x in w)
        med[key] = (ms, mw)
        print(f"  {key[0]:30s} {key[1]:6.0f} s: streamed ({s[0][2]}) {ts:.2f} s / {ms:.0f} MB, whole ({w[0][2]}) "
              f"{tw:.2f} s / {mw:.0f} MB: peak RSS {ms / mw:.2f}x, time {ts / tw:.2f}x")
    lo, hi = min(a.durations), max(a.durations)
    if hi > lo:
        for kind in dict.fromkeys(k for k, _d in logs):
            (s0, w0), (s1, w1) = med[(kind, lo)], med[(kind, hi)]
            print(f"  {kind:30s} peak RSS {hi:.0f} s / {lo:.0f} s: streamed {s1 / s0:.2f}x, whole {w1 / w0:.2f}x")
    print(f"load average at the end {os.getloadavg()[0]:.1f}")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
