"""Study: residues (and poles) refit over the whole record vs ERA's, over noise seeds (issue 10 item 3).

For each noise level and seed: the default truss's test data, ERA at the configured order
and Hankel size (``harness.config.IdentificationConfig``), the identify stage's physical-mode
criterion (``moms.selection``) on ERA's modes, then identified models of the kept modes,
each through CBSI (``moms.cbsi.normalize_modes``: modes that cannot be mass-normalized are
dropped) and MOMS and scored against the truth with the identify stage's
``TruthScore`` definitions:

* ``era``: ERA's residues (the identify stage today);
* ``projection``: residues at ERA's poles by least squares over all samples, rank-one
  SVD projection (``moms.refit``, ``method="projection"``);
* ``als``: the same, rank-one residues by weighted alternating least squares;
* ``poles+als``: poles moved to the weighted least-squares optimum of the whole record
  (variable projection), then ``als`` (``refine_poles=True``);
* ``oracle``: ``als`` at the TRUE poles of the modes ERA found (a bound, not an
  identification: what the best residue fit of this record gives with perfect poles).

Data: the plant stage's truth gives exact ZOH Markov parameters (``moms.discretize``; MuJoCo's
impulse responses agree with them to <= 0.1 % rms), with noise from
``harness.sim.impulse.add_noise`` drawn from the ``impulse-noise`` stream of the config
with seed ``base + i`` (so seed 0 is the default run's noise). ``--mujoco-seeds K`` also
runs the first K seeds on MuJoCo impulse data (``harness.stages.impulse.impulse``, the
identify stage's input) to confirm.

Scores (truth only scores, it decides nothing): static completeness of Eq. 29, both as the
paper's Table 2 measures it ("percentage difference in the norm of the system receptance",
``static_norm_diff_pct``; the paper: 0.0499 %) and as the norm of the difference
(``static_completeness_pct``), Kbar error (%) as in the identify stage's ``TruthScore`` (recomputed here with the
same functions), mode-shape error at the sensors (mass-normalized,
``moms.scoring.match_modes``: median over modes and mode 1), MAC of mode 1, the first
mode's damping error and the largest frequency error. Table: median, quartiles, max.

Usage::

    nice -n 10 python benchmarks/study_refit.py --seeds 20 --noise 0.05 --json /tmp/refit.json
    nice -n 10 python benchmarks/study_refit.py --seeds 20 --noise 0.01,0.05,0.10 --mujoco-seeds 3
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import harness  # first: pins BLAS to one thread before numpy loads
import numpy as np

from harness.config import Config, rng_for
from harness.sim.impulse import add_noise
from harness.stages.impulse import impulse
from harness.stages.plant import plant as plant_stage
from moms import cbsi, era, refit, selection
from moms import reduction
from moms.mass_stiffness import build_moms, guyan_stiffness
from moms.scoring import match_modes
from moms.discretize import discretize_zoh, markov_parameters

del harness

VARIANTS = ("era", "projection", "als", "poles+als", "oracle")
METRICS = ("n_kept_era_modes", "static_norm_diff_pct", "static_completeness_pct", "kbar_err_pct",
           "shape_err_median_pct", "shape_err_mode1_pct",
           "mac_mode1_loss", "zeta1_rel_err_pct", "max_abs_freq_err_pct", "n_modes", "seconds")
#: The issue's target for the median static-completeness error at 5 % noise (the paper's 0.0499 %).
TARGET_STATIC_PCT = 0.05


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=20, help="noise seeds per level (default %(default)s)")
    p.add_argument("--noise", default="0.05", help="comma-separated noise fractions (default %(default)s)")
    p.add_argument("--base-seed", type=int, default=Config().seed, help="seed of i = 0 (default: the config's)")
    p.add_argument("--mujoco-seeds", type=int, default=0,
                   help="also run the first K seeds of each level on MuJoCo impulse data (default %(default)s)")
    p.add_argument("--from-json", default=None, help="only print the table of a (partial) JSON file of this script")
    p.add_argument("--json", default=None, help="write all per-seed results and the table to this JSON file")
    return p.parse_args(argv)


def mac(a: np.ndarray, b: np.ndarray) -> float:
    """Modal assurance criterion of two real shapes."""
    return float((a @ b) ** 2 / ((a @ a) * (b @ b)))


def kept_modes(real) -> np.ndarray:
    """The identify stage's physical-mode criterion on ERA's modes (``moms.selection``), no truth.

    Persistence enters the criterion with threshold 0 (``moms.selection``), so it is passed as 1
    here instead of running the order sweep.
    """
    sel = selection.select_modes(real.modes, persistence=np.ones(real.modes.n_modes),
                                 complexity=cbsi.complexity(real.continuous))
    return sel.kept_index


def evaluate(real, markov, variant: str, pl, collocated, idx) -> dict[str, float]:
    """Scores of one identified model (variant) against the truth; ``idx``: the kept ERA modes."""
    t0 = time.perf_counter()
    dt = real.discrete.dt_s
    if variant == "era":
        ss = era.continuous_subset(real, idx)
    elif variant == "oracle":  # truth used to bound, never to identify
        tr = pl.truth
        lam_t = -tr.zeta * tr.omega_rad_s + 1j * tr.omega_rad_s * np.sqrt(1 - tr.zeta**2)
        j = np.argmin(np.abs(np.log(real.modes.lambda_c[idx, None] / lam_t[None, :])), axis=1)
        ss = refit.refit_residues(np.exp(lam_t[j] * dt), markov, dt).continuous
    else:
        ss = refit.refit_residues(real.modes.z[idx], markov, dt,
                                  method="projection" if variant == "projection" else "als",
                                  refine_poles=variant == "poles+als").continuous
    modes = cbsi.normalize_modes(ss, collocated=collocated).modes   # drops non-normalizable modes
    mm = build_moms(modes)
    elapsed = time.perf_counter() - t0
    truth = pl.truth
    phi_true = truth.C_vel @ truth.Phi
    # the TruthScore's definitions (harness.stages.identify.score_against_truth)
    m = match_modes(modes, omega_true_rad_s=truth.omega_rad_s, zeta_true=truth.zeta, phi_sensors_true=phi_true)
    static = reduction.static_completeness(reduction.full_order_model(modes).system,
                                           truth.second_order.state_space())
    kbar_true = guyan_stiffness(truth.K, pl.truss.actuator_dof)
    kbar_err = np.linalg.norm(mm.Kbar - kbar_true, 2) / np.linalg.norm(kbar_true, 2)
    i1 = int(np.flatnonzero(m.truth_index == 0)[0]) if np.any(m.truth_index == 0) else None
    return {
        "static_norm_diff_pct": static.percent_norm_difference,
        "static_completeness_pct": static.percent_error_norm,
        "kbar_err_pct": float(100 * kbar_err),
        "shape_err_median_pct": float(100 * np.median(m.shape_err)),
        "shape_err_mode1_pct": float(100 * m.shape_err[i1]) if i1 is not None else float("nan"),
        "mac_mode1_loss": 1 - mac(modes.phi_sensors[:, i1], phi_true[:, 0]) if i1 is not None else float("nan"),
        "zeta1_rel_err_pct": float(100 * m.zeta_err[i1] / truth.zeta[0]) if i1 is not None else float("nan"),
        "max_abs_freq_err_pct": float(100 * np.abs(m.freq_err).max()),
        "n_kept_era_modes": int(len(idx)),
        "n_modes": modes.n_modes,
        "seconds": elapsed,
    }


def stats(values) -> dict[str, float]:
    v = np.asarray(values, dtype=float)
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    return {"median": float(med), "q1": float(q1), "q3": float(q3), "max": float(np.max(v)),
            "min": float(np.min(v)), "n": int(v.size)}


def table(rows, source: str, noise: float) -> tuple[list[str], dict]:
    """Markdown lines and the summary dict of one (source, noise level)."""
    sel = [r for r in rows if r["source"] == source and r["noise"] == noise]
    out = {}
    lines = [f"Noise {100 * noise:g} %, {source} data, {len(sel) // len(VARIANTS)} seeds "
             "(median [q1, q3] max):", "",
             "| metric | " + " | ".join(VARIANTS) + " |", "|---" * (len(VARIANTS) + 1) + "|"]
    for met in METRICS:
        cells = []
        for var in VARIANTS:
            s = stats([r[met] for r in sel if r["variant"] == var])
            out.setdefault(var, {})[met] = s
            cells.append(f"{s['median']:.4g} [{s['q1']:.3g}, {s['q3']:.3g}] {s['max']:.3g}")
        lines.append(f"| {met} | " + " | ".join(cells) + " |")
    return lines, out


def report(rows) -> tuple[dict, list[str]]:
    """Print and return the tables (per noise level and data source) and the 5 % verdict."""
    noises = sorted({r["noise"] for r in rows})
    summary, md = {}, []
    for noise in noises:
        for source in ("exact_zoh", "mujoco"):
            if not any(r["source"] == source and r["noise"] == noise for r in rows):
                continue
            lines, out = table(rows, source, noise)
            summary[f"{source}@{noise:g}"] = out
            md += lines + [""]
    print("\n".join(md))
    key = "exact_zoh@0.05"
    if key in summary:
        for var in VARIANTS[1:]:
            for met in ("static_norm_diff_pct", "static_completeness_pct"):
                med = summary[key][var][met]["median"]
                print(f"{var}: median {met} at 5 % noise {med:.4f} % "
                      f"({'<=' if med <= TARGET_STATIC_PCT else '>'} {TARGET_STATIC_PCT} %)")
    return summary, md


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    if args.from_json:
        with open(args.from_json) as f:
            report(json.load(f)["rows"])
        return 0
    noises = [float(x) for x in args.noise.split(",")]
    cfg0 = Config()
    idc = cfg0.identification
    print("plant (default truss) ...", flush=True)
    pl = plant_stage(cfg0)
    dt = 1.0 / cfg0.impulse.sample_rate_hz
    n_t = int(round(cfg0.impulse.duration_s * cfg0.impulse.sample_rate_hz)) + 1
    y_exact = markov_parameters(discretize_zoh(pl.truth.second_order.state_space(), dt), n_t)
    collocated = np.array(pl.truss.collocated_rows)
    rows = []
    for noise in noises:
        for i in range(args.seeds):
            cfg = dataclasses.replace(cfg0, seed=args.base_seed + i,
                                      impulse=dataclasses.replace(cfg0.impulse, noise_rms_fraction=noise))
            sources = [("exact_zoh", None)]
            if i < args.mujoco_seeds:
                sources.append(("mujoco", cfg))
            for source, c in sources:
                t0 = time.perf_counter()
                if source == "exact_zoh":
                    y, _ = add_noise(y_exact, fraction=noise, rng=rng_for(cfg, "impulse-noise"))
                else:
                    y = impulse(pl, c.impulse, rng=rng_for(c, "impulse-noise"), seed=c.seed).Y_noisy
                real = era.era(y, dt, order=idc.order, n_block_rows=idc.hankel_block_rows or None,
                               n_block_cols=idc.hankel_block_cols or None)
                t_era = time.perf_counter() - t0
                line = []
                idx = kept_modes(real)
                for var in VARIANTS:
                    r = evaluate(real, y, var, pl, collocated, idx)
                    rows.append({"noise": noise, "seed": cfg.seed, "source": source, "variant": var, **r})
                    line.append(f"{var} {r['static_norm_diff_pct']:.4f}/{r['static_completeness_pct']:.4f}")
                print(f"noise {100 * noise:g} % seed {i + 1}/{args.seeds} ({source}, ERA {t_era:.1f} s): "
                      "static completeness % (norm difference / error norm) " + ", ".join(line), flush=True)
                if args.json:  # partial results survive an interrupted study
                    with open(args.json, "w") as f:
                        json.dump({"args": vars(args), "rows": rows, "complete": False}, f, indent=1)
    summary, md = report(rows)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "rows": rows, "summary": summary, "markdown": md, "complete": True},
                      f, indent=1)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
