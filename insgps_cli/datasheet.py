"""An IMU data sheet -> the filter's [imu] tuning keys (``insgps datasheet``; formats/sensors.md).

A data sheet gives, per sensor: the white noise (ARW / VRW), the in-run bias instability (the
floor of the Allan deviation, at some averaging time), the turn-on (run-to-run) bias, the
scale-factor error and the misalignment. The filter has a 15-state model (white noise, a bias
state per axis): the conversion is the one the ``physical`` preset applies to the sensor model of a
generated log (:func:`insgps_cli.sim.generate.physical_tuning`), after the bias instability is
turned into the first-order Gauss–Markov process whose Allan deviation peaks at the quoted
floor, at the quoted averaging time:

* a Gauss–Markov bias of steady-state σ and correlation time Tc has the Allan variance
  σ_A²(τ) = σ² (2 Tc/τ) [1 − (Tc / 2τ)(3 − 4 e^(−τ/Tc) + e^(−2τ/Tc))], whose maximum is
  ``GM_PEAK_RATIO`` σ = 0.6174 σ at τ = ``GM_PEAK_X`` Tc = 1.893 Tc: σ = BI / 0.6174,
  Tc = τ_BI / 1.893 (a number that is already a Gauss–Markov σ, as KF-GINS's ``gbstd``,
  is taken as it is with ``sigma=True`` and its own Tc);
* the filter carries that GM as a random walk of PSD 2σ²/Tc (exact for t << Tc; see
  physical_tuning for why), added to the data sheet's rate / acceleration random walk;
* scale factor s and misalignment m act on a 15-state filter as extra bias s·|x|, m·|x| at the
  expected RMS rate / specific force |x|: added (root-sum-square) to the turn-on bias, which
  gives the bias P0.
"""

from __future__ import annotations

import math
from functools import lru_cache

from . import units
from .errors import ConfigError

#: data sheet keys per sensor: key -> (unit of a bare number, meaning)
SHEET_KEYS = {
    "gyro": {
        "arw": ("deg/sqrt(h)", "angle random walk"),
        "bias_instability": ("deg/h", "in-run bias instability (Allan deviation floor)"),
        "bias_instability_tau": ("s", "averaging time of the Allan deviation floor"),
        "bias_tau": ("s", "Gauss-Markov correlation time Tc (instead of bias_instability_tau)"),
        "rrw": ("deg/h/sqrt(h)", "rate random walk"),
        "turn_on_bias": ("deg/h", "turn-on (run-to-run) bias, 1 sigma"),
        "scale_factor": ("ppm", "scale-factor error, 1 sigma"),
        "misalignment": ("mrad", "axis misalignment, 1 sigma"),
    },
    "accel": {
        "vrw": ("m/s/sqrt(h)", "velocity random walk"),
        "bias_instability": ("mg", "in-run bias instability (Allan deviation floor)"),
        "bias_instability_tau": ("s", "averaging time of the Allan deviation floor"),
        "bias_tau": ("s", "Gauss-Markov correlation time Tc (instead of bias_instability_tau)"),
        "bias_random_walk": ("m/s/h/sqrt(h)", "acceleration random walk"),
        "turn_on_bias": ("mg", "turn-on (run-to-run) bias, 1 sigma"),
        "scale_factor": ("ppm", "scale-factor error, 1 sigma"),
        "misalignment": ("mrad", "axis misalignment, 1 sigma"),
    },
}
#: correlation time when the sheet gives neither bias_instability_tau nor bias_tau [s] (our presets')
DEFAULT_TC = 3600.0
#: expected RMS rate [rad/s] and specific force [m/s^2] for the scale-factor terms (physical_tuning's)
DEFAULT_RMS_RATE = 0.1
DEFAULT_RMS_FORCE = 9.80665


def gm_allan_variance(tau, sigma, tc):
    """Allan variance of a first-order Gauss–Markov process of steady-state σ, correlation time Tc."""
    x = tau / tc
    return sigma ** 2 * (2.0 / x) * (1.0 - (3.0 - 4.0 * math.exp(-x) + math.exp(-2.0 * x)) / (2.0 * x))


@lru_cache(maxsize=1)
def gm_peak() -> tuple[float, float]:
    """(τ/Tc at the maximum of a GM's Allan deviation, that maximum / σ): (1.893, 0.6174)."""
    from scipy.optimize import minimize_scalar

    r = minimize_scalar(lambda x: -gm_allan_variance(x, 1.0, 1.0), bounds=(0.5, 5.0), method="bounded",
                        options={"xatol": 1e-10})
    return float(r.x), math.sqrt(gm_allan_variance(r.x, 1.0, 1.0))


def _value(path, where, v, unit):
    """A number (in ``unit``) or "VALUE UNIT" -> float in ``unit``; 3 values allowed (per axis)."""
    if isinstance(v, list):
        if len(v) != 3:
            raise ConfigError(path, where, f"must be a number or 3 numbers, not {len(v)} values")
        return [_value(path, where, x, unit) for x in v]
    if isinstance(v, str):
        try:
            v = units.convert(v, unit)
        except units.UnitError as e:
            raise ConfigError(path, where, f"{e} (the key's unit: {unit or 'none'})") from None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
        raise ConfigError(path, where, f"must be a number or a value with its unit, not {v!r}")
    if v < 0:
        raise ConfigError(path, where, f"must not be negative ({v!r})")
    return float(v)


def read_sheet(doc: dict, path=None) -> dict:
    """Check a data sheet table {gyro: {...}, accel: {...}} (also under [imu]) and convert its values
    to the units of SHEET_KEYS. Errors name the key."""
    if "imu" in doc and isinstance(doc["imu"], dict):
        doc = doc["imu"]
    out = {"gyro": {}, "accel": {}}
    for sec, tab in doc.items():
        if sec not in SHEET_KEYS:
            raise ConfigError(path, sec, f"unknown data sheet table (known: {', '.join(SHEET_KEYS)})")
        if not isinstance(tab, dict):
            raise ConfigError(path, sec, "must be a table")
        for key, v in tab.items():
            if key not in SHEET_KEYS[sec]:
                raise ConfigError(path, f"{sec}.{key}", f"unknown key (known in [{sec}]: {', '.join(SHEET_KEYS[sec])})")
            out[sec][key] = _value(path, f"{sec}.{key}", v, SHEET_KEYS[sec][key][0])
    for sec, tab in out.items():
        if "bias_instability_tau" in tab and "bias_tau" in tab:
            raise ConfigError(path, f"{sec}.bias_tau", "give bias_instability_tau or bias_tau, not both")
        for k in ("bias_instability_tau", "bias_tau"):
            if k in tab and not all(x > 0 for x in (tab[k] if isinstance(tab[k], list) else [tab[k]])):
                raise ConfigError(path, f"{sec}.{k}", "must be positive")
    return out


def _each(v, fn):
    return [fn(x) for x in v] if isinstance(v, list) else fn(v)


def sheet_to_spec(sheet: dict, sigma: bool = False) -> tuple[dict, list[str]]:
    """(the sensor-model dict physical_tuning reads, the conversion notes). ``sigma``: the bias
    instabilities are already Gauss–Markov σ (not an Allan deviation floor)."""
    x_peak, ratio = gm_peak()
    spec, notes = {}, []
    for sec in ("gyro", "accel"):
        t = sheet.get(sec, {})
        wn = "arw" if sec == "gyro" else "vrw"
        spec[f"{sec}_{wn}"] = t.get(wn, 0.0)
        spec[f"{sec}_{'rrw' if sec == 'gyro' else 'bias_random_walk'}"] = t.get("rrw" if sec == "gyro" else
                                                                               "bias_random_walk", 0.0)
        for k in ("turn_on_bias", "scale_factor", "misalignment"):
            spec[f"{sec}_{k}"] = t.get(k, 0.0)
        bi = t.get("bias_instability", 0.0)
        if "bias_tau" in t:
            tc = t["bias_tau"]
        elif "bias_instability_tau" in t:
            tc = _each(t["bias_instability_tau"], lambda a: a / x_peak)
        else:
            tc = DEFAULT_TC
        if not sigma and bi:
            g = lambda v: _each(v, lambda a: float(f"{a:.6g}"))  # noqa: E731
            notes.append(f"{sec}: bias instability {g(bi)} (Allan deviation floor) -> Gauss-Markov sigma "
                         f"{g(_each(bi, lambda b: b / ratio))} = BI / {ratio:.4f}, Tc {g(tc)} s"
                         + (f" = {g(t['bias_instability_tau'])} s / {x_peak:.4f}" if "bias_instability_tau" in t
                            and "bias_tau" not in t else ""))
            bi = _each(bi, lambda b: b / ratio)
        spec[f"{sec}_bias_instability"] = bi
        spec[f"{sec}_bias_tau"] = tc
    return spec, notes


def datasheet_tuning(sheet: dict, *, sigma: bool = False, rms_rate: float = DEFAULT_RMS_RATE,
                     rms_force: float = DEFAULT_RMS_FORCE) -> tuple[dict, list[str]]:
    """({"imu": the filter's [imu] table in its keys' units}, conversion notes) of a checked sheet."""
    from .sim.generate import physical_tuning

    spec, notes = sheet_to_spec(sheet, sigma)
    tab = physical_tuning({"imu_error_spec": spec}, None, f_rms=rms_force, w_rms=rms_rate)
    return {"imu": tab["imu"]}, notes
