"""Study: do the closed-loop stage's standard errors match the spread of seeded MuJoCo replicas?

Runs ``--replicas`` independent replicas of one case (``harness.stages.closed_loop.run_case``:
MuJoCo and its twin on the same noise from the same stationary draw, the stage's automatic
length and batches) on a truss with ``--zeta`` modal damping (default 1 %: slowest closed-loop
time constant ~0.9 s, so a replica is ~9 s simulated instead of the default truss's 70 s), on
worker processes (``harness.parallel``). For sigma_y and sigma_u it reports

* replica variance of MuJoCo's plain estimate / mean squared ``predicted_std_error`` (the exact
  SE of the twin's average) and / mean squared raw batch-means ``std_error``;
* replica variance of the MuJoCo - twin difference / mean squared ``difference_se`` (the
  stage's corrected batch means), and / the raw batch-means one (corrected x sqrt(kappa));
* how often each pass criterion held,

each ratio with its 99.9 % chi-square interval for R replicas (1 = the SE is right).

Usage::

    python benchmarks/study_closed_loop_se.py --replicas 50 --workers 2 --json out.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import harness  # noqa: F401  (first: pins BLAS to one thread before numpy is imported)

CASE = "MOMS:12:collocated"


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--replicas", type=int, default=50)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--zeta", type=float, default=0.01, help="modal damping ratio of the truss (default 0.01)")
    p.add_argument("--json", default=None)
    return p.parse_args(argv)


def replica(args: tuple[float, int]) -> list[list[float]]:
    """[[simulated, predicted_se, std_error, difference, difference_se, kappa, within, within_diff], ...]
    for sigma_y and sigma_u of one seeded replica."""
    import numpy as np

    from harness.config import config_from_dict, parse_case
    from harness.stages import closed_loop as stage
    from harness.stages.identify import IdentifiedModel
    from harness.stages.plant import plant as plant_stage
    from moms import lqg, mass_stiffness
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from bench_closed_loop import exact_modes

    zeta, seed = args
    cfg = config_from_dict({"seed": seed, "physics": {"zeta": zeta}, "closed_loop": {"target_rel_se": 0.2}})
    p = plant_stage(cfg)
    modes = exact_modes(p.truth)
    model = IdentifiedModel(modes=modes, msv=None, moms=mass_stiffness.build_moms(modes))
    plan = stage.plan_case(parse_case(CASE), model, p, cfg.closed_loop, cfg.control,
                           truth_modal=lqg.to_modal_coordinates(p.truth.second_order.state_space()))
    res = stage.run_case(plan, p, cfg.closed_loop, rng=np.random.default_rng([seed, 1]),
                         initial_rng=np.random.default_rng([seed, 2]), long_rng=np.random.default_rng([seed, 3]),
                         diagnose=False)  # the study measures SEs: no cause reruns
    kappa = (res.batch_kappa_sigma_y, res.batch_kappa_sigma_u)
    return [[r.simulated - r.analytic_sampled, r.predicted_std_error, r.std_error, r.difference, r.difference_se,
             kappa[i], float(r.within_3se), float(r.within_3se_difference)] for i, r in enumerate(res.rows[:2])]


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    import numpy as np
    import scipy.stats

    from harness.parallel import process_map

    t0 = time.perf_counter()
    out = np.array(process_map(replica, [(args.zeta, 1000 + k) for k in range(args.replicas)],
                               workers=args.workers))  # (R, 2, 8)
    r = args.replicas
    lo, hi = scipy.stats.chi2.ppf([5e-4, 1 - 5e-4], r - 1) / (r - 1)
    report = {"replicas": r, "zeta": args.zeta, "case": CASE, "chi2_interval_99.9": [lo, hi],
              "wall_s": time.perf_counter() - t0}
    for i, q in enumerate(("sigma_y", "sigma_u")):
        x = out[:, i]
        plain_var, diff_var = x[:, 0].var(ddof=1), x[:, 3].var(ddof=1)
        report[q] = {"plain_var_over_predicted_se2": plain_var / np.mean(x[:, 1] ** 2),
                     "plain_var_over_batch_se2": plain_var / np.mean(x[:, 2] ** 2),
                     "difference_var_over_difference_se2": diff_var / np.mean(x[:, 4] ** 2),
                     "difference_var_over_raw_batch_se2": diff_var / np.mean(x[:, 4] ** 2 * x[:, 5]),
                     "kappa": float(x[0, 5]), "within_3se_fraction": float(x[:, 6].mean()),
                     "within_3se_difference_fraction": float(x[:, 7].mean()),
                     "mean_difference_over_se_of_mean": float(x[:, 3].mean() / (x[:, 3].std(ddof=1) / np.sqrt(r)))}
    print(json.dumps(report, indent=1))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
