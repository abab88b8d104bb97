"""Injected faults of the closed loop: what the validation checks must catch (tests/harness/sim/test_faults.py).

A ``LoopFaults`` is passed keyword-only to ``harness.stages.closed_loop.closed_loop``; the
stage runs its real MuJoCo loop, twin and long twin with the faults applied where the
fault lives, while the analysis (the analytic covariances, the predicted standard errors)
does not know of them:

* shared by MuJoCo and both twins (the simulation's own parts): ``sensor_noise_scale`` (the
  amplitude of v_k in ``NoiseSource``); the controller faults ``wrong_feedback`` (the controller
  fed another sensor's row in one input) and ``late_state_update`` (the controller state updated
  with the previous tick's measurement) when ``controller_scope = "shared"`` (a wrong controller
  realization, which the twins run too), in MuJoCo's loop alone with ``"mujoco"`` (the running
  implementation's timing or wiring, unlike the analysed loop the twins are);
* MuJoCo only (a plant unlike its model): ``sensor_sign_flip`` (one sensor's reading negated),
  ``stiffness_scale`` (every bar's EA), ``actuator_gain`` (the motors' gear), ``damping_scale``
  (the modal damping matrix, i.e. every zeta), ``actuator_cubic_per_n2`` (an artificial
  amplitude-scaled nonlinearity: force f -> f + c f^3).

``faulty_truth`` gives the linear truth of a faulted MuJoCo plant and ``faulty_controller`` the
faulted controller, so the fault's effect on sigma can be computed from the faulty linear loop.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass

import numpy as np

from harness.sim.plant import Plant
from moms import lqg, statistics
from moms.lqg import SampledLqgDesign
from moms.types import SecondOrderModel, StateSpace


#: Where the controller faults act (``LoopFaults.controller_scope``).
CONTROLLER_SCOPES = ("shared", "mujoco")


@dataclass(frozen=True)
class LoopFaults:
    """Faults injected into the closed loop (all off by default).

    Attributes
    ----------
    sensor_noise_scale : factor on the amplitude of the sensor noise v_k (shared).
    wrong_feedback : (input j, sensor row r): controller input j gets sensor row r (shared), or None.
    late_state_update : the controller state update uses z_{k-1} instead of z_k (shared).
    sensor_sign_flip : index of the sensor whose reading is negated in MuJoCo, or None.
    stiffness_scale : factor on every bar's stiffness in MuJoCo.
    actuator_gain : factor on the actuators' gear in MuJoCo (control and disturbance force alike).
    damping_scale : factor on MuJoCo's modal damping matrix.
    actuator_cubic_per_n2 : c of the actuator force f -> f + c f^3 in MuJoCo, 1/N^2.
    controller_scope : where the controller faults act: ``"shared"`` (MuJoCo and the twins) or ``"mujoco"``.
    """

    sensor_noise_scale: float = 1.0
    wrong_feedback: tuple[int, int] | None = None
    late_state_update: bool = False
    sensor_sign_flip: int | None = None
    stiffness_scale: float = 1.0
    actuator_gain: float = 1.0
    damping_scale: float = 1.0
    actuator_cubic_per_n2: float = 0.0
    controller_scope: str = "shared"

    def __post_init__(self) -> None:
        if self.controller_scope not in CONTROLLER_SCOPES:
            raise ValueError(f"controller_scope = {self.controller_scope!r}: must be one of {CONTROLLER_SCOPES}")

    @property
    def controller(self) -> bool:
        """Whether a controller fault is set."""
        return self.wrong_feedback is not None or self.late_state_update

    @property
    def twin_controller(self) -> bool:
        """Whether the twins run the faulted controller."""
        return self.controller and self.controller_scope == "shared"


NO_FAULTS = LoopFaults()


def faulty_plant(plant: Plant, faults: LoopFaults) -> Plant:
    """A copy of the MuJoCo plant with the plant faults applied (the original is untouched).

    Parameters
    ----------
    plant : the MuJoCo truss.
    faults : the faults; ``stiffness_scale``, ``actuator_gain`` and ``damping_scale`` act here.
    """
    if faults.stiffness_scale == 1.0 and faults.actuator_gain == 1.0 and faults.damping_scale == 1.0:
        return plant
    model = copy.copy(plant.model)  # MjModel copies are deep
    model.tendon_stiffness[:] *= faults.stiffness_scale
    model.actuator_gear[:, 0] *= faults.actuator_gain
    return dataclasses.replace(plant, model=model, damping_n_s_m=plant.damping_n_s_m * faults.damping_scale)


def sensor_gain(n_y: int, faults: LoopFaults) -> np.ndarray | None:
    """(n_y,) factor on each sensor's reading in MuJoCo, or None (no sign fault).

    Parameters
    ----------
    n_y : number of sensors.
    faults : the faults (``sensor_sign_flip``).
    """
    if faults.sensor_sign_flip is None:
        return None
    g = np.ones(n_y)
    g[faults.sensor_sign_flip] = -1.0
    return g


def faulty_truth(truth: SecondOrderModel, faults: LoopFaults) -> SecondOrderModel:
    """The linear model of the faulted MuJoCo plant (its exact linearization at rest).

    K and D scale with the bar stiffness and the damping matrix, B with the gear, and the
    flipped sensor's row of C_vel changes sign (the cubic term has no linear part).

    Parameters
    ----------
    truth : the unfaulted truth.
    faults : the faults.
    """
    c = truth.C_vel.copy()
    if faults.sensor_sign_flip is not None:
        c[faults.sensor_sign_flip] *= -1.0
    return SecondOrderModel(M=truth.M, D=truth.D * faults.damping_scale, K=truth.K * faults.stiffness_scale,
                            B=truth.B * faults.actuator_gain, C_vel=c)


def faulty_controller(controller: StateSpace, feedback_rows: tuple[int, ...],
                      faults: LoopFaults) -> tuple[StateSpace, tuple[int, ...]]:
    """The controller as the faulted loop runs it, and the sensor rows it is fed.

    ``late_state_update`` appends the previous measurement to the state:
    [xi; zp]_{k+1} = [[A, B], [0, 0]] [xi; zp]_k + [0; I] z_k, u_k = [C, 0] [xi; zp]_k + D z_k.

    Parameters
    ----------
    controller : the discrete controller (A_k, B_k, C_k, D_k), z -> u.
    feedback_rows : (n_z,) sensor rows it should be fed.
    faults : the faults (``wrong_feedback``, ``late_state_update``).

    Returns
    -------
    The controller (n_c or n_c + n_z states) and the rows it is fed.
    """
    rows = tuple(feedback_rows)
    if faults.wrong_feedback is not None:
        j, r = faults.wrong_feedback
        rows = rows[:j] + (r,) + rows[j + 1:]
    if not faults.late_state_update:
        return controller, rows
    k = controller
    n_c, n_z = k.a.shape[0], k.b.shape[1]
    a = np.block([[k.a, k.b], [np.zeros((n_z, n_c)), np.zeros((n_z, n_z))]])
    b = np.vstack([np.zeros((n_c, n_z)), np.eye(n_z)])
    c = np.hstack([k.c, np.zeros((k.c.shape[0], n_z))])
    return StateSpace(a=a, b=b, c=c, d=k.d, dt_s=k.dt_s), rows


def faulty_design(design: SampledLqgDesign, faults: LoopFaults) -> SampledLqgDesign:
    """The sampled design with its controller replaced by the faulted one (``faulty_controller``).

    ``moms.lqg.assemble_sampled_loop`` of it is the linear loop the faulted controller closes;
    the analysis keeps the unfaulted design.

    Parameters
    ----------
    design : the sampled LQG design.
    faults : the faults (only the controller's act here).
    """
    if faults.wrong_feedback is None and not faults.late_state_update:
        return design
    ctrl, rows = faulty_controller(design.controller, tuple(design.continuous.feedback_rows), faults)
    return dataclasses.replace(design, controller=ctrl,
                               continuous=dataclasses.replace(design.continuous, feedback_rows=rows))


@dataclass(frozen=True, eq=False)
class LinearEffect:
    """Stationary sigma_y ((m/s)^2) and sigma_u (N^2) of a loop, and the fault's relative effect on them.

    Attributes
    ----------
    sigma_y, sigma_u : of the faulted linear loop; rel_y, rel_u : sigma / sigma_nominal - 1
        (inf if the faulted loop is unstable).
    """

    sigma_y: float
    sigma_u: float
    rel_y: float
    rel_u: float


def linear_effect(truth: SecondOrderModel, design: SampledLqgDesign, faults: LoopFaults, *,
                  mujoco_faults: bool, shared_faults: bool) -> LinearEffect:
    """The fault's effect on sigma from the faulted *linear* loop (the cubic term has none at this order).

    Parameters
    ----------
    truth : the unfaulted linear truth.
    design : the sampled design the analysis knows.
    faults : the faults.
    mujoco_faults : apply the faults MuJoCo runs and the twins do not (the plant's; the controller's
        with ``controller_scope = "mujoco"``);
    shared_faults : apply the ones the twins run too (noise; the controller's if ``"shared"``).
        MuJoCo runs both.
    """
    w = design.continuous.weights
    n_u, n_z = truth.B.shape[1], len(design.continuous.feedback_rows)

    def sigmas(tr: SecondOrderModel, des: SampledLqgDesign, v_scale: float) -> tuple[float, float]:
        loop = lqg.assemble_sampled_loop(lqg.to_modal_coordinates(tr.state_space()), des)
        if not np.max(np.abs(np.linalg.eigvals(loop.a))) < 1:
            return np.inf, np.inf
        e = np.diag(np.r_[np.full(n_u, w.w_intensity), np.full(n_z, v_scale ** 2 * w.v_intensity)]) / design.period_s
        n_y = tr.C_vel.shape[0]
        return tuple(statistics.trace_estimator_variance(loop.a, loop.b, loop.c[sl], loop.d[sl], e).mean
                     for sl in (slice(0, n_y), slice(n_y, None)))

    y0, u0 = sigmas(truth, design, 1.0)
    tr = faulty_truth(truth, faults) if mujoco_faults else truth
    shared_ctrl = faults.controller_scope == "shared"
    des = faulty_design(design, faults) if (shared_faults if shared_ctrl else mujoco_faults) else design
    y1, u1 = sigmas(tr, des, faults.sensor_noise_scale if shared_faults else 1.0)
    return LinearEffect(sigma_y=y1, sigma_u=u1, rel_y=y1 / y0 - 1.0, rel_u=u1 / u0 - 1.0)
