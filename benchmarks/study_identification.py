"""Study: how well the physical-mode criterion (``moms.selection``) separates true from spurious modes.

For each truss layout x noise level x seed, the identify stage (``harness.stages.identify``:
ERA order study, the criterion, CBSI, MOMS) runs on the exact ZOH Markov parameters of the
truth plus seeded noise (``harness.sim.impulse.add_noise``, the impulse stage's noise model;
MuJoCo's impulse responses agree with the exact ZOH ones to <= 0.1 % rms, so MuJoCo is not
re-run here). Every ERA mode at the chosen order is labelled with the truth (scoring only):
*spurious* if it is more than ``moms.scoring.SPURIOUS_FREQ_RTOL`` (0.5 %) from every truth mode
(or a second mode on one truth mode), else *true*. Reported:

* per noise level: ERA modes, modes kept, spurious kept, true modes lost (true ERA modes the
  criterion dropped), truth modes not found by any kept mode, split by the truth mode's
  share of the noise-free response energy (``moms.scoring.modal_energy_share``) against
  ``ENERGY_FACTOR`` x noise^2;
* the distributions (quantiles) of each indicator over true and over spurious ERA modes,
  which justify the thresholds of ``moms.selection``.

Usage::

    nice -n 10 python benchmarks/study_identification.py --json /tmp/study.json
    python benchmarks/study_identification.py --rescore /tmp/study.json    # tables again, today's thresholds
    python benchmarks/study_identification.py --seeds 2 --noise 0.05 --layouts default
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from harness.config import config_from_dict, rng_for, validate
from harness.sim.impulse import add_noise
from harness.sim.truss import build_truss, normal_modes
from harness.stages.identify import identify
from harness.stages.impulse import ImpulseResult
from harness.stages.plant import plant
from moms.cbsi import normalize_modes
from moms.discretize import discretize_zoh, markov_parameters
from moms.era import ModeTable
from moms.scoring import found_truth_modes, match_frequencies
from moms.selection import SelectionCriteria, select_modes

#: The ``moms.era`` default Hankel size, blocks: used for the 12-bay truss and the two 9-bay variants
#: (the default layout keeps the configured size; 4-8x cheaper factorization
#: than the configured 400 x 4000; on this shared 2-core machine the configured size took 1.5-3 min
#: per 12-bay data set). Not for the 20-bay truss: its first mode (0.55 Hz) needs the configured
#: 4.4 s window (with 200 x 2000 blocks, 2.2 s, it came out 1.1 % off at 20 % noise).
LEAN_HANKEL = {"hankel_block_rows": 200, "hankel_block_cols": 2000}
#: Truss layouts: TOML-like overrides of the ``truss`` and ``identification`` sections.
LAYOUTS = {
    "default": ({}, {}),
    "12 bays": ({"n_bays": 12, "actuators": ["t12_z", "b8_z", "t4_z"], "extra_sensors": ["b12_x", "t9_z", "b5_z"]},
                {"order": 0, **LEAN_HANKEL}),
    "20 bays": ({"n_bays": 20, "actuators": ["t20_z", "b13_z", "t6_z"], "extra_sensors": ["b20_x", "t15_z", "b9_z"]},
                {"order": 0}),
    "2 act + 4 extra": ({"actuators": ["t9_z", "b6_z"], "extra_sensors": ["b9_x", "t7_z", "b4_z", "t5_x"]},
                        {**LEAN_HANKEL}),
    "x-braced": ({"pattern": "x-braced"}, {**LEAN_HANKEL}),
}
NOISE_LEVELS = (0.01, 0.05, 0.10, 0.20)
SEEDS = (20261213, 1, 2, 3, 4)
#: Truth modes are split at this energy share / noise^2 in the table (as in tests/harness/stages/test_identify_matrix.py).
ENERGY_FACTOR = 5.0
INDICATORS = ("persistence", "emac", "mpc", "complexity", "msv", "zeta")
QUANTILES = (0.0, 0.01, 0.05, 0.5, 0.95, 0.99, 1.0)


def synthetic_impulse(p, cfg, noise: float) -> ImpulseResult:
    """Exact ZOH Markov parameters of the truth plus the impulse stage's seeded noise.

    Parameters
    ----------
    p : ``PlantResult``.
    cfg : configuration (record length, sample rate, seed).
    noise : rms noise fraction per channel.
    """
    dt = 1.0 / cfg.impulse.sample_rate_hz
    n_t = int(round(cfg.impulse.duration_s * cfg.impulse.sample_rate_hz)) + 1
    exact = markov_parameters(discretize_zoh(p.truth.second_order.state_space(), dt), n_t)
    y, rms = add_noise(exact, fraction=noise, rng=rng_for(cfg, "impulse-noise"))
    return ImpulseResult(dt_s=dt, Y_clean=exact, Y_noisy=y, Y_exact_zoh=exact, seed=cfg.seed,
                         noise_rms_fraction=noise, noise_rms=rms, sensor_names=tuple(p.truss.sensor_names),
                         actuator_names=tuple(p.truss.actuator_names))


def one_case(layout: str, noise: float, seed: int) -> dict:
    """Identify one data set; per-mode indicators, labels and the truth modes found."""
    truss, ident = LAYOUTS[layout]
    cfg = config_from_dict({"seed": seed, "impulse": {"noise_rms_fraction": noise}, "truss": truss,
                            "identification": ident}, stages=("plant", "impulse", "identify"))
    validate(cfg)
    p = plant(cfg)
    t0 = time.perf_counter()
    res = identify(synthetic_impulse(p, cfg, noise), p, cfg.identification)
    sel, em = res.selection, res.score.era_match
    # CBSI's normalizability of every ERA mode (the stage only tries the selected ones)
    try:
        cb = normalize_modes(res.realization.continuous, collocated=np.array(p.truss.collocated_rows))
        bad = {d.index for d in cb.dropped}
    except ValueError:
        bad = set(range(sel.n_modes))
    f_true = p.truth.omega_rad_s / (2 * np.pi)
    found = found_truth_modes(sel.freq_hz[sel.kept], truth_freq_hz=f_true)
    found_era = found_truth_modes(sel.freq_hz, truth_freq_hz=f_true)
    share = res.score.energy_share
    return {
        "layout": layout, "noise": noise, "seed": seed, "order": res.realization.order,
        "seconds": time.perf_counter() - t0, "n_truth": int(f_true.size), "f_true_hz": f_true.tolist(),
        "modes": [{"freq_hz": float(sel.freq_hz[i]), "spurious": bool(em.is_spurious[i]), "kept": bool(sel.kept[i]),
                   "truth_mode": int(em.truth_index[i]) + 1, "reason": sel.reasons[i],
                   "normalizable": i not in bad,
                   **{k: float(getattr(sel, k)[i]) for k in INDICATORS}} for i in range(sel.n_modes)],
        "truth": [{"mode": j + 1, "share": float(share[j]), "found": bool(found[j]), "found_by_era": bool(found_era[j])}
                  for j in range(f_true.size)],
    }


def truth_freq_hz(layout: str) -> np.ndarray:
    """(n,) truth natural frequencies of a layout, Hz (the hand-assembled truss, no MuJoCo)."""
    cfg = config_from_dict({"truss": LAYOUTS[layout][0]}, stages=("plant",))
    t = build_truss(cfg.truss.spec())
    return normal_modes(t.M, t.K)[0] / (2 * np.pi)


def rescore(cases: list[dict], criteria: SelectionCriteria = SelectionCriteria()) -> list[dict]:
    """The cases with ``kept`` re-decided by ``criteria`` from the stored indicators (and CBSI's
    normalizability), and ``found`` of the truth modes updated: thresholds can be tried without
    re-running ERA."""
    out = []
    for c in cases:
        f = np.array([x["freq_hz"] for x in c["modes"]])
        fm = match_frequencies(f, truth_freq_hz=np.array(c["f_true_hz"]) if "f_true_hz" in c else truth_freq_hz(c["layout"]))
        m = [dict(x, spurious=bool(s_), truth_mode=int(j) + 1) for x, s_, j in zip(c["modes"], fm.is_spurious, fm.truth_index)]
        n = len(m)
        zeta = np.array([x["zeta"] for x in m])
        lam = 2 * np.pi * f * (-zeta + 1j * np.sqrt(np.clip(1 - zeta**2, 0, None)))
        table = ModeTable(lambda_c=lam, z=np.exp(lam * 1e-3), omega_rad_s=2 * np.pi * f, freq_hz=f, zeta=zeta,
                          b_modal=np.zeros((n, 1), complex), c_modal=np.zeros((1, n), complex),
                          msv=np.array([x["msv"] for x in m]), emac=np.array([x["emac"] for x in m]),
                          mpc=np.array([x["mpc"] for x in m]))
        sel = select_modes(table, persistence=np.array([x["persistence"] for x in m]),
                           complexity=np.array([x["complexity"] for x in m]), criteria=criteria)
        kept = sel.kept & np.array([x["normalizable"] for x in m], dtype=bool)
        modes = [dict(x, kept=bool(k)) for x, k in zip(m, kept)]
        found = {x["truth_mode"] for x in modes if x["kept"] and not x["spurious"]}
        out.append(dict(c, modes=modes, truth=[dict(t, found=t["mode"] in found) for t in c["truth"]]))
    return out


def table(cases: list[dict]) -> str:
    """Markdown table: noise level x (ERA modes, kept, spurious kept, true lost, strong truth modes missed)."""
    lines = ["| noise | data sets | ERA modes | kept | spurious in ERA | spurious kept | true modes dropped | "
             f"truth modes with share > {ENERGY_FACTOR:g} noise^2 | of them not found (not in ERA's output) | "
             "weaker truth modes found |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for nu in sorted({c["noise"] for c in cases}):
        cs = [c for c in cases if c["noise"] == nu]
        m = [x for c in cs for x in c["modes"]]
        strong = [t for c in cs for t in c["truth"] if t["share"] > ENERGY_FACTOR * nu**2]
        weak = [t for c in cs for t in c["truth"] if t["share"] <= ENERGY_FACTOR * nu**2]
        lines.append(f"| {100 * nu:g} % | {len(cs)} | {len(m)} | {sum(x['kept'] for x in m)} | "
                     f"{sum(x['spurious'] for x in m)} | {sum(x['kept'] and x['spurious'] for x in m)} | "
                     f"{sum(not x['kept'] and not x['spurious'] for x in m)} | {len(strong)} | "
                     f"{sum(not t['found'] for t in strong)} ({sum(not t['found_by_era'] for t in strong)}) | "
                     f"{sum(t['found'] for t in weak)} of {len(weak)} |")
    return "\n".join(lines)


def distributions(cases: list[dict]) -> str:
    """Markdown table of indicator quantiles over true and spurious ERA modes."""
    m = [x for c in cases for x in c["modes"]]
    head = "| indicator | modes | n | " + " | ".join(f"q{100 * q:g}" for q in QUANTILES) + " |"
    lines = [head, "|" + "---|" * (3 + len(QUANTILES))]
    for k in INDICATORS:
        for label, sub in (("true", [x for x in m if not x["spurious"]]), ("spurious", [x for x in m if x["spurious"]])):
            v = np.array([x[k] for x in sub])
            qs = " | ".join(f"{q:.3g}" for q in np.quantile(v, QUANTILES)) if v.size else " | ".join("-" for _ in QUANTILES)
            lines.append(f"| {k} | {label} | {v.size} | {qs} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--layouts", nargs="*", default=list(LAYOUTS), choices=list(LAYOUTS))
    ap.add_argument("--noise", nargs="*", type=float, default=list(NOISE_LEVELS))
    ap.add_argument("--seeds", type=int, default=len(SEEDS), help=f"first N of {SEEDS}")
    ap.add_argument("--skip-seeds", type=int, default=0, help="leave out the first K of those (resume)")
    ap.add_argument("--json", help="write every case (per-mode indicators and labels) to this file")
    ap.add_argument("--rescore", nargs="*", metavar="JSON",
                    help="no ERA: re-decide the cases stored in these --json files with today's criteria, print the tables")
    args = ap.parse_args(argv)
    if args.rescore:
        stored = {}
        for name in args.rescore:
            with open(name) as f:
                for c in json.load(f):
                    stored[(c["layout"], c["noise"], c["seed"])] = c
        cases = rescore(list(stored.values()))
        print(f"{len(cases)} stored cases: " + ", ".join(
            f"{lay} ({sum(c['layout'] == lay for c in cases)})" for lay in dict.fromkeys(c["layout"] for c in cases)))
        print(table(cases))
        print()
        print(distributions(cases))
        return 0
    cases = []
    t0 = time.perf_counter()
    seeds = SEEDS[args.skip_seeds:args.seeds]
    total = len(args.layouts) * len(args.noise) * len(seeds)
    for layout in args.layouts:
        for seed in seeds:      # seeds outside: a partial run covers every noise level
            for nu in args.noise:
                c = one_case(layout, nu, seed)
                cases.append(c)
                m = c["modes"]
                print(f"[{len(cases)}/{total}] {layout}, {100 * nu:g} %, seed {seed}: order {c['order']}, "
                      f"{len(m)} ERA modes, {sum(x['kept'] for x in m)} kept, "
                      f"{sum(x['kept'] and x['spurious'] for x in m)} spurious kept, "
                      f"{sum(not x['kept'] and not x['spurious'] for x in m)} true dropped "
                      f"({c['seconds']:.1f} s; {time.perf_counter() - t0:.0f} s total)", flush=True)
                if args.json:
                    with open(args.json, "w") as f:
                        json.dump(cases, f)
    print()
    print(table(cases))
    print()
    print(distributions(cases))
    return 0


if __name__ == "__main__":
    sys.exit(main())
