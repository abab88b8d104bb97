"""Benchmark: lockstep SIL (Python and C example clients) against the in-process loop; real-time run.

One identified run (``--run``, or a small one made in a temporary directory: 2 s of impulse data,
ERA order 70, ~15 s), one case (``--case``, default MOMS:12:collocated). Per repeat, interleaved
(so drifts of this shared VM hit all alike): ``harness simulate`` (the in-process loop), ``harness
sil`` with ``examples/sil_client.py`` and with ``examples/sil_client.c`` (compiled here with ``cc
-O2``), each ``--seconds`` simulated, all with the same recording (MCAP), twin and statistics. Speed
is the case's ``ticks_per_s`` (ticks over the wall time of ``run_case``: loop, recording, twin;
not the process start or the planning). Reported: medians over repeats, and the paired ratios (each
repeat's SIL speed over the same repeat's in-process speed), median over repeats: ``ratio_python``
(target >= 0.75) and ``ratio_c`` (target >= 0.9), with the clients as shipped (they poll for up to
2 ms before a blocking read); ``ratio_python_blocking`` and ``ratio_c_blocking`` with
``MOMS_SIL_SPIN_US=0`` (a blocking read at once: a process wake-up per tick); and
``ratio_best_of_repeats``, the fastest SIL repeat over the fastest in-process one (the least
disturbed by other work on the machine, as ``timeit`` takes the minimum).

Then, unless ``--realtime-s 0``, one real-time run of ``--realtime-s`` s (default 60) at the
controller rate with the C client: misses, round-trip p50 / p99 / max, the client's compute time
and the realized real-time factor. Load averages before and after are reported: on a shared
machine real-time figures are only as good as the machine was idle.

Usage::

    python benchmarks/bench_sil.py --json out.json                 # 5 s x 5 repeats, then 60 s real time
    python benchmarks/bench_sil.py --run recordings/<run> --seconds 10 --repeat 5 --realtime-s 0
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import harness  # noqa: F401  (first: pins BLAS to one thread before numpy is imported)
from harness import cli

ROOT = Path(__file__).resolve().parents[1]
#: The example clients' spin before a blocking read (environment variable; their default, us).
SPIN_ENV, SPIN_DEFAULT = "MOMS_SIL_SPIN_US", "2000"
SMALL_RUN_TOML = """\
stages = ["plant", "impulse", "identify"]
[impulse]
duration_s = 2.0
[identification]
hankel_block_rows = 100
hankel_block_cols = 900
order_sweep_min = 68
order_sweep_max = 70
"""


def quiet(argv: list[str]) -> None:
    with contextlib.redirect_stdout(io.StringIO()):
        rc = cli.main(argv)
    if rc != 0:
        raise SystemExit(f"harness {' '.join(argv)} exited {rc}")


def newest(d: Path) -> Path:
    return sorted(d.iterdir())[-1]


def case_speed(out: Path) -> float:
    return float(json.loads((out / "manifest.json").read_text())["summary"]["closed_loop"][0]["ticks_per_s"])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", help="an identified run (default: a small one in a temporary directory)")
    p.add_argument("--case", default="MOMS:12:collocated")
    p.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per lockstep run")
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--realtime-s", dest="realtime_s", type=float, default=60.0, help="0: no real-time run")
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    args = p.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="bench-sil-"))
    try:
        return _bench(args, tmp)
    finally:
        shutil.rmtree(tmp)  # the temporary directory made above: the small run, the controller, the client


def _bench(args: argparse.Namespace, tmp: Path) -> int:
    load_before = os.getloadavg()
    if args.run:
        run = Path(args.run)
    else:
        (tmp / "id.toml").write_text(SMALL_RUN_TOML)
        run = tmp / "run"
        quiet(["run", "--config", str(tmp / "id.toml"), "--out", str(run)])
    ctrl = tmp / "ctrl.json"
    quiet(["export-controller", str(run), "--case", args.case, "--out", str(ctrl)])
    exe = tmp / "sil_client"
    subprocess.run(["cc", "-std=c11", "-D_POSIX_C_SOURCE=200809L", "-O2", "-o", str(exe),
                    str(ROOT / "examples" / "sil_client.c")], check=True)
    py, c = f"{sys.executable} {ROOT / 'examples' / 'sil_client.py'} {ctrl}", f"{exe} {ctrl}"

    def spinning(cmd: str, spin_us: str) -> str:  # the client with its spin set (this process's env is left alone)
        return f"env {SPIN_ENV}={spin_us} {cmd}"

    # the clients as shipped (their default spin, whatever this shell's environment says), and blocking at once
    clients = {"python": spinning(py, SPIN_DEFAULT), "c": spinning(c, SPIN_DEFAULT),
               "python_blocking": spinning(py, "0"), "c_blocking": spinning(c, "0")}
    common = ["--case", args.case, "--duration-s", f"{args.seconds:g}"]
    speeds: dict[str, list[float]] = {"in_process": [], **{name: [] for name in clients}}
    for i in range(args.repeat):
        quiet(["simulate", "--run", str(run), *common])
        speeds["in_process"].append(case_speed(newest(run / "simulations")))
        for name, cmd in clients.items():
            quiet(["sil", str(run), *common, "--controller-cmd", cmd])
            speeds[name].append(case_speed(newest(run / "sil")))
        print(f"repeat {i + 1}/{args.repeat}: " + ", ".join(f"{k} {v[-1]:.0f}" for k, v in speeds.items())
              + " ticks/s", file=sys.stderr)
    paired = {name: statistics.median(s / b for s, b in zip(speeds[name], speeds["in_process"]))
              for name in clients}
    best = {name: max(speeds[name]) / max(speeds["in_process"]) for name in clients}
    result: dict[str, object] = {
        "case": args.case, "seconds": args.seconds, "repeat": args.repeat,
        "ticks_per_s_median": {k: statistics.median(v) for k, v in speeds.items()}, "ticks_per_s": speeds,
        "ratio_python": paired["python"], "ratio_c": paired["c"], "targets": {"ratio_python": 0.75, "ratio_c": 0.9},
        "ratio_python_blocking": paired["python_blocking"], "ratio_c_blocking": paired["c_blocking"],
        "ratio_best_of_repeats": best}
    if args.realtime_s > 0:
        quiet(["sil", str(run), "--case", args.case, "--duration-s", f"{args.realtime_s:g}", "--realtime",
               "--controller-cmd", clients["c"]])
        result["realtime_c"] = json.loads((newest(run / "sil") / "sil.json").read_text())["timing"]
    result["load_average_before_after"] = [load_before, os.getloadavg()]
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
