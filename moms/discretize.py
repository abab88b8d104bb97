"""Zero-order-hold discretization and Markov parameters (the pulse convention of the impulse tests).

Impulse convention used throughout (see ``harness.sim.impulse``): a *unit-sample
pulse* of force, 1 N held for one sample period dt, then 0 (a ZOH input); the
outputs are sampled at t_k = k dt. For x' = A x + B u, y = C x + D u this gives
the Markov parameters of the ZOH discretization (A_d, B_d):

    Y_0 = D,    Y_k = C A_d^(k-1) B_d   (k >= 1),
    A_d = expm(A dt),   B_d = int_0^dt expm(A s) ds B.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from moms.types import StateSpace


def discretize_zoh(ss: StateSpace, dt_s: float) -> StateSpace:
    """Exact ZOH discretization of a continuous model (block-matrix exponential).

    Parameters
    ----------
    ss : continuous ``StateSpace`` (``dt_s is None``).
    dt_s : sample period, s, > 0.

    Returns
    -------
    Discrete ``StateSpace`` with the same c, d and ``dt_s`` set.
    """
    if ss.dt_s is not None:
        raise ValueError(f"discretize_zoh needs a continuous model; got dt_s = {ss.dt_s}")
    if not dt_s > 0:
        raise ValueError(f"dt_s = {dt_s!r}: must be > 0")
    n, m = ss.n_states, ss.n_inputs
    blk = np.zeros((n + m, n + m))
    blk[:n, :n] = ss.a
    blk[:n, n:] = ss.b
    e = scipy.linalg.expm(blk * dt_s)
    return StateSpace(a=e[:n, :n], b=e[:n, n:], c=ss.c, d=ss.d, dt_s=float(dt_s))


def markov_parameters(ss: StateSpace, n_t: int) -> np.ndarray:
    """Markov parameters of a discrete model: Y_0 = D, Y_k = C A^(k-1) B (k >= 1).

    Parameters
    ----------
    ss : StateSpace
        Discrete model (``dt_s`` set), e.g. from ``discretize_zoh``.
    n_t : int
        Number of samples, >= 1.

    Returns
    -------
    (n_t, n_y, n_u) array
        ``markov[k]`` is the output at t_k = k dt after a unit-sample pulse on each
        input (time first, see ``moms.types``); units of the outputs per input unit.
    """
    if ss.dt_s is None:
        raise ValueError("markov_parameters needs a discrete model (dt_s set); use discretize_zoh first")
    out = np.empty((n_t, ss.n_outputs, ss.n_inputs))
    out[0] = ss.d
    x = ss.b.copy()
    for k in range(1, n_t):
        out[k] = ss.c @ x
        x = ss.a @ x
    return out


def checked_markov(markov: np.ndarray, dt_s: float) -> np.ndarray:
    """Markov parameters as a float array, checked: the input rule of ERA and of the residue refit.

    Parameters
    ----------
    markov : (n_t, n_y, n_u) array_like
        Y_0 = D, Y_k = C A^(k-1) B (unit-sample ZOH pulse convention of this module),
        outputs per input unit.
    dt_s : float
        Sample period, s, > 0.

    Returns
    -------
    (n_t, n_y, n_u) float array (``markov`` itself when it already is one).

    Raises
    ------
    ValueError : ``markov`` is not 3-D, or ``dt_s`` is not > 0.
    """
    markov = np.asarray(markov, dtype=float)
    if markov.ndim != 3:
        raise ValueError(f"markov must be (n_t, n_y, n_u); got shape {markov.shape}")
    if not dt_s > 0:
        raise ValueError(f"dt_s = {dt_s!r}: must be > 0")
    return markov
