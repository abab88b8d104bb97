"""ROM-based LQG design and its closed-loop covariance against the full-order truth.

Continuous design and evaluation (seed Sec. V.C, Eqs. 30-40)
-----------------------------------------------------------
Truth (Eq. 30): x' = A x + B u + H w, y = C x, z = M x + v, with H = B
(disturbances at the actuators) and M = C[feedback rows]. ROM (Eq. 31): the same
with (A_R, B_R, H_R = B_R, C_R, M_R = C_R[feedback rows]). The feedback rows are a
``FeedbackSet``; ``feedback_sets`` builds the paper's three (collocated,
noncollocated, hybrid) from the output rows of the collocated sensors.

* Regulator (Eqs. 32-33): minimizes J = int (y^T Q y + rho^2 u^T R u) dt (the
  paper's factors 1/2 cancel), Q = q I on the performance outputs y (all
  outputs), R = r I, so the state weight is Q_x = C_R^T Q C_R and the control
  weight R_eff = rho^2 R. ``control.lqr`` returns K_lqr for u = -K_lqr x; the
  paper writes u = G x_R, so here **G = -K_lqr** and u = G x_hat.
* Estimator (Eqs. 34-35): x_hat' = A_R x_hat + B_R u + K (z - M_R x_hat), the
  Kalman gain of ``control.lqe`` with process noise through H_R = B_R,
  E[w w^T] = W delta, W = w I; E[v v^T] = V delta, V = v I.
* Closed loop (Eqs. 36-37): x_C = [x; x_hat], w_C = [w; v], y_C = [y; u],
  A_C = [[A, B G], [K M, A_R + B_R G - K M_R]], B_C = blkdiag(H, K),
  C_C = blkdiag(C, G). If A_C is Hurwitz, X_C solves Eq. 38,
  A_C X_C + X_C A_C^T + B_C blkdiag(W, V) B_C^T = 0, and Y, U, sigma_y = tr Y,
  sigma_u = tr U follow from Eqs. 39-40. If not, the result is recorded as
  unstable with sigma = inf (no exception, no NaN).

Weights (``LqgWeights``). The paper's values are q = 0.25 per (m/s)^2, r = 0.01
per N^2, W = 1 N^2 s and V = 0.01 (m/s)^2 s. They, the rho grid and the controller
period are not defaults here: every function takes them explicitly, and the
defaults live in the harness configuration (``harness.config.ControlConfig``).
The paper's rho grid is 1e-4 .. 1e4, log-spaced with 41 points (5 per decade). On
the 36-DOF truss with the exact full-order design (ROM = truth), sigma_y at
rho = 1e-3 is within 0.04 % of its value at rho = 1e-5 (the cheap-control floor,
estimation-limited) and at rho = 1e3 within 0.07 % of the open-loop value
(collocated, noncollocated and hybrid alike); that grid adds one decade at each
end. Below rho ~ 1e-7 (R_eff ~ 1e-16) the CARE itself fails in double precision,
so the paper's 1e-10 is not reachable.

Conditioning. The truss is 0.1 % damped with K ~ 1e6 N/m: in physical
coordinates [q; q'] the state scales differ by omega (up to 1.8e3 rad/s). All
Riccati equations here are solved in *energy-scaled real modal coordinates*
(block-diagonal Schur form, each 2x2 block rescaled to [[s, w], [-w, s]]) and
the gains are mapped back to the ROM's own coordinates; the discrete Riccati
equations fail outright in physical coordinates (both slycot and scipy back
ends, measured), and the continuous Lyapunov solution of Eq. 38 loses ~1e-7
relative accuracy there versus ~1e-11 in modal coordinates (measured on the
36-DOF truss), hence ``to_modal_coordinates`` for the truth.

Speed. One design + evaluation, N_C = 24 against the 72-state truth, takes
~7 ms with single-threaded BLAS (1230 designs: 6.4 s on this 2-core machine)
but 10-20x longer with OpenBLAS's default threading on these small matrices
(128 s measured); callers running sweeps should set ``OPENBLAS_NUM_THREADS=1``
before numpy is imported (and parallelize over processes if at all).

Rigid-body modes (free-free structures)
---------------------------------------
With force inputs and velocity outputs a rigid-body displacement is unobservable and
its eigenvalue is 0: it is neither detectable (Q_x = C^T Q C does not weigh it, so the
regulator CARE has an imaginary-axis Hamiltonian eigenvalue and no stabilizing
solution) nor does it have a stationary covariance (it random-walks under w, so
Eq. 38 has no solution). It also influences no output, no measurement, no feedback and
no force. Every design and score here therefore works on the *velocity-minimal*
realization (``remove_rigid_displacements``): the unobservable part of the
zero-eigenvalue subspace is removed (exactly; the transfer functions are unchanged),
which for a rigid-body mode leaves its one velocity state eta_r' with A = 0, observable
and controllable. The same reduction is applied to every ROM and to the full-order
truth, so the designs (Eqs. 32-35) and the scores (Eqs. 36-40) are those of the
input-output behaviour; models without eigenvalues near 0 are passed through unchanged
(bit for bit). The rigid-body velocities then are regulated like the elastic modes (the
LQR damps them); the rigid-body *positions* are not controlled by velocity feedback and
drift in a time-domain simulation, which is why the harness refuses free-free closed
loops (``harness.config``). The sampled-data functions below do not apply this reduction.

Sampled-data controller (for the time-domain loop at period T_c)
-----------------------------------------------------------------
Timing convention ("current" estimator, no computational delay): at tick
t_k = k T_c the measurement z_k = M x(t_k) + v_k is taken, u_k is computed from
z_k and all earlier measurements, and u_k + w_k is held (ZOH) over
[t_k, t_k + T_c). This, rather than a one-sample-delay controller, is the
discrete counterpart of the paper's delay-free continuous compensator (it
converges to it as T_c -> 0), and in simulation computing u_k inside the tick
costs no time; a real-time implementation with non-negligible compute time
would need the delayed form. Continuous white noises are replaced by their sampled
equivalents: w_k held over the period with covariance W / T_c (the same
low-frequency PSD W), v_k with covariance V / T_c (white noise averaged over one
period). The controller is *designed* for this sampled plant, not emulated:

* ROM discretized exactly by ZOH: x_{k+1} = A_d x_k + B_d (u_k + w_k).
* Sampled-data LQR: the continuous cost J of Eq. 32 integrated exactly over each
  period under the ZOH constraint (Van Loan), giving (Q_d, R_d, N_d) and the
  discrete gain G_d = -K_dlqr (u_k = G_d x_hat_{k|k}).
* Discrete Kalman filter on the ZOH ROM with Q_n = W / T_c through B_d and
  R_n = V / T_c; with the a-priori DARE solution P, the filter ("current") gain
  is M_f = P M_R^T (M_R P M_R^T + V / T_c)^-1.
* Controller, state xi_k = x_hat_{k|k-1} (the prediction):
  x_hat_{k|k} = xi_k + M_f (z_k - M_R xi_k), u_k = G_d x_hat_{k|k},
  xi_{k+1} = A_d x_hat_{k|k} + B_d u_k, i.e. (A_k, B_k, C_k, D_k) =
  ((A_d + B_d G_d)(I - M_f M_R), (A_d + B_d G_d) M_f, G_d (I - M_f M_R), G_d M_f).

As T_c -> 0, G_d -> G and M_f / T_c -> K, and the loop's covariances converge
to the continuous ones of Eq. 38 (tested). The sampled-loop covariance is that
of the *tick samples* y(t_k), u_k; intersample ripple of y is not included
(the time-domain simulation also records at the ticks). On the truss at
T_c = 1 ms and rho = 1 (collocated) the sampled sigma_y is 3.4 % below the
continuous one, almost all from the held disturbance, whose PSD
W sinc^2(omega T_c / 2) under-excites the upper modes; the gap is O(T_c^2).

References
----------
The seed paper, "Consistent Model Reduction of Experimental Modal Parameters for
Reduced-Order Control", Sec. V.C, Eqs. (30)-(40). C. F. Van Loan, "Computing
integrals involving the matrix exponential", IEEE TAC 23(3), 1978 (sampled
cost). G. F. Franklin, J. D. Powell, M. Workman, *Digital Control of Dynamic
Systems*, 3rd ed. (current estimator; sampled-data LQR by cost discretization).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import control as ct
import numpy as np
import scipy.linalg

from moms.rigid import RIGID_MAX_HZ
from moms.discretize import discretize_zoh
from moms.types import StateSpace

#: Names of the paper's three feedback sets, the keys of ``feedback_sets``.
FEEDBACK_NAMES = ("collocated", "noncollocated", "hybrid")

#: Closed-loop status labels.
STABLE = "stable"
UNSTABLE = "unstable"
DESIGN_FAILED = "design_failed"

#: Exceptions a Riccati solver raises when no stabilizing solution is found:
#: slycot's ``SlycotArithmeticError`` is an ``ArithmeticError``; scipy raises
#: ``LinAlgError``/``ValueError``.
#: A direction of the near-zero-eigenvalue subspace is unseen by the outputs if its singular
#: value in C Z1 is below this fraction of the largest (rigid-body displacements under
#: velocity outputs: exactly 0 up to the Schur vectors' round-off, ~1e-16).
UNOBSERVABLE_RTOL = 1e-8

_RICCATI_ERRORS = (ValueError, np.linalg.LinAlgError, ArithmeticError)


class _NotStabilizing(ArithmeticError):
    """A Riccati solution was returned but its gain does not stabilize the ROM."""


# --------------------------------------------------------------------------- knobs


@dataclass(frozen=True)
class FeedbackSet:
    """A named set of output rows used as the measurements z = y[rows] + v (Eqs. 30-31).

    Attributes
    ----------
    name : str
        Label copied into results (``LqgDesign.feedback``, ``SweepRow.feedback``),
        e.g. one of ``FEEDBACK_NAMES``.
    rows : tuple of int
        Distinct 0-based rows of the output vector y, in the order of z; M = C[rows].
        May be empty here (``feedback_sets`` can return an empty set); every design
        function refuses an empty set.
    """

    name: str
    rows: tuple[int, ...]

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"FeedbackSet name = {self.name!r}: must be a non-empty string")
        rows = tuple(self.rows)
        for r in rows:
            if isinstance(r, bool) or not isinstance(r, (int, np.integer)) or r < 0:
                raise ValueError(f"feedback set {self.name!r}: row {r!r} must be an integer >= 0")
        rows = tuple(int(r) for r in rows)
        if len(set(rows)) != len(rows):
            raise ValueError(f"feedback set {self.name!r}: rows {rows} must be distinct")
        object.__setattr__(self, "rows", rows)


def feedback_sets(collocated: Sequence[int], n_y: int) -> dict[str, FeedbackSet]:
    """The paper's collocated, noncollocated and hybrid feedback sets of an output layout.

    Parameters
    ----------
    collocated : sequence of int
        Output row of the collocated sensor of each actuator, in actuator order
        (e.g. ``Truss.collocated_rows``); distinct, in [0, n_y - 1].
    n_y : int
        Number of outputs y, >= 1.

    Returns
    -------
    dict of str to FeedbackSet
        Always the three keys of ``FEEDBACK_NAMES``: ``"collocated"`` has the rows
        ``tuple(collocated)``; ``"noncollocated"`` the other rows 0 .. n_y - 1,
        ascending; ``"hybrid"`` the collocated rows followed by the noncollocated
        ones. A set may be empty (no noncollocated sensor, or no actuator); the
        design functions refuse an empty set.

    Examples
    --------
    The default truss, collocated sensors in rows 0-2 of 6:

    >>> {k: v.rows for k, v in feedback_sets((0, 1, 2), 6).items()}
    {'collocated': (0, 1, 2), 'noncollocated': (3, 4, 5), 'hybrid': (0, 1, 2, 3, 4, 5)}
    """
    if isinstance(n_y, bool) or not isinstance(n_y, (int, np.integer)) or n_y < 1:
        raise ValueError(f"n_y = {n_y!r}: must be an integer >= 1 (the number of outputs)")
    rows = []
    for r in collocated:
        if isinstance(r, bool) or not isinstance(r, (int, np.integer)) or not 0 <= r < n_y:
            raise ValueError(f"collocated row {r!r}: must be an integer in [0, {n_y - 1}] (n_y = {n_y} outputs)")
        if int(r) in rows:
            raise ValueError(f"collocated row {int(r)} is listed twice in {list(collocated)!r}: rows must be distinct")
        rows.append(int(r))
    coll = tuple(rows)
    non = tuple(r for r in range(int(n_y)) if r not in coll)
    return {"collocated": FeedbackSet("collocated", coll), "noncollocated": FeedbackSet("noncollocated", non),
            "hybrid": FeedbackSet("hybrid", coll + non)}


@dataclass(frozen=True)
class LqgWeights:
    """Cost weights (Eqs. 32-33) and noise intensities (Eq. 35) of an LQG design.

    The paper's values are q 0.25, r 0.01, W 1.0, V 0.01; the defaults are in
    ``harness.config.ControlConfig``.

    Attributes
    ----------
    q_weight : float
        Q = q_weight I on the performance outputs y, per (m/s)^2 (Eq. 33).
    r_weight : float
        R = r_weight I on u, per N^2, scaled by rho^2 (Eq. 33).
    w_intensity : float
        Disturbance intensity W = w_intensity I at the actuators, N^2 s (Eq. 35).
    v_intensity : float
        Measurement-noise intensity V = v_intensity I, (m/s)^2 s (Eq. 35).
    """

    q_weight: float
    r_weight: float
    w_intensity: float
    v_intensity: float

    def __post_init__(self) -> None:
        for name in ("q_weight", "r_weight", "w_intensity", "v_intensity"):
            object.__setattr__(self, name, _check_positive(getattr(self, name), name))


# --------------------------------------------------------------------------- results


@dataclass(frozen=True, eq=False)
class LqgDesign:
    """Continuous LQG compensator designed on a ROM (Eqs. 32-35).

    Compensator: x_hat' = (A_R + B_R G - K M_R) x_hat + K z, u = G x_hat.

    Attributes
    ----------
    rom : continuous ROM (A_R (n, n), B_R (n, n_u), C_R (n_y, n), D = 0); y = C_R x.
    feedback : name of the ``FeedbackSet``.
    feedback_rows : (n_z,) rows of y used as measurements z; M_R = C_R[feedback_rows].
    rho : control-weight parameter of Eq. 32, > 0.
    weights : ``LqgWeights``: Q = q_weight I, R = r_weight I (Eq. 33),
        W = w_intensity I_{n_u}, V = v_intensity I_{n_z} (Eq. 35).
    ok : ``False`` if a Riccati equation had no stabilizing solution.
    failure : the solver's message if not ``ok``, else ``""``.
    G : (n_u, n) regulator gain, u = G x_hat (= -K_lqr), N per state unit; NaN if not ok.
    K_est : (n, n_z) estimator gain K of Eq. 34; NaN if not ok.
    regulator_riccati : (n, n) S of A_R^T S + S A_R - S B_R R_eff^-1 B_R^T S + Q_x = 0.
    estimator_riccati : (n, n) P of A_R P + P A_R^T - P M_R^T V^-1 M_R P + B_R W B_R^T = 0.
    regulator_residual, estimator_residual : relative CARE residuals,
        ||res||_F / (sum of the Frobenius norms of the terms); inf if not ok.
    """

    rom: StateSpace
    feedback: str
    feedback_rows: tuple[int, ...]
    rho: float
    weights: LqgWeights
    ok: bool
    failure: str
    G: np.ndarray
    K_est: np.ndarray
    regulator_riccati: np.ndarray
    estimator_riccati: np.ndarray
    regulator_residual: float
    estimator_residual: float

    @property
    def n_c(self) -> int:
        """Compensator order N_C (ROM states)."""
        return self.rom.n_states

    @property
    def compensator(self) -> StateSpace:
        """Continuous compensator z -> u: (A_R + B_R G - K M_R, K, G, 0) (Eq. 34 with u = G x_hat)."""
        a_r, b_r = self.rom.a, self.rom.b
        m_r = self.rom.c[list(self.feedback_rows)]
        return StateSpace(a=a_r + b_r @ self.G - self.K_est @ m_r, b=self.K_est, c=self.G,
                          d=np.zeros((self.G.shape[0], len(self.feedback_rows))))


@dataclass(frozen=True, eq=False)
class ClosedLoopCovariance:
    """Stationary covariance of the continuous closed loop truth + ROM compensator (Eqs. 36-40).

    Attributes
    ----------
    status : ``STABLE``, ``UNSTABLE`` (A_C not Hurwitz) or ``DESIGN_FAILED``.
    stable : ``status == STABLE``.
    max_real_pole : max Re eig(A_C), 1/s (NaN only if ``DESIGN_FAILED``: no loop exists).
    sigma_y : tr Y, (m/s)^2 (Eq. 40); inf unless stable.
    sigma_u : tr U, N^2 (Eq. 40); inf unless stable.
    Y : (n_y, n_y) output covariance (Eq. 39); inf unless stable.
    U : (n_u, n_u) control covariance (Eq. 39); inf unless stable.
    y_var, u_var : (n_y,), (n_u,) per-channel variances (diagonals of Y, U).
    X_C : (n + n_c, n + n_c) closed-loop state covariance (Eq. 38); inf unless stable.
    lyapunov_residual : ||A_C X_C + X_C A_C^T + Q_C||_F / (2 ||A_C||_F ||X_C||_F + ||Q_C||_F);
        inf unless stable.
    """

    status: str
    stable: bool
    max_real_pole: float
    sigma_y: float
    sigma_u: float
    Y: np.ndarray
    U: np.ndarray
    y_var: np.ndarray
    u_var: np.ndarray
    X_C: np.ndarray
    lyapunov_residual: float


@dataclass(frozen=True, eq=False)
class SweepRow:
    """One design of a rho sweep (one point of a sigma_y vs sigma_u curve, Figs. 6-10).

    Attributes
    ----------
    method : ROM method label, passed through. n_c : ROM order N_C.
    feedback : feedback set name. rho : Eq. 32 parameter.
    sigma_y, sigma_u : Eq. 40 traces ((m/s)^2, N^2); inf unless stable.
    stable : closed loop Hurwitz. max_real_pole : 1/s (NaN if the design failed).
    status : ``STABLE``, ``UNSTABLE`` or ``DESIGN_FAILED``.
    riccati_residual : max of the two relative CARE residuals (inf if failed).
    lyapunov_residual : relative Eq. 38 residual (inf unless stable).
    """

    method: str
    n_c: int
    feedback: str
    rho: float
    sigma_y: float
    sigma_u: float
    stable: bool
    max_real_pole: float
    status: str
    riccati_residual: float
    lyapunov_residual: float


@dataclass(frozen=True, eq=False)
class SampledLqgDesign:
    """Discrete-time LQG controller for the sampled ROM at period T_c (current estimator).

    Controller z_k -> u_k with state xi_k = x_hat_{k|k-1}:
    xi_{k+1} = A_k xi_k + B_k z_k, u_k = C_k xi_k + D_k z_k (see module docstring).

    Attributes
    ----------
    continuous : the ``LqgDesign`` with the same ROM, feedback, rho, weights and noises.
    period_s : controller period T_c, s.
    ok : ``False`` if a discrete Riccati equation failed; failure : its message.
    rom_d : ZOH-discretized ROM (A_d (n, n), B_d (n, n_u), C_R, 0, dt_s = T_c).
    G_d : (n_u, n) discrete regulator gain, u_k = G_d x_hat_{k|k}.
    filter_gain : (n, n_z) current-estimator gain M_f, x_hat_{k|k} = xi_k + M_f (z_k - M_R xi_k).
    predictor_gain : (n, n_z) predictor gain A_d M_f (``control.dlqe``'s L).
    controller : discrete ``StateSpace`` (A_k, B_k, C_k, D_k, dt_s = T_c), z -> u.
    cost_weights_d : (n + n_u, n + n_u) sampled cost [[Q_d, N_d], [N_d^T, R_d]] of Eq. 32 over
        one period in ROM coordinates: the period's cost is [x_k; u_k]^T S [x_k; u_k].
    regulator_residual, estimator_residual : relative DARE residuals (inf if not ok).
    """

    continuous: LqgDesign
    period_s: float
    ok: bool
    failure: str
    rom_d: StateSpace
    G_d: np.ndarray
    filter_gain: np.ndarray
    predictor_gain: np.ndarray
    controller: StateSpace
    cost_weights_d: np.ndarray
    regulator_residual: float
    estimator_residual: float


@dataclass(frozen=True, eq=False)
class SampledLoopCovariance:
    """Stationary covariance at the ticks of the sampled loop: ZOH truth + discrete controller.

    Attributes
    ----------
    status : ``STABLE``, ``UNSTABLE`` or ``DESIGN_FAILED``; stable : ``status == STABLE``.
    spectral_radius : max |eig| of the closed-loop transition matrix (NaN if design failed).
    max_real_pole : ln(spectral_radius) / T_c, 1/s: the continuous-equivalent of
        the slowest pole, comparable with ``ClosedLoopCovariance.max_real_pole``.
    sigma_y : tr E[y(t_k) y(t_k)^T], (m/s)^2; sigma_u : tr E[u_k u_k^T], N^2; inf unless stable.
    Y : (n_y, n_y), U : (n_u, n_u) covariances of the tick samples; y_var, u_var their diagonals.
    X : (n + n_c, n + n_c) stationary covariance of [x(t_k); xi_k].
    lyapunov_residual : ||Phi X Phi^T - X + Q||_F / (||Phi||_F^2 ||X||_F + ||X||_F + ||Q||_F).
    """

    status: str
    stable: bool
    spectral_radius: float
    max_real_pole: float
    sigma_y: float
    sigma_u: float
    Y: np.ndarray
    U: np.ndarray
    y_var: np.ndarray
    u_var: np.ndarray
    X: np.ndarray
    lyapunov_residual: float


# --------------------------------------------------------------------------- coordinates


def _modal_transform(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T, T^-1 with T^-1 a T block diagonal and each complex 2x2 block [[s, w], [-w, s]].

    ``control.bdschur`` gives standardized 2x2 blocks [[s, b], [c, s]], b c < 0;
    for a lightly damped mode in physical coordinates |b / c| ~ omega^2. The
    diagonal rescaling diag(1, sqrt(|c / b|)) equalizes the off-diagonals
    (energy scaling), which is what makes the discrete Riccati equations solvable.
    """
    a_modal, t, blocks = ct.bdschur(a)
    scale = np.ones(a.shape[0])
    i = 0
    for size in blocks:
        if size == 2 and a_modal[i, i + 1] * a_modal[i + 1, i] < 0:
            scale[i + 1] = np.sqrt(abs(a_modal[i + 1, i] / a_modal[i, i + 1]))
        i += size
    t = t * scale
    return t, np.linalg.solve(t, np.eye(a.shape[0]))


def to_modal_coordinates(ss: StateSpace) -> StateSpace:
    """The same model in energy-scaled real modal coordinates (a similarity transform).

    Input-output behaviour, and therefore every covariance of y and u in this
    module, is unchanged; the numerical accuracy of Riccati and Lyapunov solutions
    on lightly damped structures is much better (module docstring).

    Parameters
    ----------
    ss : StateSpace
        Continuous or discrete model with (n, n) ``a``.

    Returns
    -------
    StateSpace
        (T^-1 a T, T^-1 b, c T, d, dt_s): the same inputs, outputs and units.
    """
    t, t_inv = _modal_transform(ss.a)
    return StateSpace(a=t_inv @ ss.a @ t, b=t_inv @ ss.b, c=ss.c @ t, d=ss.d, dt_s=ss.dt_s)


def remove_rigid_displacements(ss: StateSpace, *, max_hz: float = RIGID_MAX_HZ) -> StateSpace:
    """Velocity-minimal realization: the unobservable part of the near-zero-eigenvalue subspace removed.

    The eigenvalues with |lambda| < 2 pi ``max_hz`` (rigid-body modes) are moved first by
    an ordered real Schur form, A Z1 = Z1 T11, and N = Z1 null(C Z1) (singular values below
    ``UNOBSERVABLE_RTOL`` of the largest) are the directions of that subspace no output
    sees: for a force-input, velocity-output structure, the rigid-body displacements
    [q_r; 0]. With W an orthonormal basis of the complement of N the model is
    (W^T A W, W^T B, C W, D): x = W a + N b gives a' = W^T A W a + W^T A N b + W^T B u, and
    W^T A N = W^T [0; -M^-1 K q_r] is the rigid-body stiffness, zero for a free body
    (exactly for the normal-mode and MOMS models, to round-off for a linearized truth:
    the truss's MuJoCo rotation mode is at 2e-4 rad/s), so the transfer function is
    unchanged (module docstring).

    Parameters
    ----------
    ss : StateSpace
        Continuous model.
    max_hz : float
        Bound of the rigid-body band, Hz (default ``moms.rigid.RIGID_MAX_HZ``).

    Returns
    -------
    StateSpace
        ``ss`` itself when no eigenvalue is in the band or nothing is unobservable there;
        else the reduced model (n - d states, same inputs and outputs).
    """
    bound = 2 * np.pi * max_hz
    if not np.any(np.abs(np.linalg.eigvals(ss.a)) < bound):
        return ss
    t, z, k = scipy.linalg.schur(ss.a, output="real", sort=lambda re, im: bool(np.hypot(re, im) < bound))
    _, sv, vt = np.linalg.svd(ss.c @ z[:, :k])
    sv_full = np.zeros(k)
    sv_full[:sv.size] = sv
    null = vt[sv_full <= UNOBSERVABLE_RTOL * sv_full.max()].T if sv_full.max() > 0 else np.eye(k)
    d = null.shape[1]
    if d == 0:
        return ss
    q, _ = np.linalg.qr(z[:, :k] @ null, mode="complete")
    w = q[:, d:]
    return StateSpace(a=w.T @ ss.a @ w, b=w.T @ ss.b, c=ss.c @ w, d=ss.d, dt_s=ss.dt_s)


# --------------------------------------------------------------------------- helpers


def _symmetric(a: np.ndarray) -> np.ndarray:
    """(a + a^T) / 2: python-control's Riccati solvers refuse a weight whose transpose differs by more
    than eps in absolute value (``control.mateqn._is_symmetric``), and a product such as C^T C or
    B W B^T is symmetric to the bit only for some BLAS kernels' summation orders (OpenBLAS's Nehalem
    kernel gives a one-ulp asymmetry, and any q_weight that is not a power of two does everywhere).
    Where the product is already symmetric this returns the same bits."""
    return 0.5 * (a + a.T)


def _feedback_rows(feedback: FeedbackSet, n_y: int) -> tuple[str, tuple[int, ...]]:
    if not isinstance(feedback, FeedbackSet):
        raise TypeError(f"feedback = {feedback!r}: must be a FeedbackSet (see feedback_sets)")
    rows = feedback.rows
    if not rows:
        raise ValueError(f"feedback set {feedback.name!r} has no rows: at least one measurement is needed")
    if max(rows) >= n_y:
        raise ValueError(f"feedback set {feedback.name!r} rows {rows}: must be within 0..{n_y - 1} "
                         f"(the model has {n_y} outputs)")
    return feedback.name, rows


def _check_continuous(ss: StateSpace, name: str) -> None:
    if ss.dt_s is not None:
        raise ValueError(f"{name}.dt_s = {ss.dt_s}: a continuous model (dt_s = None) is needed")
    if np.any(ss.d != 0):
        raise ValueError(f"{name}.d has max |d| = {np.abs(ss.d).max():.3g}: Eqs. 30-31 need strictly proper "
                         "models (D = 0); use balanced truncation without DC matching")


def _check_positive(value: float, name: str) -> float:
    value = float(value)
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"{name} = {value!r}: must be a finite number > 0")
    return value


def _care_residual(a, b, q, r_inv, s) -> float:
    """Relative residual of a^T s + s a - s b r^-1 b^T s + q = 0."""
    sa = s @ a
    sb = s @ b
    quad = sb @ r_inv @ sb.T
    res = sa.T + sa - quad + q
    return float(np.linalg.norm(res) / (2 * np.linalg.norm(sa) + np.linalg.norm(quad) + np.linalg.norm(q)))


def _dare_residual(a, b, q, r, n, s) -> float:
    """Relative residual of a^T s a - s - (a^T s b + n)(r + b^T s b)^-1 (b^T s a + n^T) + q = 0."""
    asa = a.T @ s @ a
    k = a.T @ s @ b + n
    quad = k @ np.linalg.solve(r + b.T @ s @ b, k.T)
    res = asa - s - quad + q
    return float(np.linalg.norm(res) / (np.linalg.norm(asa) + np.linalg.norm(s) + np.linalg.norm(quad) + np.linalg.norm(q)))


def _nan(shape) -> np.ndarray:
    return np.full(shape, np.nan)


# --------------------------------------------------------------------------- continuous design


def design_lqg(rom: StateSpace, *, feedback: FeedbackSet, rho: float, weights: LqgWeights) -> LqgDesign:
    """LQR (Eqs. 32-33) + Kalman estimator (Eqs. 34-35) on a ROM.

    Parameters
    ----------
    rom : StateSpace
        Continuous ROM: A_R (n, n), B_R (n, n_u) per N (per state unit), C_R (n_y, n)
        to the velocity outputs y, m/s; D must be 0.
    feedback : FeedbackSet
        Rows of y measured as z (M_R = C_R[rows]); non-empty, within 0 .. n_y - 1.
    rho : float
        Control-weight parameter of Eq. 32, > 0: R_eff = rho^2 r_weight I_{n_u}.
    weights : LqgWeights
        Q = q_weight I_{n_y} per (m/s)^2, R = r_weight I_{n_u} per N^2 (Eq. 33),
        W = w_intensity I_{n_u} N^2 s, V = v_intensity I_{n_z} (m/s)^2 s (Eq. 35).

    Returns
    -------
    LqgDesign
        A Riccati equation without a stabilizing solution (e.g. at extreme rho, or
        an unstabilizable ROM) gives ``ok = False`` and NaN gains, not an exception.
        Designed on ``remove_rigid_displacements(rom)`` (``rom`` itself without
        rigid-body modes), which is the design's ``rom``.

    Raises
    ------
    ValueError
        If ``rom`` is discrete or has D != 0, ``rho`` is not finite and > 0, or the
        feedback set is empty or names a row >= n_y.
    TypeError
        If ``feedback`` is not a ``FeedbackSet`` or ``weights`` not an ``LqgWeights``.
    """
    _check_continuous(rom, "rom")
    rom = remove_rigid_displacements(rom)
    t, t_inv = _modal_transform(rom.a)
    return _design_lqg(rom, t, t_inv, feedback=feedback, rho=rho, weights=weights)


def _design_lqg(rom, t, t_inv, *, feedback: FeedbackSet, rho: float, weights: LqgWeights) -> LqgDesign:
    label, rows = _feedback_rows(feedback, rom.n_outputs)
    rho = _check_positive(rho, "rho")
    if not isinstance(weights, LqgWeights):
        raise TypeError(f"weights = {weights!r}: must be an LqgWeights")
    q_weight, r_weight = weights.q_weight, weights.r_weight
    w_intensity, v_intensity = weights.w_intensity, weights.v_intensity
    n, n_u, n_z = rom.n_states, rom.n_inputs, len(rows)
    a, b, c = rom.a, rom.b, rom.c
    m_r = c[list(rows)]
    r_eff = rho**2 * r_weight * np.eye(n_u)  # Eqs. 32-33 (the 1/2 factors cancel)
    w = w_intensity * np.eye(n_u)  # Eq. 35
    v = v_intensity * np.eye(n_z)  # Eq. 35
    q_x = q_weight * c.T @ c  # Eq. 32: Q weights y = C_R x
    # Riccati equations in modal coordinates x = T xi; gains mapped back.
    a_m, b_m, c_m = t_inv @ a @ t, t_inv @ b, c @ t
    common = dict(rom=rom, feedback=label, feedback_rows=rows, rho=rho, weights=weights)
    try:
        k_m, s_m, e_reg = ct.lqr(a_m, b_m, _symmetric(q_weight * c_m.T @ c_m), r_eff)
        # Eq. 34, H_R = B_R: the process-noise intensity B_R W B_R^T passed with G = I, symmetric
        l_m, p_m, e_est = ct.lqe(a_m, np.eye(n), c_m[list(rows)], _symmetric(b_m @ w @ b_m.T), v)
        for name, eig in (("regulator A_R + B_R G", e_reg), ("estimator A_R - K M_R", e_est)):
            if not np.max(np.real(eig)) < 0:
                raise _NotStabilizing(f"{name} has max Re eig = {np.max(np.real(eig)):.3g} >= 0")
    except _RICCATI_ERRORS as exc:
        return LqgDesign(**common, ok=False, failure=f"{type(exc).__name__}: {exc}".strip(),
                         G=_nan((n_u, n)), K_est=_nan((n, n_z)), regulator_riccati=_nan((n, n)),
                         estimator_riccati=_nan((n, n)), regulator_residual=np.inf, estimator_residual=np.inf)
    g = -np.asarray(k_m) @ t_inv  # paper's u = G x_R, python-control's u = -K x
    k_est = t @ np.asarray(l_m)
    s = t_inv.T @ s_m @ t_inv
    s = 0.5 * (s + s.T)
    p = t @ p_m @ t.T
    p = 0.5 * (p + p.T)
    res_reg = _care_residual(a, b, q_x, np.linalg.inv(r_eff), s)
    res_est = _care_residual(a.T, m_r.T, b @ w @ b.T, np.linalg.inv(v), p)
    return LqgDesign(**common, ok=True, failure="", G=g, K_est=k_est, regulator_riccati=s,
                     estimator_riccati=p, regulator_residual=res_reg, estimator_residual=res_est)


# --------------------------------------------------------------------------- continuous evaluation


def assemble_closed_loop(truth: StateSpace, design: LqgDesign) -> StateSpace:
    """Closed loop of Eqs. 36-37: inputs w_C = [w; v], outputs y_C = [y; u], D = 0.

    Parameters
    ----------
    truth : StateSpace
        Continuous full-order model, A (n, n), B (n, n_u) per N, C (n_y, n) to m/s,
        D = 0; H = B and M = C[design.feedback_rows].
    design : LqgDesign
        Compensator designed on a ROM with the same n_u and n_y.

    Returns
    -------
    StateSpace
        Continuous; a = A_C (n + n_c, n + n_c), b = B_C (n + n_c, n_u + n_z),
        c = C_C (n_y + n_u, n + n_c), d = 0.
    """
    _check_continuous(truth, "truth")
    if truth.n_inputs != design.rom.n_inputs or truth.n_outputs != design.rom.n_outputs:
        raise ValueError(f"truth has {truth.n_inputs} inputs / {truth.n_outputs} outputs but the ROM has "
                         f"{design.rom.n_inputs} / {design.rom.n_outputs}: they must match")
    rows = list(design.feedback_rows)
    a, b, c = truth.a, truth.b, truth.c
    a_r, b_r = design.rom.a, design.rom.b
    m, m_r = c[rows], design.rom.c[rows]
    g, k = design.G, design.K_est
    a_c = np.block([[a, b @ g], [k @ m, a_r + b_r @ g - k @ m_r]])  # Eq. 37
    b_c = scipy.linalg.block_diag(b, k)  # Eq. 37, H = B
    c_c = scipy.linalg.block_diag(c, g)  # Eq. 37
    return StateSpace(a=a_c, b=b_c, c=c_c, d=np.zeros((c_c.shape[0], b_c.shape[1])))


def _unstable_cov(status: str, max_re: float, n_x: int, n_y: int, n_u: int) -> ClosedLoopCovariance:
    inf = np.inf
    return ClosedLoopCovariance(status=status, stable=False, max_real_pole=max_re, sigma_y=inf, sigma_u=inf,
                                Y=np.full((n_y, n_y), inf), U=np.full((n_u, n_u), inf),
                                y_var=np.full(n_y, inf), u_var=np.full(n_u, inf),
                                X_C=np.full((n_x, n_x), inf), lyapunov_residual=inf)


def evaluate_closed_loop(truth: StateSpace, design: LqgDesign) -> ClosedLoopCovariance:
    """Hurwitz check, then Eqs. 38-40 for the truth under the ROM compensator.

    Parameters
    ----------
    truth : StateSpace
        Continuous full-order model (see ``assemble_closed_loop``). Any coordinates
        give the same Y, U; ``to_modal_coordinates(truth)`` gives ~1e-11 instead of
        ~1e-7 relative accuracy on a 0.1 %-damped structure.
    design : LqgDesign
        The compensator; its W and V (``design.weights``) drive the truth (Eq. 38).

    Returns
    -------
    ClosedLoopCovariance
        Unstable loops and failed designs are recorded (sigma = inf), never raised.
        The truth enters as ``remove_rigid_displacements(truth)`` (itself without
        rigid-body modes): rigid-body positions have no stationary covariance and are
        seen by no output.
    """
    _check_continuous(truth, "truth")
    return _evaluate_closed_loop(remove_rigid_displacements(truth), design)


def _evaluate_closed_loop(truth: StateSpace, design: LqgDesign) -> ClosedLoopCovariance:
    n_x = truth.n_states + design.rom.n_states
    n_y, n_u = truth.n_outputs, truth.n_inputs
    if not design.ok:
        _check_continuous(truth, "truth")
        return _unstable_cov(DESIGN_FAILED, np.nan, n_x, n_y, n_u)
    loop = assemble_closed_loop(truth, design)
    n_z = len(design.feedback_rows)
    w_c = scipy.linalg.block_diag(design.weights.w_intensity * np.eye(n_u), design.weights.v_intensity * np.eye(n_z))
    q_c = loop.b @ w_c @ loop.b.T
    # One real Schur form serves the Hurwitz check and the Bartels-Stewart solve.
    # In LAPACK's standardized form a 2x2 block has equal diagonal entries, so
    # diag(T) holds the real parts of all eigenvalues.
    t_s, z_s = scipy.linalg.schur(loop.a, output="real")
    max_re = float(np.max(np.diag(t_s)))
    if not max_re < 0:
        return _unstable_cov(UNSTABLE, max_re, n_x, n_y, n_u)
    trsyl = scipy.linalg.get_lapack_funcs("trsyl", (t_s,))
    f = -(z_s.T @ q_c @ z_s)
    y_s, scale, info = trsyl(t_s, t_s, f, tranb="T")  # T Y + Y T^T = scale F
    if info < 0:
        raise ValueError(f"LAPACK trsyl: argument {-info} invalid while solving Eq. 38")
    x_c = z_s @ (y_s / scale) @ z_s.T  # Eq. 38
    x_c = 0.5 * (x_c + x_c.T)
    res = loop.a @ x_c + x_c @ loop.a.T + q_c
    lyap_res = float(np.linalg.norm(res) / (2 * np.linalg.norm(loop.a) * np.linalg.norm(x_c) + np.linalg.norm(q_c)))
    cov = loop.c @ x_c @ loop.c.T
    y_cov, u_cov = cov[:n_y, :n_y], cov[n_y:, n_y:]  # Eq. 39
    return ClosedLoopCovariance(status=STABLE, stable=True, max_real_pole=max_re,
                                sigma_y=float(np.trace(y_cov)), sigma_u=float(np.trace(u_cov)),  # Eq. 40
                                Y=y_cov, U=u_cov, y_var=np.diag(y_cov).copy(), u_var=np.diag(u_cov).copy(),
                                X_C=x_c, lyapunov_residual=lyap_res)


def sweep_rho(rom: StateSpace, truth: StateSpace, *, method: str, feedback: FeedbackSet,
              rhos: Sequence[float] | np.ndarray, weights: LqgWeights) -> tuple[SweepRow, ...]:
    """Design on ``rom`` and evaluate against ``truth`` for each rho (one curve of Figs. 6-11).

    Parameters
    ----------
    rom : StateSpace
        Continuous ROM (see ``design_lqg``); n_c = rom.n_states.
    truth : StateSpace
        Continuous full-order model with the ROM's inputs and outputs; transformed
        once to modal coordinates (``to_modal_coordinates``). ROM and truth enter
        as their velocity-minimal realizations (``remove_rigid_displacements``).
    method : str
        Label of the ROM method, copied into every row.
    feedback : FeedbackSet
        Rows of y measured as z (see ``design_lqg``).
    rhos : (n_rho,) array-like
        Control-weight parameters of Eq. 32, each > 0, n_rho >= 1 (the paper's grid:
        41 log-spaced values 1e-4 .. 1e4, ``harness.config.ControlConfig``).
    weights : LqgWeights
        Cost weights and noise intensities (see ``design_lqg``).

    Returns
    -------
    tuple of SweepRow
        In the order of ``rhos``. Failed designs and unstable loops are rows with
        sigma = inf, never exceptions.
    """
    _check_continuous(rom, "rom")
    _check_continuous(truth, "truth")
    rhos = np.asarray(rhos, dtype=float)
    if rhos.ndim != 1 or rhos.size == 0:
        raise ValueError(f"rhos has shape {rhos.shape}: must be a non-empty 1-D sequence")
    n_c = rom.n_states
    rom = remove_rigid_displacements(rom)
    truth_m = to_modal_coordinates(remove_rigid_displacements(truth))
    t, t_inv = _modal_transform(rom.a)
    rows = []
    for rho in rhos:
        design = _design_lqg(rom, t, t_inv, feedback=feedback, rho=rho, weights=weights)
        cov = _evaluate_closed_loop(truth_m, design)
        rows.append(SweepRow(method=method, n_c=n_c, feedback=design.feedback, rho=float(rho),
                             sigma_y=cov.sigma_y, sigma_u=cov.sigma_u, stable=cov.stable,
                             max_real_pole=cov.max_real_pole, status=cov.status,
                             riccati_residual=max(design.regulator_residual, design.estimator_residual),
                             lyapunov_residual=cov.lyapunov_residual))
    return tuple(rows)


# --------------------------------------------------------------------------- sampled-data design


def sampled_cost(a: np.ndarray, b: np.ndarray, q_x: np.ndarray, r: np.ndarray, period_s: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Exact sampled cost of int (x^T q_x x + u^T r u) dt over one ZOH period (Van Loan 1978).

    With A~ = [[a, b], [0, 0]], the period's cost is [x_k; u_k]^T S [x_k; u_k] with
    S = int_0^T expm(A~^T s) blkdiag(q_x, 0) expm(A~ s) ds + blkdiag(0, r T)
    (Eq. 32 integrated over one period under the ZOH constraint).

    Parameters
    ----------
    a : (n, n) array
        Continuous state matrix, 1/s.
    b : (n, n_u) array
        Continuous input matrix (per N).
    q_x : (n, n) array
        State weight of the integrand (C^T Q C for Eq. 32).
    r : (n_u, n_u) array
        Control weight of the integrand (rho^2 R for Eq. 32), per N^2.
    period_s : float
        ZOH period T, s, > 0.

    Returns
    -------
    S : (n + n_u, n + n_u) array
        Symmetric [[Q_d, N_d], [N_d^T, R_d]].
    phi : (n + n_u, n + n_u) array
        expm(A~ T) = [[A_d, B_d], [0, I]] (the ZOH model).
    """
    period_s = _check_positive(period_s, "period_s")
    n, n_u = b.shape
    k = n + n_u
    a_aug = np.zeros((k, k))
    a_aug[:n, :n] = a
    a_aug[:n, n:] = b
    q_aug = np.zeros((k, k))
    q_aug[:n, :n] = q_x
    big = np.block([[-a_aug.T, q_aug], [np.zeros((k, k)), a_aug]])
    e = scipy.linalg.expm(big * period_s)
    phi = e[k:, k:]
    s = phi.T @ e[:k, k:]
    s = 0.5 * (s + s.T)
    s[n:, n:] += r * period_s
    return s, phi


def design_sampled_lqg(rom: StateSpace, *, feedback: FeedbackSet, rho: float, period_s: float,
                       weights: LqgWeights) -> SampledLqgDesign:
    """Discrete LQG for the ZOH-sampled ROM: sampled-data LQR + current Kalman filter.

    Parameters
    ----------
    rom : StateSpace
        Continuous ROM (see ``design_lqg``).
    feedback : FeedbackSet
        Rows of y measured as z (see ``design_lqg``).
    rho : float
        Control-weight parameter of Eq. 32, > 0.
    period_s : float
        Controller period T_c, s, > 0 (the time-domain loop runs at 1 kHz: 1e-3).
    weights : LqgWeights
        Cost weights of Eq. 32 and continuous noise intensities W, V (Eq. 35);
        sampled as W / T_c and V / T_c (module docstring).

    Returns
    -------
    SampledLqgDesign
        See the module docstring for the timing convention and equations; the
        continuous design with the same knobs is ``.continuous``. Riccati failures
        give ``ok = False`` and NaN matrices.
    """
    _check_continuous(rom, "rom")
    period_s = _check_positive(period_s, "period_s")
    t, t_inv = _modal_transform(rom.a)
    cont = _design_lqg(rom, t, t_inv, feedback=feedback, rho=rho, weights=weights)
    n, n_u, n_z = rom.n_states, rom.n_inputs, len(cont.feedback_rows)
    rows = list(cont.feedback_rows)
    rom_d = discretize_zoh(rom, period_s)
    a_m, b_m, c_m = t_inv @ rom.a @ t, t_inv @ rom.b, rom.c @ t
    r_eff = cont.rho**2 * cont.weights.r_weight * np.eye(n_u)
    s_cost, phi = sampled_cost(a_m, b_m, cont.weights.q_weight * c_m.T @ c_m, r_eff, period_s)
    ad_m, bd_m = phi[:n, :n], phi[:n, n:]
    q_d, n_d, r_d = s_cost[:n, :n], s_cost[:n, n:], s_cost[n:, n:]
    w_d = cont.weights.w_intensity / period_s * np.eye(n_u)  # w_k held over the period
    v_d = cont.weights.v_intensity / period_s * np.eye(n_z)  # v averaged over the period
    m_m = c_m[rows]
    to_rom = scipy.linalg.block_diag(t_inv, np.eye(n_u))  # [x_m; u] = to_rom [x; u]
    s_cost_rom = to_rom.T @ s_cost @ to_rom
    try:
        kd_m, sd_m, e_reg = ct.dlqr(ad_m, bd_m, q_d, r_d, n_d)
        # predictor form, P a priori; B_d W_d B_d^T passed with G = I, symmetric (see _symmetric)
        lp_m, p_m, e_est = ct.dlqe(ad_m, np.eye(n), m_m, _symmetric(bd_m @ w_d @ bd_m.T), v_d)
        for name, eig in (("regulator A_d + B_d G_d", e_reg), ("predictor A_d - L M_R", e_est)):
            if not np.max(np.abs(eig)) < 1:
                raise _NotStabilizing(f"{name} has spectral radius {np.max(np.abs(eig)):.6g} >= 1")
    except _RICCATI_ERRORS as exc:
        nan_ctrl = StateSpace(a=_nan((n, n)), b=_nan((n, n_z)), c=_nan((n_u, n)), d=_nan((n_u, n_z)), dt_s=period_s)
        return SampledLqgDesign(continuous=cont, period_s=period_s, ok=False,
                                failure=f"{type(exc).__name__}: {exc}".strip(), rom_d=rom_d, G_d=_nan((n_u, n)),
                                filter_gain=_nan((n, n_z)), predictor_gain=_nan((n, n_z)), controller=nan_ctrl,
                                cost_weights_d=s_cost_rom, regulator_residual=np.inf, estimator_residual=np.inf)
    p_m = 0.5 * (p_m + p_m.T)
    mf_m = p_m @ m_m.T @ np.linalg.inv(m_m @ p_m @ m_m.T + v_d)  # current-estimator gain
    res_reg = _dare_residual(ad_m, bd_m, q_d, r_d, n_d, sd_m)
    res_est = _dare_residual(ad_m.T, m_m.T, bd_m @ w_d @ bd_m.T, v_d, np.zeros((n, n_z)), p_m)
    g_d = -np.asarray(kd_m) @ t_inv
    m_f = t @ mf_m
    m_r = rom.c[rows]
    a_d, b_d = rom_d.a, rom_d.b
    a_cl = a_d + b_d @ g_d
    i_mm = np.eye(n) - m_f @ m_r
    controller = StateSpace(a=a_cl @ i_mm, b=a_cl @ m_f, c=g_d @ i_mm, d=g_d @ m_f, dt_s=period_s)
    return SampledLqgDesign(continuous=cont, period_s=period_s, ok=True, failure="", rom_d=rom_d, G_d=g_d,
                            filter_gain=m_f, predictor_gain=t @ np.asarray(lp_m), controller=controller,
                            cost_weights_d=s_cost_rom, regulator_residual=res_reg, estimator_residual=res_est)


def assemble_sampled_loop(truth: StateSpace, design: SampledLqgDesign) -> StateSpace:
    """Discrete closed loop at the ticks: ZOH truth + discrete controller.

    State [x(t_k); xi_k], inputs [w_k; v_k], outputs [y(t_k); u_k]:
    x_{k+1} = A_t x + B_t (u_k + w_k), z_k = M x_k + v_k, u_k = C_k xi_k + D_k z_k,
    xi_{k+1} = A_k xi_k + B_k z_k, with (A_t, B_t) the ZOH truth at T_c and H = B.

    Parameters
    ----------
    truth : StateSpace
        Continuous full-order model, A (n, n), B (n, n_u) per N, C (n_y, n) to m/s, D = 0.
    design : SampledLqgDesign
        Controller designed on a ROM with the same n_u and n_y.

    Returns
    -------
    StateSpace
        Discrete, dt_s = T_c: a (n + n_c, n + n_c), b (n + n_c, n_u + n_z),
        c (n_y + n_u, n + n_c), d (n_y + n_u, n_u + n_z) with the feedthrough D_k of
        v_k into u_k.
    """
    _check_continuous(truth, "truth")
    if truth.n_inputs != design.rom_d.n_inputs or truth.n_outputs != design.rom_d.n_outputs:
        raise ValueError(f"truth has {truth.n_inputs} inputs / {truth.n_outputs} outputs but the ROM has "
                         f"{design.rom_d.n_inputs} / {design.rom_d.n_outputs}: they must match")
    td = discretize_zoh(truth, design.period_s)
    rows = list(design.continuous.feedback_rows)
    m = td.c[rows]
    k = design.controller
    n, n_c, n_u, n_y, n_z = td.n_states, k.n_states, td.n_inputs, td.n_outputs, len(rows)
    a = np.block([[td.a + td.b @ k.d @ m, td.b @ k.c], [k.b @ m, k.a]])
    b = np.block([[td.b, td.b @ k.d], [np.zeros((n_c, n_u)), k.b]])
    c = np.block([[td.c, np.zeros((n_y, n_c))], [k.d @ m, k.c]])
    d = np.block([[np.zeros((n_y, n_u)), np.zeros((n_y, n_z))], [np.zeros((n_u, n_u)), k.d]])
    return StateSpace(a=a, b=b, c=c, d=d, dt_s=design.period_s)


def evaluate_sampled_loop(truth: StateSpace, design: SampledLqgDesign) -> SampledLoopCovariance:
    """Stationary covariance of y(t_k) and u_k of the sampled loop (discrete Lyapunov).

    Noise: w_k with covariance W / T_c held over each period, v_k with
    covariance V / T_c (W, V from the design). X solves
    Phi X Phi^T - X + Gamma blkdiag(W, V) / T_c Gamma^T = 0, and
    [Y .; . U] = C_s X C_s^T + D_s blkdiag(W, V) / T_c D_s^T.

    Parameters
    ----------
    truth : StateSpace
        Continuous full-order model; ``to_modal_coordinates(truth)`` recommended.
    design : SampledLqgDesign
        The controller; its W and V (``design.continuous.weights``) drive the truth.

    Returns
    -------
    SampledLoopCovariance
        A spectral radius >= 1 is recorded as unstable (sigma = inf), never raised.
    """
    cont = design.continuous
    n_c = design.controller.n_states  # the ROM's, or more with a delay (``moms.delay``)
    n_x, n_y, n_u = truth.n_states + n_c, truth.n_outputs, truth.n_inputs
    inf = np.inf

    def not_stable(status, radius):
        max_re = np.log(radius) / design.period_s if np.isfinite(radius) else np.nan
        return SampledLoopCovariance(status=status, stable=False, spectral_radius=radius, max_real_pole=max_re,
                                     sigma_y=inf, sigma_u=inf, Y=np.full((n_y, n_y), inf),
                                     U=np.full((n_u, n_u), inf), y_var=np.full(n_y, inf), u_var=np.full(n_u, inf),
                                     X=np.full((n_x, n_x), inf), lyapunov_residual=inf)

    if not design.ok:
        _check_continuous(truth, "truth")
        return not_stable(DESIGN_FAILED, np.nan)
    loop = assemble_sampled_loop(truth, design)
    radius = float(np.max(np.abs(np.linalg.eigvals(loop.a))))
    if not radius < 1:
        return not_stable(UNSTABLE, radius)
    n_z = len(cont.feedback_rows)
    w_k = scipy.linalg.block_diag(cont.weights.w_intensity * np.eye(n_u),
                                  cont.weights.v_intensity * np.eye(n_z)) / design.period_s
    q = loop.b @ w_k @ loop.b.T
    x = scipy.linalg.solve_discrete_lyapunov(loop.a, q)
    x = 0.5 * (x + x.T)
    res = loop.a @ x @ loop.a.T - x + q
    lyap_res = float(np.linalg.norm(res) / (np.linalg.norm(loop.a) ** 2 * np.linalg.norm(x)
                                            + np.linalg.norm(x) + np.linalg.norm(q)))
    cov = loop.c @ x @ loop.c.T + loop.d @ w_k @ loop.d.T
    y_cov, u_cov = cov[:n_y, :n_y], cov[n_y:, n_y:]
    return SampledLoopCovariance(status=STABLE, stable=True, spectral_radius=radius,
                                 max_real_pole=float(np.log(radius) / design.period_s),
                                 sigma_y=float(np.trace(y_cov)), sigma_u=float(np.trace(u_cov)), Y=y_cov, U=u_cov,
                                 y_var=np.diag(y_cov).copy(), u_var=np.diag(u_cov).copy(), X=x,
                                 lyapunov_residual=lyap_res)
