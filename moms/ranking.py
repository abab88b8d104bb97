"""Controllability rankings of residual (fixed-interface) coordinates and normal modes.

* MOMS: effective interface mass Sigma_i of residual coordinate xi_i (Eq. 23).
* MT-MSM: mode shape magnitude at the inputs, Eq. (27) or Eq. (28).
* MT-MSV: modal singular values from the identification (given by the caller).

Every ranking returns the measure of each candidate, the measure normalized to a
maximum of 1 (as printed in the seed's Table 1) and the order of the candidates,
largest measure first.

References
----------
The seed paper, Eqs. (22)-(28) and Table 1; Kammer & Triller, "Ranking the dynamic
importance of fixed interface modes using a generalization of effective mass",
Int. J. Anal. Exp. Modal Anal. 9(2), 1994 (effective interface mass).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: The two mode-shape-magnitude measures of the seed (Eq. 27: |phi_u|^2, Eq. 28: |phi_u|^2/omega^2).
MSM_EQUATIONS = (27, 28)


@dataclass(frozen=True, eq=False)
class Ranking:
    """A controllability measure over candidates and their order.

    Attributes
    ----------
    name : which measure (``"effective interface mass (Eq. 23)"``, ...).
    measure : (n,) the measure of each candidate, in candidate order (residual
        coordinate or mode index, ascending frequency). Units depend on the measure.
    normalized : (n,) ``measure / max(measure)`` (Table 1's "normalized measure").
    order : (n,) int, candidate indices sorted by measure, largest first (ties keep
        the lower index first).
    """

    name: str
    measure: np.ndarray
    normalized: np.ndarray
    order: np.ndarray

    def top(self, k: int) -> np.ndarray:
        """Indices of the ``k`` candidates with the largest measure, in rank order.

        Parameters
        ----------
        k : int
            Number of candidates, in [0, n].

        Returns
        -------
        (k,) int array
            ``order[:k]``.
        """
        if not 0 <= k <= self.order.size:
            raise ValueError(f"k = {k}: must be in [0, {self.order.size}]")
        return self.order[:k]


def rank_by(name: str, measure: np.ndarray) -> Ranking:
    """Ranking of candidates by a non-negative measure, largest first.

    Parameters
    ----------
    name : str
        Label of the measure, e.g. ``"effective interface mass (Eq. 23)"``.
    measure : (n,) array
        The measure of each candidate, finite and >= 0 (units depend on the measure).

    Returns
    -------
    Ranking
        ``normalized`` is all zeros if every measure is 0.
    """
    measure = np.asarray(measure, dtype=float)
    if measure.ndim != 1:
        raise ValueError(f"{name}: measure must be 1-D; got shape {measure.shape}")
    if not np.all(np.isfinite(measure)) or np.any(measure < 0):
        raise ValueError(f"{name}: measure must be finite and >= 0; got min {measure.min() if measure.size else None}")
    peak = measure.max() if measure.size else 0.0
    normalized = measure / peak if peak > 0 else np.zeros_like(measure)
    order = np.argsort(-measure, kind="stable")
    return Ranking(name=name, measure=measure, normalized=normalized, order=order)


def effective_interface_mass(Mc: np.ndarray) -> Ranking:
    """Effective interface mass of each residual coordinate (Eq. 23).

        Sigma_i = sum_j Mc(j, i)^2 / trace(Mc Mc^T)

    Eq. (23) prints the denominator as the matrix Mc Mc^T; its trace is the only
    scalar reading, and it makes sum_i Sigma_i = 1. Any mode-independent scalar
    gives the same ranking; Table 1 prints ``normalized`` (max = 1).

    Parameters
    ----------
    Mc : (m, N - m) mass coupling of ``MomsModel.Mc``, kg^(1/2).

    Returns
    -------
    Ranking over the N - m residual coordinates (dimensionless measure).
    """
    Mc = np.asarray(Mc, dtype=float)
    if Mc.ndim != 2:
        raise ValueError(f"Mc must be 2-D (m, N - m); got shape {Mc.shape}")
    col = np.sum(Mc**2, axis=0)  # Eq. (23) numerator
    total = col.sum()  # trace(Mc Mc^T)
    if not total > 0:
        raise ValueError("Mc is identically zero: the residual coordinates are not coupled to q_m, "
                         "the effective interface mass (Eq. 23) is undefined")
    return rank_by("effective interface mass (Eq. 23)", col / total)  # Eq. (23)


def mode_shape_magnitude(phi_inputs: np.ndarray, omega_rad_s: np.ndarray, *, equation: int = 28) -> Ranking:
    """Mode-shape-magnitude controllability of each normal mode (Eqs. 26-28).

    phi_ui = Phi_ni^T B_hat is column i of ``phi_inputs`` (Eq. 26), and

        Eq. (27):  gamma_i = phi_ui^T phi_ui                    (1/kg)
        Eq. (28):  gamma_i = phi_ui^T phi_ui / omega_i^2        (1/(kg rad^2/s^2)), default.

    Parameters
    ----------
    phi_inputs : (n_u, N) mass-normalized mode shapes at the inputs, 1/sqrt(kg).
    omega_rad_s : (N,) natural frequencies, rad/s (> 0 for Eq. 28).
    equation : 27 or 28.

    Returns
    -------
    Ranking over the N normal modes.
    """
    if equation not in MSM_EQUATIONS:
        raise ValueError(f"equation = {equation!r}: must be one of {MSM_EQUATIONS}")
    phi = np.asarray(phi_inputs, dtype=float)
    omega = np.asarray(omega_rad_s, dtype=float)
    if phi.ndim != 2 or omega.shape != (phi.shape[1],):
        raise ValueError(f"phi_inputs {phi.shape} and omega_rad_s {omega.shape} must be (n_u, N) and (N,)")
    gamma = np.sum(phi**2, axis=0)  # Eq. (27)
    if equation == 27:
        return rank_by("mode shape magnitude (Eq. 27)", gamma)
    if np.any(omega <= 0):
        raise ValueError(f"Eq. (28) divides by omega^2: every omega_rad_s must be > 0; got min {omega.min()!r}")
    return rank_by("mode shape magnitude over omega^2 (Eq. 28)", gamma / omega**2)  # Eq. (28)


def msv_ranking(msv: np.ndarray) -> Ranking:
    """Rank normal modes by their modal singular values (MT-MSV; the seed's ref. 15).

    Parameters
    ----------
    msv : (N,) modal singular value of each identified mode (any positive scale; one
        value per conjugate pair, in the mode order of ``NormalModes``).

    Returns
    -------
    Ranking over the N normal modes.
    """
    return rank_by("modal singular value (MSV)", msv)
