"""Study: the free-free example identified over noise levels and seeds (issue 10 item 4).

One noise-free MuJoCo impulse record of ``models/free_free.toml`` (10 s, four inputs,
``harness.stages.impulse.impulse`` with zero noise), then for each noise level and seed
measurement noise from ``harness.sim.impulse.add_noise`` (Generator seeded with
``[seed, 1000 * fraction]``) and the identify stage (ERA order 80, Hankel 400 x 4000, order
sweep 72..84 step 4 to keep it short). Scored against the truth (scoring only): the
largest rigid-body pole frequency (acceptance: < 0.01 Hz), the rigid-body residue at the
driving points Phi_r,u Phi_r,u^T (basis-free), MOMS Kbar and Mbar against the Guyan
reduction of the truth (rigid-body modes included, Eq. 15 vs Eq. 7), static completeness
of the elastic receptance (Eq. 29, ``moms.reduction.static_receptance``), elastic modes
kept and spurious modes kept (the identify stage's summary).

Usage::

    nice -n 10 python benchmarks/study_free_free.py            # ~4 min on 2 cores
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from harness.config import load_config
from harness.sim.impulse import add_noise
from harness.stages.identify import IdentificationError, identify, required_modes
from harness.stages.impulse import impulse
from harness.stages.plant import plant
from moms.mass_stiffness import RIGID_OMEGA_RAD_S

EXAMPLE = Path(__file__).resolve().parents[1] / "models" / "free_free.toml"
FRACTIONS = (0.01, 0.05, 0.10, 0.20)
SEEDS = (1, 2)


def main() -> None:
    cfg = load_config(EXAMPLE)
    idc = dataclasses.replace(cfg.identification, order_sweep_min=72, order_sweep_max=84, order_sweep_step=4)
    p = plant(cfg)
    clean = impulse(p, dataclasses.replace(cfg.impulse, noise_rms_fraction=0.0), rng=np.random.default_rng(0), seed=0)
    K, M = p.truth.K, p.truth.M
    act = p.truss.actuator_dof
    oth = np.setdiff1d(np.arange(K.shape[0]), act)
    T = np.zeros((K.shape[0], act.size))
    T[act] = np.eye(act.size)
    T[oth] = -np.linalg.solve(K[np.ix_(oth, oth)], K[np.ix_(oth, act)])
    kbar, mbar = T.T @ K @ T, T.T @ M @ T  # Guyan, Eq. (7)
    pu = p.truth.B_force.T @ p.truth.Phi[:, p.truth.omega_rad_s < RIGID_OMEGA_RAD_S]
    err = lambda a, b: np.linalg.norm(a - b, 2) / np.linalg.norm(b, 2)  # noqa: E731
    print("| noise | seed | rigid max f, Hz | rigid residue % | Kbar % | Mbar % | SC elastic %, norm diff / err norm "
          "| elastic kept | spurious kept |")
    print("|---|---|---|---|---|---|---|---|---|")
    for frac in FRACTIONS:
        for seed in SEEDS:
            y, nr = add_noise(clean.Y_clean, fraction=frac, rng=np.random.default_rng([seed, int(1000 * frac)]))
            data = dataclasses.replace(clean, Y_noisy=y, noise_rms=nr, noise_rms_fraction=frac, seed=seed)
            t0 = time.perf_counter()
            try:
                r = identify(data, p, idc, min_modes=required_modes(cfg.control, act.size))
            except IdentificationError as exc:
                print(f"| {frac:.0%} | {seed} | failed: {exc} |")
                continue
            s, ph = r.summary(), r.rigid.modes.phi_inputs
            print(f"| {frac:.0%} | {seed} | {r.rigid.cluster.freq_hz.max():.2g} | {100 * err(ph @ ph.T, pu @ pu.T):.3f} "
                  f"| {100 * err(r.moms.Kbar, kbar):.3f} | {100 * err(r.moms.Mbar, mbar):.3f} "
                  f"| {s['static_completeness_percent_norm_difference']:.3f} / "
                  f"{s['static_completeness_percent_error_norm']:.3f} | {r.modes.n_modes - r.rigid.modes.n_modes} "
                  f"| {len(s['spurious_kept'])} |  ({time.perf_counter() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
