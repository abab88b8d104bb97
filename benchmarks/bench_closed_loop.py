"""Benchmark: closed-loop simulation speed against a bare ``mj_step`` loop on the same model.

Model: the 36-DOF truss as the harness runs it (``harness.stages.plant`` with the
default config: RK4, h = 1e-4 s, 0.1 % modal damping); controller MOMS N_C = 12
collocated, planned by ``harness.stages.closed_loop.plan_case`` from the exact modes
with the stage's defaults (rho = 0.1, 1 kHz, the paper's weights; noise W = 1,
V = 0.01, Eq. 35, from the design). All cases run in this process,
interleaved repeat by repeat (so drifts of this shared VM hit all alike), and
the median of ``--repeat`` runs is reported:

* ``bare``: Python loop of ``mujoco.mj_step(m, d)``, one physics step per call,
  no damping callback (MuJoCo alone).
* ``bare + damping``: the same with ``harness.sim.plant.modal_damping`` installed
  (the passive-force callback, evaluated at every RK4 stage). The damping is
  part of the plant, so this is the fair baseline.
* ``loop``: ``harness.sim.closed_loop.simulate`` (mj_forward per tick, controller,
  noise, ``mj_step(nstep=10)``), blocks discarded.
* ``loop + record``: the same with the stage's recording per block
  (``harness.io.recording.record_block``): MCAP (``McapRecorder``: six signal
  topics + 30 Hz truss frames) and the Rerun view (``RunView``) saved to an .rrd,
  as ``harness.io.recording.case_sinks`` does (without its attachments and metadata).

Throughput is given as ticks/s (1 ms controller ticks) and physics steps/s (10
per tick); ratios are physics steps/s over each baseline. Target: ``loop +
record`` >= 0.6 x ``bare + damping``.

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
TARGET_RATIO = 0.6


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
    from harness.io import record, view
    from harness.io.recording import SIGNAL_TOPICS, record_block, signal_names
    from harness.sim import closed_loop
    from harness.sim.plant import modal_damping
    from harness.stages.closed_loop import CaseResult, plan_case
    from harness.stages.identify import IdentifiedModel
    from harness.stages.plant import plant as plant_stage
    from moms import lqg, mass_stiffness

    cfg = Config()
    p = plant_stage(cfg)
    truss, plant = p.truss, p.plant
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
    geometry = record.TrussGeometry.from_truss(truss)
    names = signal_names(truss, plan.feedback_rows, ctrl.a.shape[0])
    tmp = Path(tempfile.mkdtemp(prefix="bench_closed_loop_"))

    def noise(rep):
        return closed_loop.NoiseSource(W=weights.w_intensity * np.eye(n_u), V=weights.v_intensity * np.eye(n_z),
                                       dt_s=period, rng=np.random.default_rng([SEED, rep]))

    def bare(rep):
        d = mujoco.MjData(m)
        d.qvel[:] = 1e-3  # a moving state (the cost does not depend on it)
        t0 = time.perf_counter()
        for _ in range(n_steps):
            mujoco.mj_step(m, d)
        return time.perf_counter() - t0

    def bare_damped(rep):
        with modal_damping(plant):
            return bare(rep)

    def loop(rep):
        t0 = time.perf_counter()
        closed_loop.simulate(plant, ctrl, noise(rep), n_ticks=n_ticks, on_block=lambda b: None)
        return time.perf_counter() - t0

    def loop_record(rep):
        stem = tmp / f"rep{rep}"
        t0 = time.perf_counter()
        viewer = view.open_viewer("save", rrd_path=stem.with_suffix(".rrd"), recording_id=stem.name,
                                  blueprint=view.default_blueprint(geometry, list(SIGNAL_TOPICS)))
        with record.McapRecorder(stem.with_suffix(".mcap"), geometry=geometry) as rec, \
                view.RunView(viewer.rec, geometry) as rv:
            closed_loop.simulate(plant, ctrl, noise(rep), n_ticks=n_ticks,
                                 on_block=lambda b: record_block(rec, rv, b, names))
            rv.flush()
            rec.add_metadata(view.VIEW_METADATA, rv.view_metadata())
        viewer.close()
        return time.perf_counter() - t0

    cases = {"bare": bare, "bare + damping": bare_damped, "loop": loop, "loop + record": loop_record}
    times = {name: [] for name in cases}
    try:
        for rep in range(args.repeat):
            for name, f in cases.items():
                times[name].append(f(rep))
        mb_per_run = sum(p.stat().st_size for p in tmp.iterdir()) / 1e6 / args.repeat
    finally:
        shutil.rmtree(tmp)
    med = {name: float(np.median(t)) for name, t in times.items()}
    steps_s = {name: n_steps / t for name, t in med.items()}

    print(f"Closed-loop benchmark: {CASE} (N_C = {plan.n_c}), rho = {plan.rho:g}, T_c = {period * 1e3:g} ms; "
          f"{args.seconds:g} s simulated per run ({n_ticks} ticks, {n_steps} {cfg.physics.integrator} steps of "
          f"{plant.timestep_s:g} s), median of {args.repeat}; MuJoCo {mujoco.__version__}, numpy {np.__version__}, "
          f"BLAS threads {os.environ.get('OPENBLAS_NUM_THREADS')}")
    print("  (ticks/s of the bare cases: physics steps / 10, the tick rate they would allow)")
    print(f"  {'case':16s} {'median s':>9s} {'ticks/s':>9s} {'steps/s':>9s} {'x bare':>7s} {'x bare+damp':>11s} "
          f"{'x realtime':>10s}")
    for name in cases:
        print(f"  {name:16s} {med[name]:9.3f} {n_ticks / med[name]:9.0f} {steps_s[name]:9.0f} "
              f"{steps_s[name] / steps_s['bare']:7.2f} {steps_s[name] / steps_s['bare + damping']:11.2f} "
              f"{args.seconds / med[name]:10.1f}")
    ratio = steps_s["loop + record"] / steps_s["bare + damping"]
    print(f"  loop + record / bare + damping = {ratio:.2f} (target >= {TARGET_RATIO}: "
          f"{'met' if ratio >= TARGET_RATIO else 'NOT met'}); recordings {mb_per_run:.1f} MB per run (MCAP + .rrd)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(dict(seconds=args.seconds, repeat=args.repeat, n_ticks=n_ticks, n_steps=n_steps,
                           times_s=times, median_s=med, steps_per_s=steps_s, ratio_vs_bare_damped=ratio), fh,
                      indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
