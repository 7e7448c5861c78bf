"""GPS and magnetometer measurement models for simulated data (SPEC §5.4, §6.5, §7.3, §7.4).

GPS (antenna fixes, NED noise)::

    p_ant = p + D_R⁻¹ C_b^n ℓ^b                                        (lever arm ℓ^b, body FRD, IMU -> antenna)
    v_ant = v^n + C_b^n (ω_ib^b × ℓ^b) − ω_in^n × (C_b^n ℓ^b)          (SPEC §5.4)
    p_GPS = p_ant ⊕ (e + n_p)   (n_p ~ N(0, diag σ_pos²) in NED metres, converted with D_R⁻¹ at p_ant)
    e_k = φ e_{k−1} + σ_m sqrt(1 − φ²) ν_k,  φ = exp(−Δt/τ_m),  e_0 = σ_m ν_0
                          (the receiver's Gauss-Markov position error per axis N, E, D: ``markov_sigma`` σ_m,
                          ``markov_tau`` τ_m; off, e = 0, by default; the log's pos_cov is σ_pos² alone,
                          as a receiver's formal covariance knows nothing of it)
    v_GPS = v_ant + n_v   (n_v ~ N(0, diag σ_vel²))

Magnetometer (body FRD, tesla)::

    b = C_n^b r^n + n_m,   r^n = [18e-6, 0, 45e-6] T by default ([T]'s r1 = [0.18, 0, 0.45] G, SPEC §6.5)

Randomness: noise is drawn for every epoch from the caller's generator in a fixed order (position
(M, 3) then velocity (M, 3)) BEFORE outage epochs are removed, so outages do not change the noise on
the epochs that remain. The Gauss-Markov error's normals come from a stream of their own
(:func:`markov_rng`), drawn only when it is on: a log without it is the log of before, bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from .. import earth
from ..errors import ConfigError, UsageError
from ..log import Gps, Mag
from ..rotation import quat_to_dcm

THESIS_MAG_REFERENCE = (18e-6, 0.0, 45e-6)   # [T] r1 = [0.18, 0, 0.45] gauss in NED, 1 G = 1e-4 T


def _triple(name: str, value: Any, *, sigma: bool) -> tuple[float, float, float]:
    """(x, y, z) floats from a scalar or a 3-sequence; σ values must be >= 0. ValueError otherwise."""
    seq = list(np.ravel(value)) if isinstance(value, (list, tuple, np.ndarray)) else [value] * 3
    if len(seq) != 3:
        raise ValueError(f"{name} must be a number or a list of 3 numbers, got {len(seq)} values")
    out = []
    for v in seq:
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise ValueError(f"{name} must contain numbers, got {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {v}")
        if sigma and v < 0:
            raise ValueError(f"{name} is a standard deviation and must be >= 0, got {v}")
        out.append(v)
    return tuple(out)


def _positive_rate(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not (v > 0 and math.isfinite(v)):
        raise ValueError(f"{name} (Hz) must be > 0 and finite, got {v}")
    return v


def _outages(value: Any) -> tuple[tuple[float, float], ...]:
    try:
        items = list(value)
    except TypeError:
        raise ValueError(f"outages must be a list of [start_s, duration_s] pairs, got {value!r}") from None
    out = []
    for w in items:
        try:
            start, dur = w
        except (TypeError, ValueError):
            raise ValueError(f"each outage must be a [start_s, duration_s] pair, got {w!r}") from None
        for v in (start, dur):
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
                raise ValueError(f"outage times must be finite numbers, got {w!r}")
        if dur < 0:
            raise ValueError(f"outage duration must be >= 0, got {w!r}")
        out.append((float(start), float(dur)))
    return tuple(out)


@dataclass(frozen=True)
class GpsSpec:
    """GPS receiver model.

    ``rate`` [Hz]; ``sigma_pos`` (N, E, D) [m] and ``sigma_vel`` (N, E, D) [m/s] 1σ white noise;
    ``lever_arm`` (3,) [m] body FRD, IMU -> antenna; ``outages``: (start_s, duration_s) windows, in
    the log's time base, in which there is no fix (epochs with start <= t < start + duration are
    removed); ``markov_sigma`` (N, E, D) [m] and ``markov_tau`` (N, E, D) [s]: the receiver's
    first-order Gauss-Markov position error (an RTK solution's time-correlated error), off while every
    sigma is 0 (the default); tau must be positive where sigma is."""

    rate: float = 1.0
    sigma_pos: Any = (0.1, 0.1, 0.1)
    sigma_vel: Any = (0.1, 0.1, 0.1)
    lever_arm: Any = (0.0, 0.0, 0.0)
    outages: Any = ()
    markov_sigma: Any = (0.0, 0.0, 0.0)
    markov_tau: Any = (0.0, 0.0, 0.0)

    def __post_init__(self):
        object.__setattr__(self, "rate", _positive_rate("rate", self.rate))
        object.__setattr__(self, "sigma_pos", _triple("sigma_pos", self.sigma_pos, sigma=True))
        object.__setattr__(self, "sigma_vel", _triple("sigma_vel", self.sigma_vel, sigma=True))
        object.__setattr__(self, "lever_arm", _triple("lever_arm", self.lever_arm, sigma=False))
        object.__setattr__(self, "outages", _outages(self.outages))
        object.__setattr__(self, "markov_sigma", _triple("markov_sigma", self.markov_sigma, sigma=True))
        object.__setattr__(self, "markov_tau", _triple("markov_tau", self.markov_tau, sigma=True))
        for sg, tau in zip(self.markov_sigma, self.markov_tau):
            if sg > 0 and not tau > 0:
                raise ValueError(f"markov_tau must be > 0 s where markov_sigma is > 0, got {self.markov_tau}")

    @property
    def markov(self) -> bool:
        """True when the receiver's Gauss-Markov position error is on."""
        return any(x > 0 for x in self.markov_sigma)


GPS_PRESETS: dict[str, GpsSpec] = {
    # SPEC §7.3 default, consistent with [T]'s R = diag(1e-2): σ_p = 0.1 m, σ_v = 0.1 m/s, 1 Hz.
    "thesis": GpsSpec(rate=1.0, sigma_pos=(0.1, 0.1, 0.1), sigma_vel=(0.1, 0.1, 0.1)),
    # SPEC §7.3 "realistic" single-point receiver: σ_N = σ_E = 2 m, σ_D = 4 m, σ_v = 0.1 m/s.
    "realistic": GpsSpec(rate=1.0, sigma_pos=(2.0, 2.0, 4.0), sigma_vel=(0.1, 0.1, 0.1)),
}


@dataclass(frozen=True)
class MagSpec:
    """Magnetometer model: ``rate`` [Hz], ``reference_ned`` (3,) [T] field in NED, ``noise`` (3,) [T]
    1σ white noise per body axis."""

    rate: float = 100.0
    reference_ned: Any = THESIS_MAG_REFERENCE
    noise: Any = (0.0, 0.0, 0.0)

    def __post_init__(self):
        object.__setattr__(self, "rate", _positive_rate("rate", self.rate))
        object.__setattr__(self, "reference_ned", _triple("reference_ned", self.reference_ned, sigma=False))
        object.__setattr__(self, "noise", _triple("noise", self.noise, sigma=True))


MAG_PRESETS: dict[str, MagSpec] = {
    # [T] chapter V: r1 = [0.18, 0, 0.45] G, noise-free (SPEC §6.5, §7.4), at the 100 Hz IMU rate.
    "thesis": MagSpec(),
    # Same field with 0.1 µT white noise per axis (≈ 0.2 % of |r|, a calibrated MEMS magnetometer).
    "realistic": MagSpec(noise=(0.1e-6, 0.1e-6, 0.1e-6)),
}


def _get(presets: dict, kind: str, name: str):
    try:
        return presets[name]
    except (KeyError, TypeError):
        raise UsageError(f"unknown {kind} preset {name!r}; valid presets: {', '.join(presets)}") from None


def get_gps_preset(name: str) -> GpsSpec:
    """The GPS preset ``name``; UsageError listing the valid names otherwise."""
    return _get(GPS_PRESETS, "GPS", name)


def get_mag_preset(name: str) -> MagSpec:
    """The magnetometer preset ``name``; UsageError listing the valid names otherwise."""
    return _get(MAG_PRESETS, "magnetometer", name)


#: keys validated together with another of the same table (GpsSpec's cross-check)
_PARTNERS = {"markov_sigma": ("markov_tau",)}


def _from_mapping(cls, presets, kind, d, path, section):
    pre = f"{section}." if section else ""
    if not isinstance(d, Mapping):
        raise ConfigError(path, section, f"must be a table, got {type(d).__name__}")
    base = cls()
    if "preset" in d:
        try:
            base = _get(presets, kind, d["preset"])
        except UsageError as exc:
            raise ConfigError(path, pre + "preset", str(exc)) from None
    names = [f.name for f in fields(cls)]
    kwargs = {k: v for k, v in d.items() if k != "preset"}
    for k in kwargs:
        if k not in names:
            raise ConfigError(path, pre + k, f"unknown key; valid keys: preset, {', '.join(names)}")
    # validate one key at a time so that the error names it; markov_sigma with the table's markov_tau
    # (checked alone first), which it needs
    checked_with = {p for ps in _PARTNERS.values() for p in ps}
    for k in [k for k in kwargs if k in checked_with] + [k for k in kwargs if k not in checked_with]:
        v = kwargs[k]
        partner = {k2: kwargs[k2] for k2 in _PARTNERS.get(k, ()) if k2 in kwargs}
        try:
            replace(base, **{k: v}, **partner)
        except ValueError as exc:
            raise ConfigError(path, pre + k, str(exc)) from None
    return replace(base, **kwargs)


def gps_spec_from_mapping(d: Mapping[str, Any], path=None, *, section: str | None = None) -> GpsSpec:
    """GpsSpec from a TOML-like table (optional ``preset`` + GpsSpec field names); ConfigError naming
    the key on unknown keys or bad values."""
    return _from_mapping(GpsSpec, GPS_PRESETS, "GPS", d, path, section)


def mag_spec_from_mapping(d: Mapping[str, Any], path=None, *, section: str | None = None) -> MagSpec:
    """MagSpec from a TOML-like table (optional ``preset`` + MagSpec field names)."""
    return _from_mapping(MagSpec, MAG_PRESETS, "magnetometer", d, path, section)


# --- epochs -----------------------------------------------------------------------------------
def gps_epochs(t_imu, rate: float) -> np.ndarray:
    """Indices of the IMU samples at which fixes (at ``rate`` Hz) occur: every
    round(imu_rate / rate)-th sample, imu_rate = 1 / median(Δt).

    The first epoch is the first of the first ``step`` samples whose time is an integer multiple of
    1/rate (within 1e-6 of a step); index 0 if none is. UsageError if ``rate`` exceeds the IMU
    rate or does not divide it within 1e-9 (relative)."""
    t = np.asarray(t_imu, dtype=float)
    if t.ndim != 1 or len(t) < 2:
        raise UsageError("need at least 2 IMU samples to place sensor epochs")
    first, step = epoch_grid(float(np.median(np.diff(t))), rate, t)
    return np.arange(first, len(t), step)


def epoch_grid(dt: float, rate: float, t_head) -> tuple[int, int]:
    """(first, step) of :func:`gps_epochs` (epochs first, first + step, ...) from the median IMU
    step ``dt`` and the first samples' times ``t_head`` (at least ``step`` of them, or all; or a
    function of ``step`` that returns them); the same checks and messages."""
    rate = float(rate)
    if not (rate > 0 and math.isfinite(rate)):
        raise UsageError(f"sensor rate must be > 0 Hz, got {rate}")
    imu_rate = 1.0 / dt
    ratio = imu_rate / rate
    step = int(round(ratio))
    if ratio < 1.0 - 1e-9 or step < 1:
        raise UsageError(f"sensor rate {rate:g} Hz exceeds the IMU rate {imu_rate:g} Hz")
    if abs(ratio - step) > 1e-9 * ratio:
        raise UsageError(f"sensor rate {rate:g} Hz does not divide the IMU rate {imu_rate:g} Hz "
                         f"(ratio {ratio:.12g} is not an integer)")
    head = (t_head(step) if callable(t_head) else np.asarray(t_head, dtype=float)[:step]) * rate
    ok = np.nonzero(np.abs(head - np.round(head)) < 1e-6 * step * dt * rate + 1e-12)[0]
    first = int(ok[0]) if len(ok) else 0
    return first, step


def outage_mask(t, outages) -> np.ndarray:
    """Boolean (M,) True where t is inside no outage window [start, start + duration)."""
    t = np.asarray(t, dtype=float)
    keep = np.ones(t.shape, dtype=bool)
    for start, dur in outages:
        keep &= ~((t >= start) & (t < start + dur))
    return keep


# --- GPS --------------------------------------------------------------------------------------
def markov_rng(seed: int) -> np.random.Generator:
    """The stream of the receiver's Gauss-Markov position error of a seed: the sixth child of the seed's
    SeedSequence (the generator's five streams, sim/generate.streams, are the first five: unchanged)."""
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(6)[5])


def markov_position_error(t, spec: GpsSpec, normals, prev=None) -> np.ndarray:
    """The receiver's Gauss-Markov position error (M, 3) NED [m] at the epochs t (M,) from the standard
    normals (M, 3): e_k = phi e_{k-1} + sigma sqrt(1 - phi^2) nu_k, phi = exp(-(t_k - t_{k-1})/tau)
    (the exact discrete process), starting stationary (e_0 = sigma nu_0) or, with ``prev`` = (t, e (3,))
    of the epoch before (the generator in time chunks), from it."""
    t = np.asarray(t, dtype=float)
    nu = np.asarray(normals, dtype=float).reshape(len(t), 3)
    sg = np.asarray(spec.markov_sigma, dtype=float)
    tau = np.where(sg > 0, np.asarray(spec.markov_tau, dtype=float), 1.0)
    out = np.empty((len(t), 3))
    t_prev, e = (None, None) if prev is None else (float(prev[0]), np.asarray(prev[1], dtype=float))
    for k in range(len(t)):
        if e is None:
            e = sg * nu[k]
        else:
            ph = np.exp(-(t[k] - t_prev) / tau)
            e = ph * e + sg * np.sqrt(1.0 - ph * ph) * nu[k]
        out[k] = e
        t_prev = t[k]
    return out


def simulate_gps(t, lat, lon, h, vel_ned, quat, omega_ib_b, spec: GpsSpec, rng: np.random.Generator | None,
                 normals=None, markov_error=None) -> Gps:
    """GPS antenna fixes from the TRUE IMU-point trajectory sampled at the GPS epochs.

    t (M,) [s]; lat, lon [rad], h [m] (M,) WGS-84; ``vel_ned`` (M, 3) [m/s]; ``quat`` (M, 4) q_b^n
    (scalar first); ``omega_ib_b`` (M, 3) [rad/s] body FRD. Returns a :class:`~insgps_cli.log.Gps`
    with antenna position/velocity plus noise, diagonal ``pos_cov`` (σ_pos² [m²], NED) and
    ``vel_cov`` (σ_vel² [(m/s)²]), the epochs inside ``spec.outages`` removed. ``normals``: the
    (position, velocity) standard normals, each (M, 3), instead of drawing them from ``rng`` (the
    generator in time chunks draws each from its own copy of the stream). ``markov_error`` (M, 3): the
    receiver's Gauss-Markov position error at the epochs (:func:`markov_position_error`), added to the
    white position noise (None: none)."""
    t = np.asarray(t, dtype=float)
    m = len(t)
    lat, lon, h = (np.broadcast_to(np.asarray(x, dtype=float), (m,)) for x in (lat, lon, h))
    vel = np.asarray(vel_ned, dtype=float).reshape(m, 3)
    quat = np.asarray(quat, dtype=float).reshape(m, 4)
    w_ib = np.asarray(omega_ib_b, dtype=float).reshape(m, 3)

    lever = np.asarray(spec.lever_arm, dtype=float)
    lat_a, lon_a, h_a, vel_a = lat.copy(), lon.copy(), h.copy(), vel.copy()
    if np.any(lever != 0):
        c_bn = quat_to_dcm(quat)                                   # (M, 3, 3) body -> NED
        l_n = c_bn @ lever                                         # C_b^n ℓ^b (M, 3)
        dlat, dlon, dh = earth.ned_increment_to_geodetic(lat, h, l_n)
        lat_a, lon_a, h_a = lat + dlat, lon + dlon, h + dh
        w_in = earth.earth_rate_ned(lat) + earth.transport_rate_ned(lat, h, vel)
        vel_a = vel + np.einsum("kij,kj->ki", c_bn, np.cross(w_ib, lever)) - np.cross(w_in, l_n)

    sp = np.asarray(spec.sigma_pos, dtype=float)
    sv = np.asarray(spec.sigma_vel, dtype=float)
    z_p, z_v = (rng.standard_normal((m, 3)), None) if normals is None else normals
    n_p = z_p * sp
    if markov_error is not None:
        n_p = n_p + np.asarray(markov_error, dtype=float).reshape(m, 3)
    n_v = (rng.standard_normal((m, 3)) if normals is None else z_v) * sv
    dlat, dlon, dh = earth.ned_increment_to_geodetic(lat_a, h_a, n_p)
    lat_g, lon_g, h_g = lat_a + dlat, lon_a + dlon, h_a + dh
    vel_g = vel_a + n_v

    keep = outage_mask(t, spec.outages)
    k = int(keep.sum())
    pos_cov = np.zeros((k, 3, 3))
    pos_cov[:, [0, 1, 2], [0, 1, 2]] = sp ** 2
    vel_cov = np.zeros((k, 3, 3))
    vel_cov[:, [0, 1, 2], [0, 1, 2]] = sv ** 2
    return Gps(t=t[keep].copy(), lat=lat_g[keep], lon=lon_g[keep], h=h_g[keep], pos_cov=pos_cov,
               vel=vel_g[keep], vel_cov=vel_cov)


# --- magnetometer -----------------------------------------------------------------------------
def simulate_mag(t, quat, spec: MagSpec, rng: np.random.Generator) -> Mag:
    """Magnetometer samples b = C_n^b r^n + n (body FRD, tesla) at times t (K,) from q_b^n (K, 4).

    Noise (K, 3) is always drawn (zero σ gives zero noise), so the generator advances the same."""
    t = np.asarray(t, dtype=float)
    quat = np.asarray(quat, dtype=float).reshape(len(t), 4)
    r = np.asarray(spec.reference_ned, dtype=float)
    c_bn = quat_to_dcm(quat)
    field = np.einsum("kji,j->ki", c_bn, r)                       # C_n^b r = (C_b^n)^T r
    field = field + rng.standard_normal((len(t), 3)) * np.asarray(spec.noise, dtype=float)
    return Mag(t=t.copy(), field=field)
