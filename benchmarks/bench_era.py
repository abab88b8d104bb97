"""Benchmark: moms.era vs python-control's ``eigensys_realization`` on the same data and Hankel size.

Data: the 36-DOF truss (``harness.sim.truss``, pure numpy), 0.1 % modal damping, velocity
outputs, unit-sample ZOH pulses, 10 s at 1 kHz (10001 samples, 6 outputs x 3 inputs),
with 5 % rms noise per channel from a seeded Generator (``--noise 0`` for exact data).

For each Hankel size (alpha block rows x beta block columns) both ERAs run in this process
on the same array, alternately, ``--repeat`` times; the best time of each is reported.
Our time includes the modal table (eigenvectors, MSV, EMAC, MPC, continuous model);
python-control's covers the realization only. Accuracy: identified frequencies of both
against the truth (matched to the nearest truth mode) and against each other.

Usage::

    python benchmarks/bench_era.py                       # default sizes, order 70, 5 % noise, a BLAS thread per core
    python benchmarks/bench_era.py --threads 1           # one BLAS thread (steadier on a busy machine)
    python benchmarks/bench_era.py --sizes 144x144 --order 72 --noise 0

BLAS threads: ``--threads``, else the environment's ``OPENBLAS_NUM_THREADS``, else one per
core (BLAS's own default). They are set before ``harness`` (which would pin one thread)
and numpy are imported.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

#: Hankel sizes: python-control's default (2 r x 2 r for r = 72), a square 1200 x 1200
#: matrix, and moms.era's default (200 x 2000, a 1200 x 6000 matrix).
DEFAULT_SIZES = ("144x144", "200x400", "200x2000")
DEFAULT_ORDER = 70
DEFAULT_NOISE_FRACTION = 0.05
DEFAULT_SEED = 20_240_601
DT_S = 1e-3
N_T = 10_001
#: Identified modes within this relative frequency error of a truth mode count as found.
MATCH_RTOL = 1e-3
#: python-control runs longer than this (s) are not repeated.
SLOW_RUN_S = 5.0
#: Environment variables that set the BLAS thread count (as ``harness.BLAS_THREAD_VARIABLES``).
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default=",".join(DEFAULT_SIZES),
                   help="comma-separated ALPHAxBETA Hankel sizes in blocks (default %(default)s)")
    p.add_argument("--order", type=int, default=DEFAULT_ORDER, help="realization order (default %(default)s)")
    p.add_argument("--noise", type=float, default=DEFAULT_NOISE_FRACTION,
                   help="noise rms / channel rms (default %(default)s)")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help="noise Generator seed (default %(default)s)")
    p.add_argument("--methods", default="gram,krylov", help="moms.era methods to time (default %(default)s)")
    p.add_argument("--repeat", type=int, default=3, help="timed runs per implementation (default %(default)s)")
    p.add_argument("--threads", type=int, default=None,
                   help="BLAS threads (sets OPENBLAS/OMP/MKL_NUM_THREADS; default: the environment's, else one per core)")
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    args = p.parse_args(argv)
    if args.threads is not None and args.threads < 1:
        p.error(f"--threads {args.threads}: must be >= 1")
    return args


def n_cores() -> int:
    """CPUs this process may run on (what OpenBLAS uses by default)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    # BLAS reads these when numpy is first imported, hence the imports below. This benchmark
    # compares thread counts, so it overrides harness's one-thread pin (harness/__init__.py).
    threads = os.environ.get("OPENBLAS_NUM_THREADS") if args.threads is None else str(args.threads)
    for var in BLAS_THREAD_VARIABLES:
        os.environ[var] = threads or str(n_cores())
    import harness  # noqa: F401, I001  (after the thread setting, before numpy)
    import control
    import numpy as np

    from harness.sim.truss import build_truss, modal_damping_matrix, normal_modes
    from moms.era import era
    from moms.discretize import discretize_zoh, markov_parameters
    from moms.types import StateSpace

    truss = build_truss()
    omega, phi = normal_modes(truss.M, truss.K)
    damp = modal_damping_matrix(truss.M, phi, omega, np.full(omega.size, 1e-3))
    n = truss.n_dof
    minv = np.linalg.inv(truss.M)
    ss = StateSpace(a=np.block([[np.zeros((n, n)), np.eye(n)], [-minv @ truss.K, -minv @ damp]]),
                    b=np.vstack([np.zeros_like(truss.B_force), minv @ truss.B_force]),
                    c=np.hstack([np.zeros_like(truss.C_vel), truss.C_vel]), d=np.zeros((6, 3)))
    y = markov_parameters(discretize_zoh(ss, DT_S), N_T)
    rng = np.random.default_rng(args.seed)
    y = y + args.noise * np.sqrt(np.mean(y**2, axis=0)) * rng.standard_normal(y.shape)
    f_true = omega / (2 * np.pi)

    def pc_freqs(sysd):
        z = np.linalg.eigvals(sysd.A)
        z = z[(z.imag > 0) & (np.abs(z) < 1)]
        return np.sort(np.abs(np.log(z) / DT_S)) / (2 * np.pi)

    def accuracy(f):
        rel = np.min(np.abs(f[:, None] / f_true[None, :] - 1), axis=1)
        found = rel < MATCH_RTOL
        return dict(n_modes=int(f.size), n_found=int(found.sum()),
                    max_rel_err=float(rel[found].max()) if found.any() else float("nan"),
                    median_rel_err=float(np.median(rel[found])) if found.any() else float("nan"))

    methods = [m for m in args.methods.split(",") if m]
    print(f"ERA benchmark: order {args.order}, noise {100 * args.noise:g} %, n_t = {N_T}, 6 outputs x 3 inputs, "
          f"BLAS threads {os.environ['OPENBLAS_NUM_THREADS']}, numpy {np.__version__}, "
          f"python-control {control.__version__}")
    results = []
    for size in args.sizes.split(","):
        alpha, beta = (int(v) for v in size.lower().split("x"))
        best = {m: np.inf for m in methods} | {"python-control": np.inf}
        out = {}
        for rep in range(args.repeat):
            for m in methods:
                t0 = time.perf_counter()
                out[m] = era(y, DT_S, order=args.order, n_block_rows=alpha, n_block_cols=beta, method=m)
                best[m] = min(best[m], time.perf_counter() - t0)
            if rep == 0 or best["python-control"] < SLOW_RUN_S:
                t0 = time.perf_counter()
                sysd, _ = control.eigensys_realization(y.transpose(1, 2, 0), args.order, m=alpha, n=beta)
                best["python-control"] = min(best["python-control"], time.perf_counter() - t0)
        f_pc = pc_freqs(sysd)
        row = dict(alpha=alpha, beta=beta, hankel=[alpha * 6, beta * 3],
                   time_s={k: float(v) for k, v in best.items()},
                   python_control=accuracy(f_pc) | dict(freq_hz=f_pc.tolist()))
        for m in methods:
            f = out[m].modes.freq_hz
            same = f.size == f_pc.size
            row[m] = accuracy(f) | dict(
                freq_hz=f.tolist(), speedup=float(best["python-control"] / best[m]),
                max_rel_diff_vs_pc=float(np.max(np.abs(f / f_pc - 1))) if same else float("nan"))
        results.append(row)
        print(f"\nHankel {alpha} x {beta} blocks = {alpha * 6} x {beta * 3}:")
        print(f"  {'implementation':16s} {'time':>9s} {'speedup':>8s} {'modes':>6s} {'found':>6s} "
              f"{'max df/f':>9s} {'med df/f':>9s} {'vs pc':>8s}")
        for name in ["python-control"] + methods:
            acc = row[name] if name in methods else row["python_control"]
            sp = f"{row[name]['speedup']:7.1f}x" if name in methods else f"{'1.0x':>8s}"
            vs = f"{row[name]['max_rel_diff_vs_pc']:8.1e}" if name in methods else f"{'-':>8s}"
            print(f"  {name:16s} {best[name] * 1e3:7.1f}ms {sp} {acc['n_modes']:6d} {acc['n_found']:6d} "
                  f"{acc['max_rel_err']:9.1e} {acc['median_rel_err']:9.1e} {vs}")
    last = results[-1]
    print(f"\nIdentified frequencies, Hz (Hankel {last['alpha']} x {last['beta']}):")
    print(f"  {'truth':>9s} {'python-control':>15s} " + " ".join(f"{m:>12s}" for m in methods))
    for ft in f_true:
        cells = []
        for f in [np.array(last["python_control"]["freq_hz"])] + [np.array(last[m]["freq_hz"]) for m in methods]:
            j = np.argmin(np.abs(f - ft)) if f.size else None
            ok = j is not None and abs(f[j] / ft - 1) < MATCH_RTOL
            cells.append(f"{f[j]:.4f}" if ok else "missed")
        print(f"  {ft:9.4f} {cells[0]:>15s} " + " ".join(f"{c:>12s}" for c in cells[1:]))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(dict(order=args.order, noise=args.noise, seed=args.seed, results=results), fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
