"""End-to-end tests of the `insgps` command line, run as a subprocess.

Every bad input must give exactly one line on stderr (``insgps: error: ...``) naming what is
wrong, a non-zero exit code (2 usage/configuration, 3 unreadable or invalid data), no traceback,
must leave what the user already had untouched, and must leave no temporary file behind
(io/atomic.py writes ``.NAME.tmp-XXXX`` / ``.NAME.old-XXXX`` siblings and renames them).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from insgps_cli import __version__

EXIT_USAGE, EXIT_DATA = 2, 3
SHORT = ("--duration", "5", "--imu-rate", "50")      # a 5 s log at 50 Hz: fast to make and replay


# ------------------------------------------------------------------------------------------------
def run(*args, cwd) -> tuple[int, str, str]:
    env = dict(os.environ)
    env.pop("INSGPS_PROGRESS", None)
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", *map(str, args)], cwd=cwd,
                       capture_output=True, text=True, timeout=180, env=env)
    return p.returncode, p.stdout, drop_compile_notice(p.stderr)


def drop_compile_notice(err: str) -> str:
    """stderr without the line a replay prints when numba compiles (a cold cache: a fresh machine or
    an edited kernel); tests/test_first_run.py checks that line, the others count the rest."""
    from insgps_cli.cli import COMPILE_NOTICE
    return "".join(ln for ln in err.splitlines(keepends=True) if ln.rstrip("\n") != COMPILE_NOTICE)


def run_many(calls) -> list[tuple[int, str, str]]:
    """Run several CLI calls [(args, cwd), ...] concurrently (each pays ~1-2 s of imports)."""
    with ThreadPoolExecutor(max_workers=max(2, min(8, 2 * (os.cpu_count() or 1)))) as pool:
        return list(pool.map(lambda c: run(*c[0], cwd=c[1]), calls))


def temp_leftovers(root: Path) -> list[Path]:
    """Files/folders named like the temporaries of io/atomic.py (`.NAME.tmp-*`, `.NAME.old-*`)."""
    return [p for p in Path(root).rglob(".*") if ".tmp-" in p.name or ".old-" in p.name]


def assert_no_traceback(out: str, err: str) -> None:
    assert "Traceback" not in out and "Traceback" not in err, err


def assert_fails(res, code, *needles, root: Path) -> str:
    """One `insgps: error:` line on stderr containing every needle, exit `code`, no traceback,
    no temporary file under `root`. Returns the line."""
    rc, out, err = res
    assert_no_traceback(out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"expected one stderr line, got {len(lines)}:\n{err}"
    line = lines[0]
    assert line.startswith("insgps: error: "), line
    for n in needles:
        assert n in line, f"{n!r} not in {line!r}"
    assert rc == code, f"exit code {rc}, expected {code}: {line}"
    assert temp_leftovers(root) == []
    return line


def assert_ok(res) -> str:
    rc, out, err = res
    assert_no_traceback(out, err)
    assert rc == 0, err
    return out


def tree_bytes(path: Path) -> dict[str, bytes] | bytes:
    path = Path(path)
    if path.is_file():
        return path.read_bytes()
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture
def cli(tmp_path):
    return lambda *args: run(*args, cwd=tmp_path)


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """A 5 s MCAP log and a 5 s CSV folder log, made once; tests copy what they modify."""
    d = tmp_path_factory.mktemp("logs")
    for res in run_many([(("generate", "circle", *SHORT, "-o", "log.mcap"), d),
                         (("generate", "circle", *SHORT, "-o", "csvlog"), d)]):
        assert_ok(res)
    return {"mcap": d / "log.mcap", "csv": d / "csvlog"}


def copy_mcap(logs, d: Path) -> None:
    shutil.copy(logs["mcap"], d / "log.mcap")


def copy_csv(logs, d: Path) -> None:
    shutil.copytree(logs["csv"], d / "csvlog")


@pytest.fixture
def mcap_log(logs, tmp_path):
    p = tmp_path / "log.mcap"
    shutil.copy(logs["mcap"], p)
    return p


@pytest.fixture
def csv_log(logs, tmp_path):
    p = tmp_path / "csvlog"
    shutil.copytree(logs["csv"], p)
    return p


# ------------------------------------------------------------------------------------------------
# version and help
@pytest.mark.parametrize("args, text", [
    (("--version",), __version__),
    (("--help",), "offline INS/GPS"),
    (("-h",), "offline INS/GPS"),
    (("generate", "--help"), "Simulate"),
    (("replay", "--help"), "Run estimators"),
], ids=["version", "help", "h", "generate-help", "replay-help"])
def test_version_and_help(cli, args, text):
    out = assert_ok(cli(*args))
    assert text in out
    if args[-1] != "--version":
        assert "Usage:" in out


# ------------------------------------------------------------------------------------------------
# Bad input, one case per row: (setup(folder, logs) or None, args, exit code, needles in the
# error line, paths that must not exist afterwards). All rows are run concurrently once (each CLI
# call pays its imports), then checked one test per row.
def files(**content):
    """setup that writes {name: text or bytes} into the case folder (`__` in a name = `.`)."""
    def setup(d, logs):
        for name, text in content.items():
            (d / name.replace("__", ".")).write_bytes(text if isinstance(text, bytes) else text.encode())
    return setup


def with_mcap(**content):
    def setup(d, logs):
        copy_mcap(logs, d)
        files(**content)(d, logs)
    return setup


def write_noimu_mcap(d, logs):
    from mcap.writer import Writer

    with open(d / "noimu.mcap", "wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        sid = w.register_schema(name="Thing", encoding="jsonschema", data=b'{"type": "object"}')
        cid = w.register_channel(topic="/thing", message_encoding="json", schema_id=sid)
        for i in range(10):
            w.add_message(cid, log_time=i * 10 ** 8, publish_time=i * 10 ** 8, data=json.dumps({"i": i}).encode())
        w.finish()


def csv_without_gps(d, logs):
    copy_csv(logs, d)
    gps = d / "csvlog" / "gps.csv"
    gps.write_text(gps.read_text().splitlines()[0] + "\n")      # header only


def csv_bad_number(d, logs):
    copy_csv(logs, d)
    imu = d / "csvlog" / "imu.csv"
    lines = imu.read_text().splitlines()
    fields = lines[4].split(",")                                   # file line 5
    fields[1] = "1.2.3"                                            # gyro_x
    lines[4] = ",".join(fields)
    imu.write_text("\n".join(lines) + "\n")


def csv_bad_meta(d, logs):
    copy_csv(logs, d)
    (d / "csvlog" / "meta.json").write_text("{not json")


U, D = EXIT_USAGE, EXIT_DATA
G = ("generate", "circle", *SHORT)
R_MCAP = ("replay", "log.mcap", "--no-recording")
BAD = {
    # generate
    "gen-scenario": (None, ("generate", "nosuch", "-o", "x.mcap"), U, ("nosuch", "circle", "figure8"), ["x.mcap"]),
    "gen-preset": (None, (*G, "--preset", "nosuch", "-o", "x.mcap"), U,
                   ("nosuch", "ideal", "thesis", "consumer", "tactical", "navigation"), ["x.mcap"]),
    "gen-gps-preset": (None, (*G, "--gps-preset", "nosuch", "-o", "x.mcap"), U, ("nosuch", "realistic"), ["x.mcap"]),
    "gen-profile-no-file": (None, ("generate", "profile", "-o", "x.mcap"), U, ("profile",), ["x.mcap"]),
    "gen-profile-missing": (None, ("generate", "profile", "missing.toml", "-o", "x.mcap"), U, ("missing.toml",),
                            ["x.mcap"]),
    "gen-profile-invalid-toml": (files(bad__toml="[[segment]\nduration = 5\n"),
                                 ("generate", "profile", "bad.toml", "-o", "x.mcap"), U, ("bad.toml", "TOML"),
                                 ["x.mcap"]),
    "gen-profile-not-utf8": (files(bad__toml=b"\xff\xfe\x00 not text"),
                             ("generate", "profile", "bad.toml", "-o", "x.mcap"), U, ("bad.toml",), ["x.mcap"]),
    "gen-profile-unknown-key": (files(bad__toml="[[segment]]\nduration = 5\nbogus = 1\n"),
                                ("generate", "profile", "bad.toml", "-o", "x.mcap"), U,
                                ("bad.toml", "segment[0].bogus"), ["x.mcap"]),
    "gen-profile-negative-duration": (files(bad__toml="[[segment]]\nduration = -3\n"),
                                      ("generate", "profile", "bad.toml", "-o", "x.mcap"), U,
                                      ("bad.toml", "segment[0].duration"), ["x.mcap"]),
    "gen-profile-no-segment": (files(bad__toml="[initial]\nspeed = 10\n"),
                               ("generate", "profile", "bad.toml", "-o", "x.mcap"), U, ("bad.toml", "segment"),
                               ["x.mcap"]),
    "gen-duration-0": (None, ("generate", "circle", "--duration", "0", "-o", "x.mcap"), U, ("--duration",),
                       ["x.mcap"]),
    "gen-duration-negative": (None, ("generate", "circle", "--duration", "-5", "-o", "x.mcap"), U, ("--duration",),
                              ["x.mcap"]),
    "gen-duration-not-number": (None, ("generate", "circle", "--duration", "abc", "-o", "x.mcap"), U,
                                ("--duration", "abc"), ["x.mcap"]),
    "gen-imu-rate-0": (None, ("generate", "circle", "--duration", "5", "--imu-rate", "0", "-o", "x.mcap"), U,
                       ("--imu-rate",), ["x.mcap"]),
    "gen-gps-rate-not-divisor": (None, (*G, "--gps-rate", "3", "-o", "x.mcap"), U, ("3", "50"), ["x.mcap"]),
    "gen-bad-triple": (None, (*G, "--lever-arm", "1,2", "-o", "x.mcap"), U, ("--lever-arm",), ["x.mcap"]),
    "gen-bad-outage": (None, (*G, "--outage", "5", "-o", "x.mcap"), U, ("--outage",), ["x.mcap"]),
    "gen-missing-folder-mcap": (None, (*G, "-o", "nofolder/x.mcap"), U, ("nofolder",), ["nofolder"]),
    "gen-missing-folder-csv": (None, (*G, "-o", "nofolder/csvout"), U, ("nofolder",), ["nofolder"]),
    "gen-unknown-output-suffix": (None, (*G, "-o", "x.txt"), U, ("x.txt", ".mcap"), ["x.txt"]),
    "gen-missing-output": (None, ("generate", "circle", *SHORT), U, ("-o",), []),
    "no-command-option": (None, ("--nosuch",), U, ("--nosuch",), []),
    "no-such-command": (None, ("nosuch",), U, ("nosuch",), []),
    # replay: logs
    "replay-missing-log": (None, ("replay", "nosuch.mcap"), D, ("nosuch.mcap",), ["nosuch.rrd"]),   # as inspect, score
    "replay-not-mcap": (files(junk__mcap=bytes(range(256)) * 16), ("replay", "junk.mcap"), D, ("junk.mcap",),
                        ["junk.rrd"]),
    "replay-empty-mcap": (files(empty__mcap=b""), ("replay", "empty.mcap"), D, ("empty.mcap",), ["empty.rrd"]),
    "replay-magic-only": (files(m__mcap=b"\x89MCAP0\r\n"), ("replay", "m.mcap"), D, ("m.mcap",), ["m.rrd"]),
    "replay-unrecognised": (files(data__bin=bytes(range(256))), ("replay", "data.bin"), D, ("data.bin",),
                            ["data.rrd"]),
    "replay-folder-not-log": (files(), ("replay", "."), D, (".",), []),
    "replay-mcap-no-imu": (write_noimu_mcap, ("replay", "noimu.mcap"), D, ("noimu.mcap", "IMU", "/thing"),
                           ["noimu.rrd"]),
    "replay-no-gps-default-estimators": (csv_without_gps, ("replay", "csvlog"), U, ("csvlog", "GPS", "-e ins"),
                                         ["csvlog.rrd"]),
    "replay-csv-bad-number": (csv_bad_number, ("replay", "csvlog"), D, ("imu.csv", "line 5", "gyro_x", "1.2.3"),
                              ["csvlog.rrd"]),
    "replay-csv-bad-meta": (csv_bad_meta, ("replay", "csvlog"), D, ("meta.json",), ["csvlog.rrd"]),
    # replay: configuration and options
    "config-unknown-key": (with_mcap(cfg__toml="[imu]\nbogus = 1\n"), (*R_MCAP, "--config", "cfg.toml"), U,
                           ("cfg.toml", "imu.bogus"), []),
    "config-unknown-section": (with_mcap(cfg__toml="[nosection]\nx = 1\n"), (*R_MCAP, "--config", "cfg.toml"), U,
                               ("cfg.toml", "nosection"), []),
    "config-gate-probability": (with_mcap(cfg__toml="[gps]\ngate_probability = 2\n"),
                                (*R_MCAP, "--config", "cfg.toml"), U, ("cfg.toml", "gps.gate_probability"), []),
    "config-arw-string": (with_mcap(cfg__toml='[imu]\narw = "abc"\n'), (*R_MCAP, "--config", "cfg.toml"), U,
                          ("cfg.toml", "imu.arw"), []),
    "config-zero-sigma": (with_mcap(cfg__toml="[init]\nsigma_pos = 0\n"), (*R_MCAP, "--config", "cfg.toml"), U,
                          ("init.sigma_pos",), []),
    "config-not-toml": (with_mcap(cfg__toml="this is = not [ toml\n"), (*R_MCAP, "--config", "cfg.toml"), U,
                        ("cfg.toml", "TOML"), []),
    "config-missing": (with_mcap(), (*R_MCAP, "--config", "nosuch.toml"), U, ("nosuch.toml",), []),
    "unknown-estimator": (with_mcap(), ("replay", "log.mcap", "-e", "nosuch"), U,
                          ("nosuch", "ins", "ekf-closed", "ekf-open"), ["log.rrd"]),
    "unknown-tuning-preset": (with_mcap(), (*R_MCAP, "--preset", "nosuch"), U, ("--preset", "nosuch"), []),
    "gnss-outage-abc": (with_mcap(), (*R_MCAP, "--gnss-outage", "abc"), U, ("--gnss-outage", "abc"), []),
    "gnss-outage-negative-length": (with_mcap(), (*R_MCAP, "--gnss-outage", "10:-1"), U, ("--gnss-outage", "10:-1"),
                                    []),
    "gnss-outage-negative-start": (with_mcap(), (*R_MCAP, "--gnss-outage", "-1:5"), U, ("--gnss-outage", "-1:5"),
                                   []),
    "gnss-outage-period-too-short": (with_mcap(), (*R_MCAP, "--gnss-outage", "10:5:2"), U,
                                     ("--gnss-outage", "10:5:2"), []),
    "gnss-outage-too-many-fields": (with_mcap(), (*R_MCAP, "--gnss-outage", "1:2:3:4"), U,
                                    ("--gnss-outage", "1:2:3:4"), []),
    "replay-output-missing-folder": (with_mcap(), ("replay", "log.mcap", "-e", "ins", "-o", "nofolder/run.rrd"), U,
                                     ("nofolder",), ["nofolder", "log.rrd"]),
    "summary-json-missing-folder": (with_mcap(), (*R_MCAP, "-e", "ins", "--summary-json", "nofolder/s.json"), U,
                                    ("nofolder",), ["nofolder"]),
}


@pytest.fixture(scope="module")
def bad_results(logs, tmp_path_factory):
    base = tmp_path_factory.mktemp("bad")
    calls = []
    for name, (setup, args, *_rest) in BAD.items():
        d = base / name
        d.mkdir()
        if setup is not None:
            setup(d, logs)
        calls.append((args, d))
    snapshot = {name: tree_bytes(d) for name, (_a, d) in zip(BAD, calls)}
    results = run_many(calls)
    return {name: (res, d, snapshot[name]) for name, res, (_a, d) in zip(BAD, results, calls)}


@pytest.mark.parametrize("name", list(BAD))
def test_bad_input(bad_results, name):
    _setup, args, code, needles, absent = BAD[name]
    res, d, before = bad_results[name]
    assert_fails(res, code, *needles, root=d)
    for p in absent:
        assert not (d / p).exists(), f"{p} was created"
    assert tree_bytes(d) == before, "a failed run changed the files in its folder"


# ------------------------------------------------------------------------------------------------
# generate: what worked before is not lost; same seed -> same bytes
def test_generate_profile_ok(cli, tmp_path):
    (tmp_path / "p.toml").write_text("[initial]\nspeed = 20\n\n[[segment]]\nduration = 5\nturn_rate = 3\n")
    out = assert_ok(cli("generate", "profile", "p.toml", "--imu-rate", "50", "-o", "p.mcap"))
    assert "wrote p.mcap" in out
    assert (tmp_path / "p.mcap").read_bytes()[:8] == b"\x89MCAP0\r\n"
    assert temp_leftovers(tmp_path) == []


def test_generate_existing_outputs_need_force(cli, tmp_path):
    mcap, folder = tmp_path / "out.mcap", tmp_path / "csvout"
    mcap.write_bytes(b"precious data the user already had")
    folder.mkdir()
    (folder / "keep.txt").write_text("mine")
    r_mcap, r_csv = run_many([((*G, "-o", "out.mcap"), tmp_path), ((*G, "-o", "csvout"), tmp_path)])
    assert_fails(r_mcap, EXIT_USAGE, "out.mcap", "--force", root=tmp_path)
    assert_fails(r_csv, EXIT_USAGE, "csvout", "--force", root=tmp_path)
    assert mcap.read_bytes() == b"precious data the user already had"
    assert tree_bytes(folder) == {"keep.txt": b"mine"}
    for res in run_many([((*G, "-o", "out.mcap", "--force"), tmp_path), ((*G, "-o", "csvout", "--force"), tmp_path)]):
        assert_ok(res)
    assert mcap.read_bytes()[:8] == b"\x89MCAP0\r\n"
    assert set(tree_bytes(folder)) >= {"imu.csv", "gps.csv", "meta.json"}
    assert temp_leftovers(tmp_path) == []


@pytest.mark.parametrize("kind", ["mcap", "csv"])
def test_generate_deterministic(tmp_path, kind):
    name = (lambda s: f"{s}.mcap") if kind == "mcap" else (lambda s: s)
    calls = [((*G, "--seed", seed, "-o", name(out)), tmp_path) for out, seed in (("a", 7), ("b", 7), ("c", 8))]
    for res in run_many(calls):
        assert_ok(res)
    a, b, c = (tree_bytes(tmp_path / name(x)) for x in "abc")
    assert a == b
    assert a != c
    if kind == "csv":
        assert set(a) >= {"imu.csv", "gps.csv", "meta.json"}


# ------------------------------------------------------------------------------------------------
# replay
@pytest.mark.parametrize("duration", ["20", "100"], ids=["one-chunk", "several-chunks"])
def test_replay_truncated_mcap(cli, tmp_path, duration):
    """Cut to 60 % of its size. 20 s fit in one MCAP chunk, so nothing readable is left: a clean data
    error. 100 s span two chunks: the first is read, exit 0, and the loss is reported by one
    warning line on stderr."""
    assert_ok(cli("generate", "circle", "--duration", duration, "--imu-rate", "50", "-o", "full.mcap"))
    data = (tmp_path / "full.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[:int(len(data) * 0.6)])
    rc, out, err = res = cli("replay", "cut.mcap", "-e", "ins", "--no-recording")
    assert_no_traceback(out, err)
    if rc == 0:
        lines = err.strip().splitlines()
        assert all(ln.startswith("insgps: warning: cut.mcap: ") for ln in lines), err
        assert any("truncated" in ln for ln in lines), err
        assert "== ins" in out
    else:
        assert_fails(res, EXIT_DATA, "cut.mcap", root=tmp_path)
    assert temp_leftovers(tmp_path) == []
    if duration == "100":
        assert rc == 0


def test_replay_no_gps_ins_only(cli, tmp_path, logs):
    csv_without_gps(tmp_path, logs)
    out = assert_ok(cli("replay", "csvlog", "-e", "ins", "--no-recording"))
    assert "0 GPS fixes" in out
    assert "== ins" in out


def test_replay_existing_outputs_need_force(cli, tmp_path, mcap_log):
    rrd, js = tmp_path / "log.rrd", tmp_path / "s.json"
    rrd.write_bytes(b"an older recording")
    js.write_text("mine")
    r_rrd, r_js = run_many([(("replay", "log.mcap", "-e", "ins"), tmp_path),
                            (("replay", "log.mcap", "-e", "ins", "--no-recording", "--summary-json", "s.json"),
                             tmp_path)])
    assert_fails(r_rrd, EXIT_USAGE, "log.rrd", "--force", root=tmp_path)
    assert_fails(r_js, EXIT_USAGE, "s.json", "--force", root=tmp_path)
    assert rrd.read_bytes() == b"an older recording"
    assert js.read_text() == "mine"
    out = assert_ok(cli("replay", "log.mcap", "-e", "ins", "--force", "--summary-json", "s.json"))
    assert "wrote log.rrd" in out and "wrote s.json" in out
    assert rrd.read_bytes() != b"an older recording" and rrd.stat().st_size > 1000
    assert json.loads(js.read_text())["estimators"][0]["estimator"] == "ins"
    assert temp_leftovers(tmp_path) == []


def test_replay_print_config(cli, tmp_path, mcap_log):
    out = assert_ok(cli("replay", "log.mcap", "--print-config"))
    doc = tomllib.loads(out)
    assert "[imu]" in out
    assert set(doc) >= {"imu", "init", "gps", "filter"}
    assert not (tmp_path / "log.rrd").exists()
    # the printed configuration is itself a valid --config file that resolves to the same table
    (tmp_path / "printed.toml").write_text(out)
    out2 = assert_ok(cli("replay", "log.mcap", "--config", "printed.toml", "--print-config"))
    assert tomllib.loads(out2) == doc


def test_replay_csv_default_estimators(cli, tmp_path, csv_log):
    out = assert_ok(cli("replay", "csvlog", "--no-recording", "--gnss-outage", "2:1"))
    assert "== ekf-closed" in out and "== ins" in out
    assert "GNSS outages" in out


def test_replay_records_the_input_hash(cli, tmp_path, mcap_log, csv_log):
    """The input's SHA-256 (hashed in a background thread while the log is read) is the file's,
    for a file and for a folder log (its files in name order)."""
    import hashlib

    from insgps_cli import recording
    from insgps_cli.io import file_sha256

    assert_ok(cli("replay", "log.mcap", "-o", "a.rrd"))
    assert recording.read_properties(tmp_path / "a.rrd")["input_sha256"] == \
        hashlib.sha256(mcap_log.read_bytes()).hexdigest()
    assert_ok(cli("replay", "csvlog", "-o", "b.rrd", "-e", "ins"))
    h = hashlib.sha256()
    for f in sorted(p for p in csv_log.iterdir() if p.is_file()):
        h.update(f.read_bytes())
    assert recording.read_properties(tmp_path / "b.rrd")["input_sha256"] == h.hexdigest() == file_sha256(csv_log)


def test_console_entry_fast_exit_keeps_codes_and_output(tmp_path):
    """The console script (cli.entry) ends with os._exit after main: exit codes, stdout and stderr
    are those of main, and the written outputs are complete."""
    import subprocess

    code = "import sys; from insgps_cli.cli import entry; sys.argv[0] = 'insgps'; entry()"

    def run(*args):
        return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=tmp_path)

    p = run("--version")
    assert p.returncode == 0 and "insgps, version" in p.stdout
    p = run("replay", "missing.mcap")
    assert p.returncode == 3 and p.stderr.startswith("insgps: error:") and "Traceback" not in p.stderr
    (tmp_path / "bad.mcap").write_bytes(b"not an mcap")
    p = run("replay", "bad.mcap", "-o", "bad.rrd")
    assert p.returncode == 3 and "bad.mcap" in p.stderr and not (tmp_path / "bad.rrd").exists()
    p = run("generate", "circle", "--duration", "5", "--imu-rate", "50", "-o", "g.mcap")
    assert p.returncode == 0, p.stderr
    p = run("replay", "g.mcap", "-e", "ekf-closed", "-o", "g.rrd", "--summary-json", "g.json")
    assert p.returncode == 0, p.stderr
    assert "wrote" in p.stdout and json.loads((tmp_path / "g.json").read_text())["estimators"]
    from insgps_cli.recording import read_scalar_series

    assert read_scalar_series(str(tmp_path / "g.rrd"))["/position/north"][1].shape[1] == 2


def test_jit_compiled_here_reads_the_dispatchers_cache_misses(monkeypatch):
    """replay imports Rerun beside the last estimator only when no kernel was compiled in this run
    (LLVM then holds its compile memory): the test reads numba's per-dispatcher cache-miss counts."""
    import collections
    import sys
    import types

    from insgps_cli.estimators import ekf

    def fake(misses):
        m = types.ModuleType("fake_kernels")
        m.kernel = types.SimpleNamespace(stats=types.SimpleNamespace(cache_misses=collections.Counter(misses)))
        m.other = 3
        return m

    monkeypatch.setattr(ekf, "KERNEL_MODULES", ("fake_kernels",))
    monkeypatch.setitem(sys.modules, "fake_kernels", fake({}))
    assert ekf.jit_compiled_here() is False
    monkeypatch.setitem(sys.modules, "fake_kernels", fake({("float64",): 1}))
    assert ekf.jit_compiled_here() is True
    monkeypatch.delitem(sys.modules, "fake_kernels")
    assert ekf.jit_compiled_here() is False               # a module not imported: nothing compiled


def test_real_kernels_report_cache_misses():
    """The numba attribute jit_compiled_here relies on exists on our dispatchers."""
    pytest.importorskip("numba")
    from insgps_cli.estimators import _ekf_kernel

    assert hasattr(_ekf_kernel.run_chunk.stats, "cache_misses")
