"""A one-tick computational delay in the sampled loop: the delayed controller and a design that expects it.

Timing with ``delay_ticks = 1``: at tick t_k the measurement z_k is taken, the controller
computes u_k from it (and its state) during the period, and u_k is applied at t_{k+1},
held (ZOH) over [t_{k+1}, t_{k+2}), as a controller that needs a full period does. At tick 0
the held input is 0.

The loop with the delay is the undelayed sampled loop (``moms.lqg.assemble_sampled_loop``) with
the controller z -> u replaced by the controller *followed by the delay*: its state is the
controller state and the held input h_k (the u applied over [t_k, t_{k+1})),

    xi_{k+1} = A_k xi_k + B_k z_k,   h_{k+1} = C_k xi_k + D_k z_k,   u_k(applied) = h_k,

i.e. (A, B, C, D) = ([[A_k, 0], [C_k, 0]], [[B_k], [D_k]], [0, I], 0) (``delayed_controller``).
Augmenting the controller rather than the plant gives the same closed loop as augmenting the
plant with the held input (state [x; h; xi]; the test builds it that way), reuses the discrete
Lyapunov analysis, the exact standard errors and the linear twin unchanged, and in the time-domain
loop u_k(applied) = [0, I] [xi; h] = h_k exactly (multiplications by 0 and 1 add no rounding).

A design for the delay (``delay_aware_design``): with the input one tick late, x_{k+1} is already
fixed by (x_k, h_k) when u_k is chosen, and u_k acts from t_{k+1} on: the optimal u_k is the
undelayed sampled-data LQR gain applied to the one-step *prediction* of the state (certainty
equivalence for a known input delay; Franklin, Powell & Workman, Sec. 8.3 / 9.4),

    x_hat_{k|k} = xi_k + M_f (z_k - M_R xi_k),
    xi_{k+1} = x_hat_{k+1|k} = A_d x_hat_{k|k} + B_d h_k,   u_k = G_d xi_{k+1},   h_{k+1} = u_k,

with G_d, M_f, A_d, B_d of ``moms.lqg.design_sampled_lqg`` (the Kalman gains do not change: the
held input is known to the estimator). Followed by the delay, the applied u_k = G_d x_hat_{k|k-1}
depends only on z_0 .. z_{k-1}: a prediction estimator, D = 0 from z_k to the applied u_k.

References
----------
G. F. Franklin, J. D. Powell, M. Workman, *Digital Control of Dynamic Systems*, 3rd ed., Sec. 8.3
(prediction estimator) and Sec. 4.3.4 / 6.3 (a one-sample computational delay modelled by augmenting
the state with the held input).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from moms.lqg import SampledLqgDesign
from moms.types import StateSpace

#: Supported computational delays, in controller ticks.
DELAY_TICKS = (0, 1)


def _check_ticks(ticks: int) -> int:
    if isinstance(ticks, bool) or not isinstance(ticks, int | np.integer) or int(ticks) not in DELAY_TICKS:
        raise ValueError(f"delay ticks = {ticks!r}: must be one of {DELAY_TICKS}")
    return int(ticks)


def delayed_controller(controller: StateSpace, *, ticks: int) -> StateSpace:
    """The controller followed by a delay of ``ticks`` controller periods (module docstring).

    Parameters
    ----------
    controller : discrete StateSpace z -> u, a (n_c, n_c), b (n_c, n_z), c (n_u, n_c), d (n_u, n_z),
        ``dt_s`` = T_c, s.
    ticks : 0 (returned unchanged) or 1.

    Returns
    -------
    StateSpace : state [xi; h] ((n_c + n_u,): controller state, then the held force, N),
        a (n_c + n_u, n_c + n_u), b (n_c + n_u, n_z), c (n_u, n_c + n_u) = [0, I], d = 0.
    """
    if _check_ticks(ticks) == 0:
        return controller
    n_c, n_u, n_z = controller.a.shape[0], controller.c.shape[0], controller.b.shape[1]
    a = np.block([[controller.a, np.zeros((n_c, n_u))], [controller.c, np.zeros((n_u, n_u))]])
    b = np.vstack([controller.b, controller.d])
    c = np.hstack([np.zeros((n_u, n_c)), np.eye(n_u)])
    return StateSpace(a=a, b=b, c=c, d=np.zeros((n_u, n_z)), dt_s=controller.dt_s)


def with_delay(design: SampledLqgDesign, *, ticks: int) -> SampledLqgDesign:
    """The design with its controller followed by the delay: what ``moms.lqg`` analyses for the delayed loop.

    Parameters
    ----------
    design : the sampled-data design (its controller computes u_k from z_k).
    ticks : 0 (returned unchanged) or 1.

    Returns
    -------
    SampledLqgDesign : the same design with ``controller = delayed_controller(design.controller)``;
        ``moms.lqg.assemble_sampled_loop`` / ``evaluate_sampled_loop`` of it are the delayed loop's.
    """
    if _check_ticks(ticks) == 0:
        return design
    return dataclasses.replace(design, controller=delayed_controller(design.controller, ticks=ticks))


def delay_aware_design(design: SampledLqgDesign) -> SampledLqgDesign:
    """The LQG controller for a loop with a one-tick delay: LQR gain on the one-step prediction.

    Parameters
    ----------
    design : a successful ``moms.lqg.design_sampled_lqg`` (its G_d, M_f and ZOH ROM are used).

    Returns
    -------
    SampledLqgDesign : ``design`` with ``controller`` the computed-form controller z_k -> u_k of the
        module docstring, state [x_hat_{k|k-1}; h_k] (n_c + n_u,),
        a = [[A_d (I - M_f M_R), B_d], [G_d A_d (I - M_f M_R), G_d B_d]], b = [[A_d M_f], [G_d A_d M_f]],
        c = [G_d A_d (I - M_f M_R), G_d B_d], d = G_d A_d M_f; it is meant to run *with* the delay
        (``with_delay(..., ticks=1)``), which makes the applied input's feedthrough 0.
    """
    if not design.ok:
        raise ValueError(f"delay_aware_design needs a successful design; this one failed: {design.failure}")
    a_d, b_d = design.rom_d.a, design.rom_d.b
    m_r = design.rom_d.c[list(design.continuous.feedback_rows)]
    m_f, g_d = design.filter_gain, design.G_d
    n = a_d.shape[0]
    i_mm = np.eye(n) - m_f @ m_r
    a_pred = np.hstack([a_d @ i_mm, b_d])          # xi_{k+1} = x_hat_{k+1|k} from [xi_k; h_k]
    b_pred = a_d @ m_f
    a = np.vstack([a_pred, g_d @ a_pred])          # h_{k+1} = u_k = G_d xi_{k+1}
    b = np.vstack([b_pred, g_d @ b_pred])
    controller = StateSpace(a=a, b=b, c=g_d @ a_pred, d=g_d @ b_pred, dt_s=design.period_s)
    return dataclasses.replace(design, controller=controller)
