"""Benchmark: closed-loop simulation speed against a bare ``mj_step`` loop on the same model.

Model: the 36-DOF truss as the harness runs it (``harness.stages.plant`` with the
default config: RK4, h = 1e-4 s, 0.1 % modal damping); controller MOMS N_C = 12
collocated, planned by ``harness.stages.closed_loop.plan_case`` from the exact modes
with the stage's defaults (rho = 0.1, 1 kHz, the paper's weights; noise W = 1,
V = 0.01, Eq. 35, from the design). All cases run in this process,
interleaved repeat by repeat (so drifts of this shared VM hit all alike), and
the median (and the best) of ``--repeat`` runs is reported, and the median over
repeats of each case's time over the bare run of the same repeat ("paired"):

* ``bare``: ``mujoco.mj_step(m, d, nstep=10)`` once per 1 ms tick, no damping
  callback: MuJoCo alone, undamped, the reference of every ratio.
* ``bare + damping``: the same inside ``harness.sim.plant.modal_damping`` (the
  native passive-force callback, evaluated at every RK4 stage): the plant alone.
* ``loop``: ``harness.sim.closed_loop.simulate`` (damping, mj_forward per tick,
  controller, noise, ``mj_step(nstep=10)``), blocks discarded.
* ``loop + record``: the same with the stage's recording per block
  (``harness.io.stage_recordings.record_block``) as the default run records
  (``closed_loop.rerun = "none"``): the MCAP (``McapRecorder``: six signal topics +
  the decimated truss frames), and the Rerun view (``RunView``) on a disabled
  stream (it only collects the view metadata), as ``harness.io.stage_recordings.case_sinks``
  does (without its attachments and metadata).
* ``loop + record + rrd``: the same with the Rerun view saved to an .rrd
  (``closed_loop.rerun = "save"``; by default the .rrd is written on demand by
  ``harness replay --save``). Its encoder runs on background threads, so on a
  loaded 2-core machine it also takes CPU from the loop.

Throughput is given as ticks/s (1 ms controller ticks) and physics steps/s (10
per tick); ratios are physics steps/s over ``bare``. ``ratio_vs_bare`` (the
acceptance number) is ``loop + record`` over ``bare``; target >= 0.9.
``ratio_vs_bare_rrd`` is ``loop + record + rrd`` over ``bare``;
``ratio_damped_vs_bare`` is ``bare + damping`` over ``bare`` (the damping's own cost).
The 1-, 5- and 15-minute load averages before and after are reported (``os.getloadavg``):
on a shared machine the wall-time ratios are only as good as the load was steady. The same
ratios from the process's CPU time (``time.process_time``: all its threads, so the .rrd
encoder's too) are reported as ``ratios_vs_bare_cpu``: they do not count time the process
waited for a core, so they measure the work itself on a loaded machine.

Usage::

    python benchmarks/bench_closed_loop.py                  # 2 s simulated per case, 5 repeats
    python benchmarks/bench_closed_loop.py --seconds 5 --repeat 7 --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import harness  # noqa: F401  (first: pins BLAS to one thread before numpy is imported)

DEFAULT_SECONDS = 2.0
DEFAULT_REPEAT = 5
#: The benchmarked case (``<method>:<n_c>:<feedback>``, as in ``closed_loop.cases``).
CASE = "MOMS:12:collocated"
SEED = 20_261_213
#: ``loop + record`` steps/s over ``bare`` steps/s (the issue's acceptance).
TARGET_RATIO = 0.9


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=DEFAULT_SECONDS,
                   help="simulated time per case and repeat, s (default %(default)s)")
    p.add_argument("--repeat", type=int, default=DEFAULT_REPEAT, help="repeats per case (default %(default)s)")
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    return p.parse_args(argv)


def exact_modes(truth):
    """NormalModes of the exact MuJoCo truth (what a perfect identification would give; as tests/conftest.py)."""
    import numpy as np

    from moms.types import NormalModes

    n = truth.omega_rad_s.size
    return NormalModes(omega_rad_s=truth.omega_rad_s, zeta=truth.zeta, phi_sensors=truth.C_vel @ truth.Phi,
                       phi_inputs=truth.B_force.T @ truth.Phi, Xi=np.diag(2 * truth.zeta * truth.omega_rad_s),
                       collocated=np.arange(truth.B_force.shape[1]), complexity=np.zeros(n))


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    import mujoco
    import numpy as np

    from harness.config import Config, parse_case
    from harness.io import view
    from harness.io.mcap_writer import McapRecorder
    from harness.io.stage_recordings import SIGNAL_TOPICS, record_block, signal_names
    from harness.io.viewer import open_viewer
    from harness.sim import closed_loop
    from harness.sim.plant import modal_damping
    from harness.sim.truss import TrussGeometry
    from harness.stages.closed_loop import CaseResult, plan_case
    from harness.stages.identify import IdentifiedModel
    from harness.stages.plant import plant as plant_stage
    from moms import lqg, mass_stiffness

    cfg = Config()
    p = plant_stage(cfg)
    truss, plant = p.truss, p.mujoco_plant
    modes = exact_modes(p.truth)
    # msv = None: exact modes have no modal singular values (a MOMS case does not need them)
    model = IdentifiedModel(modes=modes, msv=None, moms=mass_stiffness.build_moms(modes))
    plan = plan_case(parse_case(CASE), model, p, cfg.closed_loop, cfg.control,
                     truth_modal=lqg.to_modal_coordinates(p.truth.second_order.state_space()))
    if isinstance(plan, CaseResult):
        raise RuntimeError(f"{CASE}: {plan.status} ({plan.failure or f'spectral radius {plan.spectral_radius:.6f}'}); "
                           "nothing to benchmark")
    ctrl = plan.controller
    period = plan.period_s
    weights = plan.design.continuous.weights
    n_u, n_z = truss.B_force.shape[1], len(plan.feedback_rows)
    m = plant.model
    n_sub = round(period / plant.timestep_s)
    n_ticks = round(args.seconds / period)
    n_steps = n_ticks * n_sub
    geometry = TrussGeometry.from_truss(truss)
    names = signal_names(truss, plan.feedback_rows, ctrl.a.shape[0])
    tmp = Path(tempfile.mkdtemp(prefix="bench_closed_loop_"))

    def noise(rep):
        return closed_loop.NoiseSource(W=weights.w_intensity * np.eye(n_u), V=weights.v_intensity * np.eye(n_z),
                                       dt_s=period, rng=np.random.default_rng([SEED, rep]))

    def bare(rep):
        d = mujoco.MjData(m)
        d.qvel[:] = 1e-3  # a moving state (the cost does not depend on it)
        t0 = time.perf_counter()
        for _ in range(n_ticks):
            mujoco.mj_step(m, d, nstep=n_sub)
        return time.perf_counter() - t0

    def bare_damped(rep):
        with modal_damping(plant):
            return bare(rep)

    def loop(rep):
        t0 = time.perf_counter()
        closed_loop.simulate(plant, ctrl, noise(rep), n_ticks=n_ticks, on_block=lambda b: None)
        return time.perf_counter() - t0

    def loop_record(rep, mode="none"):
        stem = tmp / f"rep{rep}-{mode}"
        t0 = time.perf_counter()
        viewer = open_viewer(mode, rrd_path=stem.with_suffix(".rrd") if mode == "save" else None,
                             recording_id=stem.name, blueprint=view.default_blueprint(geometry, list(SIGNAL_TOPICS)))
        with McapRecorder(stem.with_suffix(".mcap"), geometry=geometry) as rec, \
                view.RunView(viewer.rec, geometry) as rv:
            closed_loop.simulate(plant, ctrl, noise(rep), n_ticks=n_ticks,
                                 on_block=lambda b: record_block(rec, rv, b, names))
            rv.flush()
            rec.add_metadata(view.VIEW_METADATA, rv.view_metadata())
        viewer.close()
        return time.perf_counter() - t0

    def loop_record_rrd(rep):
        return loop_record(rep, "save")

    cases = {"bare": bare, "bare + damping": bare_damped, "loop": loop, "loop + record": loop_record,
             "loop + record + rrd": loop_record_rrd}
    load_before = os.getloadavg()
    times = {name: [] for name in cases}
    cpu = {name: [] for name in cases}  # process CPU time (all threads): robust to other processes' load
    try:
        for rep in range(args.repeat):
            for name, f in cases.items():
                c0 = time.process_time()
                times[name].append(f(rep))
                cpu[name].append(time.process_time() - c0)
        mb_mcap = sum(p.stat().st_size for p in tmp.glob("*-none.mcap")) / 1e6 / args.repeat
        mb_per_run = sum(p.stat().st_size for p in tmp.glob("*-save.*")) / 1e6 / args.repeat
    finally:
        shutil.rmtree(tmp)
    load_after = os.getloadavg()
    med = {name: float(np.median(t)) for name, t in times.items()}
    best = {name: float(np.min(t)) for name, t in times.items()}
    steps_s = {name: n_steps / t for name, t in med.items()}
    steps_s_best = {name: n_steps / t for name, t in best.items()}
    ratios = {name: steps_s[name] / steps_s["bare"] for name in cases}
    ratios_best = {name: steps_s_best[name] / steps_s_best["bare"] for name in cases}
    # per repeat, each case over the bare run just before it: robust to slow drifts of the VM's load
    ratios_paired = {name: float(np.median(np.array(times["bare"]) / np.array(t))) for name, t in times.items()}
    ratios_cpu = {name: float(np.median(cpu["bare"]) / np.median(t)) for name, t in cpu.items()}

    print(f"Closed-loop benchmark: {CASE} (N_C = {plan.n_c}), rho = {plan.rho:g}, T_c = {period * 1e3:g} ms; "
          f"{args.seconds:g} s simulated per run ({n_ticks} ticks, {n_steps} {cfg.physics.integrator} steps of "
          f"{plant.timestep_s:g} s), median (best) of {args.repeat}; MuJoCo {mujoco.__version__}, "
          f"numpy {np.__version__}, BLAS threads {os.environ.get('OPENBLAS_NUM_THREADS')}")
    print("  (ticks/s of the bare cases: physics steps / 10, the tick rate they would allow)")
    print(f"  {'case':20s} {'median s':>9s} {'ticks/s':>9s} {'steps/s':>9s} {'x bare':>7s} {'x bare (best)':>13s} "
          f"{'x bare (paired)':>15s} {'x realtime':>10s}")
    for name in cases:
        print(f"  {name:20s} {med[name]:9.3f} {n_ticks / med[name]:9.0f} {steps_s[name]:9.0f} "
              f"{ratios[name]:7.2f} {ratios_best[name]:13.2f} {ratios_paired[name]:15.2f} {args.seconds / med[name]:10.1f}")
    ratio = ratios["loop + record"]
    print(f"  loop + record / bare = {ratio:.2f} (best of {args.repeat}: {ratios_best['loop + record']:.2f}, "
          f"paired: {ratios_paired['loop + record']:.2f}; target >= {TARGET_RATIO}: "
          f"{'met' if ratio >= TARGET_RATIO else 'NOT met'}); bare + damping / bare = {ratios['bare + damping']:.2f} "
          f"(best {ratios_best['bare + damping']:.2f}, paired {ratios_paired['bare + damping']:.2f}); "
          f"with the .rrd: {ratios['loop + record + rrd']:.2f} (paired {ratios_paired['loop + record + rrd']:.2f}); "
          f"CPU-time ratios (process CPU time, all threads; robust to other processes' load): loop + record "
          f"{ratios_cpu['loop + record']:.3f}, loop {ratios_cpu['loop']:.3f}, bare + damping "
          f"{ratios_cpu['bare + damping']:.3f}, with the .rrd {ratios_cpu['loop + record + rrd']:.3f}; "
          f"recordings {mb_mcap:.1f} MB per run (MCAP), {mb_per_run:.1f} MB (MCAP + .rrd); load average "
          f"{load_before[0]:.2f} before, {load_after[0]:.2f} after ({os.cpu_count()} cores)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(dict(seconds=args.seconds, repeat=args.repeat, n_ticks=n_ticks, n_steps=n_steps,
                           times_s=times, median_s=med, best_s=best, steps_per_s=steps_s,
                           steps_per_s_best=steps_s_best, ratios_vs_bare=ratios, ratios_vs_bare_best=ratios_best,
                           ratios_vs_bare_paired=ratios_paired, ratio_vs_bare=ratio,
                           ratio_vs_bare_best=ratios_best["loop + record"],
                           ratio_vs_bare_paired=ratios_paired["loop + record"],
                           ratio_damped_vs_bare=ratios["bare + damping"],
                           ratio_damped_vs_bare_best=ratios_best["bare + damping"],
                           ratio_damped_vs_bare_paired=ratios_paired["bare + damping"], target_ratio=TARGET_RATIO,
                           ratio_vs_bare_rrd=ratios["loop + record + rrd"],
                           ratio_vs_bare_rrd_paired=ratios_paired["loop + record + rrd"],
                           recordings_mb_per_run=mb_per_run, mcap_mb_per_run=mb_mcap,
                           load_average_before=list(load_before), load_average_after=list(load_after),
                           cpu_count=os.cpu_count(), cpu_s=cpu, ratios_vs_bare_cpu=ratios_cpu,
                           ratio_vs_bare_cpu=ratios_cpu["loop + record"]), fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
