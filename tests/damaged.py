"""Damaged and mis-declared logs built from our own generated logs (issue 16 §1, §5).

Each ``case_*`` function takes a clean generated log (canonical :class:`Log`, from
``insgps generate`` or :func:`insgps_cli.sim.generate.generate`) and a folder, writes one damaged
input there, and returns the path to give the command. The tests (tests/test_validate.py) use
them; ``python tests/damaged.py ROOT [--base DIR]`` builds the whole corpus from ``insgps
generate`` and runs the CLI over it (the before/after table of notes/valid.md; ``--base`` runs a
checkout of another commit through ``python -c`` with PYTHONPATH set to it).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

R2D = 180.0 / math.pi
G0 = 9.80665
FLU = np.array([1.0, -1.0, -1.0])


# ------------------------------------------------------------------------------------------------ helpers
def write(log, path):
    from insgps_cli.io import write_log

    p = Path(path)
    if p.exists():
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    write_log(log, str(p) + ("/" if p.suffix == "" else ""), force=True)
    return p


def imu_with(log, **kw):
    return log.with_(imu=dataclasses.replace(log.imu, **kw))


def gps_with(log, **kw):
    return log.with_(gps=dataclasses.replace(log.gps, **kw))


def truth_with(log, **kw):
    return log.with_(truth=dataclasses.replace(log.truth, **kw))


def _edit_csv(path: Path, fn):
    """Rewrite a CSV table of ours with fn(header list, rows (n, k) array) -> (header, rows)."""
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    rows = np.array([[float(x) for x in ln.split(",")] for ln in lines[1:] if ln.strip()])
    header, rows = fn(header, rows)
    path.write_text(",".join(header) + "\n" + "\n".join(",".join(repr(float(x)) for x in r) for r in rows) + "\n")


def col(header, name):
    return header.index(name)


# ------------------------------------------------------------------------------------------------ cases
def case_accel_g(log, d, kind="csv"):
    i = log.imu
    return write(imu_with(log, accel=i.accel / G0, dv=None if i.dv is None else i.dv / G0),
                 d / ("accel_g.mcap" if kind == "mcap" else "accel_g"))


def case_gyro_deg(log, d, kind="csv"):
    i = log.imu
    return write(imu_with(log, gyro=i.gyro * R2D, dtheta=None if i.dtheta is None else i.dtheta * R2D),
                 d / ("gyro_deg.mcap" if kind == "mcap" else "gyro_deg"))


def case_increments_deg(log, d):
    """Rates right, increments in degrees: only a cross-check sees it."""
    return write(imu_with(log, dtheta=log.imu.dtheta * R2D), d / "incr_deg")


def case_flu_for_frd(log, d, kind="mcap"):
    """Our data are FRD; the IMU written as if FLU axes were FRD (z up)."""
    i = log.imu
    return write(imu_with(log, accel=i.accel * FLU, gyro=i.gyro * FLU, dv=i.dv * FLU, dtheta=i.dtheta * FLU),
                 d / ("flu.mcap" if kind == "mcap" else "flu"))


def _plain_csv(log, folder: Path):
    """A foreign-looking text log: imu.txt with t, gyro, accel (rad/s, m/s^2, FRD); gps.txt with lat,
    lon (deg), h, velocity NED."""
    folder.mkdir(parents=True, exist_ok=True)
    i = log.imu
    rows = np.column_stack([i.t, i.gyro, i.accel])
    (folder / "imu.txt").write_text("t,gx,gy,gz,ax,ay,az\n" + "\n".join(",".join(f"{x:.10g}" for x in r) for r in rows)
                                    + "\n")
    g = log.gps
    rows = np.column_stack([g.t, np.degrees(g.lat), np.degrees(g.lon), g.h, g.vel])
    (folder / "gps.txt").write_text("t,lat,lon,h,vn,ve,vd\n" + "\n".join(",".join(f"{x:.12g}" for x in r) for r in rows)
                                    + "\n")


def case_mapping(log, d, gyro="rad/s", accel="m/s^2", frame="FRD", name="mapped"):
    folder = d / name
    _plain_csv(log, folder)
    (folder / "m.toml").write_text(
        '[imu]\nfile = "imu.txt"\nframe = "%s"\nsampling = "average"\n[imu.columns]\ngyro = ["gx", "gy", "gz"]\n'
        'accel = ["ax", "ay", "az"]\n[imu.units]\ngyro = "%s"\naccel = "%s"\n[imu.time]\ncolumn = "t"\nbase = "relative"\n'
        '[gps]\nfile = "gps.txt"\nframe = "NED"\n[gps.columns]\nlat = "lat"\nlon = "lon"\nh = "h"\n'
        'vel = ["vn", "ve", "vd"]\n[gps.units]\nlat = "deg"\nlon = "deg"\nh = "m"\nvel = "m/s"\n[gps.time]\n'
        'column = "t"\nbase = "relative"\n' % (frame, gyro, accel))
    return folder / "m.toml"


def case_latlon_swapped(log, d, kind="csv"):
    return write(gps_with(log, lat=log.gps.lon, lon=log.gps.lat), d / ("swapped.mcap" if kind == "mcap" else "swapped"))


def case_latlon_radians(log, d):
    """Radians written where degrees belong (the CSV reader converts deg -> rad again)."""
    return write(gps_with(log, lat=np.radians(log.gps.lat), lon=np.radians(log.gps.lon)), d / "radians")


def case_imu_time_ms(log, d):
    return write(imu_with(log, t=log.imu.t * 1000.0), d / "imu_ms")


def case_impossible(log, d, kind="csv", rows=(500,)):
    a = log.imu.accel.copy()
    dv = log.imu.dv.copy()
    for r in rows:
        a[r] = 1e30
        dv[r] = 1e30
    return write(imu_with(log, accel=a, dv=dv), d / ("impossible.mcap" if kind == "mcap" else "impossible"))


def case_gps_cov(log, d, how):
    c = np.array(log.gps.pos_cov, float)
    if how == "zero":
        c[:] = 0.0
    elif how == "negative":
        c[5:, 0, 0] = -4.0
    elif how == "not-pd":
        s = np.sqrt(c[:, 0, 0] * c[:, 1, 1])
        c[:, 0, 1] = c[:, 1, 0] = 3.0 * s
    else:
        raise ValueError(how)
    return write(gps_with(log, pos_cov=c), d / f"cov_{how}")


def case_truth_quat(log, d, how):
    q = np.array(log.truth.quat, float)
    if how == "zero":
        q[100:110] = 0.0
    elif how == "non-unit":
        q *= 2.0
    else:
        raise ValueError(how)
    return write(truth_with(log, quat=q), d / f"quat_{how.replace('-', '_')}")


def case_imu_gap(log, d, start=60.0, length=30.0, kind="csv"):
    t = log.imu.t
    keep = ~((t >= start) & (t < start + length))
    i = log.imu
    return write(imu_with(log, **{k: getattr(i, k)[keep] for k in ("t", "gyro", "accel", "dtheta", "dv")
                                   if getattr(i, k) is not None}),
                 d / ("gap.mcap" if kind == "mcap" else "gap"))


def case_mcap_lost_chunks(log, d):
    """Our MCAP with small chunks, a byte flipped in the middle of two consecutive chunks (the reader
    skips them: a hole of several seconds in every stream)."""
    from mcap.reader import make_reader

    from insgps_cli.io.mcap_log import write_mcap

    p = d / "chunks_ok.mcap"
    write_mcap(log, p, force=True, chunk_size=128 * 1024)
    with open(p, "rb") as f:
        cis = make_reader(f).get_summary().chunk_indexes
    data = bytearray(p.read_bytes())
    k = len(cis) // 2
    for j in (k, k + 1):
        data[cis[j].chunk_start_offset + cis[j].chunk_length // 2] ^= 0xFF
    out = d / "lost_chunks.mcap"
    out.write_bytes(bytes(data))
    p.unlink()
    return out


def case_bom_crlf(log, d):
    folder = write(log, d / "bom_crlf")
    for name in ("imu.csv", "gps.csv", "truth.csv"):
        p = folder / name
        text = p.read_text()
        p.write_bytes(b"\xef\xbb\xbf" + text.replace("\n", "\r\n").encode())
    return folder


def case_kfgins(log, d, dtheta_scale=1.0, name="kfgins"):
    """A KF-GINS folder (IMU increments, GNSS with sigmas, truth .nav) of the log."""
    from scipy.spatial.transform import Rotation

    folder = d / name
    folder.mkdir(parents=True, exist_ok=True)
    sow0 = 456300.0
    imu = log.imu
    rows = np.column_stack([sow0 + imu.t, imu.dtheta * dtheta_scale, imu.dv])
    (folder / "IMU.txt").write_text("\n".join(" ".join(repr(float(x)) for x in r) for r in rows) + "\n")
    g = log.gps
    sig = np.sqrt(np.stack([g.pos_cov[:, i, i] for i in range(3)], axis=1))
    rows = np.column_stack([sow0 + g.t, np.degrees(g.lat), np.degrees(g.lon), g.h, sig])
    (folder / "GNSS.txt").write_text("\n".join("  ".join(repr(float(x)) for x in r) for r in rows) + "\n")
    tr = log.truth
    rpy = Rotation.from_quat(np.column_stack([tr.quat[:, 1:], tr.quat[:, :1]])).as_euler("ZYX", degrees=True)[:, ::-1]
    rows = np.column_stack([np.full(len(tr.t), 2200), sow0 + tr.t, np.degrees(tr.lat), np.degrees(tr.lon), tr.h,
                            tr.vel, rpy])
    (folder / "truth.nav").write_text("\n".join(" ".join(repr(float(x)) for x in r) for r in rows) + "\n")
    return folder


def case_rosbag2(log, d, name, damage=None):
    """A rosbag2 folder of 3 MCAP files (our writer), optionally with its second file removed or an
    unlisted file added."""
    from insgps_cli.io.rosbag2 import write_rosbag2

    folder = write_rosbag2(log, d / name, 3, name=name, force=True)
    if damage == "missing":
        (folder / f"{name}_1.mcap").unlink()
    elif damage == "extra":
        shutil.copy(folder / f"{name}_0.mcap", folder / "stray.mcap")
    return folder


def export_of(insgps, base_dir, d):
    """An ekf-closed export of the clean log (a score SOLUTION)."""
    out = d / "export"
    if not (out / "ekf-closed.csv").exists():
        subprocess.run(insgps + ["replay", str(base_dir), "--no-recording", "-e", "ekf-closed", "--export", str(out),
                                 "--force"], check=True, capture_output=True)
    return out / "ekf-closed.csv"


def victim(log, d, name):
    """A fresh copy of the log for a case that may overwrite its input."""
    return write(log, d / name)


def mcap_without_imu(d):
    """A well-formed MCAP holding one JSON channel of GPS-like messages and nothing replay can use as IMU."""
    from mcap.writer import Writer

    p = d / "no_imu.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="tests/damaged.py")
        sid = w.register_schema(name="Status", encoding="jsonschema",
                                data=json.dumps({"type": "object"}).encode())
        cid = w.register_channel(topic="/status", message_encoding="json", schema_id=sid)
        for k in range(50):
            t = 1_700_000_000_000_000_000 + k * 100_000_000
            w.add_message(channel_id=cid, log_time=t, publish_time=t, data=json.dumps({"ok": k}).encode())
        w.finish()
    return p


# ------------------------------------------------------------------------------------------------ any reader
#: the readers a damaged log is written for (issue 16 §1: "in every reader where it can occur")
KINDS = ("csv", "mapped", "kfgins", "mcap")


def _rows_text(cols, fmt="%.17g", sep=","):
    a = np.column_stack(cols)
    return "\n".join(sep.join(fmt % x for x in r) for r in a) + "\n"


def write_mapped(log, folder: Path, gyro="rad/s", accel="m/s^2", frame="FRD", latlon="deg", imu_time="s",
                 swap_latlon_columns=False, bom_crlf=False):
    """A foreign-looking text log read through a --mapping: imu.txt (t, rates), gps.txt (t, lat, lon,
    h, velocity NED, position sigmas N/E/D; a negative variance written as a negative sigma), truth.txt
    (t, lat, lon, h, velocity, quaternion wxyz), and m.toml declaring the given units / frame. The
    data are written as they are in ``log`` (damage the log first for a damaged file; declare a wrong
    unit here for a mis-declared one). Returns the mapping."""
    folder.mkdir(parents=True, exist_ok=True)
    i, g, tr = log.imu, log.gps, log.truth
    files = {"imu.txt": "t,gx,gy,gz,ax,ay,az\n" + _rows_text([i.t, i.gyro, i.accel])}
    var = np.stack([np.asarray(g.pos_cov, float)[:, k, k] for k in range(3)], axis=1)
    sig = np.sign(var) * np.sqrt(np.abs(var))
    lat, lon = np.degrees(g.lat), np.degrees(g.lon)
    vvar = np.stack([np.asarray(g.vel_cov, float)[:, k, k] for k in range(3)], axis=1)
    vsig = np.sign(vvar) * np.sqrt(np.abs(vvar))
    files["gps.txt"] = "t,lat,lon,h,vn,ve,vd,sn,se,sd,svn,sve,svd\n" + _rows_text([g.t, lat, lon, g.h, g.vel, sig,
                                                                                   vsig])
    if tr is not None:
        files["truth.txt"] = "t,lat,lon,h,vn,ve,vd,qw,qx,qy,qz\n" + _rows_text(
            [tr.t, np.degrees(tr.lat), np.degrees(tr.lon), tr.h, tr.vel, tr.quat])
    for name, text in files.items():
        data = text.replace("\n", "\r\n").encode() if bom_crlf else text.encode()
        (folder / name).write_bytes((b"\xef\xbb\xbf" if bom_crlf else b"") + data)
    la, lo = ("lon", "lat") if swap_latlon_columns else ("lat", "lon")
    m = ('[imu]\nfile = "imu.txt"\nframe = "%s"\nsampling = "%s"\n[imu.columns]\ngyro = ["gx", "gy", "gz"]\n'
         'accel = ["ax", "ay", "az"]\n[imu.units]\ngyro = "%s"\naccel = "%s"\n[imu.time]\ncolumn = "t"\n'
         'unit = "%s"\nbase = "relative"\n'
         '[gps]\nfile = "gps.txt"\nframe = "NED"\n[gps.columns]\nlat = "%s"\nlon = "%s"\nh = "h"\n'
         'vel = ["vn", "ve", "vd"]\nsigma_pos = ["sn", "se", "sd"]\nsigma_vel = ["svn", "sve", "svd"]\n[gps.units]\nlat = "%s"\nlon = "%s"\n'
         '[gps.time]\ncolumn = "t"\nbase = "relative"\n'
         % (frame, i.sampling or "average", gyro, accel, imu_time, la, lo, latlon, latlon))
    if tr is not None:
        m += ('[truth]\nfile = "truth.txt"\nframe = "NED"\nquat_order = "wxyz"\n[truth.columns]\nlat = "lat"\n'
              'lon = "lon"\nh = "h"\nvel = ["vn", "ve", "vd"]\nquat = ["qw", "qx", "qy", "qz"]\n'
              '[truth.time]\ncolumn = "t"\nbase = "relative"\n')
    (folder / "m.toml").write_text(m)
    return folder / "m.toml"


def write_kfgins(log, folder: Path, truth=True, imu_time_scale=1.0, crlf=False):
    """A KF-GINS folder: IMU.txt (GPS seconds of week, dtheta [rad], dv [m/s]), GNSS.txt (sow, lat,
    lon [deg], h, sigmas N/E/D [m]; a negative variance as a negative sigma), truth.nav (week, sow,
    lat, lon, h, velocity NED, roll pitch yaw [deg]) unless ``truth`` is False."""
    from scipy.spatial.transform import Rotation

    folder.mkdir(parents=True, exist_ok=True)
    sow0 = 456300.0
    i, g = log.imu, log.gps
    files = {"IMU.txt": _rows_text([(sow0 + i.t) * imu_time_scale, i.dtheta, i.dv], sep=" ")}
    var = np.stack([np.asarray(g.pos_cov, float)[:, k, k] for k in range(3)], axis=1)
    sig = np.sign(var) * np.sqrt(np.abs(var))
    files["GNSS.txt"] = _rows_text([sow0 + g.t, np.degrees(g.lat), np.degrees(g.lon), g.h, sig], sep="  ")
    tr = log.truth
    if truth and tr is not None:
        q = np.asarray(tr.quat, float)
        rpy = Rotation.from_quat(np.column_stack([q[:, 1:], q[:, :1]])).as_euler("ZYX", degrees=True)[:, ::-1]
        files["truth.nav"] = _rows_text([np.full(len(tr.t), 2200), sow0 + tr.t, np.degrees(tr.lat),
                                         np.degrees(tr.lon), tr.h, tr.vel, rpy], sep=" ")
    for name, text in files.items():
        (folder / name).write_bytes((text.replace("\n", "\r\n") if crlf else text).encode())
    return folder


def write_kind(log, d: Path, name: str, kind: str, **mapped):
    """``log`` written for the reader ``kind`` (KINDS) under d; returns what to give the command."""
    if kind == "csv":
        return write(log, d / name)
    if kind == "mcap":
        return write(log, d / f"{name}.mcap")
    if kind == "mapped":
        return write_mapped(log, d / f"{name}_mapped", **mapped)
    if kind == "kfgins":
        return write_kfgins(log, d / f"{name}_kfgins", **mapped)
    raise ValueError(kind)


# damage on the canonical log (every reader then writes it in its own way)
def dmg_accel_g(log):
    i = log.imu
    return imu_with(log, accel=i.accel / G0, dv=None if i.dv is None else i.dv / G0)


def dmg_gyro_deg(log):
    i = log.imu
    return imu_with(log, gyro=i.gyro * R2D, dtheta=None if i.dtheta is None else i.dtheta * R2D)


def dmg_flu(log):
    i = log.imu
    return imu_with(log, accel=i.accel * FLU, gyro=i.gyro * FLU, dv=None if i.dv is None else i.dv * FLU,
                    dtheta=None if i.dtheta is None else i.dtheta * FLU)


def dmg_swapped(log):
    return gps_with(log, lat=log.gps.lon, lon=log.gps.lat)


def dmg_radians(log):
    """What a reader sees when radians are written where degrees belong."""
    return gps_with(log, lat=np.radians(log.gps.lat), lon=np.radians(log.gps.lon))


def dmg_imu_ms(log):
    return imu_with(log, t=log.imu.t * 1000.0)


def dmg_impossible(log, every=20):
    i = log.imu
    a, dv = i.accel.copy(), None if i.dv is None else i.dv.copy()
    a[100::every] = 1e30
    if dv is not None:
        dv[100::every] = 1e30
    return imu_with(log, accel=a, dv=dv)


def dmg_cov(log, how):
    c = np.array(log.gps.pos_cov, float)
    if how == "zero":
        c[:] = 0.0
    elif how == "negative":
        c[5:, 0, 0] = -4.0
    elif how == "not-pd":
        s = np.sqrt(c[:, 0, 0] * c[:, 1, 1])
        c[:, 0, 1] = c[:, 1, 0] = 3.0 * s
    return gps_with(log, pos_cov=c)


def dmg_quat(log, how):
    q = np.array(log.truth.quat, float)
    if how == "zero":
        q[100:110] = 0.0
    elif how == "vary":
        q *= np.linspace(0.5, 1.5, len(q))[:, None]
    elif how == "scaled":
        q *= 2.0
    return truth_with(log, quat=q)


def dmg_gap(log, start=60.0, length=30.0):
    t = log.imu.t
    keep = ~((t >= start) & (t < start + length))
    i = log.imu
    return imu_with(log, **{k: getattr(i, k)[keep] for k in ("t", "gyro", "accel", "dtheta", "dv")
                            if getattr(i, k) is not None})


def dmg_spikes(log, spikes, field="accel"):
    """One-sample spikes: ``spikes`` = [(row, axis, amount in rate units)] added to ``field`` (gyro or
    accel) and to its increment (x the row's step) when the log has them: a corrupted value."""
    i = log.imu
    t = np.asarray(i.t, float)
    inc = {"accel": "dv", "gyro": "dtheta"}[field]
    x = np.array(getattr(i, field), float)
    d = None if getattr(i, inc) is None else np.array(getattr(i, inc), float)
    for row, axis, amount in spikes:
        x[row, axis] += amount
        if d is not None:
            dt = t[row] - t[row - 1] if row > 0 else t[1] - t[0]
            d[row, axis] += amount * dt
    kw = {field: x}
    if d is not None:
        kw[inc] = d
    return imu_with(log, **kw)


def vibrate(log, seed=0, engine=1.0, road=0.5, shock_every=4.0, shock_g=(1.5, 4.0), shock_samples=(3, 8),
            gyro_scale=0.05, quantum=None):
    """A car's vibration added to a generated IMU (rates and increments alike): an engine's two
    harmonics at a drifting 20-35 Hz (``engine`` m/s^2 per axis), road roughness (AR(1) noise of sd
    ``road`` m/s^2), and shocks (a pothole) every ``shock_every`` s on average: half-sine pulses of
    ``shock_g`` g lasting ``shock_samples`` samples, sampled at a random phase; the gyro gets the
    same shapes x ``gyro_scale`` rad/s per m/s^2 (pitch/roll of the body). ``quantum``: (accel,
    gyro) resolution the rates are rounded to (a consumer part: 0.0024 m/s^2, 0.0011 rad/s)."""
    rng = np.random.default_rng(seed)
    i = log.imu
    t = np.asarray(i.t, float)
    n = len(t)
    dt = np.diff(t, prepend=t[0] - (t[1] - t[0]))
    rate = 1.0 / float(np.median(dt))
    f0 = 27.5 + 7.5 * np.sin(2 * np.pi * t / 60.0)
    f0 = np.minimum(f0, 0.45 * rate)              # below Nyquist at any rate
    ph = 2 * np.pi * np.cumsum(f0 * dt)
    vib = np.zeros((n, 3))
    for ax in range(3):
        a = engine * rng.uniform(0.5, 1.0)
        vib[:, ax] = a * np.sin(ph + rng.uniform(0, 2 * np.pi)) + 0.4 * a * np.sin(2 * ph + rng.uniform(0, 2 * np.pi))
    e = rng.normal(0.0, road * np.sqrt(1 - 0.7 ** 2), (n, 3))
    r = np.zeros((n, 3))
    for k in range(1, n):
        r[k] = 0.7 * r[k - 1] + e[k]
    vib += r
    if shock_every:
        k = 0
        while True:
            k += int(rng.exponential(shock_every * rate)) + 1
            D = int(rng.integers(shock_samples[0], shock_samples[1] + 1))
            if k + D >= n:
                break
            phi = rng.uniform(0, 1)
            pulse = np.sin(np.pi * (np.arange(D) + phi) / D)
            peak = rng.uniform(*shock_g) * G0
            vib[k:k + D, 2] -= peak * pulse
            vib[k:k + D, 0] += 0.3 * peak * pulse * rng.choice([-1, 1])
    gvib = gyro_scale * vib[:, [1, 0, 2]] * np.array([1.0, -1.0, 0.2])
    acc = np.asarray(i.accel, float) + vib
    gyr = np.asarray(i.gyro, float) + gvib
    if quantum is not None:
        acc = np.round(acc / quantum[0]) * quantum[0]
        gyr = np.round(gyr / quantum[1]) * quantum[1]
    kw = {"accel": acc, "gyro": gyr}
    if i.dv is not None:
        kw["dv"] = acc * dt[:, None]
        kw["dtheta"] = gyr * dt[:, None]
    return imu_with(log, **kw)


# ------------------------------------------------------------------------------------------------ corpus
def corpus(root: Path, insgps: list[str]) -> list[tuple[str, str, list[str]]]:
    """(class, case name, argv after the insgps command) for the whole corpus, built under root."""
    from insgps_cli.io import read_log

    root.mkdir(parents=True, exist_ok=True)
    base_dir = root / "base"
    if not base_dir.exists():
        subprocess.run(insgps + ["generate", "figure8", "--preset", "consumer", "--duration", "150", "-o",
                                 str(base_dir) + "/"], check=True, capture_output=True)
    log = read_log(base_dir)
    d = root / "cases"
    d.mkdir(exist_ok=True)
    rp = ["replay", "--no-recording", "-e", "ekf-closed"]
    out = [
        ("clean (reference)", "csv", rp + [str(base_dir)]),
        ("accel in g", "csv", rp + [str(case_accel_g(log, d))]),
        ("accel in g", "mcap", rp + [str(case_accel_g(log, d, "mcap"))]),
        ("gyro in deg/s", "csv", rp + [str(case_gyro_deg(log, d))]),
        ("gyro in deg/s", "mcap", rp + [str(case_gyro_deg(log, d, "mcap"))]),
        ("increments in degrees", "kf-gins", rp + [str(case_kfgins(log, d, R2D, "kfgins_deg"))]),
        ("rates vs increments disagree", "csv", rp + [str(case_increments_deg(log, d))]),
        ("mapping declares wrong unit (g for m/s^2)", "mapped", rp + [str(case_mapping(log, d, accel="g",
                                                                                          name="map_g"))]),
        ("mapping declares wrong unit (deg/s for rad/s)", "mapped",
         rp + [str(case_mapping(log, d, gyro="deg/s", name="map_degs"))]),
        ("mapping declares FLU for FRD data", "mapped", rp + [str(case_mapping(log, d, frame="FLU", name="map_flu"))]),
        ("FLU data read as FRD", "mcap", rp + ["--imu-frame", "frd", str(write(log, d / "frd.mcap"))]),
        ("lat/lon swapped", "csv", rp + [str(case_latlon_swapped(log, d))]),
        ("lat/lon swapped", "mcap", rp + [str(case_latlon_swapped(log, d, "mcap"))]),
        ("lat/lon in radians", "csv", rp + [str(case_latlon_radians(log, d))]),
        ("IMU time in ms, GNSS in s", "csv", rp + [str(case_imu_time_ms(log, d))]),
        ("1e30 m/s^2 in one row", "csv", rp + [str(case_impossible(log, d))]),
        ("1e30 m/s^2 in 5% of rows", "mcap", rp + [str(case_impossible(log, d, "mcap", rows=range(100, 15000, 20)))]),
        ("GPS covariance zero", "csv", rp + [str(case_gps_cov(log, d, "zero"))]),
        ("GPS covariance negative", "csv", rp + [str(case_gps_cov(log, d, "negative"))]),
        ("GPS covariance not positive definite", "csv", rp + [str(case_gps_cov(log, d, "not-pd"))]),
        ("truth zero quaternion", "csv", rp + [str(case_truth_quat(log, d, "zero"))]),
        ("truth non-unit quaternion", "csv", rp + [str(case_truth_quat(log, d, "non-unit"))]),
        ("30 s IMU gap", "csv", rp + [str(case_imu_gap(log, d))]),
        ("lost MCAP chunks", "mcap", rp + [str(case_mcap_lost_chunks(log, d))]),
        ("UTF-8 BOM + CRLF in our CSV", "csv", rp + [str(case_bom_crlf(log, d))]),
        # these may destroy their input (before the fix): each works on its own copy
        ("--summary-json at an input", "csv", rp + ["--force", "--summary-json", str(victim(log, d, "v1") / "gps.csv"),
                                                    str(d / "v1")]),
        ("-o at the input", "mcap", ["replay", "-e", "ekf-closed", "--force", "-o", str(victim(log, d, "v2.mcap")),
                                     str(d / "v2.mcap")]),
        ("--export at the input folder", "csv", rp + ["--force", "--export", str(victim(log, d, "v3")), str(d / "v3")]),
        ("inspect an MCAP without IMU", "mcap", ["inspect", str(mcap_without_imu(d))]),
        ("missing file: replay", "-", ["replay", str(d / "nope.mcap")]),
        ("missing file: inspect", "-", ["inspect", str(d / "nope.mcap")]),
        ("missing file: score", "-", ["score", str(d / "nope.csv"), "-r", str(d / "nope.mcap")]),
        ("bare insgps", "-", []),
        ("rosbag2 split bag (3 files)", "rosbag2", rp + [str(case_rosbag2(log, d, "bag"))]),
        ("rosbag2 bag with a file missing", "rosbag2", rp + [str(case_rosbag2(log, d, "bag_missing", "missing"))]),
        ("rosbag2 bag with an extra file", "rosbag2", ["inspect", str(case_rosbag2(log, d, "bag_extra", "extra"))]),
        ("score: reference reader's warnings", "mcap", ["score", str(export_of(insgps, base_dir, d)), "-r",
                                                        str(case_mcap_lost_chunks(log, d))]),
    ]
    return out


def run(insgps: list[str], argv: list[str], cwd: Path, env=None) -> dict:
    p = subprocess.run(insgps + argv, capture_output=True, text=True, cwd=cwd, env=env, timeout=1800)
    err = [ln for ln in p.stderr.splitlines() if ln.strip()]
    first_err = next((ln for ln in err if "error:" in ln or "Traceback" in ln), "")
    warns = [ln for ln in err if "warning:" in ln]
    hrms = nees = None
    notes = [ln for ln in p.stdout.splitlines() if ln.startswith("note:")]
    for ln in p.stdout.splitlines():
        if "horizontal position RMS" in ln:
            hrms = ln.split("RMS")[1].split(",")[0].strip()
        if "mean NEES" in ln:
            nees = ln.split("mean NEES")[1].split("(")[0].strip()
        if "IMU gaps longer" in ln:
            warns = warns + [ln.strip()]
    tb = "Traceback" in p.stderr
    return {"rc": p.returncode, "error": first_err, "warnings": warns, "h_rms": hrms, "nees": nees, "notes": notes,
            "traceback": tb,
            "stdout_head": p.stdout.splitlines()[:1]}


def main():
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("root")
    ap.add_argument("--base", help="a checkout to run instead of the installed insgps")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--only", help="run only the cases whose class contains this text")
    a = ap.parse_args()
    root = Path(a.root).resolve()
    env = dict(os.environ)
    if a.base:
        env["PYTHONPATH"] = a.base
        insgps = [sys.executable, "-c", "import sys; sys.argv[0] = 'insgps'; from insgps_cli.cli import entry; entry()"]
    else:
        insgps = [sys.executable, "-c", "import sys; sys.argv[0] = 'insgps'; from insgps_cli.cli import entry; entry()"]
    cases = corpus(root, insgps)
    work = root / ("run_base" if a.base else "run")
    work.mkdir(exist_ok=True)
    results = []
    for cls, kind, argv in cases:
        if a.only and a.only not in cls:
            continue
        r = run(insgps, argv, work, env)
        r.update({"class": cls, "kind": kind, "argv": argv})
        results.append(r)
        w = f"{len(r['warnings'])} warnings" + (f" (first: {r['warnings'][0][:160]})" if r["warnings"] else "")
        print(f"[{cls} / {kind}] rc={r['rc']} hRMS={r['h_rms']} NEES={r['nees']} tb={r['traceback']}\n"
              f"    {r['error'][:300]}\n    {w}" + "".join(f"\n    {x[:200]}" for x in r["notes"]), flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
