"""Eigensystem Realization Algorithm: Markov parameters -> identified state-space model.

Step 1 of the seed paper (Sec. II, Eq. 1): a minimum-order discrete realization of
the measured pulse responses, converted to continuous time, with the per-mode
accuracy indicators of Juang (1994) and Pappa et al. (1993).

With block Hankel matrices (alpha block rows, beta block columns, Y_k = markov[k])

    H(k-1)[i, j] = Y_{k+i+j},    i < alpha,  j < beta,

and the truncated SVD H(0) ~ R_n S_n Q_n^T, the balanced realization of order n is
(Juang 1994, eqs. 5.34-5.35)

    A = S^-1/2 R^T H(1) Q S^-1/2,   B = S^1/2 Q^T E_r,   C = E_p^T R S^1/2,   D = Y_0.

The dominant singular triplets are not computed by a dense SVD of H(0): H(0) is
(alpha p) x (beta r) with a rank of about 70, so we eigendecompose the Gram matrix
of its *smaller* side (H H^T, or H^T H through the dual data Y_k^T) and then make one
pass back through H(0) to undo the squared condition number of the Gram matrix
(``_factor_gram``). H(1) is multiplied only by that thin basis, never factored.
Measured with ``benchmarks/bench_era.py`` (5 % noise, order 70, this 2-core machine):
at the default 1200 x 6000 Hankel matrix ``method="gram"`` takes 0.5 s against 13 s for
python-control's ``eigensys_realization`` (dense SVD), with the same frequencies to
1e-14 (21x with one BLAS thread, 26-36x with two); on small Hankel matrices (864 x 432,
1200 x 1200), where a dense SVD is cheap, the gain is only 2-2.6x with one BLAS thread
and load-dependent (0.5-1.8x) with two, the Gram eigendecomposition then dominating. ``method="krylov"`` replaces the Gram
eigendecomposition by a randomized block Krylov range finder: faster again, with
frequency differences of ~1e-6 (relative) in the modes near the noise floor.

Continuous time (ZOH pulse convention of ``moms.discretize``):

    lambda_i = ln(z_i) / dt,   B_c = (A_d - I)^-1 A_c B_d,   C_c = C,   D_c = D

(in modal coordinates B_c is row-scaled by lambda_i / (z_i - 1)), which makes the
continuous model's DC gain equal to the discrete one, C (I - A_d)^-1 B_d.

References
----------
J.-N. Juang and R. S. Pappa, "An eigensystem realization algorithm for modal
parameter identification and model reduction", J. Guidance 8(5):620-627, 1985.
J.-N. Juang, *Applied System Identification*, Prentice Hall, 1994, ch. 5
(eq. 5.50: modal singular value).
R. S. Pappa, K. B. Elliott and A. Schenk, "A consistent-mode indicator for the
eigensystem realization algorithm", NASA TM-107607, 1992 (EMAC, MPC).
N. Halko, P.-G. Martinsson and J. A. Tropp, "Finding structure with randomness",
SIAM Review 53(2):217-288, 2011; C. Musco and C. Musco, "Randomized block Krylov
methods for stronger and faster approximate SVD", NeurIPS 2015 (``method="krylov"``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.lib.stride_tricks import sliding_window_view

from moms.discretize import checked_markov
from moms.types import StateSpace

#: Default Hankel size in block rows x block columns (0.2 s x 2 s at 1 kHz). Measured on
#: the 36-DOF truss, 10 s at 1 kHz, 5 % noise, order 70, 4 noise seeds: (200, 2000) found
#: 35 of 36 modes in every seed within 0.042 % in frequency; (144, 144) and (100, 3000)
#: lost up to 3 modes, and beta >= 5000 (mostly noise after the upper modes have decayed)
#: lost modes 32 and 36.
DEFAULT_BLOCK_ROWS = 200
DEFAULT_BLOCK_COLS = 2000
#: Singular values kept beyond the requested order (for singular-value plots), count.
SV_EXTRA = 20
#: Singular values below this fraction of the largest are numerically zero (the SVD of
#: a 1200 x 6000 Hankel matrix has absolute errors of about dim * eps * sigma_1 = 1e-12 sigma_1).
RANK_RTOL = 1e-11
#: Block-Krylov range finder: extra columns per block and number of blocks. Depth 3 / 4 / 5
#: gave frequency differences of 1e-5 / 2e-6 / 6e-8 from the exact SVD at 5 % noise
#: (default Hankel size) in 0.31 / 0.37 / 0.43 s, against 0.5 s for ``"gram"``.
KRYLOV_OVERSAMPLE = 10
KRYLOV_DEPTH = 4
#: Seed of the Generator used by ``method="krylov"`` when no ``rng`` is passed.
KRYLOV_SEED = 20_240_601
#: EMAC compares the first block with the one at min(alpha-1, decay) steps, where the
#: mode has decayed to this fraction (Pappa et al.; pyyeti uses 0.1 too).
EMAC_DECAY_FRACTION = 0.1
#: EMAC phase weight reaches zero at this phase error, rad (Pappa et al. 1993).
EMAC_PHASE_LIMIT_RAD = np.pi / 4
#: Stabilization-diagram criteria (classical: 1 % frequency, 5 % damping, MAC 0.98).
STAB_FREQ_RTOL = 0.01
STAB_ZETA_RTOL = 0.05
STAB_MAC_MIN = 0.98

#: ``signal_order``: singular values above this multiple of the noise floor are signal (see
#: ``benchmarks/study_identification.py``).
NOISE_FLOOR_FACTOR = 2.0
#: ``auto_order``: over-specification of the order beyond the signal rank.
ORDER_MARGIN = 1.2

METHODS = ("gram", "krylov", "dense")


@dataclass(frozen=True, eq=False)
class HankelFactorization:
    """Truncated SVD of H(0) and the projection of H(1), enough for every order <= ``max_order``.

    H(0) ~ R S Q^T with R = ``left``, S = diag(``hankel_sv``), Q^T = ``right_t``, and
    ``shifted`` = R^T H(1) Q, so that the order-n balanced ERA matrix is
    A_n = S_n^-1/2 shifted[:n, :n] S_n^-1/2 (Juang 1994 eq. 5.34).

    Attributes
    ----------
    hankel_sv : (k,) leading singular values of H(0), descending (units of markov).
    left : (alpha n_y, k) left singular vectors R.
    right_t : (k, beta n_u) right singular vectors Q^T.
    shifted : (k, k) R^T H(1) Q.
    d : (n_y, n_u) direct term Y_0.
    dt_s : sample period, s.
    n_block_rows, n_block_cols : alpha and beta.
    numerical_rank : number of singular values resolved by ``method``; the largest
        admissible realization order.
    method : decomposition used, one of ``METHODS``.
    """

    hankel_sv: np.ndarray
    left: np.ndarray
    right_t: np.ndarray
    shifted: np.ndarray
    d: np.ndarray
    dt_s: float
    n_block_rows: int
    n_block_cols: int
    numerical_rank: int
    method: str


@dataclass(frozen=True, eq=False)
class ModeTable:
    """Identified modes (one row per complex-conjugate pair), ascending frequency.

    Attributes
    ----------
    lambda_c : (N,) complex continuous eigenvalues (Im > 0), rad/s.
    z : (N,) complex discrete eigenvalues, exp(lambda_c dt).
    omega_rad_s : (N,) natural frequency |lambda_c|, rad/s.
    freq_hz : (N,) natural frequency, Hz.
    zeta : (N,) damping ratio -Re(lambda_c)/|lambda_c|.
    b_modal : (N, n_u) complex rows of the continuous modal input matrix Psi^-1 B_c.
    c_modal : (n_y, N) complex columns of the modal output matrix C Psi (mode shapes
        at the sensors); b_modal[i] and c_modal[:, i] are scaled together, their
        outer product is the residue of mode i.
    msv : (N,) modal singular value (Juang 1994 eq. 5.50), normalized to max 1.
    emac : (N,) extended modal amplitude coherence, 0..1 (Pappa et al. 1993).
    mpc : (N,) modal phase collinearity of ``c_modal[:, i]``, 0..1.
    """

    lambda_c: np.ndarray
    z: np.ndarray
    omega_rad_s: np.ndarray
    freq_hz: np.ndarray
    zeta: np.ndarray
    b_modal: np.ndarray
    c_modal: np.ndarray
    msv: np.ndarray
    emac: np.ndarray
    mpc: np.ndarray

    @property
    def n_modes(self) -> int:
        """Number of identified modes N (complex-conjugate pairs)."""
        return self.lambda_c.shape[0]


@dataclass(frozen=True, eq=False)
class RejectedPole:
    """An identified pole kept out of the modal model, with the reason.

    Attributes
    ----------
    z : complex discrete eigenvalue (the Im >= 0 member of a pair).
    lambda_c : complex continuous eigenvalue ln(z)/dt, rad/s.
    reason : why it was rejected (unstable, or real i.e. non-oscillatory).
    """

    z: complex
    lambda_c: complex
    reason: str


@dataclass(frozen=True, eq=False)
class Realization:
    """ERA result of one order.

    Attributes
    ----------
    discrete : balanced ERA model of order ``order`` (all identified poles), ``dt_s`` set.
    continuous : real block-diagonal modal model of the accepted modes only, 2 N states;
        block i is [[Re l, Im l], [-Im l, Re l]] with l = ``modes.lambda_c[i]``; inputs
        in N, outputs in the units of the Markov data.
    modes : the N accepted (stable, oscillatory) modes.
    rejected : poles left out of ``continuous`` and ``modes``.
    hankel_sv : (k,) leading singular values of H(0).
    order : requested order n (states of ``discrete``).
    n_block_rows, n_block_cols : Hankel size alpha x beta.
    """

    discrete: StateSpace
    continuous: StateSpace
    modes: ModeTable
    rejected: tuple[RejectedPole, ...]
    hankel_sv: np.ndarray
    order: int
    n_block_rows: int
    n_block_cols: int


@dataclass(frozen=True, eq=False)
class StabilizationDiagram:
    """Poles of ERA models of increasing order, flagged against the previous order.

    One entry per (order, mode); a mode is compared with the closest-frequency mode of
    the previous order in ``orders`` (the first order has nothing to compare with).

    Attributes
    ----------
    orders : (n_orders,) model orders, ascending.
    order : (P,) order of each pole entry.
    freq_hz : (P,) natural frequency, Hz.
    zeta : (P,) damping ratio.
    freq_stable : (P,) bool, |df|/f < ``freq_rtol``.
    damping_stable : (P,) bool, |dzeta|/zeta < ``zeta_rtol``.
    shape_stable : (P,) bool, MAC of the mode shapes at the sensors > ``mac_min``.
    stable : (P,) bool, all three.
    """

    orders: np.ndarray
    order: np.ndarray
    freq_hz: np.ndarray
    zeta: np.ndarray
    freq_stable: np.ndarray
    damping_stable: np.ndarray
    shape_stable: np.ndarray
    stable: np.ndarray


def block_hankel(markov: np.ndarray, n_block_rows: int, n_block_cols: int, *,
                 start: int = 1) -> np.ndarray:
    """Block Hankel matrix H[i, j] = markov[start + i + j] (Juang 1994 eq. 5.24).

    Parameters
    ----------
    markov : (n_t, n_y, n_u) Markov parameters.
    n_block_rows, n_block_cols : alpha, beta.
    start : index of the top-left block (1 for H(0), 2 for H(1)).

    Returns
    -------
    (alpha n_y, beta n_u) array.
    """
    n_t, p, r = markov.shape
    if start + n_block_rows + n_block_cols - 1 > n_t:
        raise ValueError(f"block_hankel: start {start} + {n_block_rows} rows + {n_block_cols} columns "
                         f"needs {start + n_block_rows + n_block_cols - 1} samples; markov has n_t = {n_t}")
    win = sliding_window_view(markov[start:start + n_block_rows + n_block_cols - 1], n_block_cols, axis=0)
    return win.transpose(0, 1, 3, 2).reshape(n_block_rows * p, n_block_cols * r)


def _hankel_shape(n_t: int, p: int, r: int, max_order: int, n_block_rows: int | None,
                  n_block_cols: int | None) -> tuple[int, int]:
    avail = n_t - 1  # H(1) reaches markov[alpha + beta]
    if n_block_rows is None and n_block_cols is None:
        scale = min(1.0, avail / (DEFAULT_BLOCK_ROWS + DEFAULT_BLOCK_COLS))
        alpha, beta = int(DEFAULT_BLOCK_ROWS * scale), int(DEFAULT_BLOCK_COLS * scale)
    elif n_block_rows is None:
        beta = int(n_block_cols)
        alpha = min(DEFAULT_BLOCK_ROWS, avail - beta)
    elif n_block_cols is None:
        alpha = int(n_block_rows)
        beta = min(DEFAULT_BLOCK_COLS, avail - alpha)
    else:
        alpha, beta = int(n_block_rows), int(n_block_cols)
    if alpha < 1 or beta < 1 or alpha + beta > avail:
        raise ValueError(f"Hankel size {alpha} x {beta} blocks: need alpha >= 1, beta >= 1 and "
                         f"alpha + beta <= n_t - 1 = {avail}")
    if alpha * p < max_order or beta * r < max_order:
        raise ValueError(f"order {max_order} exceeds the Hankel rank bound min(alpha n_y, beta n_u) = "
                         f"min({alpha * p}, {beta * r}); use more block rows/columns or a lower order")
    return alpha, beta


def hankel_size(markov_shape, *, n_block_rows: int | None = None, n_block_cols: int | None = None) -> tuple[int, int]:
    """Hankel size (alpha, beta) in blocks that ``factor_hankel`` uses for data of a given shape.

    Parameters
    ----------
    markov_shape : (n_t, n_y, n_u) shape of the Markov parameters.
    n_block_rows, n_block_cols : as in ``factor_hankel`` (None: the scaled defaults).

    Returns
    -------
    (alpha, beta); the Hankel rank bound is min(alpha n_y, beta n_u).
    """
    n_t, p, r = markov_shape
    return _hankel_shape(int(n_t), int(p), int(r), 1, n_block_rows, n_block_cols)


def _top_eigh(gram: np.ndarray, k: int, method: str, rng: np.random.Generator | None) -> np.ndarray:
    """Eigenvectors of the k largest eigenvalues of a symmetric PSD matrix, descending."""
    m = gram.shape[0]
    # a Krylov basis as wide as the matrix saves nothing: use the full eigensolver then
    if method == "krylov" and KRYLOV_DEPTH * min(k + KRYLOV_OVERSAMPLE, m) < m:
        rng = np.random.default_rng(KRYLOV_SEED) if rng is None else rng
        q = rng.standard_normal((m, k + KRYLOV_OVERSAMPLE))
        blocks = []
        for _ in range(KRYLOV_DEPTH):  # span{G X, G^2 X, ..., G^q X}
            q = np.linalg.svd(gram @ q, full_matrices=False)[0]
            blocks.append(q)
        basis = np.linalg.svd(np.hstack(blocks), full_matrices=False)[0]
        t = basis.T @ (gram @ basis)
        _, w = np.linalg.eigh(0.5 * (t + t.T))  # Rayleigh-Ritz
        return basis @ w[:, ::-1][:, :k]
    _, vec = scipy.linalg.eigh(gram, driver="evd")
    return vec[:, ::-1][:, :k]


def _factor_gram(markov: np.ndarray, alpha: int, beta: int, k: int, method: str,
                 rng: np.random.Generator | None):
    """Leading k singular triplets of H(0) via its row Gram matrix (alpha p <= beta r).

    The eigenvectors U0 of H(0) H(0)^T span the dominant left subspace but carry the
    squared condition number; one pass back through H(0) (Q_v = orth(H(0)^T U0), SVD of
    H(0) Q_v) restores SVD accuracy: singular values and vectors then have errors of
    eps sigma_1 / sigma_i as in a dense SVD. H(1) Q_v comes from the same product.
    Returns (R, sigma, Q^T, R^T H(1) Q).
    """
    p = markov.shape[1]
    hh = block_hankel(markov, alpha + 1, beta, start=1)   # rows of H(0) and, shifted by p, of H(1)
    h0 = hh[:alpha * p]
    u0 = _top_eigh(h0 @ h0.T, k, method, rng)
    qv = np.linalg.svd(h0.T @ u0, full_matrices=False)[0]   # orthonormal basis (LAPACK's tall QR is slower here)
    z = hh @ qv
    u, s, wt = np.linalg.svd(z[:alpha * p], full_matrices=False)   # H(0) Q_v = U S W^T
    return u, s, wt @ qv.T, u.T @ z[p:] @ wt.T                        # Q = Q_v W


def factor_hankel(markov: np.ndarray, dt_s: float, *, max_order: int, n_block_rows: int | None = None,
                  n_block_cols: int | None = None, method: str = "gram",
                  rng: np.random.Generator | None = None) -> HankelFactorization:
    """Dominant singular triplets of H(0) and R^T H(1) Q, computed once for all orders <= max_order.

    Parameters
    ----------
    markov : (n_t, n_y, n_u) Markov parameters, Y_0 = D, Y_k = C A^(k-1) B (unit-sample
        ZOH pulse, outputs per N per sample).
    dt_s : sample period, s, > 0.
    max_order : largest realization order that will be requested, >= 1.
    n_block_rows, n_block_cols : alpha, beta; default ``DEFAULT_BLOCK_ROWS`` x
        ``DEFAULT_BLOCK_COLS``, scaled down to fit the record.
    method : ``"gram"`` (eigendecomposition of the smaller Gram matrix; deterministic),
        ``"krylov"`` (randomized block Krylov on the same Gram matrix; faster for large
        Hankel matrices), or ``"dense"`` (economy SVD of H(0) and explicit H(1); the
        reference).
    rng : Generator for ``method="krylov"``; default ``default_rng(KRYLOV_SEED)``.

    Returns
    -------
    ``HankelFactorization`` with k = min(max_order + ``SV_EXTRA``, min(alpha n_y, beta n_u)).
    """
    markov = checked_markov(markov, dt_s)
    if method not in METHODS:
        raise ValueError(f"method = {method!r}: must be one of {METHODS}")
    if not isinstance(max_order, (int, np.integer)) or max_order < 1:
        raise ValueError(f"max_order = {max_order!r}: must be an integer >= 1")
    n_t, p, r = markov.shape
    alpha, beta = _hankel_shape(n_t, p, r, int(max_order), n_block_rows, n_block_cols)
    k = min(int(max_order) + SV_EXTRA, alpha * p, beta * r)

    if method == "dense":
        h0 = block_hankel(markov, alpha, beta, start=1)
        u, s, vt = np.linalg.svd(h0, full_matrices=False)
        u, s, vt = u[:, :k], s[:k], vt[:k]
        shifted = u.T @ block_hankel(markov, alpha, beta, start=2) @ vt.T
    elif alpha * p <= beta * r:
        u, s, vt, shifted = _factor_gram(markov, alpha, beta, k, method, rng)
    else:
        # H of the dual data Y_k^T is H^T: factor the dual and swap the factors back
        u_dual, s, vt_dual, shifted_dual = _factor_gram(markov.transpose(0, 2, 1), beta, alpha, k,
                                                        method, rng)
        u, vt, shifted = vt_dual.T, u_dual.T, shifted_dual.T
    rank = int(np.sum(s > RANK_RTOL * s[0]))
    return HankelFactorization(hankel_sv=s, left=u, right_t=vt, shifted=shifted, d=markov[0].copy(),
                               dt_s=float(dt_s), n_block_rows=alpha, n_block_cols=beta,
                               numerical_rank=min(rank, k), method=method)


def _mpc(c: np.ndarray) -> np.ndarray:
    """Modal phase collinearity of each column of c (n_y, N) (Pappa et al. 1993)."""
    re, im = c.real, c.imag
    sxx = np.sum(re * re, axis=0)
    syy = np.sum(im * im, axis=0)
    sxy = np.sum(re * im, axis=0)
    root = np.sqrt(((sxx - syy) / 2) ** 2 + sxy**2)
    l1 = (sxx + syy) / 2 + root
    l2 = (sxx + syy) / 2 - root
    return ((l1 - l2) / (l1 + l2)) ** 2


def _emac_part(first: np.ndarray, last: np.ndarray, z: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Per-channel EMAC: first/last (N, m) complex, predicted last = first z^steps."""
    pred = first * (z ** steps)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.abs(last) / np.abs(pred)
        r = np.minimum(ratio, 1.0 / ratio)
        w = np.clip(1.0 - np.abs(np.angle(last / pred)) / EMAC_PHASE_LIMIT_RAD, 0.0, None)
    return np.nan_to_num(r * w)


def realize(fac: HankelFactorization, order: int) -> Realization:
    """Balanced ERA realization of one order from a factorization, with its modal table.

    Parameters
    ----------
    fac : from ``factor_hankel``.
    order : state dimension n, 1 <= n <= ``fac.numerical_rank``.

    Returns
    -------
    ``Realization``; unstable (|z| >= 1) and real (non-oscillatory) poles are listed in
    ``rejected`` and left out of ``modes`` and ``continuous``.
    """
    if not isinstance(order, (int, np.integer)) or not 1 <= order <= fac.numerical_rank:
        raise ValueError(f"order = {order!r}: must be an integer in [1, {fac.numerical_rank}] (numerical "
                         f"rank of H(0) resolved by method {fac.method!r} among the {fac.hankel_sv.size} "
                         f"singular values factored; raise max_order or use method='dense')")
    n = int(order)
    p, r = fac.d.shape
    dt = fac.dt_s
    alpha, beta = fac.n_block_rows, fac.n_block_cols
    sq = np.sqrt(fac.hankel_sv[:n])
    a = fac.shifted[:n, :n] / sq[:, None] / sq[None, :]          # Juang eq. 5.34
    b = sq[:, None] * fac.right_t[:n, :r]
    c = fac.left[:p, :n] * sq[None, :]
    discrete = StateSpace(a=a, b=b, c=c, d=fac.d.copy(), dt_s=dt)

    z_all, psi = np.linalg.eig(a)
    rejected = []
    keep = []
    with np.errstate(divide="ignore", invalid="ignore"):
        lam_all = np.log(z_all) / dt                               # principal branch
    for i, zi in enumerate(z_all):
        if zi.imag < 0:
            continue
        lam = complex(lam_all[i])
        if abs(zi) >= 1.0:
            zeta = -lam.real / abs(lam) if abs(lam) > 0 else float("nan")
            rejected.append(RejectedPole(z=complex(zi), lambda_c=lam,
                                         reason=f"unstable: |z| = {abs(zi):.6g} >= 1 (zeta = {zeta:.3g})"))
        elif zi.imag == 0:
            rejected.append(RejectedPole(z=complex(zi), lambda_c=lam,
                                         reason=f"non-oscillatory: real discrete eigenvalue z = {zi.real:.6g} "
                                                f"(no complex-conjugate pair)"))
        else:
            keep.append(i)
    keep = np.array(keep, dtype=int)
    z = z_all[keep]
    lam_c = np.log(z) / dt
    order_f = np.argsort(np.abs(lam_c), kind="stable")
    keep, z, lam_c = keep[order_f], z[order_f], lam_c[order_f]

    psi_inv = np.linalg.inv(psi)[keep]                            # rows of Psi^-1 for kept modes
    psi_k = psi[:, keep]
    b_d = psi_inv @ b                                             # (N, r) discrete modal B
    c_m = c @ psi_k                                               # (p, N)
    b_c = (lam_c / (z - 1.0))[:, None] * b_d                      # B_c = (A_d - I)^-1 A_c B_d

    # Juang eq. 5.50: MSV_i = sqrt(|c_i| (1 + |z| + ... + |z|^(beta-1)) |b_i|)
    absz = np.abs(z)
    log_absz = np.log(absz)
    geo = np.expm1(beta * log_absz) / np.expm1(log_absz)          # sum_{k<beta} |z|^k, |z| < 1
    msv = np.sqrt(np.linalg.norm(c_m, axis=0) * geo * np.linalg.norm(b_d, axis=1))
    msv = msv / msv.max() if msv.size else msv

    # EMAC: observability block row / controllability block column at T steps vs z^T
    decay = np.floor(np.minimum(np.log(EMAC_DECAY_FRACTION) / log_absz, alpha + beta)).astype(int)
    t_out = np.clip(decay, 2, alpha - 1) if alpha > 2 else np.full(z.size, alpha - 1)
    t_in = np.clip(decay, 2, beta - 1) if beta > 2 else np.full(z.size, beta - 1)
    obs = fac.left[:, :n] * sq[None, :]                            # P_alpha = R S^1/2
    ctr = sq[:, None] * fac.right_t[:n]                            # Q_beta = S^1/2 Q^T
    out_last = np.einsum("ikn,ni->ik", obs.reshape(alpha, p, n)[t_out], psi_k)   # (N, p): C A^T psi_i
    in_last = np.einsum("in,nir->ir", psi_inv, ctr.reshape(n, beta, r)[:, t_in, :])  # (N, r): psi^-1_i A^T B
    emac_out = _emac_part(c_m.T, out_last, z, t_out)
    emac_in = _emac_part(b_d, in_last, z, t_in)
    c2 = np.abs(c_m.T) ** 2
    b2 = np.abs(b_d) ** 2
    emac = (np.sum(emac_out * c2, axis=1) / np.sum(c2, axis=1)
            * np.sum(emac_in * b2, axis=1) / np.sum(b2, axis=1))

    omega = np.abs(lam_c)
    modes = ModeTable(lambda_c=lam_c, z=z, omega_rad_s=omega, freq_hz=omega / (2 * np.pi),
                      zeta=-lam_c.real / omega, b_modal=b_c, c_modal=c_m, msv=msv, emac=emac,
                      mpc=_mpc(c_m))
    continuous = _real_modal_model(lam_c, b_c, c_m, fac.d)        # seed Eq. (1)
    return Realization(discrete=discrete, continuous=continuous, modes=modes, rejected=tuple(rejected),
                       hankel_sv=fac.hankel_sv.copy(), order=n, n_block_rows=alpha, n_block_cols=beta)


def _real_modal_model(lam: np.ndarray, b_m: np.ndarray, c_m: np.ndarray, d: np.ndarray) -> StateSpace:
    """Real 2x2-block model of complex modes (lam_i, b_i, c_i) and their conjugates.

    With x = Psi q + conj(Psi q) in the real basis [Re psi, Im psi]: A block
    [[Re lam, Im lam], [-Im lam, Re lam]], B rows [2 Re b; -2 Im b], C columns [Re c, Im c].
    """
    nm = lam.size
    a = np.zeros((2 * nm, 2 * nm))
    b = np.empty((2 * nm, b_m.shape[1]))
    c = np.empty((c_m.shape[0], 2 * nm))
    i = 2 * np.arange(nm)
    a[i, i] = a[i + 1, i + 1] = lam.real
    a[i, i + 1] = lam.imag
    a[i + 1, i] = -lam.imag
    b[i], b[i + 1] = 2 * b_m.real, -2 * b_m.imag
    c[:, i], c[:, i + 1] = c_m.real, c_m.imag
    return StateSpace(a=a, b=b, c=c, d=d.copy())


def continuous_subset(realization: Realization, index) -> StateSpace:
    """Real modal model (as ``Realization.continuous``) of a subset of the realization's modes.

    Parameters
    ----------
    realization : an ERA realization.
    index : sequence of int, 0-based rows of ``realization.modes`` to keep, ascending.

    Returns
    -------
    continuous ``StateSpace`` with 2 len(index) states, the same inputs, outputs and D;
    for all modes it equals ``realization.continuous``.
    """
    idx = np.asarray(index, dtype=int).reshape(-1)
    m = realization.modes
    if idx.size and (idx.min() < 0 or idx.max() >= m.n_modes or np.any(np.diff(idx) <= 0)):
        raise ValueError(f"index {idx.tolist()}: must be ascending, distinct, in [0, {m.n_modes - 1}]")
    return _real_modal_model(m.lambda_c[idx], m.b_modal[idx], m.c_modal[:, idx], realization.continuous.d)


def signal_order(hankel_sv: np.ndarray, *, floor_factor: float = NOISE_FLOOR_FACTOR) -> int:
    """Number of Hankel singular values above the noise floor (the signal rank of H(0)).

    Measurement noise adds a bulk of slowly decreasing singular values (white noise:
    the Marchenko-Pastur spread of a random matrix) under the rapidly decaying ones of
    the modes. The floor is the median of the lower half of ``hankel_sv`` (all noise if
    the signal rank is below half of the values given); values above ``floor_factor``
    times it count as signal.

    Parameters
    ----------
    hankel_sv : (k,) leading singular values of H(0), descending (``HankelFactorization.hankel_sv``),
        k at least twice the expected signal rank.
    floor_factor : threshold over the floor, > 1.

    Returns
    -------
    Signal rank n_s, 0 <= n_s <= k; ``n_s > k / 2`` means k was too small to see the floor.
    """
    s = np.asarray(hankel_sv, dtype=float)
    if s.ndim != 1 or s.size < 4:
        raise ValueError(f"hankel_sv must be a 1-D array of >= 4 values; got shape {s.shape}")
    floor = np.median(s[s.size // 2:])
    return int(np.sum(s > floor_factor * floor))


def auto_order(hankel_sv: np.ndarray, *, floor_factor: float = NOISE_FLOOR_FACTOR,
               margin: float = ORDER_MARGIN) -> int:
    """Over-specified ERA order from the Hankel singular values: ``margin`` x the signal rank, even.

    Over-specifying the order and letting a consistent-mode criterion remove the
    computational modes is the standard ERA practice (Juang 1994 Sec. 5.6; Pappa et
    al. 1993): a weakly excited mode just above the floor is then still fitted.

    Parameters
    ----------
    hankel_sv : see ``signal_order``.
    floor_factor : see ``signal_order``.
    margin : order / signal rank, >= 1.

    Returns
    -------
    Even order >= 2.
    """
    n_s = signal_order(hankel_sv, floor_factor=floor_factor)
    return max(2, 2 * int(np.ceil(margin * n_s / 2)))


def era(markov: np.ndarray, dt_s: float, *, order: int, n_block_rows: int | None = None,
        n_block_cols: int | None = None, method: str = "gram",
        rng: np.random.Generator | None = None) -> Realization:
    """ERA of one order (seed Step 1): Markov parameters -> ``Realization``.

    Parameters
    ----------
    markov : (n_t, n_y, n_u) Markov parameters (Y_0 = D; unit-sample ZOH pulse), outputs
        per N per sample.
    dt_s : sample period, s.
    order : state dimension n (2 per mode).
    n_block_rows, n_block_cols, method, rng : see ``factor_hankel``.

    Returns
    -------
    ``Realization``.
    """
    if not isinstance(order, (int, np.integer)) or order < 1:
        raise ValueError(f"order = {order!r}: must be an integer >= 1")
    fac = factor_hankel(markov, dt_s, max_order=order, n_block_rows=n_block_rows,
                        n_block_cols=n_block_cols, method=method, rng=rng)
    return realize(fac, order)


def era_orders(markov: np.ndarray, dt_s: float, *, orders, n_block_rows: int | None = None,
               n_block_cols: int | None = None, method: str = "gram",
               rng: np.random.Generator | None = None) -> tuple[Realization, ...]:
    """ERA for several orders from one factorization (model-order study, seed Fig. 3).

    Parameters
    ----------
    markov, dt_s, n_block_rows, n_block_cols, method, rng : see ``factor_hankel``.
    orders : iterable of ints >= 1; the Hankel size is fixed by the largest.

    Returns
    -------
    Tuple of ``Realization``, in the order of ``orders``.
    """
    orders = [int(o) for o in orders]
    if not orders:
        raise ValueError("orders is empty: give at least one model order")
    fac = factor_hankel(markov, dt_s, max_order=max(orders), n_block_rows=n_block_rows,
                        n_block_cols=n_block_cols, method=method, rng=rng)
    return tuple(realize(fac, o) for o in orders)


def stabilization_diagram(realizations, *, freq_rtol: float = STAB_FREQ_RTOL,
                          zeta_rtol: float = STAB_ZETA_RTOL,
                          mac_min: float = STAB_MAC_MIN) -> StabilizationDiagram:
    """Stabilization diagram of ERA models of increasing order.

    Parameters
    ----------
    realizations : sequence of ``Realization`` (e.g. from ``era_orders``), sorted by order.
    freq_rtol : relative frequency change below which a pole is frequency-stable.
    zeta_rtol : relative damping change below which it is damping-stable.
    mac_min : MAC (|c1^H c2|^2 / (|c1|^2 |c2|^2), sensor mode shapes) above which it is
        shape-stable.

    Returns
    -------
    ``StabilizationDiagram``.
    """
    reals = list(realizations)
    ords = np.array([rz.order for rz in reals], dtype=int)
    if ords.size == 0 or np.any(np.diff(ords) <= 0):
        raise ValueError(f"realizations must be non-empty with strictly increasing orders; got {ords.tolist()}")
    cols = {k: [] for k in ("order", "freq_hz", "zeta", "fs", "ds", "ss")}
    prev = None
    for rz in reals:
        m = rz.modes
        nm = m.n_modes
        fs = np.zeros(nm, bool)
        ds = np.zeros(nm, bool)
        ss = np.zeros(nm, bool)
        if prev is not None and prev.n_modes and nm:
            j = np.argmin(np.abs(m.freq_hz[:, None] - prev.freq_hz[None, :]), axis=1)
            fs = np.abs(m.freq_hz - prev.freq_hz[j]) < freq_rtol * m.freq_hz
            ds = np.abs(m.zeta - prev.zeta[j]) < zeta_rtol * np.abs(m.zeta)
            c1, c2 = m.c_modal, prev.c_modal[:, j]
            mac = np.abs(np.sum(c1.conj() * c2, axis=0)) ** 2 / (
                np.sum(np.abs(c1) ** 2, axis=0) * np.sum(np.abs(c2) ** 2, axis=0))
            ss = mac > mac_min
        cols["order"].append(np.full(nm, rz.order))
        cols["freq_hz"].append(m.freq_hz)
        cols["zeta"].append(m.zeta)
        cols["fs"].append(fs)
        cols["ds"].append(ds)
        cols["ss"].append(ss)
        prev = m
    cat = {k: np.concatenate(v) for k, v in cols.items()}
    return StabilizationDiagram(orders=ords, order=cat["order"], freq_hz=cat["freq_hz"], zeta=cat["zeta"],
                                freq_stable=cat["fs"], damping_stable=cat["ds"], shape_stable=cat["ss"],
                                stable=cat["fs"] & cat["ds"] & cat["ss"])
