"""Benchmark: peak RSS and time of replays restarted after IMU gaps, streamed vs the whole-log path (issue 22).

Generated car logs (consumer IMU, odometer, stops; the ground vehicle --aiding needs) at 200 Hz, MCAP,
from $INSGPS_BENCH_DIR (default a temporary folder; generated there when missing, as
bench_aiding_stream.py does), with IMU holes cut into a copy (every HOLE_EVERY s a HOLE_S s hole, from
HOLE_FIRST s: longer than [filter] max_imu_gap = 1 s, so every estimator restarts after each; the fixes,
odometer and truth go on through them). The copy is a streamed MCAP rewrite (the mcap library: every
record but the /imu/data messages inside a hole, in log-time order; metadata copied), O(1) memory.

Replayed with the recording, per duration, each case twice in the same run: "stream" = this checkout as
the CLI runs it; "whole" = the same checkout with pipeline.STREAM_SMOOTHER = STREAM_AIDING = False (the
whole-log reference path: run_segmented over source.whole() at the last chunk, what main did before).
Cases: ekf-rts; ekf-closed --aiding nhc,zupt,odometer. Prints wall time, peak RSS (the child's
RUSAGE_CHILDREN maxrss), the load average, and the 4 h / 1 h ratios.

Usage: python bench/bench_gaps_stream.py [--cases rts,aided] [--paths stream,whole] [DURATION_S ...]
(default 3600 14400)
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _measure import _WRAP, run_insgps, stream_bench_setup  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HOLE_FIRST, HOLE_EVERY, HOLE_S = 450.0, 900.0, 3.0
CASES = {"rts": ["-e", "ekf-rts"], "aided": ["-e", "ekf-closed", "--aiding", "nhc,zupt,odometer"]}
#: the CLI with the whole-log stages (the reference the tests compare the streamed replay with)
WHOLE = ("import sys; import insgps_cli.pipeline as p; p.STREAM_SMOOTHER = False; p.STREAM_AIDING = False; "
         "from insgps_cli.cli import entry; sys.argv[0] = 'insgps'; entry()")


def run(args, whole):
    if not whole:
        return run_insgps(args, cwd=ROOT)
    p = subprocess.run([sys.executable, "-c", _WRAP, sys.executable, "-c", WHOLE, *args], capture_output=True,
                       text=True, cwd=ROOT)
    rc, wall, peak = p.stdout.split()
    if int(rc):
        sys.exit(f"failed (whole): insgps {' '.join(args)}\n{p.stderr}")
    return float(wall), int(peak) / 1024.0


def holes(t_end):
    out, a = [], HOLE_FIRST
    while a + HOLE_S < t_end - 60.0:
        out.append((a, a + HOLE_S))
        a += HOLE_EVERY
    return out


def cut_holes(src, dst, dur):
    """``src`` without its /imu/data messages whose log time (from the file's first message) is strictly
    inside a hole; everything else (schemas, channels, messages, metadata) copied in log-time order."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    hs = holes(dur)
    tmp = dst + ".part"
    with open(src, "rb") as f, open(tmp, "wb") as g:
        r = make_reader(f)
        s = r.get_summary()
        t0 = s.statistics.message_start_time
        w = Writer(g)
        w.start(profile=r.get_header().profile, library=r.get_header().library)
        sid = {k: w.register_schema(v.name, v.encoding, v.data) for k, v in s.schemas.items()}
        cid = {k: w.register_channel(v.topic, v.message_encoding, sid.get(v.schema_id, 0), v.metadata)
               for k, v in s.channels.items()}
        imu = {k for k, v in s.channels.items() if v.topic == "/imu/data"}
        dropped = 0
        for m in r.iter_metadata():
            w.add_metadata(m.name, m.metadata)
        for a in r.iter_attachments():
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        for _, ch, m in r.iter_messages(log_time_order=True):
            if ch.id in imu:
                x = (m.log_time - t0) * 1e-9
                if any(a < x < b for a, b in hs):
                    dropped += 1
                    continue
            w.add_message(cid[ch.id], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()
    os.replace(tmp, dst)
    return len(hs), dropped


def main():
    args = sys.argv[1:]

    def opt(name, default):
        if name in args:
            i = args.index(name)
            v = args[i + 1]
            del args[i:i + 2]
            return v
        return default

    cases = opt("--cases", "rts,aided").split(",")
    paths = opt("--paths", "stream,whole").split(",")
    durs = [float(x) for x in args] or [3600.0, 14400.0]
    rate = 200.0
    print(f"machine: {os.cpu_count()} cores; logs: car at {rate:g} Hz, consumer, a {HOLE_S:g} s IMU hole every "
          f"{HOLE_EVERY:g} s from {HOLE_FIRST:g} s; with the recording")
    d, out = stream_bench_setup()

    def log_of(dur):
        plain = os.path.join(d, f"car_{int(dur)}s_{int(rate)}hz.mcap")
        if not os.path.exists(plain):
            if shutil.disk_usage(d).free < dur / 3600.0 * 300e6 * 2 + 5e9:
                sys.exit(f"not enough disk in {d} for {dur:g} s")
            w, m = run_insgps(["generate", "car", "--preset", "consumer", "--duration", str(dur), "--imu-rate",
                               str(rate), "-o", plain], cwd=ROOT)
            print(f"generate {dur:g} s: {w:.1f} s, peak RSS {m:.0f} MB")
        gap = os.path.join(d, f"car_{int(dur)}s_{int(rate)}hz_gaps.mcap")
        if not os.path.exists(gap):
            n, dropped = cut_holes(plain, gap, dur)
            print(f"cut {n} IMU holes into {os.path.basename(plain)}: {dropped} IMU samples dropped")
        return gap

    warm = log_of(60.0)             # the JIT cache filled by a short replay of each case first (no hole)
    for c in cases:
        run(["replay", warm, *CASES[c], "-o", os.path.join(out, "w.rrd"), "--force", "--progress", "never"], False)
    rows = {}
    for dur in durs:
        log = log_of(dur)
        for c in cases:
            for path in paths:
                rrd = os.path.join(out, f"{c}-{path}.rrd")
                w, m = run(["replay", log, *CASES[c], "-o", rrd, "--force", "--progress", "never"], path == "whole")
                rows[(c, path, dur)] = (w, m)
                print(f"{c:>5} {path:>6} {dur / 3600:5.2f} h: {w:7.1f} s wall, peak RSS {m:6.0f} MB, "
                      f".rrd {os.path.getsize(rrd) / 1e6:.0f} MB  (load average {os.getloadavg()[0]:.1f})", flush=True)
                os.remove(rrd)
    shutil.rmtree(out, ignore_errors=True)
    lo = min(durs)
    for c in cases:
        for path in paths:
            w1, m1 = rows[(c, path, lo)]
            for dur in durs:
                if dur > lo:
                    w, m = rows[(c, path, dur)]
                    print(f"{c:>5} {path:>6}: peak RSS {dur / 3600:g} h / {lo / 3600:g} h = {m / m1:.2f}, "
                          f"wall {w / w1:.2f}x")
        if "stream" in paths and "whole" in paths:
            for dur in durs:
                print(f"{c:>5} {dur / 3600:g} h: peak RSS stream / whole = "
                      f"{rows[(c, 'stream', dur)][1] / rows[(c, 'whole', dur)][1]:.2f}")


if __name__ == "__main__":
    main()
