"""Stage 3, identify: ERA (order study, stabilization) -> CBSI normal modes -> MOMS.

Everything the identification decides comes from the test data alone. The truth
(known because the data are simulated) enters only ``TruthScore``, which says how
well the identification did; no choice depends on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from harness.cancel import CancelToken
from harness.config import IdentificationConfig
from harness.progress import Reporter
from harness.stages.impulse import ImpulseResult
from harness.stages.plant import PlantResult
from moms import cbsi, era, ranking, reduction
from moms.era import Realization, StabilizationDiagram
from moms.mass_stiffness import MomsModel, build_moms, guyan_stiffness, kbar_from_shapes
from moms.ranking import Ranking
from moms.reduction import StaticCompleteness
from moms.scoring import ModeMatch, match_modes
from moms.types import NormalModes

#: ||Kbar|| is "converged" from the first order after which it stays within this of the last order's.
KBAR_CONVERGED_RTOL = 1e-3


@dataclass(frozen=True, eq=False)
class OrderStudy:
    """ERA over a range of orders (the paper's Fig. 3) and the stabilization diagram.

    Attributes
    ----------
    orders : (k,) ERA orders (first-order states), ascending.
    kbar_norm : (k,) spectral norm of Kbar at the actuator DOF from each order's modes (Eq. 13), N/m.
    kbar6_norm : (k,) the same at all sensor DOF (NaN where fewer modes than sensors), N/m.
    converged_order : first order after which ``kbar_norm`` stays within ``KBAR_CONVERGED_RTOL``
        of the highest order's.
    stabilization : poles of each order flagged against the previous one.
    """

    orders: np.ndarray
    kbar_norm: np.ndarray
    kbar6_norm: np.ndarray
    converged_order: int
    stabilization: StabilizationDiagram


@dataclass(frozen=True, eq=False)
class TruthScore:
    """The identified model against the truth (simulated data only; decides nothing).

    Attributes
    ----------
    match : nearest truth mode of each identified mode, frequency / damping / shape errors.
    kbar_true : (n_u, n_u) Guyan stiffness of the truth at the actuator DOF (Eq. 7), N/m.
    kbar_true_norm, kbar6_true_norm : spectral norms of the truth's Kbar at the actuator
        and at the sensor DOF, N/m.
    kbar_rel_err : ||Kbar_id - Kbar_true||_2 / ||Kbar_true||_2.
    static_completeness : the full identified model's zero-frequency receptance against
        the truth's (Eq. 29).
    """

    match: ModeMatch
    kbar_true: np.ndarray
    kbar_true_norm: float
    kbar6_true_norm: float
    kbar_rel_err: float
    static_completeness: StaticCompleteness


@dataclass(frozen=True, eq=False)
class IdentifiedModel:
    """What the later stages build ROMs and controllers from.

    Attributes
    ----------
    modes : mass-normalized normal modes.
    msv : (N,) modal singular values (MT-MSV ranking); ``None`` where unknown (exact modes).
    moms : their MOMS model (Eqs. 13-20).
    """

    modes: NormalModes
    msv: np.ndarray | None
    moms: MomsModel


@dataclass(frozen=True, eq=False)
class IdentifyResult:
    """The identified model of a run.

    Attributes
    ----------
    realization : ERA realization at the configured order (poles, modes table, rejected poles).
    modes : mass-normalized normal modes from CBSI.
    moms : minimum-order mass/stiffness model (Eqs. 13-20).
    interface_mass : effective interface mass ranking of the residual coordinates (Eq. 23).
    study : order study and stabilization diagram.
    score : comparison with the truth.
    """

    realization: Realization
    modes: NormalModes
    moms: MomsModel
    interface_mass: Ranking
    study: OrderStudy
    score: TruthScore

    @property
    def msv(self) -> np.ndarray:
        """(N,) modal singular values of the identified modes (Juang 1994 eq. 5.50), max 1."""
        return self.realization.modes.msv

    @property
    def model(self) -> IdentifiedModel:
        """The identified model (modes, MSV, MOMS) the later stages use."""
        return IdentifiedModel(modes=self.modes, msv=self.msv, moms=self.moms)

    def summary(self) -> dict[str, object]:
        """JSON-able key figures (manifest, report)."""
        real, m, sc = self.realization, self.score.match, self.score.static_completeness
        return {
            "order": real.order, "kbar_converged_order": self.study.converged_order,
            "n_modes_identified": self.modes.n_modes, "n_rejected_poles": len(real.rejected),
            "rejected": [f"{p.reason} (f = {abs(p.lambda_c) / (2 * np.pi):.2f} Hz)" for p in real.rejected],
            "missed_truth_modes": [int(i) + 1 for i in m.missed],
            "max_abs_freq_err_percent": float(100 * np.abs(m.freq_err).max()),
            "median_abs_freq_err_percent": float(100 * np.median(np.abs(m.freq_err))),
            "max_abs_zeta_err": float(np.abs(m.zeta_err).max()),
            "median_abs_zeta_err": float(np.median(np.abs(m.zeta_err))),
            "Kbar_rel_err_percent": 100 * self.score.kbar_rel_err,
            "static_completeness_percent_norm_difference": sc.percent_norm_difference,
            "static_completeness_percent_error_norm": sc.percent_error_norm,
            "hankel_block_rows": real.n_block_rows, "hankel_block_cols": real.n_block_cols,
        }


def sweep_orders(cfg: IdentificationConfig) -> list[int]:
    """The ERA orders of the study: the configured sweep, plus the chosen order if it is off the grid.

    Parameters
    ----------
    cfg : identification settings.
    """
    orders = list(range(cfg.order_sweep_min, cfg.order_sweep_max + 1, cfg.order_sweep_step))
    return orders if cfg.order in orders else sorted(set(orders) | {cfg.order})


def identify(impulse: ImpulseResult, plant: PlantResult, cfg: IdentificationConfig, *,
             cancel: CancelToken | None = None, progress: Reporter | None = None) -> IdentifyResult:
    """ERA order study on the noisy Markov parameters, CBSI at the chosen order, MOMS.

    Parameters
    ----------
    impulse : the test data (``Y_noisy`` is used; nothing else of it).
    plant : where the sensors sit (collocated rows) and, for ``TruthScore`` only, the truth.
    cfg : ERA order, Hankel size, order sweep.
    cancel : checked between the study and the final model.
    progress : gets one-line messages.

    Returns
    -------
    ``IdentifyResult``.
    """
    truth, truss = plant.truth, plant.truss
    Y, dt = impulse.Y_noisy, impulse.dt_s
    collocated = np.array(truss.collocated_rows)
    orders = sweep_orders(cfg)
    reals = era.era_orders(Y, dt, orders=orders, n_block_rows=cfg.hankel_block_rows or None,
                           n_block_cols=cfg.hankel_block_cols or None)
    if cancel is not None:
        cancel.check()
    n_sensors = len(truss.sensor_dof)
    norms, norms6 = [], []
    for r in reals:
        md = cbsi.cbsi(r.continuous, collocated=collocated)
        norms.append(np.linalg.norm(kbar_from_shapes(md.phi_inputs, md.omega_rad_s), 2))
        norms6.append(np.linalg.norm(kbar_from_shapes(md.phi_sensors, md.omega_rad_s), 2)
                      if md.n_modes >= n_sensors else np.nan)
    if progress:
        progress.line(f"ERA order study: {len(orders)} orders {orders[0]}..{orders[-1]}, Hankel "
                 f"{reals[0].n_block_rows} x {reals[0].n_block_cols} blocks")
    last = norms[-1]
    converged = next(o for k, o in enumerate(orders) if all(abs(n / last - 1) < KBAR_CONVERGED_RTOL for n in norms[k:]))
    study = OrderStudy(orders=np.array(orders), kbar_norm=np.array(norms), kbar6_norm=np.array(norms6),
                       converged_order=converged, stabilization=era.stabilization_diagram(reals))
    real = reals[orders.index(cfg.order)]
    modes = cbsi.cbsi(real.continuous, collocated=collocated)
    mm = build_moms(modes)
    return IdentifyResult(realization=real, modes=modes, moms=mm, interface_mass=ranking.effective_interface_mass(mm.Mc),
                          study=study, score=score_against_truth(modes, mm, plant))


def score_against_truth(modes: NormalModes, mm: MomsModel, plant: PlantResult) -> TruthScore:
    """``TruthScore`` of identified modes and their MOMS model.

    Parameters
    ----------
    modes : identified normal modes.
    mm : their MOMS model.
    plant : the plant stage's result (truth and truss).
    """
    truth, truss = plant.truth, plant.truss
    kbar_true = guyan_stiffness(truth.K, truss.actuator_dof)
    kbar6_true = guyan_stiffness(truth.K, truss.sensor_dof)
    match = match_modes(modes, omega_true_rad_s=truth.omega_rad_s, zeta_true=truth.zeta,
                        phi_sensors_true=truth.C_vel @ truth.Phi)
    sc = reduction.static_completeness(reduction.full_order_model(modes).system, truth.second_order.state_space())
    return TruthScore(match=match, kbar_true=kbar_true, kbar_true_norm=float(np.linalg.norm(kbar_true, 2)),
                      kbar6_true_norm=float(np.linalg.norm(kbar6_true, 2)),
                      kbar_rel_err=float(np.linalg.norm(mm.Kbar - kbar_true, 2) / np.linalg.norm(kbar_true, 2)),
                      static_completeness=sc)
