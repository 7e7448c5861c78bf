"""WGS-84 earth model (SPEC §1.2-1.6, §2, §3.2).

Plain functions over numpy arrays (scalars broadcast). Latitude/longitude in radians, height in
metres above the WGS-84 ellipsoid, vectors in NED. Scalar variants (suffix ``_s``) take and return
Python floats: they are the kernels (:func:`insgps_cli._jit.kernel`) that the compiled
per-sample loops of the mechanization and the filters call.
"""

from __future__ import annotations

import math

import numpy as np

from ._jit import kernel

# --- WGS-84 constants (SPEC §1.2) -----------------------------------------------------------
A = 6378137.0                      # semi-major axis [m]
F = 1.0 / 298.257223563            # flattening
E2 = F * (2.0 - F)                 # first eccentricity squared
B = A * (1.0 - F)                  # semi-minor axis [m]
EP2 = (A * A - B * B) / (B * B)    # second eccentricity squared
OMEGA_IE = 7.292115e-5             # earth rotation rate [rad/s]
GM = 3.986004418e14                # [m^3/s^2]

# --- normal gravity coefficients (SPEC §2) --------------------------------------------------
GA1 = 9.7803267715
GA2 = 0.0052790414
GA3 = 0.0000232718
GA4 = -0.0000030876910891
GA5 = 0.0000000043977311
GA6 = 0.0000000000007211


def radii(lat):
    """Meridian and prime-vertical radii of curvature (R_M, R_N) [m] at geodetic latitude `lat`."""
    s2 = np.sin(lat) ** 2
    w = 1.0 - E2 * s2
    rn = A / np.sqrt(w)
    rm = A * (1.0 - E2) / (w * np.sqrt(w))
    return rm, rn


@kernel
def radii_s(lat: float):
    s = math.sin(lat)
    w = 1.0 - E2 * s * s
    sw = math.sqrt(w)
    return A * (1.0 - E2) / (w * sw), A / sw


def gravity(lat, h):
    """Normal gravity magnitude gamma(lat, h) [m/s^2], positive down (SPEC §2).

    For h < 0 the Savage form gamma(lat, 0) (1 + h / sqrt(R_M R_N)) is used."""
    lat = np.asarray(lat, dtype=float)
    h = np.asarray(h, dtype=float)
    s2 = np.sin(lat) ** 2
    g0 = GA1 * (1.0 + GA2 * s2 + GA3 * s2 * s2)
    g_pos = g0 + (GA4 + GA5 * s2) * h + GA6 * h * h
    if np.any(h < 0):
        rm, rn = radii(lat)
        g_neg = g0 * (1.0 + h / np.sqrt(rm * rn))
        return np.where(h < 0, g_neg, g_pos)
    return g_pos


@kernel
def gravity_s(lat: float, h: float) -> float:
    s = math.sin(lat)
    s2 = s * s
    g0 = GA1 * (1.0 + GA2 * s2 + GA3 * s2 * s2)
    if h < 0.0:
        rm, rn = radii_s(lat)
        return g0 * (1.0 + h / math.sqrt(rm * rn))
    return g0 + (GA4 + GA5 * s2) * h + GA6 * h * h


def dgravity_dh(lat, h):
    """d gamma / dh [1/s^2] (SPEC §2)."""
    s2 = np.sin(lat) ** 2
    return GA4 + GA5 * s2 + 2.0 * GA6 * h


def earth_rate_ned(lat):
    """omega_ie^n = [w cos(lat), 0, -w sin(lat)] [rad/s], shape (..., 3)."""
    lat = np.asarray(lat, dtype=float)
    return np.stack([OMEGA_IE * np.cos(lat), np.zeros_like(lat), -OMEGA_IE * np.sin(lat)], axis=-1)


def transport_rate_ned(lat, h, v_ned):
    """omega_en^n = [v_E/(R_N+h), -v_N/(R_M+h), -v_E tan(lat)/(R_N+h)] [rad/s]."""
    lat = np.asarray(lat, dtype=float)
    v = np.asarray(v_ned, dtype=float)
    rm, rn = radii(lat)
    return np.stack([v[..., 1] / (rn + h), -v[..., 0] / (rm + h), -v[..., 1] * np.tan(lat) / (rn + h)], axis=-1)


@kernel
def rates_s(lat: float, h: float, vn: float, ve: float):
    """Scalar earth rate and transport rate: (wie_n, wie_d, wen_n, wen_e, wen_d); wie_e = 0."""
    rm, rn = radii_s(lat)
    s, c = math.sin(lat), math.cos(lat)
    return (OMEGA_IE * c, -OMEGA_IE * s, ve / (rn + h), -vn / (rm + h), -ve * s / c / (rn + h))


def gravity_ned(lat, h):
    """g^n = [0, 0, gamma] (plumb-bob gravity, down positive), shape (..., 3)."""
    g = np.asarray(gravity(lat, h))
    z = np.zeros_like(g)
    return np.stack([z, z, g], axis=-1)


# --- coordinate conversions -------------------------------------------------------------------
def geodetic_to_ecef(lat, lon, h):
    """(lat, lon, h) -> ECEF (x, y, z) [m] (SPEC §1.4). Returns an array (..., 3)."""
    lat = np.asarray(lat, dtype=float)
    lon = np.asarray(lon, dtype=float)
    _, rn = radii(lat)
    cl = np.cos(lat)
    x = (rn + h) * cl * np.cos(lon)
    y = (rn + h) * cl * np.sin(lon)
    z = (rn * (1.0 - E2) + h) * np.sin(lat)
    return np.stack([x, y, z], axis=-1)


def ecef_to_geodetic(xyz):
    """ECEF -> (lat, lon, h), exact closed form of Heikkinen (SPEC §1.5a); poles handled apart."""
    xyz = np.asarray(xyz, dtype=float)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    e4 = E2 * E2
    with np.errstate(divide="ignore", invalid="ignore"):
        fh = 54.0 * B * B * z * z
        g = p * p + (1.0 - E2) * z * z - E2 * (A * A - B * B)
        c = e4 * fh * p * p / (g ** 3)
        s = np.cbrt(1.0 + c + np.sqrt(c * c + 2.0 * c))
        k = s + 1.0 + 1.0 / s
        pp = fh / (3.0 * k * k * g * g)
        q = np.sqrt(1.0 + 2.0 * e4 * pp)
        r0 = -pp * E2 * p / (1.0 + q) + np.sqrt(
            np.maximum(A * A * (1.0 + 1.0 / q) / 2.0 - pp * (1.0 - E2) * z * z / (q * (1.0 + q)) - pp * p * p / 2.0, 0.0))
        u = np.sqrt((p - E2 * r0) ** 2 + z * z)
        v = np.sqrt((p - E2 * r0) ** 2 + (1.0 - E2) * z * z)
        z0 = B * B * z / (A * v)
        h = u * (1.0 - B * B / (A * v))
        lat = np.arctan((z + EP2 * z0) / p)
    polar = p < 1e-9
    if np.any(polar):
        lat = np.where(polar, np.copysign(np.pi / 2.0, z), lat)
        h = np.where(polar, np.abs(z) - B, h)
    return lat, lon, h


def ecef_to_geodetic_iterative(xyz, tol=1e-6, max_iter=20):
    """ECEF -> (lat, lon, h), Farrell's iteration (SPEC §1.5b), with the near-pole height form."""
    xyz = np.asarray(xyz, dtype=float)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    h = np.zeros_like(p)
    rn = np.full_like(p, A)
    lat = np.zeros_like(p)
    for _ in range(max_iter):
        sinlat = z / ((1.0 - E2) * rn + h)
        lat = np.arctan2(z + E2 * rn * sinlat, p)
        rn = A / np.sqrt(1.0 - E2 * np.sin(lat) ** 2)
        near_pole = np.abs(lat) > np.radians(89.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            h_new = np.where(near_pole, z / np.sin(lat) - rn * (1.0 - E2), p / np.cos(lat) - rn)
        done = np.all(np.abs(h_new - h) < tol)
        h = h_new
        if done:
            break
    return lat, lon, h


def dcm_ned_to_ecef(lat, lon):
    """C_n^e (SPEC §1.1), shape (..., 3, 3)."""
    lat = np.asarray(lat, dtype=float)
    lon = np.asarray(lon, dtype=float)
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    z = np.zeros_like(sl)
    return np.stack([
        np.stack([-sl * co, -so, -cl * co], axis=-1),
        np.stack([-sl * so, co, -cl * so], axis=-1),
        np.stack([cl, z, -sl], axis=-1),
    ], axis=-2)


def ned_increment_to_geodetic(lat, h, d_ned):
    """Small NED displacement [m] -> (dlat, dlon, dh) using D_R^-1 (SPEC §1.6)."""
    d = np.asarray(d_ned, dtype=float)
    rm, rn = radii(lat)
    return d[..., 0] / (rm + h), d[..., 1] / ((rn + h) * np.cos(lat)), -d[..., 2]


def geodetic_increment_to_ned(lat, h, dlat, dlon, dh):
    """(dlat, dlon, dh) -> NED displacement [m] using D_R (SPEC §1.6). Returns (..., 3)."""
    rm, rn = radii(lat)
    return np.stack([(rm + h) * dlat, (rn + h) * np.cos(lat) * dlon, -np.asarray(dh, dtype=float)], axis=-1)


def geodetic_to_local_ned(lat, lon, h, lat0, lon0, h0):
    """Exact local NED coordinates [m] of points relative to a reference point (via ECEF)."""
    r = geodetic_to_ecef(lat, lon, h) - geodetic_to_ecef(lat0, lon0, h0)
    cne = dcm_ned_to_ecef(lat0, lon0)
    return np.einsum("...ji,...j->...i", cne, r)  # (C_n^e)^T r; broadcasts over the reference too


def local_ned_to_geodetic(ned, lat0, lon0, h0):
    """Inverse of :func:`geodetic_to_local_ned`."""
    cne = dcm_ned_to_ecef(lat0, lon0)
    r = np.einsum("...ij,...j->...i", cne, np.asarray(ned, dtype=float)) + geodetic_to_ecef(lat0, lon0, h0)
    return ecef_to_geodetic(r)
