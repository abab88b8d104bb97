"""Frozen dataclasses passed between the stages of ``moms``.

Axis conventions (used everywhere in ``moms`` and ``harness``):

* Time is the first array axis. Markov parameters are ``(n_t, n_y, n_u)``:
  ``markov[k, i, j]`` is output i at sample k after a unit pulse on input j.
* Mode index is the *last* axis of mode-shape arrays: ``phi_sensors[:, i]`` is mode i.
* Units are SI: forces in N, velocities in m/s, frequencies in rad/s unless a
  name says ``_hz``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class StateSpace:
    """Linear state-space model x' = a x + b u, y = c x + d u (or x[k+1] = ... if ``dt_s``).

    Attributes
    ----------
    a : (n, n) array.
    b : (n, n_u) array.
    c : (n_y, n) array.
    d : (n_y, n_u) array.
    dt_s : sample period in s for a discrete-time model, ``None`` if continuous.
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray
    dt_s: float | None = None

    @property
    def n_states(self) -> int:
        """Number of states n."""
        return self.a.shape[0]

    @property
    def n_inputs(self) -> int:
        """Number of inputs n_u."""
        return self.b.shape[1]

    @property
    def n_outputs(self) -> int:
        """Number of outputs n_y."""
        return self.c.shape[0]


@dataclass(frozen=True, eq=False)
class SecondOrderModel:
    """Second-order structural model M q'' + D q' + K q = B u with velocity outputs y = C_vel q'.

    ``state_space`` is the one place where this model is put in first-order form
    (x = [q; q'], seed Eqs. 30-31 for the truth and for a MOMS ROM, Eq. 21).

    Attributes
    ----------
    M : (n, n) mass matrix, kg.
    D : (n, n) damping matrix, N s/m.
    K : (n, n) stiffness matrix, N/m.
    B : (n, n_u) force influence matrix (generalized force per N of input).
    C_vel : (n_y, n) velocity output matrix: y = C_vel q', m/s.
    """

    M: np.ndarray
    D: np.ndarray
    K: np.ndarray
    B: np.ndarray
    C_vel: np.ndarray

    def __post_init__(self) -> None:
        for name in ("M", "D", "K", "B", "C_vel"):
            value = np.asarray(getattr(self, name))
            if value.ndim != 2:
                raise ValueError(f"{name} has shape {value.shape}; must be a 2-D array")
            object.__setattr__(self, name, value)
        if self.M.shape[0] != self.M.shape[1]:
            raise ValueError(f"M has shape {self.M.shape}; must be square (n, n)")
        n = self.M.shape[0]
        for name, a in (("D", self.D), ("K", self.K)):
            if a.shape != (n, n):
                raise ValueError(f"{name} has shape {a.shape}; must be ({n}, {n}) like M")
        if self.B.shape[0] != n or self.C_vel.shape[1] != n:
            raise ValueError(f"B {self.B.shape} and C_vel {self.C_vel.shape} must be ({n}, n_u) and (n_y, {n})")

    @property
    def n_dof(self) -> int:
        """Number of second-order DOF n."""
        return self.M.shape[0]

    @property
    def n_inputs(self) -> int:
        """Number of inputs n_u."""
        return self.B.shape[1]

    @property
    def n_outputs(self) -> int:
        """Number of velocity outputs n_y."""
        return self.C_vel.shape[0]

    def state_space(self) -> StateSpace:
        """First-order form with x = [q; q'] (m, m/s):

            A = [[0, I], [-M^-1 K, -M^-1 D]],  B = [0; M^-1 B],  C = [0, C_vel],  D = 0

        Returns
        -------
        StateSpace
            Continuous, 2n states: a (2n, 2n) in 1/s and 1/s^2 blocks, b (2n, n_u),
            c (n_y, 2n), d = 0 (n_y, n_u).
        """
        M, D, K, B, C_vel = self.M, self.D, self.K, self.B, self.C_vel
        n = M.shape[0]
        minv = np.linalg.solve(M, np.hstack([K, D, B]))
        a = np.block([[np.zeros((n, n)), np.eye(n)], [-minv[:, :n], -minv[:, n:2 * n]]])
        b = np.vstack([np.zeros((n, B.shape[1])), minv[:, 2 * n:]])
        c = np.hstack([np.zeros((C_vel.shape[0], n)), C_vel])
        return StateSpace(a=a, b=b, c=c, d=np.zeros((C_vel.shape[0], B.shape[1])))


@dataclass(frozen=True, eq=False)
class NormalModes:
    """Mass-normalized real normal modes of a proportionally damped structure.

    The second-order model is eta'' + Xi eta' + Omega eta = phi_inputs^T u,
    velocity outputs y = phi_sensors eta' (seed Eq. 4 in modal coordinates).

    Attributes
    ----------
    omega_rad_s : (N,) natural frequencies, rad/s, ascending.
    zeta : (N,) modal damping ratios.
    phi_sensors : (n_y, N) mode shapes at the sensor DOF (mass-normalized, 1/sqrt(kg)).
    phi_inputs : (n_u, N) mode shapes at the actuator DOF (= phi_m of Eq. 13 when
        q_m is the actuator set).
    Xi : (N, N) modal damping matrix, 1/s (diagonal 2 zeta omega for proportional damping).
    collocated : (n_u,) int array; sensor row of the collocated sensor of each input.
    complexity : (N,) per-mode complexity diagnostic (0 for exactly real, rank-one residues).
    """

    omega_rad_s: np.ndarray
    zeta: np.ndarray
    phi_sensors: np.ndarray
    phi_inputs: np.ndarray
    Xi: np.ndarray
    collocated: np.ndarray
    complexity: np.ndarray

    @property
    def n_modes(self) -> int:
        """Number of modes N."""
        return self.omega_rad_s.shape[0]

    @property
    def Omega(self) -> np.ndarray:
        """(N, N) diagonal matrix of squared natural frequencies, rad^2/s^2."""
        return np.diag(self.omega_rad_s**2)
