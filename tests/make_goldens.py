"""Regenerate the golden fixtures on purpose: python tests/make_goldens.py

1. generate each fixture log with our own command (seeded, so the values are reproducible:
   tests/test_golden.py compares a regenerated log value by value, to the last bits);
2. replay it and store the summary JSON and a decimated set of decoded recording series.
Review `git diff fixtures/` before committing.

``--keep-logs``: step 2 only, on the committed fixture logs (where step 1 does not reproduce the
bytes, e.g. another numpy/libm, and only the replay's numbers are meant to change).
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from click.testing import CliRunner  # noqa: E402

from goldens import CASES, GOLDEN, SERIES, SERIES_STRIDE, log_path  # noqa: E402
from insgps_cli.cli import main  # noqa: E402
from insgps_cli.recording import read_scalar_series  # noqa: E402


def run(args):
    r = CliRunner().invoke(main, args, catch_exceptions=False)
    if r.exit_code:
        sys.exit(f"insgps {' '.join(args)} failed ({r.exit_code}):\n{r.output}")
    return r.output


def golden_series(rrd):
    series = read_scalar_series(str(rrd))
    out = {}
    for ent, (t, v) in sorted(series.items()):
        if any(ent == s or ent.startswith(s + "/") for s in SERIES):
            out[ent] = {"t_ns": t[::SERIES_STRIDE].tolist(), "values": v[::SERIES_STRIDE].tolist()}
    return out


def main_():
    GOLDEN.mkdir(parents=True, exist_ok=True)
    keep = "--keep-logs" in sys.argv[1:]
    for name, (gen_args, rep_args) in CASES.items():
        out = log_path(name)
        if not keep:
            if out.is_dir():
                shutil.rmtree(out)
            run(["generate", *gen_args, "-o", str(out), "--force"])
        with tempfile.TemporaryDirectory() as d:
            rrd = Path(d) / "run.rrd"
            sj = Path(d) / "summary.json"
            run(["replay", str(out), *rep_args, "-o", str(rrd), "--summary-json", str(sj)])
            summary = json.loads(sj.read_text())
            summary["log"] = str(out.relative_to(GOLDEN.parent.parent))
            (GOLDEN / f"{name}.summary.json").write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
            (GOLDEN / f"{name}.series.json").write_text(json.dumps(golden_series(rrd)) + "\n")
        print(f"regenerated {name}")


if __name__ == "__main__":
    main_()
