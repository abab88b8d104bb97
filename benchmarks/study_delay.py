"""Study: what a one-tick computational delay costs each ROM controller, analysed and simulated.

For every closed-loop case of an identified run's configuration (default: the default run's three,
MOMS:24, MOMS:12 and BR:24 collocated at rho = 0.1, 1 kHz), three variants: no delay (the stage's
default), a one-tick delay with the delay-free design, and a one-tick delay with the delay-aware
design (``moms.delay``). Per variant: the sampled-data analysis (b) of sigma_y and sigma_u *with*
the delay and, unless ``--duration-s 0``, the MuJoCo loop of the closed-loop stage with its twin
(the combined estimate (b) + [MuJoCo - twin] ± SE and both pass criteria). Writes a JSON table and
the figure of sigma_y against the delay per ROM case (``--figure``).

Usage::

    python benchmarks/study_delay.py --run recordings/<run> --duration-s 20 --json delay.json --figure delay.png
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

import harness  # noqa: F401  (first: pins BLAS to one thread before numpy is imported)
from harness.config import load_config, parse_case, rng_for
from harness.io import artifacts
from harness.report import charts
from harness.stages import closed_loop as stage
from moms import lqg

VARIANTS = (("0 ticks", 0, False), ("1 tick", 1, False), ("1 tick, delay-aware design", 1, True))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True, help="a run that finished 'identify'")
    p.add_argument("--duration-s", dest="duration_s", type=float, default=20.0, help="0: analysis only")
    p.add_argument("--json", default=None)
    p.add_argument("--figure", default=None)
    args = p.parse_args(argv)
    run = Path(args.run)
    cfg = load_config(run / "config.toml")
    plant = artifacts.load_plant(run, cfg)
    ident = artifacts.load_result(run, "identify")
    truth_modal = lqg.to_modal_coordinates(plant.truth.second_order.state_space())
    rows = []
    for text in cfg.closed_loop.cases:
        case = parse_case(text)
        for label, ticks, aware in VARIANTS:
            cl = dataclasses.replace(cfg.closed_loop, delay_ticks=ticks, delay_aware_design=aware,
                                     duration_s=args.duration_s)
            plan = stage.plan_case(case, ident.model, plant, cl, cfg.control, truth_modal=truth_modal)
            row = {"case": case.name, "variant": label, "delay_ticks": ticks, "delay_aware": aware}
            if isinstance(plan, stage.CaseResult):
                rows.append({**row, "status": plan.status})
                continue
            row.update(status="analysed", sigma_y=plan.sampled.sigma_y, sigma_u=plan.sampled.sigma_u,
                       spectral_radius=plan.sampled.spectral_radius)
            if args.duration_s > 0:
                stream = f"closed-loop/{case.name}"
                res = stage.run_case(plan, plant, cl, rng=rng_for(cfg, stream),
                                     initial_rng=rng_for(cfg, f"{stream}/{stage.INITIAL_STATE_STREAM}"))
                sy, su = res.rows[0], res.rows[1]
                row.update(status="simulated", simulated_s=res.simulated_s,
                           estimate_sigma_y=sy.estimate, estimate_se_sigma_y=sy.estimate_se,
                           estimate_sigma_u=su.estimate, estimate_se_sigma_u=su.estimate_se,
                           simulated_sigma_y=sy.simulated, criterion_se_sigma_y=sy.criterion_std_error,
                           within_3se=bool(sy.within_3se and su.within_3se),
                           within_3se_difference=bool(sy.within_3se_difference and su.within_3se_difference))
            rows.append(row)
            print(json.dumps(row))
    cases = list(dict.fromkeys(r["case"] for r in rows))

    def grid(key: str) -> np.ndarray:
        return np.array([[next((r.get(key, np.nan) for r in rows if r["case"] == c and r["variant"] == v[0]), np.nan)
                          for v in VARIANTS] for c in cases], dtype=float)

    for c, sy in zip(cases, grid("sigma_y")):
        print(f"{c}: sigma_y delay cost {100 * (sy[1] / sy[0] - 1):+.3f} % (delay-free design), "
              f"{100 * (sy[2] / sy[0] - 1):+.3f} % (delay-aware design)")
    if args.figure:
        charts.plot_delay_study(cases, grid("sigma_y"), grid("estimate_sigma_y"), grid("estimate_se_sigma_y"),
                                [v[0] for v in VARIANTS], Path(args.figure))
    if args.json:
        Path(args.json).write_text(json.dumps({"run": str(run), "duration_s": args.duration_s, "rows": rows},
                                              indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
