"""The summary statistics of one estimator as running accumulators, fed chunk by chunk.

:class:`RunningSummary` takes the error series of each chunk of a run (``metrics.error_series`` of
the chunk's Result against the truth at its epochs) and keeps only sums, maxima, counts and the last
rows: the RMS / max per axis, the RMS of error over sigma, the NEES at the update epochs, the final
bias error and the drift in each GNSS outage window. :meth:`RunningSummary.summary` gives the same
dict as :func:`insgps_cli.metrics.summarize` over the whole run (which is this class fed once), to
rounding: sums of chunks are added in another order than one pass's.
"""

from __future__ import annotations

import numpy as np

from . import chisq
from . import metrics as M

_AXES = (("position_m", "pos", "NED", 1.0), ("velocity_mps", "vel", "NED", 1.0),
         ("attitude_deg", "att", ("roll", "pitch", "yaw"), float(np.degrees(1.0))))
_RATIOS = (("position", "pos", "sigma_pos"), ("velocity", "vel", "sigma_vel"), ("attitude", "att", "sigma_att"),
           ("bias_accel", "bias_accel", "sigma_bias_accel"), ("bias_gyro", "bias_gyro", "sigma_bias_gyro"))


def _merge_moments(acc, new):
    """acc (k, 3) += new (k, 3) as (sum, max, count)."""
    acc[:, 0] += new[:, 0]
    acc[:, 1] = np.maximum(acc[:, 1], new[:, 1])
    acc[:, 2] += new[:, 2]


class RunningSummary:
    """The statistics of one estimator, accumulated over the chunks of its run."""

    def __init__(self, name: str, windows=(), jit: bool | None = None):
        self.name = name
        self.K = M._kernels(jit)       # compiled, or the same passes as plain Python (jit False)
        self.epochs = 0
        self.t_first = self.t_last = None
        self.errors = None        # {group: (k, 3) moments}
        self.ratios = {}          # {group: (k, 2) sum of r^2, count}
        self.final_bias = None
        self.final_imu = None     # the 21/27-state filters' last scale-factor / misalignment estimates
        self.nees = None          # {block: sum}, count, inside-single-band count
        self.windows = list(windows)
        self.win = [None] * len(self.windows)
        self.has_es = False

    # -- feeding ----------------------------------------------------------------------------
    def add_epochs(self, t) -> None:
        """The epochs of a chunk of the run (counted whether or not a truth covers them)."""
        if not len(t):
            return
        self.epochs += len(t)
        if self.t_first is None:
            self.t_first = float(t[0])
        self.t_last = float(t[-1])

    def add(self, res_chunk, es) -> None:
        """One chunk: its Result (epochs) and its error series against truth (None: no truth)."""
        self.add_epochs(res_chunk.t)
        x = (getattr(res_chunk, "extra", None) or {}).get("imu_errors")
        if x is not None and len(res_chunk.t):
            self.final_imu = _final_imu(x[-1], None if res_chunk.sigma is None else res_chunk.sigma[-1],
                                        None if es is None or es.imu_errors is None or not len(es.t)
                                        else es.imu_errors[-1])
        if es is None:
            return
        self.has_es = True
        self._add_errors(es)
        if es.sigma_pos is not None:
            self._add_ratios(es)
        if es.bias_accel is not None and len(es.t):
            self.final_bias = {
                "accel_mps2": es.bias_accel[-1].tolist(), "gyro_degph": np.degrees(es.bias_gyro[-1] * 3600).tolist(),
                "accel_sigma_mps2": None if es.sigma_bias_accel is None else es.sigma_bias_accel[-1].tolist(),
                "gyro_sigma_degph": None if es.sigma_bias_gyro is None else
                np.degrees(es.sigma_bias_gyro[-1] * 3600).tolist()}
        if es.nees is not None and len(es.nees):
            # the series at the update epochs is kept (one value per fix): the band of its time mean
            # needs its autocorrelation (metrics.time_mean_band)
            if self.nees is None:
                self.nees = {"bounds": es.nees_bounds, "blocks": {k: [] for k in es.nees_blocks},
                             "dof": int(getattr(es, "nees_dof", 15))}
            for k, v in es.nees_blocks.items():
                self.nees["blocks"][k].append(np.asarray(v, dtype=float))
        if self.windows:
            self.add_window_errors(es.t, es.pos, es.att)

    def _add_errors(self, es):
        K = self.K
        if self.errors is None:
            self.errors = {key: np.zeros((3, 3)) for key, *_ in _AXES}
            self.errors["norms"] = np.zeros((2, 3))
        for key, attr, _names, scale in _AXES:
            arr = getattr(es, attr)
            new = np.zeros((arr.shape[1], 3))
            K.abs_stats(arr, float(scale), new)
            _merge_moments(self.errors[key], new)
        new = np.zeros((2, 3))
        K.norm_stats(es.pos, new)
        _merge_moments(self.errors["norms"], new)

    def _add_ratios(self, es):
        K = self.K
        for key, ea, sa in _RATIOS:
            e, s = getattr(es, ea), getattr(es, sa)
            if e is None or s is None:
                continue
            if e.shape != s.shape or e.ndim != 2:
                raise ValueError(f"{key}: errors {e.shape} and sigmas {s.shape} differ")
            new = np.zeros((e.shape[1], 2))
            K.ratio_stats(e, s, new)
            if key in self.ratios:
                self.ratios[key] += new
            else:
                self.ratios[key] = new

    def add_window_errors(self, t, pos, att=None) -> None:
        """Errors of a chunk's epochs (t, NED position error, roll/pitch/yaw error or None) into the
        outage windows' maxima (metrics.window_drift, merged over the chunks)."""
        if not len(t):
            return
        for i, w in enumerate(self.windows):
            if w[1] <= t[0] or w[0] > t[-1]:
                continue
            rows = M.window_drift(t, pos, [w], att, t_end=np.inf)
            if not rows:
                continue
            r = rows[0]
            old = self.win[i]
            if old is None:
                self.win[i] = r
                continue
            old["epochs"] += r["epochs"]
            for k in ("max_north", "max_east", "max_horizontal", "max_height", "max_3d"):
                old[k] = max(old[k], r[k])
            old["final_horizontal"] = r["final_horizontal"]
            for k in ("max_roll", "max_pitch", "max_yaw"):
                if k in r:
                    a, b = old.get(k), r[k]
                    old[k] = b if a is None else (a if b is None else max(a, b))

    # -- result -----------------------------------------------------------------------------
    def outages(self) -> dict:
        """metrics.outage_drift's dict against the truth: a window that reaches the run's last epoch
        was cut short by the end of the log (metrics.window_drift)."""
        rows = [dict(r, cut_short=bool(r["end"] >= self.t_last - 1e-9)) for r in self.win if r is not None]
        return {"windows": rows, "kfgins_table2": M.kfgins_table2(rows)}

    def summary(self, meta: dict, innovations=None) -> dict:
        """metrics.summarize's dict: ``meta`` the run's (init, position_estimated, fixes_available,
        reanchors), ``innovations`` its GPS innovations (None: no GPS updates)."""
        out = {"estimator": self.name, "epochs": int(self.epochs),
               "duration_s": float(self.t_last - self.t_first) if self.epochs else float("nan"),
               "init": meta.get("init"), "init_note": meta.get("init_note")}
        if meta.get("position_estimated") is False:
            out["position_estimated"] = False
            out["note"] = (f"position is not estimated ({meta.get('position_source', 'taken from the GPS')}): its "
                           "errors below are those of that source")
        if self.has_es and self.errors is not None:
            comp = {}
            for key, _attr, names, _scale in _AXES:
                comp[key] = {n: M._moments(self.errors[key][i]) for i, n in enumerate(names)}
            comp["position_m"]["horizontal"] = M._moments(self.errors["norms"][0])
            comp["position_m"]["3d"] = M._moments(self.errors["norms"][1])
            out["errors"] = comp
            if self.ratios:
                z = {}
                for key, *_ in _RATIOS:
                    if key in self.ratios:
                        acc = self.ratios[key]
                        with np.errstate(all="ignore"):
                            z[key] = np.sqrt(acc[:, 0] / acc[:, 1]).round(4).tolist()
                out["rms_error_over_sigma"] = z
            if self.final_bias is not None:
                out["final_bias_error"] = self.final_bias
            if self.nees is not None:
                blocks = {k: np.concatenate(v) for k, v in self.nees["blocks"].items()}
                nees = blocks["total"]
                lo, hi, ne = M.time_mean_band(nees, self.nees["dof"])
                mean = float(np.mean(nees))
                b0, b1 = self.nees["bounds"]
                out["nees"] = {"dof": self.nees["dof"], "mean": mean, "band_time_mean": (lo, hi), "effective_samples": round(ne, 1),
                               "inside": bool(lo <= mean <= hi), "epochs": int(len(nees)),
                               "fraction_in_single_epoch_band": float(np.mean((nees >= b0) & (nees <= b1))),
                               "blocks_mean": {k: float(np.mean(v)) for k, v in blocks.items()}}
        if self.final_imu is not None:
            out["imu_errors"] = self.final_imu
        if innovations is not None:
            out.update(gps_summary(innovations, meta))
        return out


def _final_imu(x, sig, err) -> dict:
    """The last scale-factor / misalignment estimates of a 21/27-state filter in display units
    (error_model.IMU_STATE_LABELS: ppm, mrad): {group/axis: {estimate, sigma, error (vs truth, when
    known), unit}}."""
    from .estimators.error_model import IMU_STATE_LABELS

    out = {}
    for j, (group, ax, unit, f) in enumerate(IMU_STATE_LABELS[:len(x)]):
        out[f"{group}/{ax}"] = {"estimate": float(x[j] * f), "unit": unit,
                                "sigma": None if sig is None or len(sig) <= 15 + j else float(sig[15 + j] * f),
                                "error": None if err is None else float(err[j] * f)}
    return out


#: the innovation components (Innovations.nu's columns) as the summary names them
INNOVATION_COMPONENTS = ("pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d")


def innovation_whiteness(inn, passed, p: float = 0.95, min_pairs: int = 20) -> dict | None:
    """The whiteness test of a run's GNSS innovations (Bar-Shalom, Li & Kirubarajan 2001, §5.4.2):
    the lag-1 sample autocorrelation of each normalised component z = nu / sqrt(S_ii) over the pairs
    of consecutive fixes that are both inside the gate (a pair across an outage, a rejected fix or a
    gap longer than 1.5 times the median fix interval is left out),
    rho = sum z_k z_k+1 / sqrt(sum z_k^2 sum z_k+1^2). A consistent filter's innovations are white, so
    under that hypothesis rho ~ N(0, 1/n) for n pairs; the test is two-sided at family-wise level
    1 - p over the components present (Bonferroni), ``white`` when every |rho| is inside its bound.
    Also the band of the mean NIS that allows for the NIS series' own correlation: the chi-square
    band of n_eff independent fixes, n_eff by Geyer's estimator (metrics.effective_sample_size)
    about the run's own mean: the mean of correlated fixes carries the information of fewer of them.
    About the dof instead (as metrics.time_mean_band for the NEES), a mean far from the dof would
    itself look like correlation and widen the band (the drive's drift-tuned run, mean NIS 2.6:
    n_eff 2, band [2.3, 11.3]; about its own mean n_eff 250, band [5.6, 6.4]). On the drive with the
    hand tuning (lag-1 autocorrelation 0.99, n_eff 99 of 1527 fixes, band [5.3, 6.7]) the spread of
    the mean NIS over six placements of the outages (sd 0.44, issue 20's notes) says n_eff ~ 60:
    the same order, where the white band [5.83, 6.17] is five times too narrow. None with fewer than ``min_pairs``
    pairs on every component."""
    idx = np.flatnonzero(passed)
    if len(idx) < min_pairs + 1:
        return None
    t = np.asarray(inn.t, dtype=float)
    step = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    a, b = idx[:-1], idx[1:]
    ok = (b == a + 1) & (t[b] - t[a] <= 1.5 * step)
    a, b = a[ok], b[ok]
    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.asarray(inn.nu, dtype=float) / np.sqrt(np.asarray(inn.s_diag, dtype=float))
    rho, pairs = {}, {}
    for c, name in enumerate(INNOVATION_COMPONENTS[:z.shape[1]]):
        za, zb = z[a, c], z[b, c]
        v = np.isfinite(za) & np.isfinite(zb)
        n = int(v.sum())
        if n < min_pairs:
            continue
        za, zb = za[v], zb[v]
        den = float(np.sqrt(np.dot(za, za) * np.dot(zb, zb)))
        if den > 0:
            rho[name], pairs[name] = float(np.dot(za, zb) / den), n
    if not rho:
        return None
    zq = float(np.sqrt(chisq.ppf(p ** (1.0 / len(rho)), 1)))      # two-sided N(0,1) quantile, per component
    bound = {k: zq / np.sqrt(n) for k, n in pairs.items()}
    white = all(abs(rho[k]) <= bound[k] for k in rho)
    nis = np.asarray(inn.nis, dtype=float)[passed]
    dof = float(np.mean(np.asarray(inn.dof, dtype=float)[passed]))
    ne = M.effective_sample_size(nis)          # about the run's own mean (see the docstring)
    lo, hi = M.chi2_band(dof, ne, p)
    mean = float(np.mean(nis))
    return {"lag1": rho, "bound": {k: float(v) for k, v in bound.items()}, "pairs": pairs, "white": bool(white),
            "nis_effective_fixes": float(ne), "band_correlated": (lo, hi), "inside_correlated": bool(lo <= mean <= hi)}


def gps_summary(inn, meta: dict) -> dict:
    """The "gps" and "nis" blocks of the summary from a run's innovations."""
    from .health import final_rejected_run

    out = {}
    considered = ~np.isnan(inn.nis)
    re = inn.reanchor if inn.reanchor is not None else np.zeros(len(inn.t), dtype=np.int64)
    passed = considered & inn.accepted & (re == 0)      # inside the gate: what the NIS test is about
    outside = considered & ~passed                      # rejected, or used only by re-anchoring
    events = meta.get("reanchors") or []
    out["gps"] = {"available": int(meta.get("fixes_available", len(inn.t))),
                  "used": int(inn.accepted.sum()), "rejected": int((considered & ~inn.accepted).sum()),
                  "reanchored": int((re > 0).sum()), "jumps": int(sum(e["kind"] == "jump" for e in events)),
                  "reanchors": events, "final_rejected": final_rejected_run(inn)}
    k = int(passed.sum())
    if k:
        dof = float(np.mean(inn.dof[passed]))
        mean_nis = float(np.mean(inn.nis[passed]))
        band = (float(chisq.ppf(0.025, dof * k) / k), float(chisq.ppf(0.975, dof * k) / k))
        out["nis"] = {"mean": mean_nis, "dof": dof, "fixes": k, "band_time_mean": band,
                      "inside": bool(band[0] <= mean_nis <= band[1]),
                      "excluded": int(outside.sum()),
                      "excluded_mean": float(np.mean(inn.nis[outside])) if outside.any() else None}
        w = innovation_whiteness(inn, passed)
        if w is not None:
            out["nis"]["whiteness"] = w
    return out
