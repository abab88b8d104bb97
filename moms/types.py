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
        return self.a.shape[0]

    @property
    def n_inputs(self) -> int:
        return self.b.shape[1]

    @property
    def n_outputs(self) -> int:
        return self.c.shape[0]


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
        return self.omega_rad_s.shape[0]

    @property
    def Omega(self) -> np.ndarray:
        """(N, N) diagonal matrix of squared natural frequencies, rad^2/s^2."""
        return np.diag(self.omega_rad_s**2)
