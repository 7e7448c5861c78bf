"""The golden fixtures: logs made by our own `insgps generate`, and what `insgps replay` makes of them.

`python tests/make_goldens.py` regenerates everything here on purpose; the tests in
tests/test_golden.py compare against it with per-field tolerances.
"""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "fixtures"
GOLDEN = FIXTURES / "golden"

# name -> (generate arguments, replay arguments)
CASES = {
    "circle_tactical": (["circle", "--duration", "60", "--preset", "tactical", "--seed", "1", "--mag-rate", "10"],
                        ["-e", "ekf-closed", "-e", "ekf-open", "-e", "ins"]),
    "circle_thesis": (["circle", "--duration", "60", "--preset", "thesis", "--seed", "2", "--no-mag"],
                      ["--preset", "thesis", "-e", "ekf-closed", "-e", "ekf-open"]),
    "figure8_consumer_csv": (["figure8", "--duration", "40", "--preset", "consumer", "--seed", "3",
                              "--imu-rate", "50", "--no-mag", "--lever-arm", "0.5,0.2,-0.3"],
                             ["-e", "ekf-closed", "--gnss-outage", "15:10"]),
}


def log_path(name: str) -> Path:
    return FIXTURES / (f"{name}" if name.endswith("_csv") else f"{name}.mcap")


# decoded recording series kept in the golden (entity suffixes), decimated further to keep files small
SERIES = ("/position/north", "/error/ekf-closed/position", "/error/ekf-closed/attitude",
          "/bias/accel/x", "/innovation/ekf-closed/nis")
SERIES_STRIDE = 25

# per-field tolerances for the summary comparison: relative and absolute
RTOL = 1e-6
ATOL = 1e-9
