"""rosbag2 folders read streamed (issue 22): the bag's MCAP files (io/rosbag2.py) scanned one after
the other into the temporary files of a :class:`insgps_cli.source_text.TextSource` (its Checker pass
and reading side), as ``rosbag2.read`` + ``validate.check_log`` read it whole.

Each file is scanned by the streamed MCAP read (``io.mcap.stream.stream_mcap``, the plain case only:
intact summary, one IMU channel, stamps strictly increasing in the file, ...): its IMU and truth blocks
(times on the file's own origin) are appended to the source's files, then put on the first file's
origin (``t + (t0_k - t0_0) / 1e9``, in place: the whole read's ``merge`` adds the same offset). The
GPS fixes, magnetometer and metadata of each file are the whole read's (``stream_mcap`` returns
them), checked against ``metadata.yaml`` and merged by ``rosbag2.read_pieces`` / ``merge`` (the same
warnings: message counts, starting times, unlisted files).

Messages near a split can be stamped out of the file order (ROS splits by receive time): the whole
read sorts the merged rows (stable). Here the rows of file k later than the first of file k + 1 and
the rows of file k + 1 earlier than the last of file k are one window of the file, sorted the same
way (stable: file k first on equal stamps) and written back: the rows before and after the window are
already in place, so the result is the whole read's order. Read whole instead (NotStreamable) when a
window reaches the other end of a file (a file inside another's span) or holds more than
MERGE_ROWS rows, or when the files differ in truth biases, increments or time base.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .log import Imu, Log
from .source import _Spill
from .source_text import NotStreamable

#: the most rows of one out-of-order window at a split that are sorted in memory (56 B a row)
MERGE_ROWS = 1 << 20


def scan_rosbag2(path, scan, opts: dict) -> None:
    """Fill ``scan`` (source_text._Scan) with the bag at ``path``: IMU and truth rows in its files,
    the skeleton Log (merged GPS / magnetometer / metadata, empty IMU of the merged sampling)."""
    from .errors import LogError
    from .io import rosbag2
    from .io.mcap.stream import NotStreamable as McapNotStreamable
    from .io.mcap.stream import stream_mcap

    opts = {k: v for k, v in opts.items() if v is not None}
    kw = dict(imu_frame=opts.pop("imu_frame", None), topics=opts.pop("topics", None), time=opts.pop("time", None))
    if opts:
        raise NotStreamable(f"options {sorted(opts)}")
    imu = scan.imu = _Spill(7)
    ends = {"imu": [], "truth": []}          # per file: (first row, rows, first t, last t) on the common origin
    st: dict = {"t0": None, "tbias": None}

    def on_imu(block):
        if block.dtheta is not None or block.dv is not None:
            raise McapNotStreamable("increments")
        imu.append(block.t, block.gyro, block.accel)

    def on_truth(block):
        biases = block.bias_accel is not None, block.bias_gyro is not None
        if scan.truth is None:
            st["tbias"], scan.truth = biases, _Spill(11 + 3 * sum(biases))
            scan.tbias = biases
        elif biases != st["tbias"]:
            raise McapNotStreamable("truth biases in some files only")
        scan.truth.append(block.t, block.lat, block.lon, block.h, block.vel, block.quat,
                          *[x for x in (block.bias_accel, block.bias_gyro) if x is not None])

    def read_one(p: Path) -> Log:
        n0 = {"imu": imu.n, "truth": 0 if scan.truth is None else scan.truth.n}
        try:
            skel = stream_mcap(p, on_imu, on_truth, **kw)
        except McapNotStreamable as e:
            raise NotStreamable(f"{p.name}: {e}") from None
        if st["t0"] is None:
            st["t0"] = skel.t0_ns
        off = (skel.t0_ns - st["t0"]) / 1e9           # rosbag2.merge's offset of this file
        for key in ("imu", "truth"):
            sp = getattr(scan, key)
            a = n0[key]
            if sp is None or sp.n == a:
                ends[key].append(None)
                continue
            if off != 0.0:
                _shift(sp, a, sp.n, off)
            ends[key].append((a, sp.n - a, float(sp.read(a, a + 1)[0, 0]), float(sp.read(sp.n - 1, sp.n)[0, 0])))
        return skel

    try:
        merged = rosbag2.read_pieces(Path(path), read_one)
    except LogError as e:            # the whole read reports it
        raise NotStreamable(str(e)) from None
    if imu.n < 2:
        raise NotStreamable("fewer than 2 IMU samples")
    for key in ("imu", "truth"):
        if getattr(scan, key) is not None:
            _merge_splits(getattr(scan, key), [e for e in ends[key] if e is not None])
    z3 = np.zeros((0, 3))
    scan.incr = False
    scan.skel = Log(imu=Imu(t=np.zeros(0), gyro=z3, accel=z3, sampling=merged.imu.sampling), gps=merged.gps,
                    mag=merged.mag, truth=None, t0_ns=merged.t0_ns, time_base=merged.time_base, meta=merged.meta,
                    path=str(path))


def _shift(sp: _Spill, a: int, b: int, off: float) -> None:
    """Rows [a, b) of ``sp``: the stamp column + off (in place)."""
    B = 1 << 16
    for k in range(a, b, B):
        blk = sp.read(k, min(b, k + B))
        blk[:, 0] = blk[:, 0] + off
        sp.f.seek(k * sp.ncol * 8)
        sp.f.write(blk.data)


def _merge_splits(sp: _Spill, ends: list) -> None:
    """Each split where the next file starts before the last row of the one before: the window of
    rows out of order sorted (stable) in place (see the module docstring)."""
    prev_hi = 0
    for (a0, n0, _f0, last0), (a1, n1, first1, _l1) in zip(ends, ends[1:]):
        if first1 > last0:
            continue
        tail = sp.read(a0, a0 + n0)[:, 0] if n0 <= MERGE_ROWS else None
        if tail is None:
            raise NotStreamable("a split window larger than MERGE_ROWS")
        k0 = int(np.searchsorted(tail, first1, "right"))            # file k's rows later than file k+1's first
        if k0 == 0:
            raise NotStreamable("a file starts before the one before it")
        head = sp.read(a1, a1 + min(n1, MERGE_ROWS))[:, 0]
        k1 = int(np.searchsorted(head, last0, "left"))              # file k+1's rows earlier than file k's last
        if k1 >= n1 or (k1 == len(head) and len(head) < n1):
            raise NotStreamable("a file inside another's time span, or a split window larger than MERGE_ROWS")
        lo, hi = a0 + k0, a1 + k1
        if hi - lo > MERGE_ROWS or lo < prev_hi:
            raise NotStreamable("a split window larger than MERGE_ROWS, or reaching the one before")
        prev_hi = hi
        win = sp.read(lo, hi)
        win = win[np.argsort(win[:, 0], kind="stable")]
        sp.f.seek(lo * sp.ncol * 8)
        sp.f.write(np.ascontiguousarray(win).data)
