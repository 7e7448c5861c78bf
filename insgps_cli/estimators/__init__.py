"""Estimator registry: ``names()``, ``get(name)``, ``describe()``."""

from __future__ import annotations

from .base import Result, describe, get, names, register

__all__ = ["Result", "describe", "get", "names", "register"]


def _ekf(mode):
    def run(log, cfg, init, name, progress=None):
        from .ekf import run_filter

        return run_filter(log, cfg, init, mode, name, progress=progress)

    return run


register("ins", _ekf("none"), "free strapdown navigation (no aiding), with its covariance propagated so the ±3σ envelopes show the drift")
register("ekf-closed", _ekf("closed"), "15-state error-state EKF, closed loop (errors fed back after each fix)")
register("ekf-open", _ekf("open"), "15-state error-state EKF, open loop (INS uncorrected, output = INS - dx)")


def _rts(log, cfg, init, name, progress=None):
    from .rts import run_rts

    return run_rts(log, cfg, init, name, progress=progress)


register("ekf-rts", _rts, "Rauch-Tung-Striebel fixed-interval smoother over ekf-closed (a backward pass over what "
         "the forward pass stored): every epoch uses the fixes before and after it; recorded beside its forward pass "
         "(docs/rts.md)")


def _ogg(log, cfg, init, name, progress=None):
    from .ogg import run_ogg

    return run_ogg(log, cfg, init, name, progress=progress)


register("ogg", _ogg, "velocity-aided nonlinear attitude observer of the thesis (ch. IV, corrected: SPEC 6); "
         "attitude only, no bias estimation; needs a magnetometer and GPS velocity; [ogg] earth_model = paper "
         "(default, fidelity to the thesis) or ned (recommended for real use)")
