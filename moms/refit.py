"""Residue refit: given the identified poles, least-squares residues over the whole record.

ERA (``moms.era``) estimates poles and residues together from a Hankel matrix that spans
alpha + beta samples (4.4 s of the default 10 s record). The lightly damped first mode of
the truss (2.48 Hz, zeta = 0.1 %: a 64 s time constant) is still at 86 % of its initial
amplitude after 10 s, so the samples ERA leaves out carry as much information about its
residue as those it uses. With the poles fixed, the pulse response is *linear* in the
residues (ZOH pulse convention of ``moms.discretize``; seed Eq. 1 in modal form):

    Y_k = sum_i 2 Re(R_i z_i^(k-1)) + sum_j R_j z_j^(k-1),     k = 1 .. n_t - 1,

with complex residues R_i = c_i b_i (n_y x n_u) of the oscillatory pairs (Im z_i > 0)
and real residues R_j of real poles (0 < z_j <= 1, e.g. rigid-body poles z ~ 1 of a
free-free structure seen by velocity sensors). The real design matrix X (one column per
real parameter: 2 Re z_i^(k-1), -2 Im z_i^(k-1), z_j^(k-1)) is the same for every
channel, so all n_y n_u channels are fitted by one Householder QR with many right-hand
sides. For white noise of constant variance on each channel (``harness.sim.impulse``)
and exact poles this is the best linear unbiased estimate (Gauss-Markov); z^(k-1) is
evaluated as exp((k-1) log z).

Parametrization (``method``):

* ``"projection"``: the unconstrained ("full") residue matrices R_i (n_y n_u complex
  numbers per mode) by ordinary least squares, then each projected on rank one by its
  dominant singular triplet;
* ``"als"`` (default): rank-one residues R_i = c_i b_i fitted directly by alternating
  least squares on c and b, weighting each channel by the inverse of its noise variance
  estimated from the residual of the full fit (Gaussian maximum likelihood with the
  poles fixed). It starts from the projection and never increases the weighted misfit.

Why rank one: a structural mode with proportional damping has a rank-one residue
(phi_y phi_u^T times a scalar, Alvin & Park 1994); CBSI (``moms.cbsi``) assumes it for the
mass normalization, and a 2N-state modal realization (the form ERA gives and CBSI
takes) can only carry rank-one residues. The full fit has n_y n_u complex parameters per
mode instead of n_y + n_u - 1 (18 against 8 on the default truss): it fits more noise.
The projection discards the part of that noise off the rank-one set but weights all
channels alike (they have different noise levels) and ignores the correlation between
modes in X; ALS solves the constrained weighted problem. ``benchmarks/study_refit.py``
compares both with ERA's residues.

The continuous modal model follows ``moms.era``: lambda = ln(z)/dt and
b_c = b_d lambda/(z - 1) (B_c = (A_d - I)^-1 A_c B_d; -> b_d/dt at z = 1), in the real
block form of ``moms.era._real_modal_model`` (pair i: [[Re l, Im l], [-Im l, Re l]], B
rows [2 Re b; -2 Im b], C columns [Re c, Im c]; a real pole: one state [l], B row b,
C column c).

References
----------
J.-N. Juang, *Applied System Identification*, Prentice Hall, 1994, ch. 5 (residues of
the modal realization).
K. F. Alvin and K. C. Park, "Second-order structural identification procedure via
state-space-based system identification", AIAA J. 32(2):397-406, 1994 (rank-one
residues of proportionally damped modes).
G. H. Golub and C. F. Van Loan, *Matrix Computations*, 4th ed., 2013, Sec. 5.3
(Householder least squares).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg

from moms.discretize import checked_markov
from moms.era import Realization
from moms.era import _mpc  # the same MPC definition as the ERA table it replaces
from moms.types import StateSpace

METHODS = ("als", "projection")
#: ALS stops when the weighted misfit decreases by less than this fraction of the
#: noise-level misfit in one sweep (a change of 1e-10 of the noise variance is far below
#: the resolution of any estimate from 1e4 samples).
ALS_RTOL = 1e-10
#: ALS sweeps at most; measured: 28-46 sweeps on the default truss at 5 % noise (ERA's poles).
ALS_MAX_SWEEPS = 200
#: Floor of the per-channel noise estimate, as a fraction of the channel's rms: keeps the
#: ALS weights finite on noise-free data (any weights give the exact residues there).
NOISE_FLOOR_FRACTION = 1e-9
#: Levenberg-Marquardt of the pole refinement: initial / smallest / largest damping
#: parameter (relative to diag(J^T J)), its factors, and the stopping rule (relative
#: decrease of the weighted misfit per step; the misfit of 1.8e5 noise samples has a
#: relative standard deviation of 3e-3, so 1e-9 is far inside its resolution).
LM_MU0 = 1e-3
LM_MU_MIN = 1e-12
LM_MU_MAX = 1e8
LM_MU_UP = 10.0
LM_MU_DOWN = 3.0
LM_RTOL = 1e-9
LM_MAX_ITER = 50
#: A pole counts as real when |Im z| <= this (a real eigenvalue of a real matrix is
#: returned with Im exactly 0 by LAPACK; the tolerance is for poles passed in by hand).
REAL_POLE_ATOL = 0.0


@dataclass(frozen=True, eq=False)
class ResidueFit:
    """Least-squares residues of fixed poles over the whole record, and the refit modal model.

    Attributes
    ----------
    z : (N,) complex discrete poles of the model (Im >= 0; Im = 0: a real pole): ``z_given``,
        or the refined ones with ``refine_poles``.
    z_given : (N,) the poles passed in.
    lambda_c : (N,) continuous poles ln(z)/dt, rad/s.
    b_modal : (N, n_u) complex continuous modal input rows b_c (real for real poles).
    c_modal : (n_y, N) complex modal output columns (mode shapes at the sensors); the
        outer product c_modal[:, i] b_modal[i] is the continuous residue of pole i, split
        with ||c_i|| = ||b_d,i|| and the largest |b_d,i| entry real positive.
    residues_full : (N, n_y, n_u) complex discrete residues R_i of the unconstrained
        least-squares fit (``method``-independent).
    continuous : real block-diagonal modal model (Im z > 0: 2 states, real: 1 state),
        states in the order of ``z``; d = Y_0 of the data.
    method : ``"als"`` or ``"projection"``.
    noise_rms : (n_y, n_u) residual rms of the full fit per channel (the noise estimate
        that weights ALS), units of the Markov data.
    residual_rms : (n_y, n_u) residual rms per channel of the rank-one model.
    weighted_misfit : sum over channels of the rank-one model's squared residual over
        ``noise_rms``^2, divided by the number of fitted values (about 1 when the model
        explains everything but the noise).
    condition : 2-norm condition number of the column-equilibrated design matrix.
    n_samples : samples fitted per channel (k = 1 .. n_samples).
    n_sweeps : ALS sweeps (0 for ``"projection"``).
    n_pole_iterations : accepted Levenberg-Marquardt steps of the pole refinement (0 without).
    """

    z: np.ndarray
    z_given: np.ndarray
    lambda_c: np.ndarray
    b_modal: np.ndarray
    c_modal: np.ndarray
    residues_full: np.ndarray
    continuous: StateSpace
    method: str
    noise_rms: np.ndarray
    residual_rms: np.ndarray
    weighted_misfit: float
    condition: float
    n_samples: int
    n_sweeps: int
    n_pole_iterations: int

    @property
    def residues(self) -> np.ndarray:
        """(N, n_y, n_u) continuous rank-one residues c_i b_c,i of the refit model."""
        return np.einsum("pi,ir->ipr", self.c_modal, self.b_modal)


def pole_powers(z: np.ndarray, n_samples: int) -> np.ndarray:
    """z_i^k for k = 0 .. n_samples - 1, as exp(k log z_i).

    Parameters
    ----------
    z : (N,) complex discrete poles, z != 0.
    n_samples : number of powers, >= 1.

    Returns
    -------
    (n_samples, N) complex array (time first).
    """
    z = np.asarray(z, dtype=complex)
    k = np.arange(int(n_samples), dtype=float)
    return np.exp(k[:, None] * np.log(z)[None, :])


def design_matrix(z: np.ndarray, n_samples: int) -> np.ndarray:
    """Real design matrix of the pulse response in the residues of fixed poles.

    Parameters
    ----------
    z : (N,) complex discrete poles, Im >= 0 (Im = 0: real pole, 0 < z).
    n_samples : samples k = 1 .. n_samples of the response.

    Returns
    -------
    (n_samples, P) array; for a complex pole two columns 2 Re z^(k-1), -2 Im z^(k-1)
    (parameters Re R, Im R), for a real pole one column z^(k-1) (parameter R), in the
    order of ``z``; P = 2 (complex poles) + (real poles).
    """
    z = np.asarray(z, dtype=complex)
    zk = pole_powers(z, n_samples)
    cols = []
    for i in range(z.size):
        if _is_real(z[i]):
            cols.append(zk[:, i].real[:, None])
        else:
            cols.append(np.column_stack([2 * zk[:, i].real, -2 * zk[:, i].imag]))
    return np.hstack(cols) if cols else np.zeros((int(n_samples), 0))


def refit_residues(z: np.ndarray, markov: np.ndarray, dt_s: float, *, method: str = "als",
                   refine_poles: bool = False, n_samples: int | None = None) -> ResidueFit:
    """Residues of fixed poles by least squares over all samples of all channels.

    Parameters
    ----------
    z : (N,) complex discrete poles (Im >= 0, |z| < 1, or 0 < z <= 1 for a real pole), e.g.
        ``Realization.modes.z``.
    markov : (n_t, n_y, n_u) Markov parameters, Y_0 = D, Y_k = C A^(k-1) B (unit-sample ZOH
        pulse, ``moms.discretize``), outputs per N per sample.
    dt_s : sample period, s, > 0.
    method : ``"als"`` (rank-one, weighted alternating least squares; default) or
        ``"projection"`` (rank-one SVD projection of the unconstrained fit).
    refine_poles : first move the oscillatory poles to the weighted least-squares optimum
        of the whole record (variable projection, ``_refine_poles``); real poles stay.
    n_samples : fit Y_1 .. Y_n_samples; default all (n_t - 1).

    Returns
    -------
    ``ResidueFit``.
    """
    markov = checked_markov(markov, dt_s)
    z = np.atleast_1d(np.asarray(z, dtype=complex))
    if method not in METHODS:
        raise ValueError(f"method = {method!r}: must be one of {METHODS}")
    if z.ndim != 1 or z.size == 0:
        raise ValueError(f"z must be a non-empty 1-D array of poles; got shape {z.shape}")
    real = np.array([_is_real(zi) for zi in z])
    bad = np.flatnonzero((z.imag < 0) | (~real & (np.abs(z) >= 1)) | (real & ((z.real <= 0) | (z.real > 1))))
    if bad.size:
        raise ValueError(f"poles {z[bad].tolist()}: need Im z >= 0 and |z| < 1 for a pair, 0 < z <= 1 "
                         f"for a real pole (give one member of each conjugate pair)")
    n_t, n_y, n_u = markov.shape
    n_fit = n_t - 1 if n_samples is None else int(n_samples)
    if not 1 <= n_fit <= n_t - 1:
        raise ValueError(f"n_samples = {n_samples!r}: must be in [1, {n_t - 1}]")
    n_par = int(np.sum(np.where(real, 1, 2)))
    if n_fit < n_par:
        raise ValueError(f"{n_fit} samples cannot determine {n_par} residue parameters per channel")

    y = markov[1:n_fit + 1].reshape(n_fit, n_y * n_u)             # channel (p, r) -> column p n_u + r
    rms = np.sqrt(np.mean(y**2, axis=0))
    z_given = z.copy()
    x, scale, q, t, theta_full, noise = _full_fit(z, y, rms, n_par)
    n_iter = 0
    if refine_poles:
        z, n_iter = _refine_poles(z, y, 1.0 / noise**2, real)
        x, scale, q, t, theta_full, noise = _full_fit(z, y, rms, n_par)
    sv = scipy.linalg.svdvals(t)

    cols = _param_columns(real)
    r_full = _params_to_residues(theta_full, cols, real, n_y, n_u)        # (N, n_y, n_u) complex
    c, b = _rank_one_projection(r_full)
    tt = t / scale[None, :]                                       # X = Q tt: misfit = ||tt (theta - theta_full)||^2
    n_sweeps = 0
    if method == "als":
        c, b, n_sweeps = _als(c, b, theta_full, tt, 1.0 / noise**2, cols, real, n_y, n_u)

    c, b = _balance(c, b, real)
    theta = _residues_to_params(np.einsum("pi,ir->ipr", c, b), cols, real)
    resid1 = y - x @ theta
    misfit = float(np.sum(resid1**2 / noise**2) / resid1.size)
    lam = np.log(z) / dt_s
    b_c = _zoh_to_continuous(z, lam, dt_s)[:, None] * b                # B_c = (A_d - I)^-1 A_c B_d
    b_c = np.where(real[:, None], b_c.real, b_c)
    continuous = modal_state_space(lam, b_c, c, markov[0], real=real)  # seed Eq. (1)
    return ResidueFit(z=z.copy(), z_given=z_given, lambda_c=lam, b_modal=b_c, c_modal=c, residues_full=r_full,
                      continuous=continuous, method=method, noise_rms=noise.reshape(n_y, n_u),
                      residual_rms=np.sqrt(np.mean(resid1**2, axis=0)).reshape(n_y, n_u),
                      weighted_misfit=misfit, condition=float(sv[0] / sv[-1]), n_samples=n_fit,
                      n_sweeps=n_sweeps, n_pole_iterations=n_iter)


def refit_realization(real: Realization, markov: np.ndarray, *, method: str = "als",
                      refine_poles: bool = False) -> tuple[Realization, ResidueFit]:
    """ERA realization with its modes refit over the whole record.

    Parameters
    ----------
    real : from ``moms.era`` (its ``modes`` give the poles; ``rejected`` poles stay out).
    markov : (n_t, n_y, n_u) the Markov parameters ERA was run on.
    method, refine_poles : see ``refit_residues``.

    Returns
    -------
    (realization, fit): ``real`` with ``continuous`` and, in ``modes``, ``b_modal``,
    ``c_modal``, ``mpc`` (and with ``refine_poles`` the poles ``z``, ``lambda_c``,
    ``omega_rad_s``, ``freq_hz``, ``zeta``) replaced by the refit ones, the modes in the
    same order; ``discrete``, ``msv`` and ``emac`` stay ERA's (they describe the ERA
    model); and the ``ResidueFit``.
    """
    fit = refit_residues(real.modes.z, markov, real.discrete.dt_s, method=method, refine_poles=refine_poles)
    omega = np.abs(fit.lambda_c)
    modes = replace(real.modes, z=fit.z, lambda_c=fit.lambda_c, omega_rad_s=omega, freq_hz=omega / (2 * np.pi),
                    zeta=-fit.lambda_c.real / omega, b_modal=fit.b_modal, c_modal=fit.c_modal,
                    mpc=_mpc(fit.c_modal))
    return replace(real, continuous=fit.continuous, modes=modes), fit


def modal_state_space(lam: np.ndarray, b_m: np.ndarray, c_m: np.ndarray, d: np.ndarray, *,
                      real: np.ndarray | None = None) -> StateSpace:
    """Real block-diagonal modal model of complex pairs (and real poles), ``moms.era``'s convention.

    Parameters
    ----------
    lam : (N,) continuous poles, rad/s (one member, Im > 0, of each pair; real poles real).
    b_m : (N, n_u) complex modal input rows.
    c_m : (n_y, N) complex modal output columns.
    d : (n_y, n_u) direct term.
    real : (N,) bool, True for a real pole (one state); default ``Im lam == 0``.

    Returns
    -------
    Continuous ``StateSpace``: pair i has A block [[Re l, Im l], [-Im l, Re l]], B rows
    [2 Re b; -2 Im b], C columns [Re c, Im c] (x = Psi q + conj(Psi q) in the basis
    [Re psi, Im psi]); a real pole has A = [l], B row b, C column c. Blocks in the order
    of ``lam``.
    """
    lam = np.asarray(lam, dtype=complex)
    real = lam.imag == 0 if real is None else np.asarray(real, dtype=bool)
    sizes = np.where(real, 1, 2)
    n = int(sizes.sum())
    start = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(int)
    a = np.zeros((n, n))
    b = np.empty((n, b_m.shape[1]))
    c = np.empty((c_m.shape[0], n))
    for i, s in enumerate(start):
        if real[i]:
            a[s, s] = lam[i].real
            b[s], c[:, s] = b_m[i].real, c_m[:, i].real
        else:
            a[s, s] = a[s + 1, s + 1] = lam[i].real
            a[s, s + 1], a[s + 1, s] = lam[i].imag, -lam[i].imag
            b[s], b[s + 1] = 2 * b_m[i].real, -2 * b_m[i].imag
            c[:, s], c[:, s + 1] = c_m[:, i].real, c_m[:, i].imag
    return StateSpace(a=a, b=b, c=c, d=np.array(d, dtype=float, copy=True))


def _full_fit(z: np.ndarray, y: np.ndarray, rms: np.ndarray, n_par: int):
    """Unconstrained least squares of all channels at poles z: design, QR, parameters, noise rms."""
    x = design_matrix(z, y.shape[0])
    scale = np.linalg.norm(x, axis=0)
    q, t = scipy.linalg.qr(x / scale, mode="economic")            # X D^-1 = Q T (Householder)
    theta = scipy.linalg.solve_triangular(t, q.T @ y) / scale[:, None]   # (P, n_ch)
    resid = y - x @ theta
    noise = np.maximum(np.sqrt(np.sum(resid**2, axis=0) / (y.shape[0] - n_par)), NOISE_FLOOR_FRACTION * rms)
    return x, scale, q, t, theta, noise


def _projected_misfit(z: np.ndarray, y: np.ndarray, w: np.ndarray) -> float:
    """sum_ch w_ch ||P_perp(z) y_ch||^2, the variable-projection objective."""
    x = design_matrix(z, y.shape[0])
    q, _ = scipy.linalg.qr(x / np.linalg.norm(x, axis=0), mode="economic")
    r = y - q @ (q.T @ y)
    return float(np.sum(w * np.sum(r**2, axis=0)))


def _refine_poles(z: np.ndarray, y: np.ndarray, w: np.ndarray, real: np.ndarray):
    """Oscillatory poles minimizing sum_ch w_ch ||P_perp(z) y_ch||^2 (Golub-Pereyra variable projection).

    Parameters s_i = log z_i = lambda_i dt (Re and Im of each pair; real poles fixed).
    Levenberg-Marquardt on Kaufman's Jacobian J_ch = -P_perp (dX/ds) theta_ch, with
    d z^m / ds = m z^m; a step is kept only if the objective decreases and every pair
    stays stable (Re s < 0, 0 < Im s < pi).
    """
    pairs = np.flatnonzero(~real)
    if pairs.size == 0:
        return z, 0
    n_fit, n_ch = y.shape
    cols = _param_columns(real)
    m = np.arange(n_fit, dtype=float)
    s = np.log(z)
    f = _projected_misfit(z, y, w)
    mu = LM_MU0
    accepted = 0
    for _ in range(LM_MAX_ITER):
        zc = np.exp(s)
        x = design_matrix(zc, n_fit)
        scale = np.linalg.norm(x, axis=0)
        q, t = scipy.linalg.qr(x / scale, mode="economic")
        qty = q.T @ y
        theta = scipy.linalg.solve_triangular(t, qty) / scale[:, None]
        r = y - q @ qty
        mzm = m[:, None] * np.exp(m[:, None] * s[pairs][None, :])      # (n_fit, n_pairs): m z^m
        ipar = np.array([cols[i] for i in pairs])                     # (n_pairs, 2) parameter rows
        jtj = np.zeros((2 * pairs.size, 2 * pairs.size))
        jtr = np.zeros(2 * pairs.size)
        for ch in range(n_ch):
            res = theta[ipar[:, 0], ch] + 1j * theta[ipar[:, 1], ch]   # R_i of this channel
            e = mzm * res[None, :]
            d = np.empty((n_fit, 2 * pairs.size))
            d[:, 0::2], d[:, 1::2] = 2 * e.real, -2 * e.imag             # d(X theta)/d Re s, d Im s
            qd = q.T @ d
            jtj += w[ch] * (d.T @ d - qd.T @ qd)                       # D^T P_perp D
            jtr += w[ch] * (d.T @ r[:, ch])
        diag = np.diag(jtj).copy()
        improved = False
        while mu < LM_MU_MAX:
            step = np.linalg.solve(jtj + mu * np.diag(diag), jtr)
            s_new = s.copy()
            s_new[pairs] += step[0::2] + 1j * step[1::2]
            if np.all(s_new[pairs].real < 0) and np.all((s_new[pairs].imag > 0) & (s_new[pairs].imag < np.pi)):
                f_new = _projected_misfit(np.exp(s_new), y, w)
                if f_new < f:
                    improved = True
                    break
            mu *= LM_MU_UP
        if not improved:
            break
        accepted += 1
        done = f - f_new <= LM_RTOL * f
        s, f, mu = s_new, f_new, max(mu / LM_MU_DOWN, LM_MU_MIN)
        if done:
            break
    return np.exp(s), accepted


def _is_real(zi: complex) -> bool:
    return abs(complex(zi).imag) <= REAL_POLE_ATOL


def _zoh_to_continuous(z: np.ndarray, lam: np.ndarray, dt_s: float) -> np.ndarray:
    """lambda / (z - 1), the ZOH row scaling of b_d (limit 1/dt at z = 1)."""
    w = z - 1.0
    out = np.full(z.shape, 1.0 / dt_s, dtype=complex)
    nz = w != 0
    out[nz] = lam[nz] / w[nz]
    return out


def _param_columns(real: np.ndarray) -> list[np.ndarray]:
    """Column indices of each pole's parameters in the design matrix (1 or 2)."""
    out, s = [], 0
    for r in real:
        k = 1 if r else 2
        out.append(np.arange(s, s + k))
        s += k
    return out


def _params_to_residues(theta: np.ndarray, cols, real, n_y: int, n_u: int) -> np.ndarray:
    """(P, n_ch) real parameters -> (N, n_y, n_u) complex residues."""
    res = np.empty((len(cols), n_y * n_u), dtype=complex)
    for i, ci in enumerate(cols):
        res[i] = theta[ci[0]] if real[i] else theta[ci[0]] + 1j * theta[ci[1]]
    return res.reshape(len(cols), n_y, n_u)


def _residues_to_params(res: np.ndarray, cols, real) -> np.ndarray:
    """(N, n_y, n_u) complex residues -> (P, n_ch) real parameters."""
    flat = res.reshape(res.shape[0], -1)
    theta = np.empty((sum(c.size for c in cols), flat.shape[1]))
    for i, ci in enumerate(cols):
        theta[ci[0]] = flat[i].real
        if not real[i]:
            theta[ci[1]] = flat[i].imag
    return theta


def _rank_one_projection(r_full: np.ndarray):
    """Dominant singular triplet of each residue: c (n_y, N), b (N, n_u), R_i ~ c_i b_i."""
    u, s, vh = np.linalg.svd(r_full)
    root = np.sqrt(s[:, 0])
    return (u[:, :, 0] * root[:, None]).T, vh[:, 0, :] * root[:, None]


def _mult_blocks(v: np.ndarray, cols, real, p: int) -> np.ndarray:
    """(P, P) real matrix of x -> v * x per pole (complex multiplication in (Re, Im) pairs)."""
    m = np.zeros((p, p))
    for i, ci in enumerate(cols):
        if real[i]:
            m[ci[0], ci[0]] = v[i].real
        else:
            vr, vi = v[i].real, v[i].imag
            m[np.ix_(ci, ci)] = [[vr, -vi], [vi, vr]]
    return m


def _from_params(u: np.ndarray, cols, real) -> np.ndarray:
    return np.array([u[ci[0]] if real[i] else u[ci[0]] + 1j * u[ci[1]] for i, ci in enumerate(cols)])


def _to_params(v: np.ndarray, cols, real, p: int) -> np.ndarray:
    u = np.empty(p)
    for i, ci in enumerate(cols):
        u[ci[0]] = v[i].real
        if not real[i]:
            u[ci[1]] = v[i].imag
    return u


def _als(c, b, theta_full, tt, w, cols, real, n_y: int, n_u: int):
    """Weighted ALS on R_i = c_i b_i: min sum_ch w_ch ||tt (theta_ch(c, b) - theta_full_ch)||^2.

    Since X = Q tt with Q orthonormal, this equals the weighted data misfit minus its
    value at the full fit; every sweep solves small (n_u P or n_y P) x P problems.
    """
    p = tt.shape[0]
    w = w.reshape(n_y, n_u)
    target = (tt @ theta_full).reshape(p, n_y, n_u)                    # tt theta_full per channel

    def misfit(c, b):
        th = _residues_to_params(np.einsum("pi,ir->ipr", c, b), cols, real).reshape(p, n_y, n_u)
        return float(np.sum(w * np.sum((np.einsum("ij,jpr->ipr", tt, th) - target) ** 2, axis=0)))

    noise_level = float(w.size)          # the misfit of pure noise is ~ n_ch * (n_fit - P) >> this
    prev = misfit(c, b)
    sweeps = 0
    for sweeps in range(1, ALS_MAX_SWEEPS + 1):
        for q in range(n_y):                                          # c given b
            rows = [np.sqrt(w[q, r]) * (tt @ _mult_blocks(b[:, r], cols, real, p)) for r in range(n_u)]
            rhs = [np.sqrt(w[q, r]) * target[:, q, r] for r in range(n_u)]
            u = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
            c[q] = _from_params(u, cols, real)
        for r in range(n_u):                                          # b given c
            rows = [np.sqrt(w[q, r]) * (tt @ _mult_blocks(c[q], cols, real, p)) for q in range(n_y)]
            rhs = [np.sqrt(w[q, r]) * target[:, q, r] for q in range(n_y)]
            u = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
            b[:, r] = _from_params(u, cols, real)
        c, b = _balance(c, b, real)
        now = misfit(c, b)
        if prev - now <= ALS_RTOL * max(noise_level, now):
            break
        prev = now
    return c, b, sweeps


def _balance(c: np.ndarray, b: np.ndarray, real: np.ndarray):
    """Split each c_i b_i with ||c_i|| = ||b_i|| and the largest |b_i| entry real positive."""
    c, b = c.copy(), b.copy()
    nc, nb = np.linalg.norm(c, axis=0), np.linalg.norm(b, axis=1)
    ok = (nc > 0) & (nb > 0)
    s = np.ones(b.shape[0])
    s[ok] = np.sqrt(nc[ok] / nb[ok])
    big = b[np.arange(b.shape[0]), np.argmax(np.abs(b), axis=1)]
    phase = np.where(np.abs(big) > 0, big / np.where(np.abs(big) > 0, np.abs(big), 1.0), 1.0)
    phase = np.where(real, np.sign(phase.real) + (phase.real == 0), phase)
    b *= (s / phase)[:, None]
    c *= (phase / s)[None, :]
    return c, b
