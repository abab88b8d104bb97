"""CBSI: identified continuous state-space model -> mass-normalized real normal modes.

Step 2 of the seed paper (Sec. II): transform the realization (Eq. 1) to the normal-mode
form of the second-order equations (seed Eq. 4 in modal coordinates)

    eta'' + Xi eta' + Omega eta = phi_u^T u,    y = phi_y eta^(k)   (k = 0, 1, 2:
                                                    displacement, velocity, acceleration),

with the mass normalization fixed by driving-point (collocated force/sensor) measurements.

Implementation (the "equivalent residue form" of CBSI, identical to Alvin & Park's
per-mode 2x2 transformation for proportional damping): mode i with eigenvalue lambda_i
contributes s^k phi_y phi_u^T / (s^2 + 2 zeta w s + w^2) to the transfer matrix, so its
residue R_i = c_i b_i (modal C column times modal B row) satisfies

    G_i := R_i (lambda_i - conj(lambda_i)) / lambda_i^k = phi_{y,i} phi_{u,i}^T    (real, rank one).

Per mode: rotate G_i to the best real matrix (theta_i = arg(sum G_i^2) / 2 on the
principal branch, which keeps the sign of a nearly real G_i), take the collocated block
(rows = collocated sensors, columns = their inputs, = phi_u phi_u^T), its dominant
eigenpair gives phi_u, and a least-squares fit over the collocated columns gives phi_y.
Inputs without a collocated sensor get phi_u by least squares over all sensors.
For non-proportional damping this is the proportional approximation of basic CBSI; the
imaginary remainder is reported as ``complexity``.

References
----------
K. F. Alvin and K. C. Park, "Second-order structural identification procedure via
state-space-based system identification", AIAA J. 32(2):397-406, 1994.
The seed paper, Sec. II ("Mass orthonormalization of the eigenvectors is determined
through driving-point measurements").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from moms.types import NormalModes, StateSpace

#: Marker in ``collocated`` for an input without a collocated sensor.
NO_COLLOCATED_SENSOR = -1
#: Output derivative order of each sensor type (displacement, velocity, acceleration).
SENSOR_DERIVATIVE = {"displacement": 0, "velocity": 1, "acceleration": 2}
#: Largest admissible share of negative driving-point residue of a collocated pair,
#: sum_i max(-g_i, 0) / sum_i |g_i| over modes i. A physical collocated pair has g_i =
#: phi_u,i^2 >= 0 for every mode; noise makes weakly excited (nodal) modes negative: <= 8e-5 at
#: 5 % noise on the default truss, but 5.8 % on the 20-bay truss at 10 % noise over the order
#: sweep (``benchmarks/study_identification.py``); a sign-flipped sensor gives 1, two swapped
#: collocated sensors about 0.5.
MAX_NEGATIVE_DRIVING_POINT_FRACTION = 0.25
#: A mode's driving-point block phi_u phi_u^T is positive semidefinite of rank one: its other
#: eigenvalues are rounding, +-1e-16 of the largest |eigenvalue| on noise-free data (measured on
#: OpenBLAS's Haswell, SkylakeX and Sandybridge kernels, with signs that differ between them). A
#: largest eigenvalue at most this fraction of the block's largest |eigenvalue| is such rounding, not a
#: positive residue (it would give phi_u ~1e-6 of the mode's size): 4000x above the rounding,
#: far below anything noise produces (noise eigenvalues are comparable to the block's).
POSITIVE_DRIVING_POINT_RTOL = 1e-12


@dataclass(frozen=True, eq=False)
class DroppedMode:
    """A mode CBSI could not mass-normalize, with the reason.

    Attributes
    ----------
    index : 0-based position of the mode among the input model's modes, ascending |lambda|.
    omega_rad_s : its natural frequency |lambda|, rad/s.
    reason : why it was dropped.
    """

    index: int
    omega_rad_s: float
    reason: str


@dataclass(frozen=True, eq=False)
class CbsiResult:
    """CBSI of a model whose weakly excited modes may not be normalizable.

    Attributes
    ----------
    modes : the mass-normalized modes (N_kept), ascending frequency.
    source_index : (N_kept,) position of each of them among the input modes (ascending |lambda|).
    complexity : (N,) complexity of every input mode's residue (see ``complexity``).
    dropped : the input modes that have no positive driving-point residue.
    """

    modes: NormalModes
    source_index: np.ndarray
    complexity: np.ndarray
    dropped: tuple[DroppedMode, ...]


def _residues(ss: StateSpace, sensor_type: str):
    """Per mode (ascending |lambda|): lambda, the rotated real part of G_i, complexity."""
    if ss.dt_s is not None:
        raise ValueError(f"cbsi needs a continuous model; got dt_s = {ss.dt_s} (use Realization.continuous)")
    if sensor_type not in SENSOR_DERIVATIVE:
        raise ValueError(f"sensor_type = {sensor_type!r}: must be one of {tuple(SENSOR_DERIVATIVE)}")
    lam, b_m, c_m = _complex_modes(ss)
    order = np.argsort(np.abs(lam), kind="stable")
    lam, b_m, c_m = lam[order], b_m[order], c_m[:, order]
    k = SENSOR_DERIVATIVE[sensor_type]
    g = np.einsum("pi,ir->ipr", c_m, b_m) * ((lam - lam.conj()) / lam**k)[:, None, None]  # phi_y phi_u^T
    theta = 0.5 * np.angle(np.sum(g * g, axis=(1, 2)))
    rot = g * np.exp(-1j * theta)[:, None, None]
    cx = np.linalg.norm(rot.imag, axis=(1, 2)) / np.linalg.norm(g, axis=(1, 2))
    return lam, rot.real, cx


def complexity(ss: StateSpace, *, sensor_type: str = "velocity") -> np.ndarray:
    """Complexity ||Im(G_i e^{-i theta_i})||_F / ||G_i||_F of each mode's residue, ascending |lambda|.

    0 for the real, rank-one residue of a proportionally damped mode; a noise mode's
    residue is far from real (an input to ``moms.selection``).

    Parameters
    ----------
    ss : continuous model with stable complex-pole pairs only (``Realization.continuous``).
    sensor_type : as in ``cbsi``.

    Returns
    -------
    (N,) array in [0, 1], N = n_states / 2.
    """
    return _residues(ss, sensor_type)[2]


def normalize_modes(ss: StateSpace, *, collocated, sensor_type: str = "velocity") -> CbsiResult:
    """Mass-normalized modes (seed Step 2); modes without a positive driving-point residue are dropped.

    A weakly excited mode's residue at the collocated pairs is at the noise level and
    may come out non-positive: it cannot be mass-normalized (Phi^T M Phi = I needs
    phi_u phi_u^T > 0), so it is left out with its reason instead of stopping the
    identification; whether enough modes remain is the caller's decision.

    Parameters
    ----------
    ss, collocated, sensor_type : as in ``cbsi``.

    Returns
    -------
    ``CbsiResult``.

    Raises
    ------
    ValueError
        As ``cbsi``, except for modes that merely lack a positive driving-point residue.
    """
    n_y, n_u = ss.n_outputs, ss.n_inputs
    coll = _check_collocated(collocated, n_y, n_u)
    lam, g_re, cx = _residues(ss, sensor_type)

    j_in = np.flatnonzero(coll != NO_COLLOCATED_SENSOR)
    j_out = coll[j_in]
    drive = g_re[:, j_out, j_in]                                  # (N, n_pairs): phi_u,j^2
    neg = np.sum(np.clip(-drive, 0.0, None), axis=0) / np.sum(np.abs(drive), axis=0)
    bad = np.flatnonzero(neg > MAX_NEGATIVE_DRIVING_POINT_FRACTION)
    if bad.size:
        pairs = ", ".join(f"input {j_in[q]} / sensor {j_out[q]}: {100 * neg[q]:.1f} %" for q in bad)
        raise ValueError(f"negative driving-point residue ({pairs}; allowed <= "
                         f"{100 * MAX_NEGATIVE_DRIVING_POINT_FRACTION:.0f} % of sum |residue| over modes): "
                         f"not a physical collocated pair (wrong sensor row or sign)")

    block = g_re[:, j_out][:, :, j_in]                            # (N, m, m) ~ phi_u phi_u^T
    mu, vec = np.linalg.eigh(0.5 * (block + block.transpose(0, 2, 1)))
    mu_top, v_top = mu[:, -1], vec[:, :, -1]
    ok = mu_top > POSITIVE_DRIVING_POINT_RTOL * np.abs(mu).max(axis=1)
    dropped = tuple(DroppedMode(index=int(i), omega_rad_s=float(abs(lam[i])),
                                reason=f"no positive driving-point residue at the collocated pairs (largest "
                                       f"eigenvalue {mu_top[i]:.3g}, of largest |eigenvalue| "
                                       f"{np.abs(mu[i]).max():.3g}): cannot be mass-normalized")
                    for i in np.flatnonzero(~ok))
    keep = np.flatnonzero(ok)
    lam, g_re, mu_top, v_top = lam[keep], g_re[keep], mu_top[keep], v_top[keep]
    phi_u = np.zeros((lam.size, n_u))
    phi_u[:, j_in] = np.sqrt(mu_top)[:, None] * v_top             # Phi^T M Phi = I, seed Eq. (4)
    phi_y = np.einsum("ipj,ij->ip", g_re[:, :, j_in], phi_u[:, j_in]) / np.sum(phi_u[:, j_in] ** 2, axis=1)[:, None]
    rest = np.flatnonzero(coll == NO_COLLOCATED_SENSOR)
    if rest.size:  # least squares over all sensors: G[:, k] = phi_y phi_u,k
        phi_u[:, rest] = np.einsum("ipk,ip->ik", g_re[:, :, rest], phi_y) / np.sum(phi_y**2, axis=1)[:, None]
    big = np.argmax(np.abs(phi_u), axis=1)
    sign = np.sign(phi_u[np.arange(lam.size), big])
    phi_u *= sign[:, None]
    phi_y *= sign[:, None]

    omega = np.abs(lam)
    zeta = -lam.real / omega
    modes = NormalModes(omega_rad_s=omega, zeta=zeta, phi_sensors=phi_y.T.copy(), phi_inputs=phi_u.T.copy(),
                        Xi=np.diag(2.0 * zeta * omega), collocated=coll, complexity=cx[keep])  # Eq. (4)
    return CbsiResult(modes=modes, source_index=keep, complexity=cx, dropped=dropped)


def cbsi(ss: StateSpace, *, collocated, sensor_type: str = "velocity") -> NormalModes:
    """Mass-normalized real normal modes of an identified continuous model (seed Step 2).

    Every mode must be normalizable (an exact model, or modes already selected); for
    identified data with weakly excited modes use ``normalize_modes``, which drops them.

    Parameters
    ----------
    ss : continuous ``StateSpace`` (``dt_s is None``) whose poles are all stable complex
        pairs, e.g. ``Realization.continuous`` from ``moms.era`` (unstable and real
        poles already removed there). Inputs are forces in N; outputs are sensor
        signals of type ``sensor_type``.
    collocated : (n_u,) ints, the sensor row of the collocated sensor of each input, or
        ``NO_COLLOCATED_SENSOR`` (-1) for an input without one; at least one pair.
    sensor_type : ``"displacement"`` (m), ``"velocity"`` (m/s) or ``"acceleration"``
        (m/s^2), the same for all sensors.

    Returns
    -------
    ``NormalModes`` with N = n_states / 2 modes in ascending frequency (for
    ``Realization.continuous`` the order of ``Realization.modes``, so MSV, EMAC and MPC
    of that table apply mode by mode):
    ``phi_sensors`` (n_y, N) and ``phi_inputs`` (n_u, N) in 1/sqrt(kg), the largest
    |phi_inputs| entry of each mode positive; ``Xi`` = diag(2 zeta omega) in 1/s;
    ``complexity`` = ||Im(G_i e^{-i theta_i})||_F / ||G_i||_F.

    Raises
    ------
    ValueError
        If ``collocated`` names no pair, an invalid or repeated sensor row, if a pole is
        unstable or real, if a collocated pair's driving-point residues are negative
        (not a physical collocated pair), or if a mode cannot be mass-normalized.
    """
    res = normalize_modes(ss, collocated=collocated, sensor_type=sensor_type)
    if res.dropped:
        bad = [d.index for d in res.dropped]
        raise ValueError(f"modes {bad} (omega = {[round(d.omega_rad_s, 3) for d in res.dropped]} rad/s) have no "
                         f"positive driving-point residue at the collocated pairs; they cannot be mass-normalized "
                         f"(moms.cbsi.normalize_modes drops them)")
    return res.modes


def _check_collocated(collocated, n_y: int, n_u: int) -> np.ndarray:
    coll = np.asarray(collocated)
    if coll.ndim != 1 or coll.size != n_u or not np.issubdtype(coll.dtype, np.integer):
        raise ValueError(f"collocated = {collocated!r}: must be {n_u} integers (one sensor row per input, "
                         f"{NO_COLLOCATED_SENSOR} for none)")
    coll = coll.astype(int)
    pairs = coll[coll != NO_COLLOCATED_SENSOR]
    if pairs.size == 0:
        raise ValueError(f"collocated = {coll.tolist()}: no collocated force/sensor pair; mass normalization "
                         f"needs at least one driving-point measurement")
    if np.any((pairs < 0) | (pairs >= n_y)):
        raise ValueError(f"collocated = {coll.tolist()}: sensor rows must be in [0, {n_y - 1}] "
                         f"or {NO_COLLOCATED_SENSOR}")
    if np.unique(pairs).size != pairs.size:
        raise ValueError(f"collocated = {coll.tolist()}: a sensor is paired with two inputs")
    return coll


def _complex_modes(ss: StateSpace):
    """Eigenvalues with Im > 0 and their modal B rows / C columns; checks stability and pairing."""
    lam_all, psi = np.linalg.eig(ss.a)
    real = lam_all.imag == 0
    if np.any(real):
        raise ValueError(f"real (non-oscillatory) poles {lam_all[real].real.tolist()} rad/s: CBSI needs "
                         f"complex-conjugate pairs (moms.era lists such poles in Realization.rejected)")
    if np.any(lam_all.real >= 0):
        bad = lam_all[(lam_all.real >= 0) & (lam_all.imag > 0)]
        raise ValueError(f"unstable poles {bad.tolist()} rad/s (Re >= 0): CBSI needs stable modes")
    pos = np.flatnonzero(lam_all.imag > 0)
    b_all = np.linalg.solve(psi, ss.b)
    return lam_all[pos], b_all[pos], ss.c @ psi[:, pos]
