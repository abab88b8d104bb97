"""Benchmark: the impulse tests in ``mujoco.rollout`` against the stepwise loop and a bare ``mj_step`` loop.

Model: the 36-DOF truss as the harness runs it (``harness.stages.plant`` with the
default config: RK4, h = 1e-4 s, 0.1 % modal damping); the default impulse
config (3 inputs, 1 kHz, ``--seconds`` of record, default 10 s: 3 x 100 001 RK4
steps). All cases run in this process, interleaved repeat by repeat (so drifts
of this shared VM's load hit all alike); the median (and the best) of
``--repeat`` runs is reported, and per repeat each case's time over the bare
run of the same repeat ("paired"):

* ``bare``: ``mujoco.mj_step(m, d, nstep=n_sub)`` once per sample, one input after
  another, on one thread, no damping callback: MuJoCo alone, undamped, the same
  steps as the tests (the reference of ``ratio_vs_bare``).
* ``bare + damping``: the same inside ``harness.sim.plant.modal_damping``.
* ``stepwise``: ``tests/oracles.py``'s ``simulate_impulses_stepwise`` (the former
  harness path: a Python loop of mj_forward, read, set ctrl, ``mj_step(nstep=n_sub)``).
* ``rollout, 1 thread``: ``simulate_impulses(threads=1)``: the C loop alone.
* ``rollout``: ``simulate_impulses`` with its default threads (one per input, at
  most one per core): what the stage runs.
* ``stage, stepwise`` / ``stage``: the whole impulse stage (``harness.stages.impulse.impulse``:
  tests, exact ZOH Markov parameters of the truth, noise), with the stepwise
  simulation patched in (the stage before) and as it is (after).

Each run's result is compared with the stepwise one (bitwise, and the max relative
difference is reported). Besides wall time, each case's CPU time (``time.process_time``:
all threads of this process) is reported: on a machine loaded by other work the wall
times mostly measure the load, while CPU time per case still compares the work done.
And an *idle-core estimate* of the wall time (``ThreadCpu``): the calling thread's CPU
time plus the largest CPU time of one rollout pool thread, i.e. the wall time with a core
per thread, which this shared machine cannot show while others' jobs take the cores
(rollout's calls are balanced, one equal chunk per thread, so waiting inside a call is
small). It is an estimate from CPU times, labelled as such. Ratios are speed ratios: time of the reference over the
case's time (> 1: the case is faster). ``ratio_vs_bare`` = bare / rollout,
``ratio_vs_stepwise`` = stepwise / rollout, ``stage_ratio`` = stage before / stage after.
Timings on a shared machine: the load average before and after is reported.

Measured here (2 cores, MuJoCo 4.1.0, 10 s records, bit-identical results throughout): in a
quiet moment (load average 1.4, median of 3) the impulse stage took 8.07 s before and 4.18 s
after (1.93x; rollout 1.70x the stepwise path, 1.61x the bare loop; one thread alone 1.08x
the stepwise path); under the other engineers' load (load average 8-10, median of 5) the wall
times were all ~18 s (stage 1.05x) while the idle-core estimate gave 2.07x, which the quiet
run's best times confirm (rollout 4.00 s measured vs 3.93 s estimated).

Usage::

    python benchmarks/bench_impulse.py                        # 10 s records, 5 repeats
    python benchmarks/bench_impulse.py --seconds 2 --repeat 3 --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path
from unittest import mock

import harness  # noqa: F401  (first: pins BLAS to one thread before numpy is imported)

DEFAULT_REPEAT = 5
SEED = 20_261_216
#: Seconds between two readings of the per-thread CPU times (``ThreadCpu``): the rollout pool's threads
#: end with their call, so each one's CPU time is its last reading, at most this much short.
WATCH_S = 0.05


class ThreadCpu:
    """CPU time of each thread of this process while a ``with`` block runs (Linux ``/proc/self/task``).

    ``critical_s`` after the block: the calling thread's CPU time plus the largest CPU time of a
    thread started during the block (a rollout pool thread), i.e. the wall time the block would
    take with a core of its own per thread; ``None`` where ``/proc`` is missing.
    """

    def __init__(self):
        self._stop = threading.Event()
        self._watcher = threading.Thread(target=self._watch, daemon=True)
        self._tick_s = 1.0 / os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else None
        self.critical_s = None

    @staticmethod
    def _read():
        out = {}
        try:
            tids = os.listdir("/proc/self/task")
        except OSError:
            return None
        for tid in tids:
            try:
                with open(f"/proc/self/task/{tid}/stat") as fh:
                    fields = fh.read().rsplit(")", 1)[1].split()
            except OSError:  # the thread ended meanwhile
                continue
            out[int(tid)] = int(fields[11]) + int(fields[12])  # utime + stime, clock ticks
        return out

    def _watch(self):
        while not self._stop.wait(WATCH_S):
            now = self._read() or {}
            for tid, ticks in now.items():
                if tid not in self._start:
                    self._last[tid] = ticks

    def __enter__(self):
        self._main = threading.get_native_id()
        self._start = self._read()
        self._last = {}
        if self._start is not None:
            self._watcher.start()
        return self

    def __exit__(self, *exc):
        if self._start is None:
            return
        self._stop.set()
        self._watcher.join()
        end = self._read() or {}
        for tid, ticks in end.items():
            if tid not in self._start:
                self._last[tid] = ticks
        self._last.pop(self._watcher.native_id, None)
        main = end.get(self._main, 0) - self._start.get(self._main, 0)
        self.critical_s = (main + max(self._last.values(), default=0)) * self._tick_s


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=None,
                   help="record length, s (default: the config's impulse.duration_s)")
    p.add_argument("--repeat", type=int, default=DEFAULT_REPEAT, help="repeats per case (default %(default)s)")
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    import dataclasses

    import mujoco
    import numpy as np

    from harness.config import Config
    from harness.sim import impulse as sim
    from harness.sim.plant import modal_damping
    from harness.stages import impulse as stage
    from harness.stages.plant import plant as plant_stage
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the stepwise reference is a test oracle
    from oracles import simulate_impulses_stepwise

    cfg = Config()
    icfg = cfg.impulse if args.seconds is None else dataclasses.replace(cfg.impulse, duration_s=args.seconds)
    p = plant_stage(cfg)
    plant, m = p.mujoco_plant, p.mujoco_plant.model
    rate, seconds = icfg.sample_rate_hz, icfg.duration_s
    n_sub = round(1.0 / rate / plant.timestep_s)
    n_t = sim.n_samples(sample_rate_hz=rate, duration_s=seconds)
    n_u = len(plant.actuator_ids)
    n_steps = n_u * (n_t - 1) * n_sub  # the tests' integrating steps (rollout takes one more per input)
    threads = sim.default_threads(n_u)
    reference = simulate_impulses_stepwise(plant, sample_rate_hz=rate, duration_s=seconds)
    diffs = {}

    def check(name, Y):
        same = bool(np.array_equal(Y, reference))
        rel = float(np.abs(Y - reference).max() / np.abs(reference).max())
        prev = diffs.get(name, (True, 0.0))
        diffs[name] = (prev[0] and same, max(prev[1], rel))

    def bare():
        d = mujoco.MjData(m)
        for act in plant.actuator_ids:
            mujoco.mj_resetData(m, d)
            d.ctrl[act] = sim.PULSE_N
            for _ in range(n_t - 1):
                mujoco.mj_step(m, d, nstep=n_sub)
                d.ctrl[act] = 0.0

    def bare_damped():
        with modal_damping(plant):
            bare()

    def timed(name, f):
        def run():
            with ThreadCpu() as tc:
                t0, c0 = time.perf_counter(), time.process_time()
                Y = f()
                wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            if Y is not None:
                check(name, Y)
            return wall, cpu, tc.critical_s
        return run

    def stepwise_as_stage_calls(plant_, *, sample_rate_hz, duration_s, threads, progress, cancel):
        return simulate_impulses_stepwise(plant_, sample_rate_hz=sample_rate_hz, duration_s=duration_s)

    def stage_run():
        return stage.impulse(p, icfg, rng=np.random.default_rng(SEED), seed=SEED).Y_clean

    def stage_stepwise():
        with mock.patch.object(stage, "simulate_impulses", stepwise_as_stage_calls):
            return stage_run()

    cases = {
        "bare": timed("bare", bare),
        "bare + damping": timed("bare + damping", bare_damped),
        "stepwise": timed("stepwise", lambda: simulate_impulses_stepwise(plant, sample_rate_hz=rate,
                                                                             duration_s=seconds)),
        "rollout, 1 thread": timed("rollout, 1 thread", lambda: sim.simulate_impulses(
            plant, sample_rate_hz=rate, duration_s=seconds, threads=1)),
        "rollout": timed("rollout", lambda: sim.simulate_impulses(plant, sample_rate_hz=rate, duration_s=seconds)),
        "stage, stepwise": timed("stage, stepwise", stage_stepwise),
        "stage": timed("stage", stage_run),
    }
    load_before = os.getloadavg()
    times = {name: [] for name in cases}
    cpu = {name: [] for name in cases}
    critical = {name: [] for name in cases}
    for _ in range(args.repeat):
        for name, f in cases.items():
            wall, c, crit = f()
            times[name].append(wall)
            cpu[name].append(c)
            critical[name].append(crit)
    load_after = os.getloadavg()
    med_cpu = {name: float(np.median(t)) for name, t in cpu.items()}
    cpu_vs_stepwise = {name: t / med_cpu["stepwise"] for name, t in med_cpu.items()}
    med_crit = {name: float(np.median(t)) if None not in t else None for name, t in critical.items()}
    crit_speed_vs_stepwise = {name: med_crit["stepwise"] / t if t and med_crit["stepwise"] else None
                              for name, t in med_crit.items()}
    crit_speed_vs_bare = {name: med_crit["bare"] / t if t and med_crit["bare"] else None
                          for name, t in med_crit.items()}
    med = {name: float(np.median(t)) for name, t in times.items()}
    best = {name: float(np.min(t)) for name, t in times.items()}
    steps_s = {name: n_steps / t for name, t in med.items()}
    vs_bare = {name: med["bare"] / t for name, t in med.items()}
    vs_bare_best = {name: best["bare"] / t for name, t in best.items()}
    vs_bare_paired = {name: float(np.median(np.array(times["bare"]) / np.array(t))) for name, t in times.items()}
    vs_stepwise = {name: med["stepwise"] / t for name, t in med.items()}
    stage_ratio = med["stage, stepwise"] / med["stage"]
    stage_ratio_paired = float(np.median(np.array(times["stage, stepwise"]) / np.array(times["stage"])))

    def fmt(x, spec):
        return format(x, spec) if x is not None else format("-", spec[:-2].split(".")[0] + "s")

    print(f"Impulse benchmark: {n_u} inputs x {n_t} samples at {rate:g} Hz ({seconds:g} s), {n_steps} "
          f"{cfg.physics.integrator} steps of {plant.timestep_s:g} s in all; rollout on {threads} threads; "
          f"median (best) of {args.repeat}; MuJoCo {mujoco.__version__}, numpy {np.__version__}, "
          f"{os.cpu_count()} CPUs, load average {load_before[0]:.2f} before, {load_after[0]:.2f} after")
    print(f"  {'case':18s} {'median s':>9s} {'best s':>8s} {'steps/s':>9s} {'x bare':>7s} {'x bare (paired)':>15s} "
          f"{'x stepwise':>10s} {'CPU s':>7s} {'CPU / stepwise':>14s} {'idle-core s':>11s} {'x stepwise':>10s}"
          f"  same bits as stepwise")
    for name in cases:
        same = diffs.get(name)
        same_txt = "-" if same is None else ("yes" if same[0] else f"NO (max rel diff {same[1]:.1e})")
        print(f"  {name:18s} {med[name]:9.3f} {best[name]:8.3f} {steps_s[name]:9.0f} {vs_bare[name]:7.2f} "
              f"{vs_bare_paired[name]:15.2f} {vs_stepwise[name]:10.2f} {med_cpu[name]:7.2f} {cpu_vs_stepwise[name]:14.2f}"
              f" {fmt(med_crit[name], '11.2f')} {fmt(crit_speed_vs_stepwise[name], '10.2f')}  {same_txt}")
    print(f"  rollout: {vs_bare['rollout']:.2f} x the bare loop's speed, {vs_stepwise['rollout']:.2f} x the stepwise "
          f"path's; impulse stage {med['stage, stepwise']:.2f} s -> {med['stage']:.2f} s ({stage_ratio:.2f} x, "
          f"paired {stage_ratio_paired:.2f} x)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(dict(seconds=seconds, sample_rate_hz=rate, n_inputs=n_u, n_samples=n_t, n_steps=n_steps,
                           threads=threads, repeat=args.repeat, cpus=os.cpu_count(),
                           load_average_before=load_before, load_average_after=load_after,
                           times_s=times, median_s=med, best_s=best, steps_per_s=steps_s,
                           cpu_s=cpu, median_cpu_s=med_cpu, cpu_vs_stepwise=cpu_vs_stepwise,
                           idle_core_estimate_s=critical, median_idle_core_estimate_s=med_crit,
                           idle_core_speed_vs_stepwise=crit_speed_vs_stepwise,
                           idle_core_speed_vs_bare=crit_speed_vs_bare,
                           idle_core_ratio_vs_stepwise=crit_speed_vs_stepwise["rollout"],
                           idle_core_ratio_vs_bare=crit_speed_vs_bare["rollout"],
                           idle_core_stage_ratio=(med_crit["stage, stepwise"] / med_crit["stage"]
                                                  if med_crit["stage"] and med_crit["stage, stepwise"] else None),
                           speed_vs_bare=vs_bare, speed_vs_bare_best=vs_bare_best, speed_vs_bare_paired=vs_bare_paired,
                           speed_vs_stepwise=vs_stepwise,
                           ratio_vs_bare=vs_bare["rollout"], ratio_vs_bare_paired=vs_bare_paired["rollout"],
                           ratio_vs_stepwise=vs_stepwise["rollout"],
                           ratio_1thread_vs_stepwise=vs_stepwise["rollout, 1 thread"],
                           stage_before_s=med["stage, stepwise"], stage_after_s=med["stage"],
                           stage_ratio=stage_ratio, stage_ratio_paired=stage_ratio_paired,
                           same_bits_as_stepwise={k: v[0] for k, v in diffs.items()},
                           max_rel_diff_vs_stepwise={k: v[1] for k, v in diffs.items()}), fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
