"""Estimator registry: ``names()``, ``get(name)``, ``describe()``."""

from __future__ import annotations

from .base import Result, describe, get, names, register  # noqa: F401


def _ekf(mode):
    def run(log, cfg, init, name, progress=None):
        from .ekf import run_filter

        return run_filter(log, cfg, init, mode, name, progress=progress)

    return run


register("ins", _ekf("none"), "free strapdown navigation (algorithm B), covariance propagated, no aiding")
register("ekf-closed", _ekf("closed"), "15-state error-state EKF, closed loop (errors fed back after each fix)")
register("ekf-open", _ekf("open"), "15-state error-state EKF, open loop (INS uncorrected, output = INS - dx)")
