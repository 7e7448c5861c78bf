"""Progress of long work on stderr (``--progress auto|always|never``).

* on a terminal: a bar redrawn in place (``\\r``), from 1.5 s into the work (``always``: at once);
* elsewhere (a pipe, a CI log, nohup): one plain line every :data:`LINE_EVERY_S` seconds, from
  that long into the work (``always``: the first call and then every :data:`LINE_EVERY_ALWAYS_S`),
  and a closing line when something was shown, so a 100-run campaign under CI is not silent;
* ``never``: nothing.

``INSGPS_PROGRESS=1`` (the old switch) means ``always``, ``INSGPS_PROGRESS=0`` ``never``; the
command-line option wins over it. A :class:`Progress` is the ``progress(k, n)`` callback the
estimators and the Monte-Carlo campaign call.
"""

from __future__ import annotations

import os
import sys
import time

MODES = ("auto", "always", "never")
#: the bar appears after this long (auto)
BAR_AFTER_S = 1.5
#: seconds between plain progress lines when stderr is not a terminal (auto)
LINE_EVERY_S = 10.0
#: the same with --progress always
LINE_EVERY_ALWAYS_S = 2.0


def resolve_mode(mode: str | None) -> str:
    """The option's value, else INSGPS_PROGRESS (1 = always, 0 = never), else auto."""
    if mode:
        return mode
    env = os.environ.get("INSGPS_PROGRESS")
    if env == "1":
        return "always"
    if env == "0":
        return "never"
    return "auto"


class Progress:
    """progress(k, n): k of n done. ``stream`` defaults to sys.stderr, ``tty`` to its isatty()."""

    def __init__(self, label: str, mode: str | None = None, stream=None, tty: bool | None = None, clock=None,
                 unit: str = ""):
        self.label, self.mode = label, resolve_mode(mode)
        self.stream = stream
        self.clock = clock or time.monotonic
        self.t0 = self.clock()
        s = self.stream if self.stream is not None else sys.stderr
        try:
            self.tty = bool(s.isatty()) if tty is None else bool(tty)
        except (AttributeError, ValueError):
            self.tty = False
        self.unit = unit
        self.shown = False
        self.done = False
        self.last_line = None

    def _write(self, text: str) -> None:
        s = self.stream if self.stream is not None else sys.stderr
        try:
            s.write(text)
            s.flush()
        except (OSError, ValueError):    # a closed pipe: nothing more can be said there
            pass

    def __call__(self, k, n) -> None:
        if self.mode == "never" or self.done:
            return
        el = self.clock() - self.t0
        frac = k / max(n, 1)
        finished = k >= n
        eta = el / frac - el if frac > 0 else 0.0
        if self.tty:
            if not finished and el < BAR_AFTER_S and self.mode == "auto":
                return
            if finished and not self.shown and self.mode == "auto":
                self.done = True
                return
            bar = "#" * int(30 * frac)
            self._write(f"\r{self.label:>11} [{bar:<30}] {100 * frac:5.1f}%  {el:5.1f} s  eta {eta:5.1f} s"
                        + ("\n" if finished else ""))
            self.shown = True
            self.done = finished
            return
        every = LINE_EVERY_S if self.mode == "auto" else LINE_EVERY_ALWAYS_S
        if finished:
            if self.shown or self.mode == "always":
                self._write(f"{self.label}: done, {k}{self.unit} of {n} in {el:.1f} s\n")
            self.done = True
            return
        if self.last_line is None:
            due = el >= every if self.mode == "auto" else True
        else:
            due = el - self.last_line >= every
        if due:
            self._write(f"{self.label}: {100 * frac:.0f}% ({k}{self.unit} of {n}), {el:.1f} s, eta {eta:.0f} s\n")
            self.shown = True
            self.last_line = el
