"""IMU error model for simulated data (SPEC §3.1, §5.2, §7.4).

Two layers:

* :class:`ImuErrorSpec` — what a user writes, in **datasheet units** (deg/√h, deg/h, mg, ppm, mrad,
  m/s/√h ...), a scalar (same for the three axes) or a 3-sequence (body FRD x, y, z) per item;
* :class:`ImuErrorModel` — the same numbers converted **once** to SI (rad/s, m/s², PSDs in rad²/s
  and m²/s³ ...) by :meth:`ImuErrorSpec.to_si`. Only the SI model is used by
  :class:`ImuErrorStream` (chunk by chunk, as the generator feeds it) and :func:`apply_imu_errors`
  (one chunk of all rows).

Measurement model (body FRD, per sample k, rates at t[k], increments over (t[k-1], t[k]])::

    ω̃ = (I + S_g + M_g) ω + b_g(t) + n_g          Δθ̃ = (I + S_g + M_g) Δθ + b̄_g Δt + n_g Δt
    f̃ = (I + S_a + M_a) f + b_a(t) + n_a          Δṽ = (I + S_a + M_a) Δv + b̄_a Δt + n_a Δt

* ``S = diag(s_x, s_y, s_z)``: scale-factor errors, s_i ~ N(0, σ_s,i²), drawn once per run;
* ``M``: small-angle axis misalignment / non-orthogonality, zero diagonal and six independent
  off-diagonal terms ``M[i, j] ~ N(0, σ_m,i²)`` (i ≠ j), drawn once per run. Row i says how much of
  the true rate about axis j leaks into sensing axis i, so σ_m,i is the misalignment of sensing
  axis i [rad];
* ``b(t) = b_turn_on + b_GM(t) + b_RW(t) (+ thesis bias)`` is the additive bias:
  - turn-on bias: random constant, N(0, σ_to²), drawn once per run;
  - first-order Gauss–Markov ``ḃ = −b/τ + w``, steady-state σ = the datasheet bias instability,
    simulated exactly (SPEC §5.2): ``b_{k+1} = e^{−Δt/τ} b_k + σ sqrt(1 − e^{−2Δt/τ}) ν_k``, started
    from its stationary distribution; τ = ∞ gives a random constant;
  - random walk ``ḃ = w``, PSD q_rw, ``b_{k+1} = b_k + sqrt(q_rw Δt) ν_k``, starting at 0;
  - [T]'s injected bias (SPEC §7.4): ``bound · U[0,1)³``, drawn once per run ("constant") or at every
    sample ("per_sample");
  b̄ (used for the increments) is the average of the bias at the two ends of the interval;
* ``n``: white noise of PSD q (q_g = ARW², q_a = VRW²): per-sample σ = sqrt(q/Δt) on rates. The
  increments get the *same* realisation times Δt, i.e. σ = sqrt(q Δt) (SPEC §5.2).

Randomness: the caller's ``numpy.random.Generator`` gives one 63-bit root seed per call (it always
advances by exactly one draw, whatever the model), and each error source (sensor × source) gets its
own child generator seeded with ``[root, sensor, source]``. Same seed → identical output; switching
one error source on or off does not change the realisation of the others.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from ..errors import ConfigError, UsageError

# --- datasheet -> SI conversions (applied once, in ImuErrorSpec.to_si) ------------------------
G0 = 9.80665                              # standard gravity [m/s^2] (definition of the g/mg unit)
MG = G0 * 1e-3                            # 1 mg = 9.80665e-3 m/s^2
DEG = math.pi / 180.0                     # 1 deg = π/180 rad
DEG_PER_H = DEG / 3600.0                  # 1 deg/h = π/180/3600 rad/s = 4.8481e-6 rad/s
DEG_PER_SQRT_H = DEG / 60.0               # 1 deg/√h = π/180/60 rad/√s = 2.9089e-4 rad/√s (√h = 60 √s)
DEG_PER_H_PER_SQRT_H = DEG / 3600.0 / 60.0  # 1 deg/h/√h = π/180/3600/60 rad/s/√s (RRW)
MPS_PER_SQRT_H = 1.0 / 60.0               # 1 m/s/√h = 1/60 m/s/√s (VRW)
MPS_PER_H_PER_SQRT_H = 1.0 / 3600.0 / 60.0  # 1 m/s/h/√h = 1/216000 m/s²/√s (accel bias random walk)
PPM = 1e-6                                # 1 ppm = 1e-6
MRAD = 1e-3                               # 1 mrad = 1e-3 rad

THESIS_BIAS_MODES = (None, "constant", "per_sample")
THESIS_ACCEL_BOUND = 0.1    # [T] eq. V-3: f_m = f + 0.1·rand(3,1)   [m/s^2]
THESIS_GYRO_BOUND = 0.01    # [T] eq. V-4: ω_m = ω + 0.01·rand(3,1)  [rad/s]

# fields holding a σ / noise density (>= 0, finite); taus (> 0, may be inf) are handled apart
_SIGMA_FIELDS = (
    "gyro_arw", "gyro_bias_instability", "gyro_rrw", "gyro_turn_on_bias", "gyro_scale_factor",
    "gyro_misalignment",
    "accel_vrw", "accel_bias_instability", "accel_bias_random_walk", "accel_turn_on_bias",
    "accel_scale_factor", "accel_misalignment",
)
_TAU_FIELDS = ("gyro_bias_tau", "accel_bias_tau")
_BOUND_FIELDS = ("thesis_accel_bound", "thesis_gyro_bound")


def _as_vec(name: str, value: Any, *, tau: bool = False):
    """Validate a scalar or 3-sequence of non-negative finite numbers (taus: > 0, inf allowed).

    Returns a float or a tuple of 3 floats; raises ValueError naming the problem."""
    if isinstance(value, (list, tuple, np.ndarray)):
        seq = list(np.ravel(value)) if isinstance(value, np.ndarray) else list(value)
        if len(seq) != 3:
            raise ValueError(f"{name} must be a number or a list of 3 numbers (x, y, z), got {len(seq)} values")
        return tuple(_as_scalar(name, v, tau=tau) for v in seq)
    return _as_scalar(name, value, tau=tau)


def _as_scalar(name: str, value: Any, *, tau: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if math.isnan(v):
        raise ValueError(f"{name} must be a number, got NaN")
    if tau:
        if not v > 0.0:
            raise ValueError(f"{name} (correlation time, s) must be > 0 (use inf for a random constant), got {v}")
    else:
        if v < 0.0:
            raise ValueError(f"{name} is a standard deviation / noise density and must be >= 0, got {v}")
        if math.isinf(v):
            raise ValueError(f"{name} must be finite, got {v}")
    return v


def _vec3(value) -> np.ndarray:
    return np.broadcast_to(np.asarray(value, dtype=float), (3,)).copy()


@dataclass(frozen=True)
class ImuErrorSpec:
    """IMU error parameters in datasheet units (1σ values); each item a scalar or (x, y, z) FRD.

    Gyro:
      ``gyro_arw``               angle random walk [deg/√h]   (white rate noise, PSD = ARW²)
      ``gyro_bias_instability``  Gauss–Markov bias σ [deg/h]  (steady-state σ of the GM process)
      ``gyro_bias_tau``          GM correlation time [s]      (inf: random constant)
      ``gyro_rrw``               rate random walk [deg/h/√h]  (bias random walk)
      ``gyro_turn_on_bias``      turn-on (run-to-run) bias σ [deg/h]
      ``gyro_scale_factor``      scale-factor error σ [ppm]
      ``gyro_misalignment``      axis misalignment σ [mrad]
    Accelerometer:
      ``accel_vrw``              velocity random walk [m/s/√h] (white specific-force noise)
      ``accel_bias_instability`` Gauss–Markov bias σ [mg]
      ``accel_bias_tau``         GM correlation time [s]
      ``accel_bias_random_walk`` accelerometer bias random walk [m/s/h/√h]
      ``accel_turn_on_bias``     turn-on bias σ [mg]
      ``accel_scale_factor``     scale-factor error σ [ppm]
      ``accel_misalignment``     axis misalignment σ [mrad]
    [T] (SPEC §7.4):
      ``thesis_bias_mode``       None (off), "constant" (b = bound·U[0,1)³ drawn once per run) or
                                 "per_sample" (a new uniform draw at every sample)
      ``thesis_accel_bound``     [m/s²] (SI already: [T] gives it so), default 0.1
      ``thesis_gyro_bound``      [rad/s], default 0.01
    """

    gyro_arw: Any = 0.0
    gyro_bias_instability: Any = 0.0
    gyro_bias_tau: Any = 3600.0
    gyro_rrw: Any = 0.0
    gyro_turn_on_bias: Any = 0.0
    gyro_scale_factor: Any = 0.0
    gyro_misalignment: Any = 0.0
    accel_vrw: Any = 0.0
    accel_bias_instability: Any = 0.0
    accel_bias_tau: Any = 3600.0
    accel_bias_random_walk: Any = 0.0
    accel_turn_on_bias: Any = 0.0
    accel_scale_factor: Any = 0.0
    accel_misalignment: Any = 0.0
    thesis_bias_mode: str | None = None
    thesis_accel_bound: float = THESIS_ACCEL_BOUND
    thesis_gyro_bound: float = THESIS_GYRO_BOUND

    def __post_init__(self):
        for name in _SIGMA_FIELDS:
            object.__setattr__(self, name, _as_vec(name, getattr(self, name)))
        for name in _TAU_FIELDS:
            object.__setattr__(self, name, _as_vec(name, getattr(self, name), tau=True))
        for name in _BOUND_FIELDS:
            object.__setattr__(self, name, _as_scalar(name, getattr(self, name)))
        if self.thesis_bias_mode not in THESIS_BIAS_MODES:
            raise ValueError(f"thesis_bias_mode must be one of {THESIS_BIAS_MODES}, got {self.thesis_bias_mode!r}")

    def to_si(self) -> "ImuErrorModel":
        """Convert once to SI (see the module constants for each factor)."""
        return ImuErrorModel(
            # ARW [deg/√h] · π/180/60 -> rad/√s;  PSD q_g = ARW² [rad²/s]
            gyro_psd=(_vec3(self.gyro_arw) * DEG_PER_SQRT_H) ** 2,
            # BI [deg/h] · π/180/3600 -> rad/s
            gyro_gm_sigma=_vec3(self.gyro_bias_instability) * DEG_PER_H,
            gyro_gm_tau=_vec3(self.gyro_bias_tau),
            # RRW [deg/h/√h] · π/180/3600/60 -> rad/s/√s;  PSD [rad²/s³]
            gyro_rw_psd=(_vec3(self.gyro_rrw) * DEG_PER_H_PER_SQRT_H) ** 2,
            gyro_turn_on_sigma=_vec3(self.gyro_turn_on_bias) * DEG_PER_H,
            gyro_scale_sigma=_vec3(self.gyro_scale_factor) * PPM,
            gyro_misalign_sigma=_vec3(self.gyro_misalignment) * MRAD,
            # VRW [m/s/√h] / 60 -> m/s/√s = m/s²/√Hz;  PSD q_a = VRW² [m²/s³]
            accel_psd=(_vec3(self.accel_vrw) * MPS_PER_SQRT_H) ** 2,
            # BI [mg] · 9.80665e-3 -> m/s²
            accel_gm_sigma=_vec3(self.accel_bias_instability) * MG,
            accel_gm_tau=_vec3(self.accel_bias_tau),
            # bias RW [m/s/h/√h] / 3600 / 60 -> m/s²/√s;  PSD [m²/s⁵]
            accel_rw_psd=(_vec3(self.accel_bias_random_walk) * MPS_PER_H_PER_SQRT_H) ** 2,
            accel_turn_on_sigma=_vec3(self.accel_turn_on_bias) * MG,
            accel_scale_sigma=_vec3(self.accel_scale_factor) * PPM,
            accel_misalign_sigma=_vec3(self.accel_misalignment) * MRAD,
            thesis_bias_mode=self.thesis_bias_mode,
            thesis_accel_bound=float(self.thesis_accel_bound),
            thesis_gyro_bound=float(self.thesis_gyro_bound),
        )


@dataclass(frozen=True, eq=False)
class ImuErrorModel:
    """IMU error parameters in SI, each (3,) per body FRD axis (built by :meth:`ImuErrorSpec.to_si`).

    PSDs: ``gyro_psd`` q_g [rad²/s], ``accel_psd`` q_a [m²/s³] (white noise); ``*_rw_psd`` bias
    random-walk PSDs [rad²/s³], [m²/s⁵]. ``*_gm_sigma`` steady-state GM σ [rad/s], [m/s²] with
    ``*_gm_tau`` [s] (driving PSD q_b = 2σ²/τ, SPEC §5.2). ``*_turn_on_sigma`` [rad/s], [m/s²];
    ``*_scale_sigma`` [-]; ``*_misalign_sigma`` [rad]; thesis bounds in m/s² and rad/s."""

    gyro_psd: np.ndarray
    gyro_gm_sigma: np.ndarray
    gyro_gm_tau: np.ndarray
    gyro_rw_psd: np.ndarray
    gyro_turn_on_sigma: np.ndarray
    gyro_scale_sigma: np.ndarray
    gyro_misalign_sigma: np.ndarray
    accel_psd: np.ndarray
    accel_gm_sigma: np.ndarray
    accel_gm_tau: np.ndarray
    accel_rw_psd: np.ndarray
    accel_turn_on_sigma: np.ndarray
    accel_scale_sigma: np.ndarray
    accel_misalign_sigma: np.ndarray
    thesis_bias_mode: str | None = None
    thesis_accel_bound: float = THESIS_ACCEL_BOUND
    thesis_gyro_bound: float = THESIS_GYRO_BOUND

    def _sensor(self, which: str) -> dict:
        p = which
        return dict(psd=getattr(self, f"{p}_psd"), gm_sigma=getattr(self, f"{p}_gm_sigma"),
                    gm_tau=getattr(self, f"{p}_gm_tau"), rw_psd=getattr(self, f"{p}_rw_psd"),
                    turn_on=getattr(self, f"{p}_turn_on_sigma"), scale=getattr(self, f"{p}_scale_sigma"),
                    misalign=getattr(self, f"{p}_misalign_sigma"),
                    bound=self.thesis_gyro_bound if p == "gyro" else self.thesis_accel_bound)

    @property
    def is_ideal(self) -> bool:
        """True when no error at all is injected (the output is then the input, bit for bit)."""
        arrays = [getattr(self, f"{p}_{n}") for p in ("gyro", "accel")
                  for n in ("psd", "gm_sigma", "rw_psd", "turn_on_sigma", "scale_sigma", "misalign_sigma")]
        thesis_on = self.thesis_bias_mode is not None and (self.thesis_accel_bound > 0 or self.thesis_gyro_bound > 0)
        return not thesis_on and not any(np.any(a > 0) for a in arrays)


# --- presets ----------------------------------------------------------------------------------
PRESETS: dict[str, ImuErrorSpec] = {
    # Perfect sensors: the output is the input, bit for bit.
    "ideal": ImuErrorSpec(),
    # [T] eqs. V-3/V-4 (SPEC §7.4): b_a = 0.1·U[0,1)³ m/s², b_g = 0.01·U[0,1)³ rad/s, drawn ONCE per
    # run ("constant", the default reading of [T]'s word "biais"). NO white noise, no GM, no scale
    # factor: [T] injects nothing else. For the other reading use
    # dataclasses.replace(PRESETS["thesis"], thesis_bias_mode="per_sample") (or the TOML key
    # thesis_bias_mode = "per_sample").
    "thesis": ImuErrorSpec(thesis_bias_mode="constant"),
    # Consumer MEMS (phone / drone class: InvenSense ICM-42688-P, Bosch BMI088).
    "consumer": ImuErrorSpec(
        gyro_arw=0.3,                # ICM-42688 2.8 mdps/√Hz = 0.17 deg/√h, BMI088 14 mdps/√Hz = 0.84 deg/√h
        gyro_bias_instability=10.0,  # in-run stability of MEMS gyros of this class: a few to ~10 deg/h
        gyro_bias_tau=300.0,         # typical MEMS GM correlation time (minutes)
        gyro_turn_on_bias=360.0,     # 0.1 deg/s residual offset (datasheet ZRO ±0.5 deg/s, untrimmed)
        gyro_scale_factor=2000.0,    # 0.2 % (datasheet sensitivity tolerance ±0.5 %)
        gyro_misalignment=2.0,       # ≈ 0.1 deg; datasheet cross-axis sensitivity ±1-2 %
        accel_vrw=0.1,               # BMI088 175 µg/√Hz = 0.10 m/s/√h (ICM-42688 70 µg/√Hz = 0.04)
        accel_bias_instability=0.1,  # ~100 µg in-run bias stability
        accel_bias_tau=300.0,
        accel_turn_on_bias=5.0,      # 5 mg residual (datasheet zero-g offset ±20 mg untrimmed)
        accel_scale_factor=2000.0,   # 0.2 %
        accel_misalignment=2.0,
    ),
    # Tactical grade (Honeywell HG1700-AG58 / Safran-Sensonor STIM300 class).
    "tactical": ImuErrorSpec(
        gyro_arw=0.1,                # HG1700 0.125-0.3 deg/√h, STIM300 0.15 deg/√h
        gyro_bias_instability=1.0,   # HG1700 1 deg/h, STIM300 0.5 deg/h
        gyro_bias_tau=3600.0,
        gyro_turn_on_bias=3.0,       # HG1700 bias repeatability 1-10 deg/h
        gyro_scale_factor=150.0,     # HG1700 scale-factor stability 150 ppm
        gyro_misalignment=0.1,       # ≈ 20 arcsec after factory alignment calibration
        accel_vrw=0.05,              # HG1700 0.065 m/s/√h, STIM300 0.07 m/s/√h
        accel_bias_instability=0.05,  # STIM300 0.05 mg in-run
        accel_bias_tau=3600.0,
        accel_turn_on_bias=1.0,      # HG1700 bias repeatability 1 mg
        accel_scale_factor=300.0,    # HG1700 300 ppm
        accel_misalignment=0.1,
    ),
    # Navigation grade (Honeywell HG9900 class ring-laser gyro INS).
    "navigation": ImuErrorSpec(
        gyro_arw=0.002,              # HG9900 ARW < 0.002 deg/√h
        gyro_bias_instability=0.005,  # < 0.003-0.005 deg/h in-run
        gyro_bias_tau=3600.0,
        gyro_turn_on_bias=0.01,      # run-to-run 0.003-0.01 deg/h
        gyro_scale_factor=5.0,       # HG9900 gyro scale-factor stability 5 ppm
        gyro_misalignment=0.02,      # ≈ 4 arcsec
        accel_vrw=0.005,             # ≈ 8 µg/√Hz-class accelerometers (QA-2000)
        accel_bias_instability=0.01,  # 10 µg in-run
        accel_bias_tau=3600.0,
        accel_turn_on_bias=0.025,    # HG9900 accel bias 25 µg
        accel_scale_factor=100.0,    # HG9900 accel scale factor 100 ppm
        accel_misalignment=0.02,
    ),
}


def get_preset(name: str) -> ImuErrorSpec:
    """The IMU error preset ``name``; UsageError listing the valid names otherwise."""
    try:
        return PRESETS[name]
    except (KeyError, TypeError):
        raise UsageError(f"unknown IMU error preset {name!r}; valid presets: {', '.join(PRESETS)}") from None


_SPEC_FIELDS = tuple(f.name for f in fields(ImuErrorSpec))
_SENSOR_TABLES = ("gyro", "accel")


def spec_from_mapping(d: Mapping[str, Any], path=None, *, section: str | None = None) -> ImuErrorSpec:
    """Build an :class:`ImuErrorSpec` from a TOML-like mapping, e.g.::

        preset = "tactical"            # optional starting point (default: all zero)
        thesis_bias_mode = "constant"  # or "per_sample", "none"
        [gyro]                         # table keys = field names without the "gyro_" prefix
        arw = 0.2                      # deg/√h
        bias_instability = [1, 1, 2]   # deg/h, per axis
        [accel]
        vrw = 0.06

    Flat prefixed keys (``gyro_arw = 0.2``) are accepted too. Unknown keys and bad values (not a
    number, negative σ, wrong length) raise :class:`ConfigError` naming the key (prefixed with
    ``section.`` when given) and the file ``path``."""
    pre = f"{section}." if section else ""
    if not isinstance(d, Mapping):
        raise ConfigError(path, section, f"must be a table, got {type(d).__name__}")
    base = ImuErrorSpec()
    if "preset" in d:
        try:
            base = get_preset(d["preset"])
        except UsageError as exc:
            raise ConfigError(path, pre + "preset", str(exc)) from None
    flat: dict[str, tuple[str, Any]] = {}   # field name -> (key as written, value)
    for key, value in d.items():
        if key == "preset":
            continue
        if key in _SENSOR_TABLES:
            if not isinstance(value, Mapping):
                raise ConfigError(path, pre + key, "must be a table")
            for sub, v in value.items():
                name = f"{key}_{sub}"
                if name not in _SPEC_FIELDS:
                    valid = sorted(n[len(key) + 1:] for n in _SPEC_FIELDS if n.startswith(key + "_"))
                    raise ConfigError(path, f"{pre}{key}.{sub}", f"unknown key; valid keys: {', '.join(valid)}")
                flat[name] = (f"{pre}{key}.{sub}", v)
        elif key in _SPEC_FIELDS:
            flat[key] = (pre + key, value)
        else:
            valid = ["preset", "gyro", "accel"] + [n for n in _SPEC_FIELDS]
            raise ConfigError(path, pre + key, f"unknown key; valid keys: {', '.join(valid)}")
    kwargs: dict[str, Any] = {}
    for name, (key, value) in flat.items():
        try:
            if name == "thesis_bias_mode":
                if isinstance(value, str) and value.lower() in ("none", "off", ""):
                    value = None
                if value not in THESIS_BIAS_MODES:
                    raise ValueError(f"must be one of 'none', 'constant', 'per_sample', got {value!r}")
            elif name in _TAU_FIELDS:
                value = _as_vec(name, value, tau=True)
            elif name in _BOUND_FIELDS:
                value = _as_scalar(name, value)
            else:
                value = _as_vec(name, value)
        except ValueError as exc:
            raise ConfigError(path, key, str(exc)) from None
        kwargs[name] = value
    return replace(base, **kwargs)


# --- application ------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class ImuErrorResult:
    """Measured IMU data and the drawn errors (body FRD, SI).

    ``gyro`` [rad/s], ``accel`` [m/s²] (N, 3): measured rates at t[k]; ``dtheta`` [rad], ``dv``
    [m/s] (N, 3): measured increments over (t[k-1], t[k]]. ``bias_gyro`` [rad/s], ``bias_accel``
    [m/s²] (N, 3): the TRUE additive bias b(t_k) (turn-on + GM + random walk + thesis bias) — what a
    filter's bias estimate should converge to. In thesis "per_sample" mode the bias series holds the
    mean bound/2 of the uniform draws; their zero-mean part (σ = bound/√12) is white noise that no
    filter can track. ``scale_*`` (3,) are the drawn scale-factor errors (diagonal of S),
    ``misalign_*`` (3, 3) the drawn misalignment matrices M (zero diagonal)."""

    gyro: np.ndarray
    accel: np.ndarray
    dtheta: np.ndarray
    dv: np.ndarray
    bias_gyro: np.ndarray
    bias_accel: np.ndarray
    scale_gyro: np.ndarray
    scale_accel: np.ndarray
    misalign_gyro: np.ndarray
    misalign_accel: np.ndarray

    @property
    def gain_gyro(self) -> np.ndarray:
        """I + S_g + M_g (3, 3)."""
        return np.eye(3) + np.diag(self.scale_gyro) + self.misalign_gyro

    @property
    def gain_accel(self) -> np.ndarray:
        """I + S_a + M_a (3, 3)."""
        return np.eye(3) + np.diag(self.scale_accel) + self.misalign_accel


# child-stream numbering (fixed: never reorder, only append)
_SENSOR_INDEX = {"gyro": 0, "accel": 1}
_SRC_TURN_ON, _SRC_SCALE, _SRC_MISALIGN, _SRC_THESIS, _SRC_GM, _SRC_RW, _SRC_WHITE = range(7)
_UNIFORM_TOL = 1e-6   # relative spread of Δt under which the GM recursion uses one coefficient
_CHUNK_DECAY = 30.0   # max decay exponent per block in the non-uniform GM recursion


_OFF_DIAGONAL = ((0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1))


class _GaussMarkov:
    """One axis of the exact discrete first-order GM (SPEC §5.2), fed the samples chunk by chunk.

    b[0] = b0, b[k+1] = a_k b[k] + σ sqrt(1 − a_k²) ν_k with a_k = exp(−dt_k/τ), in closed form:
    b[k+1] = P_k (b_start + Σ_{j≤k} u_j / P_j), P_k = Π a_i = exp(−e_k) over blocks of at most
    ``_CHUNK_DECAY`` time constants (bounded exponents), one numpy pass per block, no per-sample loop
    (and no scipy.signal, whose import alone costs ~1.4 s). A block's start, running sum and the last
    value are carried across chunks, so the blocks lie where one pass over all samples puts them
    whatever the chunking (tests/test_sim_stream.py)."""

    def __init__(self, sigma: float, tau: float, b0):
        self.sigma, self.tau = sigma, tau
        self.cum_last, self.out_last = 0.0, b0     # cum and b at the sample before the next one
        self.open, self.first = False, True
        self.base = self.cur = self.total = None

    def step(self, cum: np.ndarray, nu: np.ndarray, dt: np.ndarray) -> np.ndarray:
        """b at the ends of the chunk's intervals, from their cumulative decay exponents ``cum``
        (cumsum(dt) / tau, continued), normals ``nu`` and steps ``dt``."""
        u = self.sigma * np.sqrt(-np.expm1(-2.0 * dt / self.tau)) * nu
        m = len(cum)
        out = np.empty(m)
        pos = 0
        while pos < m:
            if not self.open:
                self.base, self.cur, self.total = self.cum_last, self.out_last, None
                self.open, self.first = True, True
            end = pos + int(np.searchsorted(cum[pos:], self.base + _CHUNK_DECAY, side="right"))
            if self.first:
                end = max(end, pos + 1)
            if end == pos:              # the block ended with the previous chunk
                self.open = False
                continue
            e = cum[pos:end] - self.base
            x = u[pos:end] * np.exp(e)
            s = np.cumsum(x) if self.total is None else np.cumsum(np.concatenate([[self.total], x]))[1:]
            out[pos:end] = np.exp(-e) * (self.cur + s)
            self.total, self.first = s[-1], False
            self.cum_last, self.out_last = cum[end - 1], out[end - 1]
            if end < m:
                self.open = False
            pos = end
        return out


def _rows_at(x: np.ndarray, k: np.ndarray) -> np.ndarray:
    """``x @ k.T`` for (m, 3) rows, each row as a product of two or more rows computes it, so that a
    row's value does not depend on the chunk it falls in: numpy sends a single row to BLAS's
    matrix-vector product, whose sums differ in the last bit from the matrix-matrix product of two
    or more rows (measured), so one row is multiplied as two."""
    if len(x) == 1:
        return (np.concatenate([x, x]) @ k.T)[:1]
    return x @ k.T


def _cumsum_from(carry, x: np.ndarray) -> np.ndarray:
    """np.cumsum(x, axis=0) continuing a cumsum whose last row was ``carry`` (None: a new one)."""
    if carry is None:
        return np.cumsum(x, axis=0)
    return np.cumsum(np.concatenate([carry[None], x]), axis=0)[1:]


class _TriadErrors:
    """The errors of one triad (see the module docstring), chunk by chunk: the constants (turn-on
    bias, S, M, [T]'s constant bias) drawn at construction in a fixed order, each from its own child
    stream; the processes (GM, random walk, white noise, [T]'s per-sample draws) drawn row by row per
    chunk, their sums carried. ``dt_uniform``: the steps are uniform (one scalar step)."""

    def __init__(self, p: dict, mode, stream, dt_uniform: bool):
        self.p, self.scalar_dt = p, dt_uniform
        self.scale = np.zeros(3)
        self.mis = np.zeros((3, 3))
        const = np.zeros(3)
        self.thesis = None
        if np.any(p["turn_on"] > 0):
            const += p["turn_on"] * stream(_SRC_TURN_ON).standard_normal(3)
        if np.any(p["scale"] > 0):
            self.scale = p["scale"] * stream(_SRC_SCALE).standard_normal(3)
        if np.any(p["misalign"] > 0):
            z = stream(_SRC_MISALIGN).standard_normal(6)
            for k, (i, j) in enumerate(_OFF_DIAGONAL):
                self.mis[i, j] = p["misalign"][i] * z[k]
        if mode is not None and p["bound"] > 0:
            g = stream(_SRC_THESIS)
            if mode == "constant":
                const += p["bound"] * g.random(3)
            else:
                self.thesis = g
                const += 0.5 * p["bound"]
        self.const = const
        self.gm = None
        var0 = None
        if np.any(p["gm_sigma"] > 0):
            self.gm_rng = stream(_SRC_GM)
            b0 = self.gm_rng.standard_normal(3)
            self.gm = [_GaussMarkov(p["gm_sigma"][i], p["gm_tau"][i], p["gm_sigma"][i] * b0[i]) for i in range(3)]
            self.cum_dt = None            # last value of cumsum(dt)
            var0 = np.array([g.out_last for g in self.gm], dtype=float)
        self.rw = stream(_SRC_RW) if np.any(p["rw_psd"] > 0) else None
        self.rw_carry = None
        if self.rw is not None and var0 is None:
            var0 = np.zeros(3)
        self.var_last = var0               # the time-varying bias at the chunk's start (None: none)
        self.white = stream(_SRC_WHITE) if np.any(p["psd"] > 0) else None
        self.k = np.diag(self.scale) + self.mis

    def chunk(self, rate, inc, dt):
        """(rate_meas, inc_meas, bias) of the chunk's rows; ``dt``: the whole log's scalar step or the
        chunk's (m, 1) steps."""
        p, n = self.p, len(rate)
        white = None
        if self.thesis is not None:
            white = self.thesis.random((n, 3))
            white -= 0.5
            white *= p["bound"]
        var = None
        if self.gm is not None:
            nu = self.gm_rng.standard_normal((n, 3))
            dts = np.full(n, float(dt)) if self.scalar_dt else dt[:, 0]
            raw = _cumsum_from(None if self.cum_dt is None else np.asarray(self.cum_dt), dts)
            self.cum_dt = raw[-1]
            var = np.empty((n + 1, 3))
            var[0] = self.var_last
            for i, g in enumerate(self.gm):
                var[1:, i] = g.step(raw / g.tau, nu[:, i], dts)
        if self.rw is not None:
            nu = self.rw.standard_normal((n, 3))
            nu *= np.sqrt(p["rw_psd"] * dt)
            cs = _cumsum_from(self.rw_carry, nu)
            self.rw_carry = cs[-1]
            if var is None:
                var = np.empty((n + 1, 3))
                var[0] = self.var_last
                var[1:] = cs
            else:
                var[1:] += cs
        if self.white is not None:
            nu = self.white.standard_normal((n, 3))
            nu *= np.sqrt(p["psd"] / dt)
            if white is None:
                white = nu
            else:
                white += nu
        const = self.const
        if var is not None:
            self.var_last = var[-1].copy()
            bias = var[1:] + const
            avg = var[:-1] + var[1:]
            avg *= 0.5
            avg += const
        else:
            bias = np.tile(const, (n, 1))
            avg = bias
        any_bias = var is not None or np.any(const != 0)
        err_rate = err_inc = None
        if any_bias or white is not None:
            if white is None:
                err_rate, err_inc = bias.copy(), avg * dt
            else:
                err_rate = white + bias if any_bias else white
                err_inc = (white + avg) * dt if any_bias else white * dt
        k = self.k
        if np.any(k != 0):
            sr, si = _rows_at(rate, k), _rows_at(inc, k)
            if err_rate is None:
                err_rate, err_inc = sr, si
            else:
                err_rate += sr
                err_inc += si
        rate_m = rate + err_rate if err_rate is not None else rate.copy()
        inc_m = inc + err_inc if err_inc is not None else inc.copy()
        return rate_m, inc_m, bias


class ImuErrorStream:
    """The IMU error model applied to consecutive chunks of samples (the one implementation:
    :func:`apply_imu_errors` is one chunk of all rows, the generator feeds its pieces). ``rng``
    advances by exactly one draw (the root of the child streams); ``dt_mean``: the mean step of
    the whole series, used when ``uniform`` (steps within ``_UNIFORM_TOL``), else each row's own."""

    def __init__(self, model: ImuErrorModel, rng: np.random.Generator, dt_mean: float, uniform: bool):
        self.dt_mean, self.uniform = dt_mean, uniform
        root = int(rng.integers(0, 2 ** 63 - 1))
        self.ideal = model.is_ideal
        self.triads = {}
        if not self.ideal:
            for sensor in ("gyro", "accel"):
                s_idx = _SENSOR_INDEX[sensor]

                def stream(src, _s=s_idx):
                    return np.random.default_rng([root, _s, src])

                self.triads[sensor] = _TriadErrors(model._sensor(sensor), model.thesis_bias_mode, stream, uniform)

    def constants(self) -> dict:
        """The drawn S and M (Truth.sensor_errors)."""
        z, zz = np.zeros(3), np.zeros((3, 3))
        g, a = self.triads.get("gyro"), self.triads.get("accel")
        return {"scale_gyro": (z if g is None else g.scale).copy(), "scale_accel": (z if a is None else a.scale).copy(),
                "misalign_gyro": (zz if g is None else g.mis).copy(),
                "misalign_accel": (zz if a is None else a.mis).copy()}

    def chunk(self, gyro, accel, dtheta, dv, steps):
        """(gyro, accel, dtheta, dv, bias_gyro, bias_accel) measured, for the chunk's rows (ideal
        inputs, ``steps``: the rows' interval lengths)."""
        if self.ideal:
            z = np.zeros((len(gyro), 3))
            return gyro.copy(), accel.copy(), dtheta.copy(), dv.copy(), z, z.copy()
        dt_b = self.dt_mean if self.uniform else steps[:, None]
        g = self.triads["gyro"].chunk(gyro, dtheta, dt_b)
        a = self.triads["accel"].chunk(accel, dv, dt_b)
        return g[0], a[0], g[1], a[1], g[2], a[2]


def _check_triad(name: str, x, n: int) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.shape != (n, 3):
        raise ValueError(f"{name} must have shape ({n}, 3), got {x.shape}")
    return x


def apply_imu_errors(t, gyro, accel, dtheta, dv, model: ImuErrorModel, rng: np.random.Generator,
                     *, dt0: float | None = None) -> ImuErrorResult:
    """Corrupt ideal IMU data with the error ``model`` (see the module docstring for the equations).

    t (N,) [s], strictly increasing; ``gyro`` [rad/s] / ``accel`` [m/s²] (N, 3): ideal body FRD rates
    at t[k]; ``dtheta`` [rad] / ``dv`` [m/s] (N, 3): ideal increments over (t[k-1], t[k]]. Row 0's
    interval has the nominal length ``dt0`` (default t[1] − t[0]). The same error realisation is
    applied to rates and increments. ``rng`` always advances by exactly one draw. With an ideal model
    the inputs are returned unchanged (copies, bit-identical) with zero biases.
    Vectorised: 720 000 samples take a fraction of a second."""
    if isinstance(model, ImuErrorSpec):
        model = model.to_si()
    t = np.asarray(t, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"t must be 1-D, got shape {t.shape}")
    n = len(t)
    gyro, accel = _check_triad("gyro", gyro, n), _check_triad("accel", accel, n)
    dtheta, dv = _check_triad("dtheta", dtheta, n), _check_triad("dv", dv, n)
    if dt0 is None:
        if n < 2:
            raise ValueError("need at least 2 samples (or dt0) to know the first interval")
        dt0 = float(t[1] - t[0])
    dt = np.diff(t, prepend=t[0] - dt0)
    if n and not np.all(dt > 0):
        raise ValueError("t must be strictly increasing (and dt0 > 0)")

    mean = float(dt.mean()) if n else 0.0
    uniform = n > 0 and float(np.ptp(dt)) <= _UNIFORM_TOL * mean      # then one scalar step
    errs = ImuErrorStream(model, rng, mean, uniform)
    g, a, dth, dvm, b_g, b_a = errs.chunk(gyro, accel, dtheta, dv, dt)
    c = errs.constants()
    return ImuErrorResult(gyro=g, accel=a, dtheta=dth, dv=dvm, bias_gyro=b_g, bias_accel=b_a,
                          scale_gyro=c["scale_gyro"], scale_accel=c["scale_accel"],
                          misalign_gyro=c["misalign_gyro"], misalign_accel=c["misalign_accel"])
