"""Benchmark: per-sample kernel throughput (IMU samples/s) of the closed-loop EKF and of the observer
`ogg`, in process (no MCAP, no recording): the log is generated with insgps_cli.sim.generate (tactical
circle, realistic GPS, thesis magnetometer) and each estimator is called through the registry after
one warm-up call (JIT compiled and loaded).

(a) ekf-closed on the long log with the covariance at the IMU rate and with [filter] covariance_step
    0.1 s and 1 s; the plain Python loop (INSGPS_NO_JIT path, jit=False) on a short log of the same
    kind, next to the compiled one on that short log (the ratio is measured in this run);
(b) the same for ogg (default [ogg] config: paper, unit), plain vs compiled;
(c) the machine: core count and load average at start; and the cold compile time of each kernel
    (a fresh process with an empty NUMBA_CACHE_DIR) next to a warm-cache start.

Usage: python bench/bench_kernel.py [DURATION_S=3600] [IMU_RATE_HZ=200] [PLAIN_S=60]
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import tempfile
import time

_COLD = """
import dataclasses, time
t0 = time.perf_counter()
from insgps_cli import config
from insgps_cli.estimators import get
from insgps_cli.estimators.init import initial_state
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate, physical_tuning
from insgps_cli.sim.trajectory import scenario
log = generate(scenario("circle", duration=2.0), imu_rate=50, imu_spec=sensors.get_preset("tactical"),
               preset_name="tactical", gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
               mag_spec=dataclasses.replace(gnss.get_mag_preset("thesis"), rate=50.0), seed=0)
cfg = config.to_si(config.resolve(None, {}, None, physical_tuning(log.meta, log.imu))[0])
init = initial_state(log, cfg, None)
t1 = time.perf_counter()
r = get(NAME)(log, cfg, init, NAME)
assert r.meta["kernel"] == "numba", r.meta["kernel"]
print(time.perf_counter() - t1)
"""


def _first_call_s(name, cache_dir):
    env = {**os.environ, "NUMBA_CACHE_DIR": cache_dir}
    env.pop("INSGPS_NO_JIT", None)
    p = subprocess.run([sys.executable, "-c", _COLD.replace("NAME", repr(name))], capture_output=True, text=True,
                       env=env)
    if p.returncode:
        sys.exit(f"cold-compile probe for {name} failed:\n{p.stderr}")
    return float(p.stdout.split()[-1])


def _make_log(dur, rate):
    from insgps_cli.sim import gnss, sensors
    from insgps_cli.sim.generate import generate
    from insgps_cli.sim.trajectory import scenario

    mag = dataclasses.replace(gnss.get_mag_preset("thesis"), rate=min(rate, 100.0))
    return generate(scenario("circle", duration=dur), imu_rate=rate, imu_spec=sensors.get_preset("tactical"),
                    preset_name="tactical", gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                    mag_spec=mag, seed=1)


def _cfg(log, cov_step=0.0):
    from insgps_cli import config
    from insgps_cli.estimators.init import initial_state
    from insgps_cli.sim.generate import physical_tuning

    user = {"filter": {"covariance_step": cov_step}} if cov_step else {}
    doc, _ = config.resolve(None, user, None, physical_tuning(log.meta, log.imu))
    cfg = config.to_si(doc)
    return cfg, initial_state(log, cfg, None)


class _LoopTimer:
    """Wraps a kernel module's run_chunk (looked up at call time by the estimators) to add up the time
    spent inside the compiled loop, apart from the estimator's numpy set-up and result assembly."""

    def __init__(self, module):
        self.module, self.inner, self.total = module, module.run_chunk, 0.0

        def run_chunk(*a):
            t0 = time.perf_counter()
            out = self.inner(*a)
            self.total += time.perf_counter() - t0
            return out

        module.run_chunk = run_chunk

    def reset(self):
        self.total = 0.0


def _time(fn, repeat=1):
    best = float("inf")
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main():
    dur = float(sys.argv[1]) if len(sys.argv) > 1 else 3600.0
    rate = float(sys.argv[2]) if len(sys.argv) > 2 else 200.0
    plain_s = float(sys.argv[3]) if len(sys.argv) > 3 else 60.0
    la = os.getloadavg()
    print(f"machine: {os.cpu_count()} cores, load average at start {la[0]:.2f} {la[1]:.2f} {la[2]:.2f} "
          f"(1/5/15 min); python {sys.version.split()[0]}")
    try:
        import numba
        print(f"numba {numba.__version__}")
    except ImportError:
        sys.exit("numba is not installed: nothing to compare (the plain loop is the only path)")
    os.environ.pop("INSGPS_NO_JIT", None)

    from insgps_cli.estimators import _ekf_kernel, _ogg_kernel, get
    from insgps_cli.estimators.ekf import run_filter
    from insgps_cli.estimators.ogg import run_ogg

    # (c) cold compile vs warm-cache first call, each in a fresh process
    with tempfile.TemporaryDirectory() as cache:
        for name in ("ekf-closed", "ogg"):
            cold = _first_call_s(name, cache)
            warm = _first_call_s(name, cache)
            print(f"{name}: first call in a fresh process (2 s log at 50 Hz): {cold:.2f} s with an empty JIT "
                  f"cache (compile), {warm:.2f} s with the cache filled")

    t0 = time.perf_counter()
    log = _make_log(dur, rate)
    short = _make_log(plain_s, rate)
    n_long, n_short = len(log.imu.t), len(short.imu.t)
    print(f"logs: circle {dur:g} s and {plain_s:g} s at {rate:g} Hz ({n_long} and {n_short} IMU samples), "
          f"tactical, generated in {time.perf_counter() - t0:.1f} s")

    def rate_s(n, s):
        return f"{n / s / 1e3:8.0f} k samples/s ({s:7.2f} s)"

    # (a) ekf-closed
    ekf_loop, ogg_loop = _LoopTimer(_ekf_kernel), _LoopTimer(_ogg_kernel)
    ekf = get("ekf-closed")
    print("\n(a) ekf-closed, compiled kernel, through estimators.get('ekf-closed'), after one warm-up call")
    for step in (0.0, 0.1, 1.0):
        cfg, init = _cfg(log, step)
        ekf(short, *_cfg(short, step), "ekf-closed")           # warm-up (compile / load)
        ekf_loop.reset()
        s, r = _time(lambda: ekf(log, cfg, init, "ekf-closed"))
        assert r.meta["kernel"] == "numba"
        label = "covariance at the IMU rate" if not step else f"covariance_step {step:g} s"
        print(f"  {dur:g} s log, {label:26s}: {rate_s(n_long, s)}; inside the compiled loop "
              f"{rate_s(n_long, ekf_loop.total)}")
    print(f"  plain (jit=False) vs compiled on the {plain_s:g} s log:")
    for step in (0.0, 0.1, 1.0):
        cfg, init = _cfg(short, step)
        sp, rp = _time(lambda: run_filter(short, cfg, init, "closed", "x", jit=False))
        sc, rc = _time(lambda: run_filter(short, cfg, init, "closed", "x", jit=True), repeat=3)
        assert rp.meta["kernel"] == "python" and rc.meta["kernel"] == "numba"
        label = "IMU rate" if not step else f"step {step:g} s"
        print(f"    {label:10s} plain {rate_s(n_short, sp)}, compiled {rate_s(n_short, sc)}: x{sp / sc:.0f}")

    # (b) ogg
    ogg = get("ogg")
    print("\n(b) ogg (default [ogg]: paper, unit), compiled kernel, through estimators.get('ogg'), after one "
          "warm-up call")
    cfg, init = _cfg(log)
    ogg(short, *_cfg(short), "ogg")
    ogg_loop.reset()
    s, r = _time(lambda: ogg(log, cfg, init, "ogg"))
    assert r.meta["kernel"] == "numba"
    print(f"  {dur:g} s log: {rate_s(n_long, s)}; inside the compiled loop {rate_s(n_long, ogg_loop.total)}; "
          f"sub-stepped epochs {r.meta['substepped_epochs']}, "
          f"max sub-steps {r.meta['max_substeps']}")
    cfg, init = _cfg(short)
    sp, rp = _time(lambda: run_ogg(short, cfg, init, "ogg", jit=False))
    sc, rc = _time(lambda: run_ogg(short, cfg, init, "ogg", jit=True), repeat=3)
    assert rp.meta["kernel"] == "python" and rc.meta["kernel"] == "numba"
    print(f"  plain vs compiled on the {plain_s:g} s log: plain {rate_s(n_short, sp)}, compiled "
          f"{rate_s(n_short, sc)}: x{sp / sc:.0f}")
    la = os.getloadavg()
    print(f"\nload average at the end {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}")


if __name__ == "__main__":
    main()
