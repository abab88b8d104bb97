"""Stage 3, identify: ERA (order study, stabilization) -> physical-mode criterion -> CBSI -> MOMS.

ERA runs over an order sweep from one Hankel factorization (the order: configured, or
``moms.era.auto_order`` from the Hankel singular values when ``order = 0``); at every order
the criterion of ``moms.selection`` decides which ERA modes are physical and CBSI
mass-normalizes those it can (``moms.cbsi.normalize_modes``); only the kept modes of the
chosen order go on to MOMS and the ROMs. Every dropped mode keeps its reasons
(``IdentifyResult.selection``). Everything the identification decides comes from the test
data alone. The truth (known because the data are simulated) enters only ``TruthScore``,
which says how well the identification did; no choice depends on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from harness.cancel import CancelToken
from harness.config import ConfigError, ControlConfig, IdentificationConfig
from harness.progress import Reporter
from harness.stages.impulse import ImpulseResult
from harness.stages.plant import PlantResult
from moms import cbsi, era, ranking, reduction, refit, selection
from moms.era import Realization, RejectedPole, StabilizationDiagram
from moms.mass_stiffness import RIGID_OMEGA_RAD_S, MomsModel, build_moms, guyan_stiffness, kbar_from_shapes
from moms.ranking import Ranking
from moms.rigid import PLANAR_RIGID_MODES, RigidModes, merge_modes, rigid_cluster, rigid_modes
from moms.reduction import StaticCompleteness
from moms.scoring import FrequencyMatch, ModeMatch, match_frequencies, match_modes, modal_energy_share
from moms.selection import ModeSelection, SelectionCriteria
from moms.types import NormalModes

#: ||Kbar|| is "converged" from the first order after which it stays within this of the last order's.
KBAR_CONVERGED_RTOL = 1e-3
#: Automatic order sweep (``order_sweep_min/max = 0``): from the order minus / plus these many
#: states (the paper's Fig. 3 sweep 40..80 around order 70).
SWEEP_BELOW = 30
SWEEP_ABOVE = 10
#: ``order = 0``: Hankel singular values factored to find the noise floor (``moms.era.auto_order``;
#: the lower half of them must be noise: signal ranks up to 200, i.e. 100 modes), bounded by the
#: Hankel rank.
AUTO_PROBE_SV = 400


#: What the reports say instead of a K̄ error where K̄ is zero by construction (``kbar_error_text``).
KBAR_ZERO_TEXT = ("K̄ = 0 by construction (as many inputs as rigid-body modes: q_m only moves the truss rigidly, "
                  "Eq. 15), as is the truth's Guyan K̄; no relative error")


class IdentificationError(ConfigError):
    """The identified model cannot deliver what the configuration asks for (e.g. too few modes).

    A ``ConfigError``: the CLI prints its one line and exits with code 2.
    """


@dataclass(frozen=True, eq=False)
class OrderStudy:
    """ERA over a range of orders (the paper's Fig. 3) and the stabilization diagram.

    Attributes
    ----------
    orders : (k,) ERA orders (first-order states), ascending.
    kbar_norm : (k,) spectral norm of Kbar at the actuator DOF from each order's modes (Eq. 13), N/m.
    kbar_sensors_norm : (k,) the same at all sensor DOF (NaN where fewer modes than sensors), N/m.
    converged_order : first order after which ``kbar_norm`` stays within ``KBAR_CONVERGED_RTOL``
        of the highest order's.
    stabilization : poles of each order flagged against the previous one.
    """

    orders: np.ndarray
    kbar_norm: np.ndarray
    kbar_sensors_norm: np.ndarray
    converged_order: int
    stabilization: StabilizationDiagram


@dataclass(frozen=True, eq=False)
class TruthScore:
    """The identified model against the truth (simulated data only; decides nothing).

    Attributes
    ----------
    match : nearest truth mode of each identified mode, frequency / damping / shape errors.
    kbar_true : (n_u, n_u) Guyan stiffness of the truth at the actuator DOF (Eq. 7), N/m.
    kbar_true_norm, kbar_sensors_true_norm : spectral norms of the truth's Kbar at the actuator
        and at the sensor DOF, N/m.
    kbar_rel_err : ||Kbar_id - Kbar_true||_2 / ||Kbar_true||_2; NaN where Kbar is zero by
        construction (``kbar_relative_error``: as many inputs as rigid-body modes).
    static_completeness : the full identified model's zero-frequency receptance against
        the truth's (Eq. 29).
    era_match : nearest truth mode of every ERA mode at the chosen order, kept or dropped
        (rows of ``IdentifyResult.selection``).
    energy_share : (n_true,) share of each truth mode in the noise-free response energy
        (``moms.scoring.modal_energy_share``, the test record's length).
    """

    match: ModeMatch
    kbar_true: np.ndarray
    kbar_true_norm: float
    kbar_sensors_true_norm: float
    kbar_rel_err: float
    static_completeness: StaticCompleteness
    era_match: FrequencyMatch
    energy_share: np.ndarray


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
class IdentifySummary:
    """Key figures of the identification (the manifest's ``summary.identify``, the report's paragraph).

    Attributes
    ----------
    order : the chosen ERA order (first-order states).
    kbar_converged_order : ``OrderStudy.converged_order``.
    n_modes_identified : modes kept and mass-normalized (rigid-body ones included).
    n_rejected_poles, rejected : ERA's unstable / real poles, and each one's reason with its
        frequency (``"<reason> (f = <f> Hz)"``).
    n_modes_dropped, dropped : ERA modes the physical-mode criterion dropped (``"<f> Hz: <reasons>"``).
    spurious_kept : frequencies (``"<f> Hz"``) of kept modes more than 0.5 % from every truth mode
        (scoring only).
    missed_truth_modes : 1-based elastic truth modes no identified mode matches.
    max_abs_freq_err_percent, median_abs_freq_err_percent : frequency error of the kept modes
        against their truth modes, %.
    max_abs_zeta_err, median_abs_zeta_err : damping-ratio error (absolute).
    Kbar_rel_err_percent : ``TruthScore.kbar_rel_err`` in %.
    static_completeness_percent_norm_difference, static_completeness_percent_error_norm : the full
        identified model's static completeness (Eq. 29), difference of norms and norm of the
        difference, %.
    hankel_block_rows, hankel_block_cols : Hankel size in blocks.
    rigid_body_pole_freq_hz : free-free: the frequencies of the rigid-body pole cluster, Hz; empty
        for a fixed truss.
    """

    order: int
    kbar_converged_order: int
    n_modes_identified: int
    n_rejected_poles: int
    rejected: tuple[str, ...]
    n_modes_dropped: int
    dropped: tuple[str, ...]
    spurious_kept: tuple[str, ...]
    missed_truth_modes: tuple[int, ...]
    max_abs_freq_err_percent: float
    median_abs_freq_err_percent: float
    max_abs_zeta_err: float
    median_abs_zeta_err: float
    Kbar_rel_err_percent: float
    static_completeness_percent_norm_difference: float
    static_completeness_percent_error_norm: float
    hankel_block_rows: int
    hankel_block_cols: int
    rigid_body_pole_freq_hz: tuple[float, ...]


@dataclass(frozen=True, eq=False)
class IdentifyResult:
    """The identified model of a run.

    Attributes
    ----------
    realization : ERA realization at the chosen order (poles, modes table, rejected poles).
    selection : the physical-mode decision for every mode of ``realization.modes``
        (``moms.selection``, CBSI's drops included); only kept modes go on.
    modes : mass-normalized normal modes from CBSI of the kept modes.
    moms : minimum-order mass/stiffness model (Eqs. 13-20).
    interface_mass : effective interface mass ranking of the residual coordinates (Eq. 23).
    study : order study and stabilization diagram.
    score : comparison with the truth (of the elastic modes; MOMS with all).
    rigid : free-free only: the rigid-body modes (``moms.rigid``), the first
        ``rigid.modes.n_modes`` of ``modes``; ``None`` for a fixed truss.
    """

    realization: Realization
    selection: ModeSelection
    modes: NormalModes
    moms: MomsModel
    interface_mass: Ranking
    study: OrderStudy
    score: TruthScore
    rigid: RigidModes | None = None

    @property
    def msv(self) -> np.ndarray:
        """(N,) modal singular values of the identified modes (Juang 1994 eq. 5.50), max 1."""
        msv = self.realization.modes.msv[self.selection.kept_index]
        n_rigid = 0 if self.rigid is None else self.rigid.modes.n_modes  # rigid-body modes: not ranked (NaN)
        return np.concatenate([np.full(n_rigid, np.nan), msv]) if n_rigid else msv

    @property
    def model(self) -> IdentifiedModel:
        """The identified model (modes, MSV, MOMS) the later stages use."""
        return IdentifiedModel(modes=self.modes, msv=self.msv, moms=self.moms)

    def summary(self) -> IdentifySummary:
        """Key figures (manifest, report)."""
        real, m, sc, sel = self.realization, self.score.match, self.score.static_completeness, self.selection
        em = self.score.era_match
        spurious = [int(i) for i in sel.kept_index if em.is_spurious[i]]
        # free-free: the first truth modes are the rigid-body ones, identified by moms.rigid (self.rigid)
        n_rigid = 0 if self.rigid is None else self.rigid.modes.n_modes
        return IdentifySummary(
            order=real.order, kbar_converged_order=self.study.converged_order,
            n_modes_identified=self.modes.n_modes, n_rejected_poles=len(real.rejected),
            rejected=tuple(f"{p.reason} (f = {abs(p.lambda_c) / (2 * np.pi):.2f} Hz)" for p in real.rejected),
            n_modes_dropped=int(sel.dropped_index.size),
            dropped=tuple(f"{sel.freq_hz[i]:.2f} Hz: {sel.reasons[i]}" for i in sel.dropped_index),
            spurious_kept=tuple(f"{sel.freq_hz[i]:.2f} Hz" for i in spurious),
            missed_truth_modes=tuple(int(i) + 1 for i in m.missed if i >= n_rigid),
            max_abs_freq_err_percent=float(100 * np.abs(m.freq_err).max()),
            median_abs_freq_err_percent=float(100 * np.median(np.abs(m.freq_err))),
            max_abs_zeta_err=float(np.abs(m.zeta_err).max()),
            median_abs_zeta_err=float(np.median(np.abs(m.zeta_err))),
            Kbar_rel_err_percent=100 * self.score.kbar_rel_err,
            static_completeness_percent_norm_difference=sc.percent_norm_difference,
            static_completeness_percent_error_norm=sc.percent_error_norm,
            hankel_block_rows=real.n_block_rows, hankel_block_cols=real.n_block_cols,
            rigid_body_pole_freq_hz=() if self.rigid is None else tuple(self.rigid.cluster.freq_hz.tolist()))


def sweep_orders(cfg: IdentificationConfig, order: int | None = None) -> list[int]:
    """The ERA orders of the study: the sweep, plus the chosen order if it is off the grid.

    Parameters
    ----------
    cfg : identification settings; ``order_sweep_min/max = 0`` means ``order - SWEEP_BELOW`` /
        ``order + SWEEP_ABOVE``.
    order : the chosen order (default ``cfg.order``; needed when ``cfg.order = 0``, automatic).
    """
    order = cfg.order if order is None else int(order)
    lo = cfg.order_sweep_min or max(2, order - SWEEP_BELOW)
    hi = cfg.order_sweep_max or order + SWEEP_ABOVE
    orders = list(range(lo, hi + 1, cfg.order_sweep_step))
    return orders if order in orders else sorted(set(orders) | {order})


def required_modes(ctl: ControlConfig, n_u: int) -> int:
    """Fewest identified modes the control stage needs: the largest ROM / Table 1 order, MOMS's n_u + 1.

    Parameters
    ----------
    ctl : control settings (``rom_sizes``, ``table1_n_c``, first-order states).
    n_u : number of actuators (MOMS retains them and needs one residual mode, Eq. 24).
    """
    return max(max(ctl.rom_sizes, default=0) // 2, ctl.table1_n_c // 2, n_u + 1)


def select_and_normalize(real: Realization, sweep, collocated: np.ndarray, *,
                         rigid_body_expected: bool,
                         refit_markov: np.ndarray | None = None,
                         criteria: SelectionCriteria = SelectionCriteria()) -> tuple[ModeSelection, NormalModes]:
    """The physical-mode criterion on one realization, then CBSI of the kept modes.

    Parameters
    ----------
    real : the realization judged.
    sweep : all realizations of the order sweep (persistence).
    collocated : (n_u,) collocated sensor row of each input.
    rigid_body_expected : free-free structure (poles below ``RIGID_MAX_HZ`` are rigid-body).
    refit_markov : (n_t, n_y, n_u) the Markov data ERA ran on: if given, the kept modes' poles
        and residues are refit to the whole record (``moms.refit``, ``refine_poles=True``)
        before CBSI; ``None``: ERA's own (``IdentificationConfig.residue_refit``).
    criteria : the physical-mode criterion's thresholds (``IdentificationConfig.persistence_min`` among them).

    Returns
    -------
    (selection with CBSI's drops added, the kept modes mass-normalized).
    """
    sel = selection.select_modes(real.modes, persistence=selection.persistence(real, sweep),
                                 complexity=cbsi.complexity(real.continuous), rigid_body_expected=rigid_body_expected,
                                 criteria=criteria)
    idx = sel.kept_index
    if refit_markov is not None and idx.size:
        ss = refit.refit_residues(real.modes.z[idx], refit_markov, real.discrete.dt_s, refine_poles=True).continuous
    else:
        ss = era.continuous_subset(real, idx)
    res = cbsi.normalize_modes(ss, collocated=collocated)
    for d in res.dropped:
        sel = sel.drop([idx[d.index]], f"CBSI: {d.reason}")
    return sel, res.modes


def rejected_reason(pole: RejectedPole, *, rigid_body_expected: bool) -> str:
    """Why ERA left a pole out, with the rigid-body label of ``moms.selection`` for poles near s = 0.

    Parameters
    ----------
    pole : an unstable or real pole of ``Realization.rejected``.
    rigid_body_expected : free-free structure (a pole below ``RIGID_MAX_HZ`` is rigid-body).

    Returns
    -------
    The reason text.
    """
    f = abs(pole.lambda_c) / (2 * np.pi)
    if f < selection.RIGID_MAX_HZ:
        label = selection.RIGID_REASON if rigid_body_expected else "noise (no rigid-body mode expected)"
        return f"{pole.reason}; f = {f:.3g} Hz < {selection.RIGID_MAX_HZ:g} Hz: {label}"
    return pole.reason


def identify(impulse: ImpulseResult, plant: PlantResult, cfg: IdentificationConfig, *, min_modes: int = 1,
             cancel: CancelToken | None = None, progress: Reporter | None = None) -> IdentifyResult:
    """ERA order study on the noisy Markov parameters, the physical-mode criterion, CBSI, MOMS.

    Parameters
    ----------
    impulse : the test data (``Y_noisy`` is used; nothing else of it).
    plant : where the sensors sit (collocated rows), whether the truss is free-free, and,
        for ``TruthScore`` only, the truth.
    cfg : ERA order (0: ``moms.era.auto_order`` from the Hankel singular values), Hankel
        size, order sweep, the persistence threshold of the physical-mode criterion.
    min_modes : fewest kept modes the later stages need (``required_modes``).
    cancel : checked between the study and the final model.
    progress : gets one-line messages.

    Returns
    -------
    ``IdentifyResult``.

    Raises
    ------
    IdentificationError
        If fewer than ``min_modes`` modes pass the criterion at the chosen order.
    """
    truss = plant.truss
    Y, dt = impulse.Y_noisy, impulse.dt_s
    collocated = np.array(truss.collocated_rows)
    rigid = not truss.spec.fixed_nodes
    criteria = SelectionCriteria(persistence_min=cfg.persistence_min)
    fac, order, orders = factor_for_order(Y, dt, cfg, progress=progress)
    reals = [era.realize(fac, o) for o in orders]
    if cancel is not None:
        cancel.check()
    study, (real, sel, modes) = order_study(reals, order, collocated, rigid_body_expected=rigid,
                                            n_sensors=len(truss.sensor_dof), criteria=criteria)
    if progress:
        progress.line(f"ERA order study: {len(orders)} orders {orders[0]}..{orders[-1]}, Hankel "
                      f"{reals[0].n_block_rows} x {reals[0].n_block_cols} blocks")
    if cfg.residue_refit:  # the chosen order only: the order study compares ERA's own models across orders
        sel, modes = select_and_normalize(real, reals, collocated, rigid_body_expected=rigid, refit_markov=Y,
                                          criteria=criteria)
        if progress:
            progress.line(f"residue refit: poles and residues of the kept modes fitted to all {Y.shape[0] - 1} "
                          f"samples of all {Y.shape[1] * Y.shape[2]} channels (moms.refit)")
    if modes.n_modes < min_modes:
        raise IdentificationError(
            f"identification at order {order}: {modes.n_modes} of {real.modes.n_modes} ERA modes kept "
            f"({sel.dropped_index.size} dropped, see the reasons in modes.csv), but the configured ROM sizes need "
            f">= {min_modes} modes (control.rom_sizes / table1_n_c <= {2 * modes.n_modes} states); lower them, "
            f"or lower the noise")
    if progress:
        progress.line(f"physical-mode criterion: {modes.n_modes} of {real.modes.n_modes} ERA modes kept, "
                      f"{sel.dropped_index.size} dropped, {len(real.rejected)} poles rejected")
    elastic, fit = modes, None
    if rigid:
        fit = rigid_body_modes(real, collocated, order=order, progress=progress)
        modes = merge_modes(fit.modes, elastic)
    mm = build_moms(modes)  # Eq. (15) with the rigid-body partition when free-free
    return IdentifyResult(realization=real, selection=sel, modes=modes, moms=mm,
                          interface_mass=ranking.effective_interface_mass(mm.Mc), study=study,
                          score=score_against_truth(elastic, mm, plant, real=real, n_t=Y.shape[0], dt_s=dt),
                          rigid=fit)


def kbar_relative_error(mm: MomsModel, kbar_true: np.ndarray) -> float:
    """||Kbar_id - Kbar_true||_2 / ||Kbar_true||_2, or NaN where both are zero by construction.

    With as many retained DOF as rigid-body modes (m = n_r: a free-free truss with one input per
    rigid-body motion) the q_m only move the structure rigidly, so Kbar is identically zero
    (Eq. 15, ``moms.mass_stiffness.constraint_coordinates``) and so is the truth's Guyan Kbar
    (up to round-off, ~1e-9 of ||K||): their ratio would read 100 %, a figure of round-off.

    Parameters
    ----------
    mm : the identified MOMS model (``Kbar``, ``n_rigid``).
    kbar_true : (m, m) the truth's Guyan Kbar at the same DOF, N/m.
    """
    if mm.n_rigid == mm.n_retained:
        return float("nan")
    return float(np.linalg.norm(mm.Kbar - kbar_true, 2) / np.linalg.norm(kbar_true, 2))


def kbar_error_text(rel_err_percent: float, *, digits: int = 3) -> str:
    """The K̄ error for a report: ``"0.123 %"``, or ``KBAR_ZERO_TEXT`` where it is NaN (K̄ zero by construction).

    Parameters
    ----------
    rel_err_percent : ``TruthScore.kbar_rel_err`` in percent (NaN: zero by construction).
    digits : decimals of the percentage.
    """
    if np.isnan(rel_err_percent):
        return KBAR_ZERO_TEXT
    return f"{rel_err_percent:.{digits}f} %"


def factor_for_order(Y: np.ndarray, dt_s: float, cfg: IdentificationConfig, *,
                     progress: Reporter | None = None) -> tuple[era.HankelFactorization, int, list[int]]:
    """The Hankel factorization of the data, the chosen ERA order and the orders of the study.

    Parameters
    ----------
    Y : (n_t, n_y, n_u) Markov parameters ERA runs on, m/s per N of the pulse.
    dt_s : their sample period, s.
    cfg : ERA order (0: ``moms.era.auto_order`` from ``AUTO_PROBE_SV`` Hankel singular values),
        Hankel size, order sweep (``sweep_orders``).
    progress : gets the automatic order's line.

    Returns
    -------
    (factorization, order, orders): the study's orders ascending, none above the Hankel
    matrix's numerical rank.

    Raises
    ------
    IdentificationError
        If the automatic order does not see the noise floor, or the order exceeds the rank.
    """
    rows, cols = cfg.hankel_block_rows or None, cfg.hankel_block_cols or None
    if cfg.order:
        order = cfg.order
        orders = sweep_orders(cfg, order)
        fac = era.factor_hankel(Y, dt_s, max_order=max(orders), n_block_rows=rows, n_block_cols=cols)
    else:
        alpha, beta = era.hankel_size(Y.shape, n_block_rows=rows, n_block_cols=cols)
        probe = min(AUTO_PROBE_SV, alpha * Y.shape[1], beta * Y.shape[2]) - era.SV_EXTRA
        fac = era.factor_hankel(Y, dt_s, max_order=probe, n_block_rows=rows, n_block_cols=cols)
        n_signal = era.signal_order(fac.hankel_sv)
        if 2 * n_signal > fac.hankel_sv.size:
            raise IdentificationError(
                f"identification.order = 0 (automatic): {n_signal} of the {fac.hankel_sv.size} Hankel singular values "
                f"factored are above the noise floor, so the floor is not seen; set identification.order (even, "
                f"e.g. {2 * n_signal}) or more Hankel block rows/columns")
        order = min(era.auto_order(fac.hankel_sv), fac.numerical_rank)
        orders = [o for o in sweep_orders(cfg, order) if o <= fac.numerical_rank]
        if progress:
            progress.line(f"automatic ERA order {order}: {era.signal_order(fac.hankel_sv)} Hankel singular values "
                          f"above {era.NOISE_FLOOR_FACTOR:g} x the noise floor, x {era.ORDER_MARGIN:g}")
    if order > fac.numerical_rank:
        raise IdentificationError(f"identification.order = {order}: above the numerical rank {fac.numerical_rank} of the "
                                  f"Hankel matrix (noise-free data, or fewer modes than states); use an order <= "
                                  f"{fac.numerical_rank}")
    return fac, order, [o for o in orders if o <= fac.numerical_rank]   # noise-free data: no states beyond the rank


def order_study(reals: list[Realization], order: int, collocated: np.ndarray, *, rigid_body_expected: bool,
                n_sensors: int, criteria: SelectionCriteria) -> tuple[OrderStudy, tuple[Realization, ModeSelection, NormalModes]]:
    """||Kbar|| over the orders of the sweep (Fig. 3), and the chosen order's selection and modes.

    Parameters
    ----------
    reals : the realizations of the sweep, ascending order; one of them has ``order``.
    order : the chosen order.
    collocated : (n_u,) collocated sensor row of each input.
    rigid_body_expected : free-free structure (``select_and_normalize``).
    n_sensors : number of sensor DOF (``kbar_sensors_norm`` needs at least as many modes).
    criteria : the physical-mode criterion (``identification.persistence_min`` included).

    Returns
    -------
    (study, (realization, selection, modes) of the chosen order).
    """
    norms, norms_sensors, chosen = [], [], None
    for r in reals:
        sel, md = select_and_normalize(r, reals, collocated, rigid_body_expected=rigid_body_expected,
                                       criteria=criteria)
        if r.order == order:
            chosen = (r, sel, md)
        norms.append(np.linalg.norm(kbar_from_shapes(md.phi_inputs, md.omega_rad_s), 2) if md.n_modes else np.nan)
        norms_sensors.append(np.linalg.norm(kbar_from_shapes(md.phi_sensors, md.omega_rad_s), 2)
                             if md.n_modes >= n_sensors else np.nan)
    orders = [r.order for r in reals]
    last = norms[-1]
    converged = next((o for k, o in enumerate(orders) if all(abs(n / last - 1) < KBAR_CONVERGED_RTOL for n in norms[k:])),
                     orders[-1])
    study = OrderStudy(orders=np.array(orders), kbar_norm=np.array(norms), kbar_sensors_norm=np.array(norms_sensors),
                       converged_order=converged, stabilization=era.stabilization_diagram(reals))
    return study, chosen


def rigid_body_modes(real: Realization, collocated: np.ndarray, *, order: int,
                     progress: Reporter | None = None) -> RigidModes:
    """Free-free: the rigid-body modes of the pole cluster at z ~ 1 of ``real``, normalized jointly (``moms.rigid``).

    Parameters
    ----------
    real : the chosen realization.
    collocated : (n_u,) collocated sensor row of each input.
    order : its order (for the error message).
    progress : gets one line.

    Raises
    ------
    IdentificationError
        If the data do not agree with the physics (``PLANAR_RIGID_MODES`` rigid-body modes): one line, exit 2.
    """
    try:
        fit = rigid_modes(rigid_cluster(real.discrete), collocated=collocated, n_rigid=PLANAR_RIGID_MODES)
    except ValueError as exc:
        raise IdentificationError(f"free-free truss (truss.fixed_nodes = []), order {order}: {exc}") from None
    if progress:
        progress.line(f"rigid-body modes: {fit.cluster.n_poles} poles below {selection.RIGID_MAX_HZ:g} Hz "
                      f"(max {fit.cluster.freq_hz.max():.2g} Hz), {PLANAR_RIGID_MODES} mass-normalized "
                      f"through the driving points, residue truncation {fit.truncation_error:.2g}")
    return fit


def score_against_truth(modes: NormalModes, mm: MomsModel, plant: PlantResult, *, real: Realization,
                        n_t: int, dt_s: float) -> TruthScore:
    """``TruthScore`` of identified modes and their MOMS model.

    Parameters
    ----------
    modes : identified (kept) normal modes.
    mm : their MOMS model.
    plant : the plant stage's result (truth and truss).
    real : the realization they came from (every ERA mode is matched too).
    n_t : record length, samples, and ``dt_s`` its sample period, s (energy shares).
    dt_s : sample period, s.
    """
    truth, truss = plant.truth, plant.truss
    kbar_true = guyan_stiffness(truth.K, truss.actuator_dof)
    kbar_sensors_true = guyan_stiffness(truth.K, truss.sensor_dof)
    with np.errstate(divide="ignore"):
        match = match_modes(modes, omega_true_rad_s=truth.omega_rad_s, zeta_true=truth.zeta,
                            phi_sensors_true=truth.C_vel @ truth.Phi)
    sc = reduction.static_completeness(reduction.full_order_model(modes).system, truth.second_order.state_space())
    phi_y, phi_u = truth.C_vel @ truth.Phi, truth.B_force.T @ truth.Phi
    # free-free: rigid-body truth modes (omega < RIGID_OMEGA_RAD_S) are scored by moms.rigid, not here:
    # no elastic mode matches them (frequency ratio to 0 is infinite) and they get no energy share (NaN)
    flex = truth.omega_rad_s >= RIGID_OMEGA_RAD_S
    energy = np.full(flex.size, np.nan)
    energy[flex] = modal_energy_share(truth.omega_rad_s[flex], truth.zeta[flex], phi_y[:, flex], phi_u[:, flex],
                                      n_t=n_t, dt_s=dt_s)
    with np.errstate(divide="ignore"):
        era_match = match_frequencies(real.modes.freq_hz, truth_freq_hz=truth.omega_rad_s / (2 * np.pi))
    rigid_era = real.modes.freq_hz < selection.RIGID_MAX_HZ
    if rigid_era.any() and not flex.all():
        # an ERA pair of the rigid-body cluster (moms.rigid) belongs to the rigid-body truth modes: not spurious;
        # its frequency error against 0 Hz means nothing (NaN)
        rigid_truth = np.flatnonzero(~flex)
        idx, err = era_match.truth_index.copy(), era_match.freq_err.copy()
        idx[rigid_era] = rigid_truth[np.arange(rigid_era.sum()) % rigid_truth.size]
        err[rigid_era] = np.nan
        era_match = FrequencyMatch(truth_index=idx, freq_err=err, is_spurious=era_match.is_spurious & ~rigid_era)
    return TruthScore(era_match=era_match, energy_share=energy,
                      match=match, kbar_true=kbar_true, kbar_true_norm=float(np.linalg.norm(kbar_true, 2)),
                      kbar_sensors_true_norm=float(np.linalg.norm(kbar_sensors_true, 2)),
                      kbar_rel_err=kbar_relative_error(mm, kbar_true),
                      static_completeness=sc)
