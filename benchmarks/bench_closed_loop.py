"""Benchmark: closed-loop simulation speed against a bare ``mj_step`` loop on the same model.

Model: the 36-DOF truss as the harness runs it (RK4, h = 1e-4 s, 0.1 % modal
damping); controller MOMS N_C = 12 collocated, rho = 0.1 (the stage default), at
1 kHz; noise W = 1, V = 0.01 (Eq. 35). All cases run in this process,
interleaved repeat by repeat (so drifts of this shared VM hit all alike), and
the median of ``--repeat`` runs is reported:

* ``bare``: Python loop of ``mujoco.mj_step(m, d)``, one physics step per call,
  no damping callback (MuJoCo alone).
* ``bare + damping``: the same with ``harness.sim.plant.modal_damping`` installed
  (the passive-force callback, evaluated at every RK4 stage). The damping is
  part of the plant, so this is the fair baseline.
* ``loop``: ``harness.sim.closed_loop.simulate`` (mj_forward per tick, controller,
  noise, ``mj_step(nstep=10)``), blocks discarded.
* ``loop + record``: the same with the stage's recording per block: MCAP
  (``McapRecorder``: six signal topics + 30 Hz truss frames) and the Rerun view
  (``RunView``) saved to an .rrd, as in ``harness.closed_loop_stage.run_case``.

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

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy: small matrices are much faster single-threaded

DEFAULT_SECONDS = 2.0
DEFAULT_REPEAT = 5
PERIOD_S = 1e-3
N_C = 12
RHO = 0.1
SEED = 20_261_213
TARGET_RATIO = 0.6


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=DEFAULT_SECONDS,
                   help="simulated time per case and repeat, s (default %(default)s)")
    p.add_argument("--repeat", type=int, default=DEFAULT_REPEAT, help="repeats per case (default %(default)s)")
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    import mujoco
    import numpy as np

    from harness.io import record, view
    from harness.sim import closed_loop
    from harness.closed_loop_stage import record_block, signal_names
    from harness.sim.plant import linearize, load_plant, modal_damping
    from harness.sim.truss import TrussSpec, build_truss, to_mjcf
    from moms import lqg, mass_stiffness, reduction
    from moms.types import NormalModes

    truss = build_truss(TrussSpec())
    plant = load_plant(to_mjcf(truss), truss, zeta=1e-3, timestep_s=1e-4)
    truth = linearize(plant)
    modes = NormalModes(omega_rad_s=truth.omega_rad_s, zeta=truth.zeta, phi_sensors=truth.C_vel @ truth.Phi,
                        phi_inputs=truth.B_force.T @ truth.Phi, Xi=np.diag(2 * truth.zeta * truth.omega_rad_s),
                        collocated=np.arange(3), complexity=np.zeros(truth.omega_rad_s.size))
    design = lqg.design_sampled_lqg(reduction.moms_rom(mass_stiffness.build_moms(modes), N_C).system,
                                    feedback="collocated", rho=RHO, period_s=PERIOD_S)
    k = design.controller
    ctrl = closed_loop.DiscreteController(a=k.a, b=k.b, c=k.c, d=k.d, dt_s=PERIOD_S,
                                          feedback_rows=np.array(design.continuous.feedback_rows))
    m = plant.model
    n_sub = round(PERIOD_S / plant.timestep_s)
    n_ticks = round(args.seconds / PERIOD_S)
    n_steps = n_ticks * n_sub
    geometry = record.TrussGeometry.from_truss(truss)
    topics = [record.TOPIC_Y, record.TOPIC_U, record.TOPIC_W, record.TOPIC_V, record.TOPIC_Z, record.TOPIC_XHAT]
    names = signal_names(truss, ctrl)
    tmp = Path(tempfile.mkdtemp(prefix="bench_closed_loop_"))

    def noise(rep):
        return closed_loop.NoiseSource(W=lqg.W_INTENSITY * np.eye(3), V=lqg.V_INTENSITY * np.eye(3), dt_s=PERIOD_S,
                                       rng=np.random.default_rng([SEED, rep]))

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
                                  blueprint=view.default_blueprint(geometry, topics))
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

    print(f"Closed-loop benchmark: {args.seconds:g} s simulated per run ({n_ticks} ticks, {n_steps} RK4 steps of "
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
