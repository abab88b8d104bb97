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


#: A kept mode farther than this in relative frequency from every truth mode is spurious
#: (issue 10's acceptance: 0.5 %; the default run's largest error is 0.04 %).
SPURIOUS_FREQ_RTOL = 0.005


@dataclass(frozen=True, eq=False)
class FrequencyMatch:
    """Truth mode of each of a set of frequencies (e.g. every ERA mode, kept or not).

    Attributes
    ----------
    truth_index : (N,) int, 0-based truth mode: the one paired with it (see
        ``match_frequencies``), else the nearest (smallest |ln(f / f_true)|).
    freq_err : (N,) relative frequency error (f - f_true) / f_true against ``truth_index``.
    is_spurious : (N,) bool, not paired with a truth mode: no truth mode within
        ``SPURIOUS_FREQ_RTOL`` that another frequency has not taken.
    """

    truth_index: np.ndarray
    freq_err: np.ndarray
    is_spurious: np.ndarray


def match_frequencies(freq_hz: np.ndarray, *, truth_freq_hz: np.ndarray,
                      rtol: float = SPURIOUS_FREQ_RTOL) -> FrequencyMatch:
    """Pair frequencies one-to-one with truth modes within ``rtol``; the unpaired ones are spurious.

    Pairs (i, j) with |f_i / f_true,j - 1| <= ``rtol`` are taken greedily in order of
    increasing |ln(f_i / f_true,j)|, each frequency and each truth mode at most once, so a
    mode between two close truth modes pairs with the one still free, and a second mode on
    a truth mode (a split mode) is spurious.

    Parameters
    ----------
    freq_hz : (N,) identified natural frequencies, Hz, > 0.
    truth_freq_hz : (n_true,) truth natural frequencies, Hz, > 0.
    rtol : relative frequency tolerance of a pair.

    Returns
    -------
    FrequencyMatch
    """
    f = np.asarray(freq_hz, dtype=float)
    ft = np.asarray(truth_freq_hz, dtype=float)
    if f.ndim != 1 or ft.ndim != 1 or ft.size == 0:
        raise ValueError(f"freq_hz {f.shape} and truth_freq_hz {ft.shape} must be 1-D, truth non-empty")
    if f.size == 0:
        return FrequencyMatch(truth_index=np.zeros(0, int), freq_err=np.zeros(0), is_spurious=np.zeros(0, bool))
    with np.errstate(divide="ignore", invalid="ignore"):
        dist = np.nan_to_num(np.abs(np.log(np.abs(f)[:, None] / ft[None, :])), nan=np.inf)
    idx = np.argmin(dist, axis=1)
    close = np.abs(f[:, None] / ft[None, :] - 1.0) <= rtol
    paired = np.zeros(f.size, bool)
    taken = np.zeros(ft.size, bool)
    ii, jj = np.nonzero(close)
    for q in np.argsort(dist[ii, jj], kind="stable"):
        i, j = ii[q], jj[q]
        if not paired[i] and not taken[j]:
            paired[i], taken[j], idx[i] = True, True, j
    err = (f - ft[idx]) / ft[idx]
    return FrequencyMatch(truth_index=idx, freq_err=err, is_spurious=~paired)


def found_truth_modes(freq_hz: np.ndarray, *, truth_freq_hz: np.ndarray, rtol: float = SPURIOUS_FREQ_RTOL) -> np.ndarray:
    """Which truth modes have an identified frequency within ``rtol`` of theirs.

    Parameters
    ----------
    freq_hz : (N,) identified (kept) natural frequencies, Hz.
    truth_freq_hz : (n_true,) truth natural frequencies, Hz.
    rtol : relative frequency tolerance.

    Returns
    -------
    (n_true,) bool.
    """
    f = np.asarray(freq_hz, dtype=float)
    ft = np.asarray(truth_freq_hz, dtype=float)
    if f.size == 0:
        return np.zeros(ft.shape, bool)
    return np.any(np.abs(f[None, :] / ft[:, None] - 1.0) <= rtol, axis=1)


def modal_energy_share(omega_rad_s: np.ndarray, zeta: np.ndarray, phi_sensors: np.ndarray,
                       phi_inputs: np.ndarray, *, n_t: int, dt_s: float) -> np.ndarray:
    """Share of each mode in the noise-free impulse-response energy of a record.

    Mode i of a proportionally damped structure contributes
    Y_k^(i) = h_i[k] phi_y,i phi_u,i^T to the velocity Markov parameters (unit-sample ZOH
    force pulse), h_i the ZOH pulse response of eta'' + 2 zeta w eta' + w^2 eta = u,
    output eta'. Its energy over the record is E_i = sum_k h_i[k]^2 ||phi_y,i||^2 ||phi_u,i||^2;
    the share is E_i / sum_j E_j (the sum of modal energies: the cross terms average out
    between modes of distinct frequencies). The noise energy of ``harness.sim.impulse.add_noise``
    at fraction nu is nu^2 times the total, so a share is read against nu^2.

    Parameters
    ----------
    omega_rad_s : (n,) natural frequencies, rad/s, > 0.
    zeta : (n,) damping ratios.
    phi_sensors : (n_y, n) mass-normalized shapes at the sensors, 1/sqrt(kg).
    phi_inputs : (n_u, n) mass-normalized shapes at the inputs, 1/sqrt(kg).
    n_t : record length, samples (k = 0 .. n_t - 1).
    dt_s : sample period, s.

    Returns
    -------
    (n,) shares, summing to 1.
    """
    w = np.asarray(omega_rad_s, dtype=float)
    z = np.asarray(zeta, dtype=float)
    if w.ndim != 1 or z.shape != w.shape or np.any(w <= 0):
        raise ValueError(f"omega_rad_s {w.shape} (> 0) and zeta {z.shape} must be (n,) arrays")
    lam = -z * w + 1j * w * np.sqrt(1.0 - z**2)                    # continuous pole, Im > 0
    zd = np.exp(lam * dt_s)
    # velocity pulse response of one mode: residue r = lam / (lam - conj lam) of eta' per pole;
    # ZOH pulse: B_d = (z - 1) / lam per unit force, so h[k] = 2 Re(r (z - 1) / lam z^(k-1)), k >= 1
    coef = 2.0 * (zd - 1.0) / (lam - lam.conj())
    # sum_{k=1}^{n_t-1} Re(c z^(k-1))^2 = (|c|^2 S(|z|^2) + Re(c^2 S(z^2))) / 2, S(q) = sum_{j<n_t-1} q^j
    energy_h = 0.5 * (np.abs(coef) ** 2 * _geometric_sum(np.abs(zd) ** 2, n_t - 1)
                      + np.real(coef**2 * _geometric_sum(zd**2, n_t - 1)))
    e = energy_h * np.sum(np.asarray(phi_sensors) ** 2, axis=0) * np.sum(np.asarray(phi_inputs) ** 2, axis=0)
    return e / e.sum()


def _geometric_sum(q: np.ndarray, n: int) -> np.ndarray:
    """sum_{j<n} q^j for |q| < 1 (complex allowed)."""
    return -np.expm1(n * np.log(q)) / -np.expm1(np.log(q))
