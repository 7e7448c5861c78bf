"""Aiding measurement models beside the GNSS update (issue 19): the non-holonomic constraint, zero
velocity / zero angular rate at standstill, wheel odometry. One module per model, each registered
here like the estimators (``names()``, ``get(name)``, ``describe()``); ``--aiding nhc,zupt,...`` and
the ``[aiding]`` table of the tuning choose and tune them (formats/config.md).

A model turns the filter's estimate at one epoch (:class:`.base.NavPoint`) and its measurement into
``(z, H, R)``: the innovation "prediction minus measurement" (the GNSS update's convention, SPEC
§5.4), its Jacobian with respect to the error state of SPEC §5.1 (z ~= H dx + noise) and the noise
covariance. :mod:`.update` applies it (gate, Joseph form); :mod:`.runner` schedules the updates in
the filter's loop.
"""

from __future__ import annotations

from .base import AIDING_NAMES, describe, get, names, parse_list, register

__all__ = ["AIDING_NAMES", "describe", "get", "names", "parse_list", "register"]

register("nhc", "insgps_cli.aiding.nhc", "non-holonomic constraint: the vehicle's lateral and vertical velocity "
         "are zero (a car or robot without sideslip), at [aiding] nhc_rate, with the IMU-to-vehicle mounting "
         "rotation [aiding] mounting")
register("zupt", "insgps_cli.aiding.zupt", "zero-velocity update while the IMU (and GNSS speed, when present) "
         "says the vehicle stands still ([aiding] still_* thresholds)")
register("zaru", "insgps_cli.aiding.zupt", "zero angular-rate update while still: the gyros measure the Earth "
         "rate plus their bias")
register("odometer", "insgps_cli.aiding.odometer", "wheel speed (the log's odometer stream) along the vehicle's "
         "forward axis, with a scale-factor estimate")
