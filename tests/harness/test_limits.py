"""Every input checked before work starts, its size included (issue 19, item 2), and the issue's
traceback reproductions (item 5): each is one line naming the key and the limit, exit 2, and
nothing written.
"""

from __future__ import annotations

import contextlib
import io
import resource
import subprocess
import time
import uuid

import pytest

from harness import cli, limits
from harness.cancel import Cancelled, CancelToken, call_interruptible

pytestmark = [pytest.mark.mujoco]


def run_cli(argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = cli.main(argv)
        except SystemExit as e:
            rc = e.code
    return rc, err.getvalue()


def one_line(rc: int, err: str, *needles: str) -> None:
    lines = err.splitlines()
    assert rc == cli.EXIT_USAGE, err
    assert len(lines) == 1 and lines[0].startswith("harness: error: ") and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], (n, lines[0])


RUN_CONFIGS = [
    # (id, TOML, what the line must name)
    ("order 2000", "identification.order = 2000\n", ["identification.order", "600"]),
    ("order sweep to 10^12", "identification.order_sweep_max = 1000000000000\n", ["order", "600"]),
    ("timestep 1e-7", "physics.timestep_s = 1e-7\n", ["physics.timestep_s", "far below", "h >="]),
    ("timestep 1e-300", "physics.timestep_s = 1e-300\n", ["physics.timestep_s", "magnitude"]),
    ("rho_max 1e300", "control.rho_max = 1e300\n", ["control.rho_max", "1e+100"]),
    ("workers 10000", "workers = 10000\n", ["workers = 10000", "at most"]),
    ("1000 bays", "truss.n_bays = 1000\n", ["truss.n_bays", "at most"]),
    ("a 10^9 s record", "impulse.duration_s = 1e9\n", ["impulse.duration_s", "GiB"]),
    ("a Hankel matrix beyond memory", "[impulse]\nduration_s = 300.0\n[identification]\nhankel_block_rows = 100000\n"
     "hankel_block_cols = 100000\n", ["Hankel", "GiB", "budget"]),
    ("n_rho 10^9", "control.n_rho = 1000000000\n", ["control.n_rho", "1000"]),
    ("n_batches 10^9", "closed_loop.n_batches = 1000000000\n", ["closed_loop.n_batches"]),
]


@pytest.mark.parametrize(("toml", "needles"), [c[1:] for c in RUN_CONFIGS], ids=[c[0] for c in RUN_CONFIGS])
def test_sizes_are_refused_before_work(tmp_path, toml, needles):
    (tmp_path / "c.toml").write_text(toml)
    t0 = time.monotonic()
    rc, err = run_cli(["run", "--config", str(tmp_path / "c.toml"), "--out", str(tmp_path / "r")])
    one_line(rc, err, *needles)
    assert time.monotonic() - t0 < 5.0
    assert not (tmp_path / "r").exists()


def test_worker_bound_follows_cores_and_open_files():
    n, why = limits.max_workers()
    assert 1 <= n <= limits.WORKERS_PER_CORE * (len(__import__("os").sched_getaffinity(0)))
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    try:  # a low open-file limit lowers the bound
        resource.setrlimit(resource.RLIMIT_NOFILE, (limits.FDS_RESERVED + 2 * limits.FDS_PER_WORKER, hard))
        assert limits.max_workers()[0] == 2
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))


CAMPAIGNS = [
    ("group = [1, 2]", "[campaign]\ngroup = [1, 2]\n", ["campaign.group[0]", "table"]),
    ("seeds = 10^7", "[campaign]\nseeds = 10000000\n", ["10000000", "at most 10000"]),
    ("duplicate seeds", "[campaign]\nseeds = [7, 7]\n", ["7", "more than once"]),
    ("a grid over seed", '[campaign]\nseeds = 2\n[campaign.grid]\nseed = [1, 2]\n', ["'seed'", "[campaign] seeds"]),
    ("a grid over workers", '[campaign]\n[campaign.grid]\nworkers = [1, 2]\n', ["'workers'"]),
    ("a cell id too long", '[campaign]\nstages = ["plant"]\n[campaign.grid]\n"truss.extra_sensors" = [["b9_x", '
     + ", ".join(['"t7_z"'] * 40) + "]]\n", ["cell id", "bytes"]),
]


@pytest.mark.parametrize(("toml", "needles"), [c[1:] for c in CAMPAIGNS], ids=[c[0] for c in CAMPAIGNS])
def test_campaign_inputs_are_refused_before_work(tmp_path, toml, needles):
    (tmp_path / "c.toml").write_text(toml)
    rc, err = run_cli(["campaign", "--config", str(tmp_path / "c.toml"), "--out", str(tmp_path / "camp"),
                       "--workers", "1"])
    one_line(rc, err, *needles)
    assert not (tmp_path / "camp").exists()


@pytest.mark.parametrize(("argv", "needles"), [
    (["--workers", "10000"], ["--workers = 10000", "at most"]),
    (["--scheduler", "junk"], ["--scheduler 'junk'", "tcp://HOST:PORT"]),
    (["--scheduler", "tcp://127.0.0.1:99999"], ["port"]),
    (["--scheduler", "tcp://127.0.0.1:1"], ["cannot connect", "3 s"]),
], ids=["workers 10000", "scheduler junk", "scheduler port", "scheduler unreachable"])
def test_campaign_arguments(tmp_path, argv, needles):
    """The issue: `--scheduler junk` was a ValueError traceback; `tcp://127.0.0.1:1` was refused after 22 s and
    after writing the campaign directory; `--workers 10000` gave 21,744 tracebacks."""
    (tmp_path / "c.toml").write_text('[campaign]\nseeds = 1\nstages = ["plant"]\n')
    t0 = time.monotonic()
    rc, err = run_cli(["campaign", "--config", str(tmp_path / "c.toml"), "--out", str(tmp_path / "camp"), *argv])
    one_line(rc, err, *needles)
    assert time.monotonic() - t0 < 5.0
    assert not (tmp_path / "camp").exists()


def test_long_path_components_and_paths(tmp_path):
    """The issue: `--out` with a 256-character component was `OSError: File name too long`."""
    rc, err = run_cli(["run", "--stages", "plant", "--out", str(tmp_path / ("a" * 256))])
    one_line(rc, err, "256 bytes", "255")
    rc, err = run_cli(["run", "--stages", "plant", "--out", str(tmp_path) + "/d" * 2100])
    one_line(rc, err, "bytes long")
    rc, err = run_cli(["campaign", "--out", str(tmp_path / ("c" * 250)), "--workers", "1"])
    one_line(rc, err, "component")
    assert list(tmp_path.iterdir()) == []


def test_replay_save_into_a_read_only_directory(tmp_path):
    """The issue: `replay --save` into a read-only directory was a traceback (a Rerun RuntimeError)."""
    mcap = tmp_path / "x.mcap"
    mcap.write_bytes(b"\x89MCAP0\r\n")  # never read: the directory is refused first
    ro = tmp_path / f"ro-{uuid.uuid4().hex[:6]}"
    ro.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(ro)], capture_output=True)
    if r.returncode != 0:
        pytest.skip("cannot mount a read-only tmpfs here (and root ignores permission bits)")
    try:
        rc, err = run_cli(["replay", str(mcap), "--save", str(ro / "v.rrd")])
    finally:
        subprocess.run(["umount", str(ro)], check=False)
    one_line(rc, err, "not writable")


def test_call_interruptible_returns_within_a_slice():
    """A computation stuck in one long C call (here a 3 s sleep) still yields to a cancellation at once."""
    token = CancelToken()
    t0 = time.monotonic()
    threading_timer = __import__("threading").Timer(0.2, token.cancel)
    threading_timer.start()
    with pytest.raises(Cancelled):
        call_interruptible(time.sleep, 3.0, cancel=token)
    assert time.monotonic() - t0 < 0.2 + 0.5
    assert call_interruptible(sum, [1, 2], cancel=CancelToken()) == 3
    with pytest.raises(ZeroDivisionError):
        call_interruptible(divmod, 1, 0, cancel=CancelToken())
