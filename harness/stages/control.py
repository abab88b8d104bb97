"""Stage 4, control: ROMs, Tables 1-2, LQG rho sweeps scored against the truth (Figs. 6-11)."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np

from harness.cancel import CancelToken
from harness.config import ControlConfig
from harness.parallel import process_map
from harness.progress import Reporter
from harness.stages.claims import Claim, claims
from harness.stages.identify import IdentifiedModel
from harness.stages.plant import PlantResult
from moms import lqg, reduction
from moms.lqg import FeedbackSet, LqgWeights, SweepRow
from moms.methods import Method
from moms.reduction import ReducedModel, Table1Row, Table2Row
from moms.types import StateSpace

#: Labels of the two full-order reference designs in the sweep.
FULL_IDENTIFIED = "full identified"
FULL_TRUTH = "full truth"


@dataclass(frozen=True, eq=False)
class LabeledRom:
    """A ROM of the sweep: its label (as in the sweep rows), order and continuous state space."""

    label: str
    n_c: int
    system: StateSpace


@dataclass(frozen=True, eq=False)
class ClaimSummary:
    """One of the paper's statements with this run's numbers and verdict (``harness.report.claims.Claim``).

    Attributes
    ----------
    claim : the statement.
    numbers : this run's numbers behind it.
    verdict : the verdict.
    """

    claim: str
    numbers: str
    verdict: str


@dataclass(frozen=True, eq=False)
class ControlSummary:
    """Key figures of the control stage (the manifest's ``summary.control``).

    Attributes
    ----------
    n_designs : rows of the LQG sweep.
    n_unstable : designs whose loop around the truth is unstable.
    table2 : Table 2's rows (``ControlResult.table2``).
    claims : the paper's statements.
    """

    n_designs: int
    n_unstable: int
    table2: tuple[Table2Row, ...]
    claims: tuple[ClaimSummary, ...]


@dataclass(frozen=True, eq=False)
class ControlResult:
    """ROM tables and LQG trade-off curves of a run.

    Attributes
    ----------
    table1 : Table 1 rows (ordered normalized controllability measures).
    table2 : Table 2 rows (static completeness error of each ROM, Eq. 29).
    sweep : one row per (ROM or reference, feedback set, rho): sigma_y, sigma_u of the
        ROM-based design closed around the truth (Eqs. 36-40).
    rhos : (n_rho,) the rho grid.
    claims : the paper's statements with this run's numbers and verdicts.
    rom_sizes : the ROM orders N_C of the sweep.
    roms : the ROMs of the sweep (for the frequency-response figures).
    """

    table1: tuple[Table1Row, ...]
    table2: tuple[Table2Row, ...]
    sweep: tuple[SweepRow, ...]
    rhos: np.ndarray
    claims: tuple[Claim, ...]
    rom_sizes: tuple[int, ...]
    roms: tuple[LabeledRom, ...]

    def summary(self) -> ControlSummary:
        """Key figures (manifest)."""
        return ControlSummary(
            n_designs=len(self.sweep), n_unstable=sum(not r.stable for r in self.sweep),
            table2=self.table2,
            claims=tuple(ClaimSummary(claim=c.statement, numbers=c.numbers, verdict=c.verdict) for c in self.claims))


def rom(model: IdentifiedModel, method: str, n_c: int, *, msm_equation: int) -> ReducedModel:
    """The ROM of ``method`` (a config name, or ``"full"``) at order ``n_c`` from the identified model.

    Parameters
    ----------
    model : the identified model.
    method : one of ``moms.reduction.ROM_METHODS`` or ``"full"``.
    n_c : ROM order (first-order states; ignored for ``"full"``).
    msm_equation : 27 or 28, the MT-MSM ordering.
    """
    return reduction.build_rom(method, n_c, modes=model.modes, msv=model.msv, moms=model.moms,
                               msm_equation=msm_equation)


def sweep_roms(model: IdentifiedModel, n_c: int, cfg: ControlConfig) -> list[tuple[str, ReducedModel]]:
    """(label, ROM) of the configured methods at ``n_c``; MT-MSM also by the other equation (27 or 28).

    Parameters
    ----------
    model : the identified model.
    n_c : ROM order.
    cfg : control settings (methods, MT-MSM equation).
    """
    out = []
    for method in cfg.methods:
        m = Method.from_config(method)
        out.append((m.label, rom(model, method, n_c, msm_equation=cfg.msm_equation)))
        if m is Method.MT_MSM:  # the paper's claim about Eq. 27 needs both orderings
            other = 27 if cfg.msm_equation == 28 else 28
            out.append((m.msm_label(other), rom(model, method, n_c, msm_equation=other)))
    return out


@dataclass(frozen=True, eq=False)
class SweepJob:
    """One curve of the sweep: a ROM (or reference) against the truth, one feedback set, every rho."""

    label: str
    rom: StateSpace
    truth: StateSpace
    feedback: FeedbackSet
    rhos: np.ndarray
    weights: LqgWeights


def run_sweep_job(job: SweepJob) -> tuple[SweepRow, ...]:
    """``moms.lqg.sweep_rho`` of one job (a module-level function, so worker processes can run it).

    Parameters
    ----------
    job : the curve to compute.
    """
    return lqg.sweep_rho(job.rom, job.truth, method=job.label, feedback=job.feedback, rhos=job.rhos,
                         weights=job.weights)


def control(model: IdentifiedModel, plant: PlantResult, cfg: ControlConfig, *, workers: int = 1,
            cancel: CancelToken | None = None, progress: Reporter | None = None) -> ControlResult:
    """Tables 1-2 and the LQG rho sweep of every ROM and both full-order references.

    Parameters
    ----------
    model : the identified model.
    plant : the truth (designs are scored against it) and the feedback sets of the truss.
    cfg : ROM sizes and methods, weights and intensities (Eqs. 33, 35), rho grid.
    workers : processes for the sweeps (``harness.parallel``; 1: this process). The result does
        not depend on it.
    cancel : checked after every (ROM, feedback set) sweep.
    progress : counts the sweeps (a bar on a terminal, a line every few seconds in a log).

    Returns
    -------
    ``ControlResult``.
    """
    modes, msv, mm = model.modes, model.msv, model.moms
    truth_ss = plant.truth.second_order.state_space()
    t1 = reduction.table1_rows(mm, modes, msv=msv, n_c=cfg.table1_n_c, msm_equation=cfg.msm_equation)
    t2 = reduction.table2_rows(modes, truth_ss, msv=msv, moms=mm, orders=cfg.rom_sizes, msm_equation=cfg.msm_equation)
    rhos = cfg.rhos
    weights = cfg.weights
    roms = tuple(LabeledRom(label=label, n_c=n_c, system=r.system)
                 for n_c in cfg.rom_sizes for label, r in sweep_roms(model, n_c, cfg))
    jobs = [(r.label, r.system, r.n_c) for r in roms]
    full = reduction.full_order_model(modes).system
    jobs += [(FULL_IDENTIFIED, full, full.n_states), (FULL_TRUTH, truth_ss, truth_ss.n_states)]
    sweeps = [SweepJob(label=label, rom=ss, truth=truth_ss, feedback=plant.feedback_set(fb), rhos=rhos,
                       weights=weights) for label, ss, _ in jobs for fb in cfg.feedback_sets]
    count = (progress.counter(f"LQG sweeps ({len(rhos)} rho each, {workers} process(es))", len(sweeps),
                              unit="sweeps") if progress else contextlib.nullcontext(lambda k: None))
    with count as update:
        curves = process_map(run_sweep_job, sweeps, workers=workers, cancel=cancel, done=update)
    rows: list[SweepRow] = [r for c in curves for r in c]
    return ControlResult(table1=tuple(t1), table2=tuple(t2), sweep=tuple(rows), rhos=rhos,
                         claims=claims(rows, t2, sizes=cfg.rom_sizes), rom_sizes=tuple(cfg.rom_sizes), roms=roms)
