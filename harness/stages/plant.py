"""Stage 1, plant: the MuJoCo truss and its exact linear model (the truth)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from harness.config import Config
from harness.jsonable import JSON_FORM, KEYED
from harness.sim import truss as truss_mod
from harness.sim.plant import Plant, TruthModel, linearize, load_plant
from moms.lqg import FEEDBACK_NAMES, FeedbackSet, feedback_sets


@dataclass(frozen=True, eq=False)
class FeedbackRows:
    """One feedback set's sensor rows, as the summary shows them (``{name: rows}`` in JSON).

    Attributes
    ----------
    name : the feedback set (one of ``FEEDBACK_NAMES``).
    rows : its 0-based sensor rows.
    """

    name: str
    rows: tuple[int, ...]


@dataclass(frozen=True, eq=False)
class PlantSummary:
    """Key figures of the plant (the manifest's ``summary.plant``).

    Attributes
    ----------
    n_dof : degrees of freedom of the truss.
    K_rel_err_vs_hand, M_rel_err_vs_hand : ``PlantResult.k_rel_err_vs_hand`` and ``m_rel_err_vs_hand``.
    f_min_hz, f_max_hz : lowest and highest natural frequency of the truth, Hz.
    feedback_rows : each feedback set's sensor rows, in ``FEEDBACK_NAMES`` order.
    """

    n_dof: int
    K_rel_err_vs_hand: float
    M_rel_err_vs_hand: float
    f_min_hz: float
    f_max_hz: float
    feedback_rows: tuple[FeedbackRows, ...] = field(metadata={JSON_FORM: KEYED})


@dataclass(frozen=True, eq=False)
class PlantResult:
    """The plant of a run.

    Attributes
    ----------
    truss : the hand-assembled truss (geometry, M, K, B, C; the independent truth).
    mjcf : MJCF text MuJoCo compiled (for the default truss identical to ``models/truss36.xml``).
    mujoco_plant : the compiled MuJoCo model with modal damping (``harness.sim.plant.Plant``).
    truth : exact linear model read back from MuJoCo.
    feedback : the feedback sets (collocated, noncollocated, hybrid) derived from which
        sensors sit at actuator DOF (``Truss.collocated_rows``), in ``FEEDBACK_NAMES`` order.
    k_rel_err_vs_hand, m_rel_err_vs_hand : ||K_mujoco - K_hand||_F / ||K_hand||_F (and M).
    """

    truss: truss_mod.Truss
    mjcf: str
    mujoco_plant: Plant
    truth: TruthModel
    feedback: tuple[FeedbackSet, ...]
    k_rel_err_vs_hand: float
    m_rel_err_vs_hand: float

    def feedback_set(self, name: str) -> FeedbackSet:
        """The feedback set called ``name`` (one of ``FEEDBACK_NAMES``).

        Parameters
        ----------
        name : str
            One of ``moms.lqg.FEEDBACK_NAMES`` (collocated, noncollocated, hybrid);
            any other name raises ``ValueError`` listing the valid ones.

        Returns
        -------
        moms.lqg.FeedbackSet
            The set's name and its 0-based sensor rows (z = y[rows] + v).
        """
        for fb in self.feedback:
            if fb.name == name:
                return fb
        raise ValueError(f"feedback set {name!r}: must be one of {', '.join(FEEDBACK_NAMES)}")

    def summary(self) -> PlantSummary:
        """Key figures (manifest)."""
        w = self.truth.omega_rad_s
        return PlantSummary(n_dof=self.truss.n_dof, K_rel_err_vs_hand=self.k_rel_err_vs_hand,
                            M_rel_err_vs_hand=self.m_rel_err_vs_hand, f_min_hz=float(w.min() / (2 * np.pi)),
                            f_max_hz=float(w.max() / (2 * np.pi)),
                            feedback_rows=tuple(FeedbackRows(name=fb.name, rows=tuple(int(r) for r in fb.rows))
                                                for fb in self.feedback))


def model_for(cfg: Config) -> tuple[truss_mod.Truss, str]:
    """The truss of a config and its generated MJCF text.

    Parameters
    ----------
    cfg : the run configuration (its ``truss`` section).

    Returns
    -------
    (truss, mjcf); for the default truss the text is byte-identical to the committed
    ``models/truss36.xml`` (a test checks it).
    """
    t = truss_mod.build_truss(cfg.truss.spec())
    return t, truss_mod.to_mjcf(t)


def plant_from_mjcf(cfg: Config, truss: truss_mod.Truss, mjcf: str) -> Plant:
    """Compile ``mjcf`` with the physics settings of ``cfg``.

    Parameters
    ----------
    cfg : the run configuration (its ``physics`` section).
    truss : the hand-assembled truss the MJCF was generated from.
    mjcf : MJCF text.
    """
    ph = cfg.physics
    return load_plant(mjcf, truss, zeta=ph.zeta, timestep_s=ph.timestep_s, integrator=ph.integrator)


def plant_result(cfg: Config, truss: truss_mod.Truss, mjcf: str, plant: Plant, truth: TruthModel) -> PlantResult:
    """Assemble a ``PlantResult`` (also used when loading a run: the truth is the stored one).

    Parameters
    ----------
    cfg : the run configuration (unused numbers; kept for symmetry with the loader).
    truss : hand-assembled truss.
    mjcf : MJCF text.
    plant : compiled MuJoCo plant.
    truth : its linear model.
    """
    del cfg
    fb = feedback_sets(truss.collocated_rows, truss.C_vel.shape[0])
    return PlantResult(
        truss=truss, mjcf=mjcf, mujoco_plant=plant, truth=truth, feedback=tuple(fb[n] for n in FEEDBACK_NAMES),
        k_rel_err_vs_hand=float(np.linalg.norm(truth.K - truss.K) / np.linalg.norm(truss.K)),
        m_rel_err_vs_hand=float(np.linalg.norm(truth.M - truss.M) / np.linalg.norm(truss.M)))


def plant(cfg: Config) -> PlantResult:
    """MuJoCo truss of ``cfg`` and its exact linear model.

    Parameters
    ----------
    cfg : the run configuration (``truss`` and ``physics`` sections).

    Returns
    -------
    ``PlantResult``; K from MuJoCo's passive forces agrees with the hand assembly to
    ~1e-10 relative (``k_rel_err_vs_hand``).
    """
    truss, mjcf = model_for(cfg)
    p = plant_from_mjcf(cfg, truss, mjcf)
    return plant_result(cfg, truss, mjcf, p, linearize(p))
