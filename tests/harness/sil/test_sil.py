"""Software in the loop: the example clients against ``harness sil``, faults, real time, Ctrl-C.

Oracles:
* Lockstep with the Python example client (``examples/sil_client.py``, numpy only, the protobuf
  encoded by hand) on the exported controller equals ``harness simulate`` of the same case and seed
  bit for bit: every recorded signal (y, u, w, v, z), the truss frames and the covariance rows.
* The C example client (``examples/sil_client.c``, compiled here with the system ``cc``) computes
  the same affine maps in another summation order than numpy's BLAS (whose order is its CPU
  kernel's: not something a portable client can copy), so its u differs from numpy's by a few ulp.
  Relative errors are norm-wise over the record, ``rel(a, b) = ||a - b||_F / ||b||_F`` over all
  ticks and channels (the measure of "agrees to 1e-12 relative" for a signal that crosses zero:
  per-sample relative error is unbounded there). Three checks:
  (1) the client's own arithmetic: its u against numpy's controller run on the z the C client
  received, from the same initial state: ``rel <= 1e-12`` (``C_U_RTOL``; measured 3e-15);
  (2) its u against ``harness simulate``'s: ``rel <= 1e-12`` (measured 4e-14);
  (3) y cannot be held to 1e-12 by any client that is not bit-identical: MuJoCo's truss computes
  bar lengths from ~1 m world positions, so once the state differs at all, bar forces re-round at
  ~ulp(1 m) / (bar deformation ~1e-4 m) ~ 1e-12 relative every step. The test measures that floor
  itself: the numpy client (``tests/harness/sil/sil_fault_client.py nudge=``) with *one* force at *one* tick
  moved by one ulp of the largest force (2.8e-14 N of 136 N; a move of one ulp of a small force
  at one tick can vanish in the step's rounding, leaving y bit-identical) gives y ``rel`` = 2.5e-12
  (1 s; the same for 2 ulp, 3e-12 over 5 s: a floor, not a response); the C client gives 2.4e-12.
  The C client's y must be within ``C_Y_FLOOR_FACTOR`` of that floor (and differ: not vacuous).
* Every fault of issue 17 item 6 ends the run with one line on stderr naming what the client did,
  exit status ``EXIT_CONTROLLER_FAULT``, an MCAP that reads back with every whole block before the
  fault (the fault is at tick 600: the first 500-tick block), and a manifest that says why.
* Real time: a 2 s paced run reports latency percentiles, misses and the real-time factor (no
  timing threshold: the machine is shared).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from harness import cli
from harness.io.mcap_reader import read_recording
from harness.sil import protocol as pb
from harness.sil import merge as sil_merge
from harness.sil import run as sil_run
from conftest import IDENTIFY_TOML, rrd_rows  # the same small identified run

pytestmark = pytest.mark.mujoco

ROOT = Path(__file__).resolve().parents[3]
PY_CLIENT = ROOT / "examples" / "sil_client.py"
C_CLIENT = ROOT / "examples" / "sil_client.c"
FAULT_CLIENT = ROOT / "tests" / "harness" / "sil" / "sil_fault_client.py"
CASE = "MOMS:12:collocated"
DURATION = "1"  # s simulated: 990 ticks (33 per batch x 30)
FAULT_TICK = 600
BLOCK = 500
#: Norm-wise relative error of the C client's u: against numpy on the same inputs, and against
#: ``harness simulate`` (module docstring; measured 3e-15 and 4e-14).
C_U_RTOL = 1e-12
#: The C client's y error over the one-ulp floor (module docstring; measured 0.97): the floor is
#: the rounding chaos of one perturbation, the C client perturbs every tick by a few ulp.
C_Y_FLOOR_FACTOR = 4.0
#: The tick at which the floor run moves one force by one ulp.
NUDGE_TICK = 10


def rel(a: np.ndarray, b: np.ndarray) -> float:
    """Norm-wise relative error ||a - b||_F / ||b||_F over the whole record (module docstring)."""
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@pytest.fixture(scope="module")
def identified(tmp_path_factory):
    d = tmp_path_factory.mktemp("sil")
    (d / "id.toml").write_text(IDENTIFY_TOML)
    with contextlib.redirect_stdout(io.StringIO()):
        assert cli.main(["run", "--config", str(d / "id.toml"), "--out", str(d / "run")]) == 0
        assert cli.main(["export-controller", str(d / "run"), "--case", CASE, "--out", str(d / "ctrl.json")]) == 0
    return d / "run", d / "ctrl.json"


def run_cli(argv: list[str], capsys) -> tuple[int, str]:
    with contextlib.redirect_stdout(io.StringIO()):
        rc = cli.main(argv)
    return rc, capsys.readouterr().err


def newest(run: Path, sub: str) -> Path:
    return sorted((run / sub).iterdir())[-1]


def signals(out: Path) -> dict[str, np.ndarray]:
    rec = read_recording(next((out / "closed_loop").glob("*.mcap")))
    return {**{k: s.values for k, s in rec.signals.items()}, "q": rec.frames.q}


def sil(run: Path, client: str, capsys, *extra: str) -> tuple[int, str, Path]:
    rc, err = run_cli(["sil", str(run), "--case", CASE, "--duration-s", DURATION, "--controller-cmd", client,
                       *extra], capsys)
    return rc, err, newest(run, sil_run.SIL_DIR)


def test_export_is_the_plans_controller(identified):
    run, ctrl = identified
    doc = json.loads(ctrl.read_text())
    plan = sil_run.plan_one(sil_run.case_config(run, CASE), *sil_run.load_source(run, sil_run.case_config(run, CASE)))
    k = plan.design.controller
    for key, m in zip("ABCD", (k.a, k.b, k.c, k.d)):
        np.testing.assert_array_equal(np.array(doc[key]), m)  # bit for bit through JSON
    assert (doc["n_x"], doc["n_z"], doc["n_u"]) == (12, 3, 3) and doc["period_s"] == plan.period_s
    assert list(doc)[-4:] == ["A", "B", "C", "D"]


def test_lockstep_python_client_equals_simulate_bitwise(identified, capsys):
    run, ctrl = identified
    rc, err = run_cli(["simulate", "--run", str(run), "--case", CASE, "--duration-s", DURATION], capsys)
    assert rc == 0, err
    ref_dir = newest(run, "simulations")
    rc, err, out = sil(run, f"{sys.executable} {PY_CLIENT} {ctrl}", capsys)
    assert rc == 0, err
    ref, got = signals(ref_dir), signals(out)
    for key in ("/signals/y", "/signals/u", "/signals/w", "/signals/v", "/signals/z", "q"):
        np.testing.assert_array_equal(got[key], ref[key], err_msg=key)
    assert "/signals/xhat" not in got and got["/sil/timing"].shape == (990, 3) and not got["/sil/missed"].any()
    ref_rows = (ref_dir / "closed_loop" / "covariance.csv").read_text()
    assert (out / "closed_loop" / "covariance.csv").read_text() == ref_rows
    info = json.loads((out / sil_run.SIL_JSON).read_text())
    assert info["mode"] == "lockstep" and info["timing"]["ticks"] == 990 and info["timing"]["misses"] == 0
    assert info["client_exit_status"] == 0
    sil_rows = (out / sil_run.SIL_CSV).read_text().splitlines()
    assert sil_rows[0].split(",") == list(sil_run.SIL_COLUMNS) and len(sil_rows) == 1 + len(ref_rows.splitlines()) - 1
    assert sil_rows[1].startswith(f"MOMS_nc12_collocated,lockstep,0,examples/sil_client.py,sigma_y,")
    # both directions recorded with the wire's own schemas: they decode to the recorded z and u
    rec = read_recording(next((out / "closed_loop").glob("*.mcap")))
    for topic, cls, column, signal in ((sil_run.TOPIC_SENSOR, pb.Sensor, "z", "/signals/z"),
                                       (sil_run.TOPIC_ACTUATOR, pb.Actuator, "u", "/signals/u")):
        schema, log_ns, wall_ns, data = rec.messages[topic]
        assert schema == cls.DESCRIPTOR.full_name and len(data) == 990
        msgs = [cls.FromString(d) for d in data]
        assert [m.tick for m in msgs] == list(range(990))
        np.testing.assert_array_equal(np.array([list(getattr(m, column)) for m in msgs]), got[signal])
        np.testing.assert_array_equal(log_ns, np.round(np.arange(990) * 1e6).astype(np.int64))
    sensor_wall, actuator_wall = rec.messages[sil_run.TOPIC_SENSOR][2], rec.messages[sil_run.TOPIC_ACTUATOR][2]
    assert np.all(actuator_wall > sensor_wall) and np.all(np.diff(sensor_wall) > 0)
    # the source run gets this run's rows beside its own, the report section and the delay figure
    merged = sil_merge.rows_of((run / "closed_loop" / "covariance.csv").read_text())
    mine = [r for r in merged if r["sil_run"] == f"{sil_run.SIL_DIR}/{out.name}"]
    assert [r["quantity"] for r in mine] == [ln.split(",")[4] for ln in ref_rows.splitlines()[1:]]
    assert mine[0]["mode"] == "lockstep" and mine[0]["misses"] == "0" and float(mine[0]["round_trip_p50_us"]) > 0
    for r in merged:  # only complete SIL runs (the fault tests' runs are failed)
        assert json.loads((run / r["sil_run"] / "manifest.json").read_text())["status"] == "complete"
    assert f"| {CASE} | lockstep | 0 |" in (run / "report.md").read_text()
    assert (run / sil_merge.DELAY_PNG).stat().st_size > 0
    cfg = sil_run.case_config(run, CASE)
    analytic = sil_run.delay_analysis(run, cfg, *sil_run.load_source(run, cfg))
    assert analytic(CASE, 0) == float(mine[0]["analytic_sampled"]) != analytic(CASE, 1)


@pytest.fixture(scope="module")
def c_client(tmp_path_factory):
    cc = shutil.which("cc")
    if cc is None:
        pytest.skip("no system C compiler (cc)")
    exe = tmp_path_factory.mktemp("cclient") / "sil_client"
    res = subprocess.run([cc, "-std=c11", "-D_POSIX_C_SOURCE=200809L", "-O2", "-Wall", "-Wextra", "-Werror",
                          "-o", str(exe), str(C_CLIENT)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    return exe


def test_lockstep_c_client_matches_simulate(identified, c_client, capsys):
    run, ctrl = identified
    rc, err = run_cli(["simulate", "--run", str(run), "--case", CASE, "--duration-s", DURATION], capsys)
    assert rc == 0, err
    ref = signals(newest(run, "simulations"))
    rc, err, out = sil(run, f"{c_client} {ctrl}", capsys)
    assert rc == 0, err
    got = signals(out)
    for key in ("/signals/w", "/signals/v"):
        np.testing.assert_array_equal(got[key], ref[key])
    # (1) the client's arithmetic: numpy's controller on the z the C client received
    doc = json.loads(ctrl.read_text())
    a, b, c, d = (np.array(doc[k]) for k in "ABCD")
    x, u_np = ref["/signals/xhat"][0], np.empty_like(got["/signals/u"])
    for k, z in enumerate(got["/signals/z"]):
        u_np[k] = c @ x + d @ z
        x = a @ x + b @ z
    assert 0 < rel(got["/signals/u"], u_np) <= C_U_RTOL, rel(got["/signals/u"], u_np)
    # (2) u against harness simulate
    assert rel(got["/signals/u"], ref["/signals/u"]) <= C_U_RTOL, rel(got["/signals/u"], ref["/signals/u"])
    # (3) y against the floor: numpy's client with one force moved by one ulp at one tick
    nudge = float(np.spacing(np.abs(ref["/signals/u"] + ref["/signals/w"]).max()))  # one ulp of the largest force
    rc, err, floor_out = sil(run, f"{sys.executable} {FAULT_CLIENT} {ctrl} nudge={nudge!r} {NUDGE_TICK}", capsys)
    assert rc == 0, err
    floor = signals(floor_out)
    moved = np.nonzero(np.any(floor["/signals/u"] + floor["/signals/w"] != ref["/signals/u"] + ref["/signals/w"], 1))[0]
    assert moved[0] == NUDGE_TICK and np.array_equal(floor["/signals/y"][:NUDGE_TICK + 1],
                                                     ref["/signals/y"][:NUDGE_TICK + 1])
    y_floor, y_c = rel(floor["/signals/y"], ref["/signals/y"]), rel(got["/signals/y"], ref["/signals/y"])
    assert y_floor > 0 and 0 < y_c <= C_Y_FLOOR_FACTOR * y_floor, f"C client y {y_c:.3g}, one-ulp floor {y_floor:.3g}"


FAULT_WORDS = {"eof": "EOF", "hang": "hangs", "malformed": "malformed", "unknown_type": "unknown message type 9",
               "huge_frame": "announcing", "dims": "wrong dimensions", "tick": "wrong tick", "nan": "u[1] = nan",
               "inf": "u[0] = inf", "goodbye": "operator stop"}


@pytest.mark.parametrize("fault", sorted(FAULT_WORDS))
def test_fault_ends_cleanly(identified, fault, capsys):
    run, ctrl = identified
    rc, err, out = sil(run, f"{sys.executable} {FAULT_CLIENT} {ctrl} {fault} {FAULT_TICK}", capsys,
                       "--tick-timeout-s", "0.5")
    assert rc == cli.EXIT_CONTROLLER_FAULT, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("harness: controller fault: "), err
    assert FAULT_WORDS[fault] in lines[0] and f"tick {FAULT_TICK}" in lines[0], lines[0]
    got = signals(out)
    assert got["/signals/y"].shape[0] == BLOCK and got["/sil/timing"].shape[0] == BLOCK  # every whole block
    rec = read_recording(next((out / "closed_loop").glob("*.mcap")))
    for topic, cls in ((sil_run.TOPIC_SENSOR, pb.Sensor), (sil_run.TOPIC_ACTUATOR, pb.Actuator)):
        # the whole block's wire messages too, and none of the block the fault cut short
        assert [cls.FromString(d).tick for d in rec.messages[topic][3]] == list(range(BLOCK)), topic
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "failed" and FAULT_WORDS[fault] in manifest["error"]
    assert not list(out.rglob("*partial*"))


def test_other_protocol_version_is_refused(identified, capsys, tmp_path):
    run, ctrl = identified
    log = tmp_path / "client.err"
    cmd = f"sh -c '{sys.executable} {FAULT_CLIENT} {ctrl} version 0 2> {log}'"
    rc, err, out = sil(run, cmd, capsys)
    assert rc == cli.EXIT_CONTROLLER_FAULT
    assert len(err.strip().splitlines()) == 1 and "protocol version 99" in err and "refused" in err
    assert "refused: the controller speaks protocol version 99" in log.read_text()  # the client was told why
    assert json.loads((out / "manifest.json").read_text())["status"] == "failed"


def test_realtime_reports_latency_and_misses(identified, capsys):
    run, ctrl = identified
    rc, err = run_cli(["sil", str(run), "--case", CASE, "--duration-s", "2", "--realtime", "--controller-cmd",
                       f"{sys.executable} {PY_CLIENT} {ctrl}"], capsys)
    assert rc == 0, err
    out = newest(run, sil_run.SIL_DIR)
    t = json.loads((out / sil_run.SIL_JSON).read_text())["timing"]
    assert t["ticks"] == 1980 and 0 <= t["misses"] <= t["ticks"] and t["answered"] + t["misses"] == t["ticks"]
    assert 0 < t["round_trip_p50_us"] <= t["round_trip_p99_us"] <= t["round_trip_max_us"]
    assert 0 < t["compute_p50_us"] and 0 < t["realtime_factor"] < 2  # paced: about 1, never much faster
    got = signals(out)
    interval, missed = got["/sil/timing"][1:, 0], got["/sil/missed"][:, 0]
    assert np.all(interval > 0) and set(np.unique(missed)) <= {0.0, 1.0} and int(missed.sum()) == t["misses"]


def test_delay_tick_sil_equals_in_process_delayed_loop(identified, capsys):
    """--delay-ticks 1: the server holds the client's u for a tick; the in-process loop does it by
    augmenting the controller (``moms.delay``: [0, I] picks the held force, exactly). Same samples."""
    run, ctrl = identified
    rc, err = run_cli(["simulate", "--run", str(run), "--case", CASE, "--duration-s", DURATION, "--delay-ticks", "1"],
                      capsys)
    assert rc == 0, err
    ref = signals(newest(run, "simulations"))
    rc, err, out = sil(run, f"{sys.executable} {PY_CLIENT} {ctrl}", capsys, "--delay-ticks", "1")
    assert rc == 0, err
    got = signals(out)
    for key in ("/signals/y", "/signals/u", "/signals/z"):
        np.testing.assert_array_equal(got[key], ref[key], err_msg=key)
    assert ref["/signals/xhat"].shape[1] == 12 + 3  # the controller state and the held force
    np.testing.assert_array_equal(ref["/signals/u"][1:], ref["/signals/xhat"][1:, 12:])
    assert json.loads((out / sil_run.SIL_JSON).read_text())["delay_ticks"] == 1


def test_tcp_transport_gives_the_same_samples(identified, capsys):
    run, ctrl = identified
    rc, err, unix = sil(run, f"{sys.executable} {PY_CLIENT} {ctrl}", capsys)
    assert rc == 0, err
    rc, err, tcp = sil(run, f"{sys.executable} {PY_CLIENT} {ctrl} {{address}}", capsys, "--tcp", "127.0.0.1:0")
    assert rc == 0, err
    a, b = signals(unix), signals(tcp)
    for key in ("/signals/y", "/signals/u"):
        np.testing.assert_array_equal(a[key], b[key])


def test_sigint_ends_server_and_client(identified, tmp_path):
    """Ctrl-C (SIGINT to the server) mid-run: the client is sent a Goodbye and ends, the server exits 130
    with the MCAP finished and the manifest 'incomplete'."""
    run, ctrl = identified
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "harness", "sil", str(run), "--case", CASE, "--duration-s", "60",
                             "--controller-cmd", f"{sys.executable} {PY_CLIENT} {ctrl}"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.monotonic()
        for line in proc.stdout:
            if "connected" in line or time.monotonic() - t0 > 60:
                break
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert rc == cli.EXIT_INTERRUPTED, proc.stderr.read()
    out = newest(run, sil_run.SIL_DIR)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "incomplete" and manifest["summary"]["sil"]["client_exit_status"] is not None
    assert signals(out)["/signals/y"].shape[0] % BLOCK == 0


def tree(d: Path) -> dict[str, object]:
    """Every path under ``d`` with its size and modification time (a write changes the mtime)."""
    return {str(p.relative_to(d)): (p.stat().st_size, p.stat().st_mtime_ns) if p.is_file() else "dir"
            for p in sorted(d.rglob("*"))}


BAD_SIL = [
    ("socket exists", lambda d: ["--socket", str(d / "ctrl.json")]),
    ("socket directory missing", lambda d: ["--socket", str(d / "nowhere" / "s.sock")]),
    ("socket path too long", lambda d: ["--socket", "/tmp/" + "x" * 120]),
    ("socket and tcp", lambda d: ["--socket", str(d / "s.sock"), "--tcp", "127.0.0.1:0"]),
    ("tcp without port", lambda d: ["--tcp", "localhost"]),
    ("command not found", lambda d: ["--controller-cmd", "no-such-controller-program x"]),
    ("command unbalanced quote", lambda d: ["--controller-cmd", "python3 'x"]),
    ("deadline negative", lambda d: ["--deadline-s", "-1"]),
    ("tick timeout zero", lambda d: ["--tick-timeout-s", "0"]),
    ("delay-aware with delay 0", lambda d: ["--delay-ticks", "0", "--delay-aware"]),
    ("case unknown method", lambda d: ["--case", "LQR:12:collocated"]),
    ("case above the identified order", lambda d: ["--case", "MOMS:100:collocated"]),
]


@pytest.mark.parametrize("make", [b[1] for b in BAD_SIL], ids=[b[0] for b in BAD_SIL])
def test_bad_sil_input_is_one_line_and_creates_nothing(identified, make, capsys):
    run, ctrl = identified
    before = tree(run.parent)
    argv = ["sil", str(run), "--case", CASE, "--controller-cmd", f"{sys.executable} {PY_CLIENT} {ctrl}",
            *make(run.parent)]
    rc, err = run_cli(argv, capsys)
    assert rc == cli.EXIT_USAGE and len(err.strip().splitlines()) == 1 and err.startswith("harness: error: "), err
    assert tree(run.parent) == before


def test_bad_export_input_is_one_line(identified, capsys):
    run, ctrl = identified
    for argv in (["--out", str(ctrl)], ["--out", str(run / "nowhere" / "c.json")], ["--case", "MOMS:7:collocated"]):
        before = tree(run.parent)
        full = ["export-controller", str(run), "--case", CASE, "--out", str(run.parent / "new.json")]
        full[full.index(argv[0]) + 1] = argv[1]
        rc, err = run_cli(full, capsys)
        assert rc == cli.EXIT_USAGE and len(err.strip().splitlines()) == 1, err
        assert tree(run.parent) == before


def test_example_clients_are_small_and_self_contained():
    """Templates a user copies: each under 150 lines; Python needs numpy only, C libc / POSIX only."""
    import ast
    import re

    assert len(PY_CLIENT.read_text().splitlines()) < 150 and len(C_CLIENT.read_text().splitlines()) < 150
    tree_ = ast.parse(PY_CLIENT.read_text())
    imported = {a.name.split(".")[0] for n in ast.walk(tree_) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module.split(".")[0] for n in ast.walk(tree_) if isinstance(n, ast.ImportFrom)}
    assert imported - set(sys.stdlib_module_names) == {"numpy"}
    headers = set(re.findall(r"#include <([^>]+)>", C_CLIENT.read_text()))
    assert headers <= {"arpa/inet.h", "netdb.h", "netinet/in.h", "netinet/tcp.h", "poll.h", "sched.h", "stdint.h",
                       "stdio.h", "stdlib.h", "string.h", "sys/socket.h", "sys/un.h", "time.h", "unistd.h"}


def test_tcp_port_in_use_is_refused_before_anything_is_created(identified, capsys):
    import socket

    run, ctrl = identified
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        before = tree(run.parent)
        rc, err = run_cli(["sil", str(run), "--case", CASE, "--tcp", f"127.0.0.1:{busy.getsockname()[1]}"], capsys)
    assert rc == cli.EXIT_USAGE and "cannot listen on tcp:127.0.0.1:" in err and len(err.strip().splitlines()) == 1
    assert tree(run.parent) == before


def test_replay_of_a_sil_record_has_the_latency_panel(identified, capsys, tmp_path):
    """``harness replay`` rebuilds the view from the SIL MCAP alone, the timing signals included."""

    run, ctrl = identified
    rc, err, out = sil(run, f"{sys.executable} {PY_CLIENT} {ctrl}", capsys)
    assert rc == 0, err
    rrd = tmp_path / "view.rrd"
    rc, err = run_cli(["replay", str(next((out / "closed_loop").glob("*.mcap"))), "--save", str(rrd)], capsys)
    assert rc == 0, err
    entities = {e for e, _ in rrd_rows(rrd)}
    assert any(e.startswith(sil_run.TOPIC_TIMING) for e in entities), sorted(entities)
    assert any(e.startswith(sil_run.TOPIC_MISSED) for e in entities)
