"""Identified modes against a known truth; only for simulated data.

An experiment has no truth to compare with; a simulation does (the exact modes of
the MuJoCo truss). ``match_modes`` pairs each identified mode with the nearest
truth mode in relative frequency and scores its frequency, damping and mode-shape
errors at the sensors. Pairing is per identified mode, so two identified modes
may pick the same truth mode (a split mode), and truth modes that no identified
mode picked are listed as missed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from moms.types import NormalModes


@dataclass(frozen=True, eq=False)
class ModeMatch:
    """Each identified mode paired with its nearest truth mode, and its errors.

    Attributes
    ----------
    truth_index : (N,) int array
        0-based index of the nearest truth mode (smallest |ln(f_id / f_true)|) of each
        identified mode, in the identified modes' order.
    freq_err : (N,) array
        Relative natural-frequency error (f_id - f_true) / f_true.
    zeta_err : (N,) array
        Damping-ratio error zeta_id - zeta_true (absolute, not relative).
    shape_err : (N,) array
        ||s phi_id - phi_true|| / ||phi_true|| of the mass-normalized mode shapes at the
        sensors (2-norm over the sensors), with the sign s = sign(phi_true . phi_id)
        that aligns the two.
    missed : tuple of int
        0-based truth modes that no identified mode was paired with, ascending.
    """

    truth_index: np.ndarray
    freq_err: np.ndarray
    zeta_err: np.ndarray
    shape_err: np.ndarray
    missed: tuple[int, ...]

    @property
    def n_modes(self) -> int:
        """Number of identified modes N."""
        return self.truth_index.shape[0]


def match_modes(modes: NormalModes, *, omega_true_rad_s: np.ndarray, zeta_true: np.ndarray,
                phi_sensors_true: np.ndarray) -> ModeMatch:
    """Pair identified modes with the nearest truth modes and score them.

    Nearest is in relative frequency, argmin over truth modes j of |ln(f_i / f_j)|.
    Mode shapes are compared at the sensors with both sets mass-normalized
    (1/sqrt(kg)), after flipping the identified shape's sign to agree with the truth's.

    Parameters
    ----------
    modes : NormalModes
        Identified modes (N modes, n_y sensors); ``omega_rad_s`` > 0.
    omega_true_rad_s : (n_true,) array
        Truth natural frequencies, rad/s, > 0.
    zeta_true : (n_true,) array
        Truth damping ratios.
    phi_sensors_true : (n_y, n_true) array
        Truth mass-normalized mode shapes at the sensors, 1/sqrt(kg) (``C_vel @ Phi``
        for the velocity-output matrix C_vel and the truth modes Phi).

    Returns
    -------
    ModeMatch
    """
    omega_true = np.asarray(omega_true_rad_s)
    zeta_true = np.asarray(zeta_true)
    phi_all = np.asarray(phi_sensors_true)
    n_true = omega_true.shape[0] if omega_true.ndim == 1 else -1
    if omega_true.ndim != 1 or n_true == 0 or zeta_true.shape != (n_true,):
        raise ValueError(f"omega_true_rad_s {omega_true.shape} and zeta_true {zeta_true.shape} must be "
                         "(n_true,) arrays, n_true >= 1")
    n_y = modes.phi_sensors.shape[0]
    if phi_all.shape != (n_y, n_true):
        raise ValueError(f"phi_sensors_true has shape {phi_all.shape}; must be ({n_y}, {n_true}) "
                         "(the identified modes' sensors x the truth modes)")
    f_true = omega_true / (2 * np.pi)
    f_id = modes.omega_rad_s / (2 * np.pi)
    match = np.argmin(np.abs(np.log(f_id[:, None] / f_true[None, :])), axis=1)
    f_err = (f_id - f_true[match]) / f_true[match]
    zeta_err = modes.zeta - zeta_true[match]
    phi_true = phi_all[:, match]
    sign = np.sign(np.sum(phi_true * modes.phi_sensors, axis=0))
    shape_err = np.linalg.norm(modes.phi_sensors * sign - phi_true, axis=0) / np.linalg.norm(phi_true, axis=0)
    missed = sorted(set(range(len(f_true))) - set(match.tolist()))
    return ModeMatch(truth_index=match, freq_err=f_err, zeta_err=zeta_err, shape_err=shape_err,
                     missed=tuple(int(i) for i in missed))
