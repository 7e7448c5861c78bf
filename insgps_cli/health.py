"""Result checks: whether an estimator's run is meaningful, judged from its own GNSS innovations.

The load-time checks (insgps_cli.validate) judge the input; these judge what an estimator made of
it. An estimator whose chi-square gate rejected most of the fixes it was given (or every fix over
the log's last minute) no longer follows the GNSS: its position, its covariance and every statistic
of its summary describe a solution that has left the data. That is the free-running INS of the open
loop on a MEMS IMU (its linearisation point drifts kilometres away within minutes: SPEC §5.5), or a
filter told a much better IMU than it has. Such a run is reported as an error (exit 3, after every
output is written, so the recording shows what happened) unless ``--accept estimator-diverged``.

Thresholds, from the runs that motivated them (ekf-closed / ekf-open, fixes rejected of those
considered): rtklibexplorer drive 0.5 % / 88 %, walk 13 % / 93 %; generated consumer car 0 % / 75 %;
thesis circle 0 % / 92 %; tactical circle and car 0 % / 0 %.
"""

from __future__ import annotations

import numpy as np

#: id -> (stream, what it finds); accepted by --accept like the load-time checks
RESULT_CHECKS = {
    "estimator-diverged": ("result", "an estimator's chi-square gate rejected most of the GNSS fixes (or all of "
                                     "the last minute's): its solution does not follow them"),
}

#: more than this fraction of the fixes considered rejected: diverged
MAX_REJECTED_FRACTION = 0.5
#: ... or a final run of rejected fixes this long [s] (and of at least MIN_REJECTED fixes)
MAX_FINAL_REJECTED_S = 60.0
#: never judged on fewer rejected fixes than this
MIN_REJECTED = 10


def final_rejected_run(inn) -> dict | None:
    """The run of consecutive rejected fixes that ends the log ({"fixes", "from_t", "to_t"}), or None
    when the last fix considered was used. Fixes without a NIS (not considered) are skipped."""
    considered = ~np.isnan(inn.nis)
    t = np.asarray(inn.t)[considered]
    acc = np.asarray(inn.accepted)[considered]
    if not len(t) or acc[-1]:
        return None
    used = np.flatnonzero(acc)
    k = int(used[-1]) + 1 if len(used) else 0
    return {"fixes": int(len(t) - k), "from_t": float(t[k]), "to_t": float(t[-1])}


def diverged(summary: dict) -> str | None:
    """The message of the estimator-diverged check for one estimator's summary, None when it passes
    (or has no GNSS updates: ins)."""
    g = summary.get("gps")
    if not g:
        return None
    rejected, used = int(g.get("rejected", 0)), int(g.get("used", 0))
    n = rejected + used
    if rejected < MIN_REJECTED or n == 0:
        return None
    name = summary.get("estimator", "?")
    nis = summary.get("nis") or {}
    mean_out = nis.get("excluded_mean")
    tail = g.get("final_rejected") or {}
    frac = rejected / n
    long_tail = (tail.get("fixes", 0) >= MIN_REJECTED
                 and tail.get("to_t", 0.0) - tail.get("from_t", 0.0) >= MAX_FINAL_REJECTED_S)
    if frac <= MAX_REJECTED_FRACTION and not long_tail:
        return None
    what = (f"{rejected} of {n} GPS fixes ({100 * frac:.0f} %) rejected by the χ² gate"
            + (f" (mean NIS of the fixes outside the gate {mean_out:.4g})" if mean_out is not None else ""))
    if long_tail:
        what += (f", every fix from t={tail['from_t']:.1f} s to the last one at t={tail['to_t']:.1f} s among them"
                 if frac > MAX_REJECTED_FRACTION else
                 f": every fix from t={tail['from_t']:.1f} s to the last one at t={tail['to_t']:.1f} s")
    hint = ("the open loop is linearised about the free-running INS, which drifts too far with this IMU, SPEC §5.5: "
            "use ekf-closed" if name.split(".pass")[0] == "ekf-open" else
            "check the IMU noise tuning ([imu] of --config) against the sensor, and the GNSS sigmas")
    return (f"{name} diverged: {what}; its solution does not follow the GNSS and its figures are not meaningful "
            f"({hint})")


def check_results(summaries: list, accept, warn) -> list[str]:
    """The estimator-diverged check over a replay's summaries: each accepted finding handed to ``warn``;
    returns the messages of the others (the replay's caller raises the first: :func:`raise_diverged`)."""
    found = [m for m in (diverged(s) for s in summaries) if m]
    if "estimator-diverged" in (accept or ()):
        for m in found:
            warn(f"{m} (accepted with --accept estimator-diverged)")
        return []
    return found


def raise_diverged(path, messages: list[str], warn) -> None:
    """After every output of the replay is written: the other diverged estimators as warnings, the
    first as the error (LogError: exit 3), with the check id to accept it."""
    if not messages:
        return
    from .errors import LogError

    for m in messages[1:]:
        warn(f"{path}: {m}")
    raise LogError(path, None, f"{messages[0]} [check estimator-diverged; to exit 0 anyway: --accept "
                               "estimator-diverged]")
