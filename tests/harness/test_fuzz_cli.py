"""No traceback reaches the user (issue 19, item 5): every subcommand, fuzzed configs and arguments.

hypothesis drives ``harness.cli.main`` in process (fast) with, per test, a bounded and
derandomized number of examples (``FUZZ_EXAMPLES``: the same inputs on every run, so CI is
stable; raise ``HARNESS_FUZZ_EXAMPLES`` locally to search further):

* ``run --stages plant`` with a fuzzed TOML config (valid keys with values of every type and
  size, unknown keys, broken TOML, binary junk);
* ``campaign`` with a fuzzed campaign file, against an unreachable scheduler (so a valid
  campaign stops at the reachability check, before any work);
* every subcommand with fuzzed argument lists over a pool of hostile paths (missing, a
  directory, a FIFO, junk, an empty file, over-long names, a real MCAP, a run without
  ``identify``) and values (NaN, inf, 1e309, negatives, huge integers).

The property: exit 0, 1 (a documented failure), 2 or 130, never "internal error" (an
unexpected error: a defect), stderr without "Traceback", and every stderr line one of this
program's. Nothing is written outside the test's directories (``--dir`` never gets ``/``). A few cases also run as real
subprocesses (``python -m harness``).
"""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
from pathlib import Path

import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from harness import cli  # noqa: E402
from harness.config import Config  # noqa: E402

pytestmark = [pytest.mark.mujoco]

#: Examples per fuzz test (3 tests); derandomized, so the same inputs each run.
FUZZ_EXAMPLES = int(os.environ.get("HARNESS_FUZZ_EXAMPLES", "60"))
#: CI: derandomized (the same inputs every run); with HARNESS_FUZZ_EXAMPLES set, random (``--hypothesis-seed``).
FUZZ = settings(max_examples=FUZZ_EXAMPLES, deadline=None, derandomize="HARNESS_FUZZ_EXAMPLES" not in os.environ,
                database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
#: An address nothing listens on: a valid campaign is refused at the reachability check.
DEAD_SCHEDULER = "tcp://127.0.0.1:1"
#: Prefixes of the lines this program (and the libraries it drives, on stderr) may print.
OWN_PREFIXES = ("harness", "harness:")

SECTIONS = {f.name: getattr(Config(), f.name) for f in __import__("dataclasses").fields(Config)}
KEYS = [(sec, f.name) for sec, v in SECTIONS.items() if __import__("dataclasses").is_dataclass(v)
        for f in __import__("dataclasses").fields(v)] + [(None, "seed"), (None, "workers"), (None, "stages")]

numbers = st.one_of(
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, 1, 2, -1, 1e-300, 1e300, 1e-7, 2000, 10**7, 0.5, 1e-4, 70, 1.0]))
scalars = st.one_of(numbers, st.booleans(), st.text(max_size=12),
                    st.sampled_from(["MOMS:24:collocated", "BR:12:hybrid", "full:2:x", "RK4", "none", "t9_z", ""]))
values = st.one_of(scalars, st.lists(scalars, max_size=4), st.dictionaries(st.text(max_size=5), scalars, max_size=2))


def toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return {float("inf"): "inf", float("-inf"): "-inf"}.get(v, "nan" if v != v else repr(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f'"{k}" = {toml_value(x)}' for k, x in v.items()) + "}"
    raise TypeError(v)


@st.composite
def run_configs(draw) -> str:
    kind = draw(st.sampled_from(["keys", "keys", "keys", "junk", "bytes"]))
    if kind == "junk":
        return draw(st.text(max_size=200))
    if kind == "bytes":
        return draw(st.binary(max_size=200)).decode("latin-1")
    lines = []
    for sec, key in draw(st.lists(st.sampled_from(KEYS), max_size=4, unique=True)):
        name = key if sec is None else f"{sec}.{key}"
        lines.append(f"{name} = {toml_value(draw(values))}")
    if draw(st.booleans()):
        lines.append(f"{draw(st.sampled_from(['bogus', 'truss.bogus', 'physics']))} = {toml_value(draw(values))}")
    return "\n".join(lines) + "\n"


@st.composite
def campaign_files(draw) -> str:
    seeds = draw(st.one_of(st.integers(-3, 20), st.lists(st.integers(-1, 30), max_size=4), st.text(max_size=3),
                           st.sampled_from([10**7, 0, True]), st.just([7, 7])))
    stages = draw(st.sampled_from([["plant"], ["plant", "impulse"], [], ["bogus"], "plant", 3]))
    lines = ["[campaign]", f"seeds = {toml_value(seeds)}", f"stages = {toml_value(stages)}"]
    if draw(st.booleans()):
        lines.append(f"group = {toml_value(draw(st.sampled_from([[1, 2], 'x', [{'name': 'g'}], [{'seeds': [1]}]])))}")
    if draw(st.booleans()):
        key = draw(st.sampled_from(["seed", "workers", "impulse.noise_rms_fraction", "closed_loop.rerun",
                                    "physics.timestep_s", "bogus.key", "truss.actuators"]))
        lines += ["[campaign.grid]", f'"{key}" = {toml_value(draw(st.lists(scalars, max_size=3)))}']
    if draw(st.booleans()):
        sec, key = draw(st.sampled_from(KEYS))
        lines += ["[base]", f"{key if sec is None else sec + '.' + key} = {toml_value(draw(values))}"]
    return "\n".join(lines) + "\n"


def call(argv: list[str]) -> tuple[int, str]:
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            rc = cli.main(argv)
        except SystemExit as e:  # argparse
            rc = e.code if isinstance(e.code, int) else 2
    return rc, err.getvalue()


def assert_no_traceback(argv: list[str], rc: int, err: str) -> None:
    assert "Traceback" not in err, (argv, err)
    # 1: a documented failure (generate-models --check out of date, failed campaign cells), never an internal error
    assert rc in (0, 1, cli.EXIT_USAGE, cli.EXIT_INTERRUPTED) and "internal error" not in err, (argv, rc, err)
    for line in err.splitlines():
        assert line.startswith(OWN_PREFIXES) or "WARN" in line or not line.strip(), (argv, err)


@pytest.fixture(scope="module")
def pool(tmp_path_factory) -> dict[str, str]:
    """Hostile paths, and two real artifacts: an MCAP and a run without ``identify``."""
    d = tmp_path_factory.mktemp("pool")
    (d / "tiny.toml").write_text("[impulse]\nduration_s = 1.5\n")
    with contextlib.redirect_stdout(io.StringIO()):
        assert cli.main(["run", "--config", str(d / "tiny.toml"), "--stages", "plant,impulse",
                         "--out", str(d / "run")]) == 0
    (d / "junk.bin").write_bytes(bytes(range(256)) * 4)
    (d / "empty").write_bytes(b"")
    os.mkfifo(d / "fifo")
    (d / "dir").mkdir()
    (d / "half.partial.mcap").write_bytes((d / "run" / "impulse.mcap").read_bytes()[:5000])
    return {"mcap": str(d / "run" / "impulse.mcap"), "run": str(d / "run"), "junk": str(d / "junk.bin"),
            "empty": str(d / "empty"), "fifo": str(d / "fifo"), "dir": str(d / "dir"),
            "partial": str(d / "half.partial.mcap"), "missing": str(d / "missing" / "x"),
            "long": str(d / ("n" * 300)), "deep": str(d) + "/d" * 2100, "nul": "a\0b", "root": "/",
            "dash": "-", "space": " ", "cfg": str(d / "tiny.toml")}


@FUZZ
@given(text=run_configs())
def test_fuzzed_run_configs(tmp_path_factory, text):
    d = tmp_path_factory.mktemp("fz")
    (d / "c.toml").write_text(text, encoding="utf-8", errors="surrogateescape")
    argv = ["run", "--config", str(d / "c.toml"), "--stages", "plant", "--out", str(d / "r")]
    rc, err = call(argv)
    assert_no_traceback(argv, rc, err)


@FUZZ
@given(text=campaign_files())
def test_fuzzed_campaign_files(tmp_path_factory, text):
    d = tmp_path_factory.mktemp("fzc")
    (d / "c.toml").write_text(text)
    argv = ["campaign", "--config", str(d / "c.toml"), "--out", str(d / "camp"), "--scheduler", DEAD_SCHEDULER]
    rc, err = call(argv)
    assert_no_traceback(argv, rc, err)
    assert rc != 0  # nothing runs without a scheduler
    assert not (d / "camp").exists()  # refused before anything is written


ARG_VALUES = st.sampled_from(["nan", "inf", "-1", "0", "1e309", "99999999999999999999", "x", "", "MOMS:24:collocated",
                              "MOMS:2:bogus", "full:99:hybrid", "save", "spawn", "junk", "tcp://127.0.0.1:1",
                              "tcp://host", "1", "10000"])
FLAGS = {
    "run": ["--config", "--out", "--stages", "--force"],
    "simulate": ["--run", "--case", "--rho", "--duration-s", "--rerun"],
    "replay": ["--save", "--serve"],
    "recover": [],
    "campaign": ["--config", "--out", "--workers", "--scheduler"],
    "generate-models": ["--dir", "--check"],
}
#: Flags whose value is never a path from the pool (a live viewer or server would start and wait).
NO_PATH = {"--stages", "--rerun", "--case", "--rho", "--duration-s", "--workers", "--scheduler"}


@st.composite
def argvs(draw, pool_keys: list[str]) -> list[str]:
    cmd = draw(st.sampled_from(sorted(FLAGS)))
    argv = [cmd]
    if cmd in ("replay", "recover"):
        argv.append(draw(st.sampled_from(pool_keys)))
    if cmd == "recover":
        argv.append(draw(st.sampled_from(["out"] + pool_keys)))
    for flag in draw(st.lists(st.sampled_from(FLAGS[cmd]), max_size=3, unique=True)) if FLAGS[cmd] else []:
        if flag in ("--force", "--check", "--serve"):
            if flag != "--serve":  # --serve waits for Ctrl-C: only with a file it refuses
                argv.append(flag)
            continue
        paths = [k for k in pool_keys if not (flag == "--dir" and k == "root")]  # never write models into /
        argv += [flag, draw(ARG_VALUES if flag in NO_PATH else st.one_of(ARG_VALUES, st.sampled_from(paths)))]
    if cmd == "campaign":
        argv += ["--scheduler", DEAD_SCHEDULER] if "--scheduler" not in argv and "--workers" not in argv else []
    if cmd == "run" and "--stages" not in argv:
        argv += ["--stages", "plant"]
    if cmd == "simulate" and "--run" not in argv:
        argv += ["--run", "run"]
    if "--rerun" in argv:
        argv[argv.index("--rerun") + 1] = "none"
    return argv


@FUZZ
@given(data=st.data())
def test_fuzzed_arguments_of_every_subcommand(pool, tmp_path_factory, data, monkeypatch):
    d = tmp_path_factory.mktemp("fza")
    monkeypatch.chdir(d)  # relative names (out, models, recordings/) land here
    raw = data.draw(argvs(sorted(pool)))
    argv = [pool.get(a, a) if not a.startswith("-") else a for a in raw]
    argv = [str(d / "out") if a == "out" else a for a in argv]
    rc, err = call(argv)
    assert_no_traceback(argv, rc, err)


@pytest.mark.parametrize("argv", [["bogus"], ["replay", "/dev/null", "--save", "/x/y.rrd"]],
                         ids=["unknown command", "device as recording"])
def test_subprocess_cases_print_one_line(argv, tmp_path):
    r = subprocess.run([sys.executable, "-m", "harness", *argv], capture_output=True, text=True, cwd=tmp_path,
                       timeout=120)
    assert r.returncode == cli.EXIT_USAGE, r.stderr
    assert "Traceback" not in r.stderr
    assert len(r.stderr.splitlines()) == 1 and r.stderr.startswith("harness"), r.stderr


def test_unexpected_error_names_its_log(tmp_path, monkeypatch):
    """A defect (here: a real TypeError from a malformed manifest's artifact list) is one line naming the log."""
    monkeypatch.setenv("HARNESS_LOG_DIR", str(tmp_path / "logs"))
    err = io.StringIO()
    line = None
    with contextlib.redirect_stderr(err):
        try:
            Path("x").joinpath(None)  # type: ignore[arg-type]
        except TypeError as exc:
            from harness import errors

            assert errors.expected_line(exc) is None
            line = errors.unexpected(exc, argv=["run"])
    assert line.startswith("harness: internal error: TypeError:") and "the traceback is in" in line
    (log,) = (tmp_path / "logs").iterdir()
    assert "Traceback" in log.read_text() and "joinpath" in log.read_text()
