"""Frequency response of a state-space model: G(i w) = C (i w I - A)^-1 B on a grid of frequencies."""

from __future__ import annotations

import numpy as np


def freq_response(a: np.ndarray, b: np.ndarray, c: np.ndarray, omega_rad_s: np.ndarray) -> np.ndarray:
    """G(i w) = C (i w I - A)^-1 B at each frequency, via an eigendecomposition of A.

    With A = V diag(lambda) V^-1, G(i w) = (C V) diag(1 / (i w - lambda)) (V^-1 B): one
    eigendecomposition for the whole grid instead of one solve per frequency. A must be
    diagonalizable (the models here are: distinct, lightly damped modal poles).

    Parameters
    ----------
    a : (n, n) array
        State matrix, 1/s.
    b : (n, n_u) array
        Input matrix.
    c : (n_y, n) array
        Output matrix.
    omega_rad_s : (n_w,) array
        Frequencies, rad/s.

    Returns
    -------
    (n_w, n_y, n_u) complex array
        G at each frequency, in the units of the outputs per input (m/s per N for the truss).
    """
    lam, v = np.linalg.eig(a)
    cb = c @ v
    bb = np.linalg.solve(v, b)
    return np.einsum("yk,wk,ku->wyu", cb, 1.0 / (1j * omega_rad_s[:, None] - lam[None, :]), bb)
