"""Minimum-order mass and stiffness (MOMS) matrices from identified normal modes.

Given mass-normalized normal modes (omega, Xi, phi) identified at a set of
physical DOF q_m (here the actuator DOF, phi_m = ``NormalModes.phi_inputs``),
build the Craig-Bampton-like model of the seed paper, Sec. III.B:

    [Mbar  Mc] [q_m'']   [Dbar  . ] [q_m']   [Kbar  0      ] [q_m]   [I]
    [Mc^T  I ] [xi''  ] + [ .   . ] [xi'  ] + [0     Omega_xi] [xi ] = [0] u

with N = m + (N - m) generalized coordinates q_hat = [q_m; xi], which reproduces
the identified modes exactly and the identified static flexibility at q_m.

References
----------
The seed paper, Eqs. (13)-(20), and for rigid-body modes Eq. (15); Alvin,
Peterson & Park, "Method for determining minimum-order mass and stiffness
matrices from modal test data", AIAA J. 33(1), 1995.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from moms.types import NormalModes

#: Modes with omega below this are rigid-body modes (treated by Eq. 15), rad/s.
#: Same threshold as the truss generator's ``RIGID_OMEGA_RAD_S``.
RIGID_OMEGA_RAD_S = 1e-3
#: Largest accepted condition number of the interface flexibility phi_m Omega^-1 phi_m^T
#: (Eq. 13) and of the rigid-body matrix X of Eq. (15): beyond ~1/sqrt(eps) the inverse
#: has no correct digits left.
MAX_CONDITION = 1e10


@dataclass(frozen=True, eq=False)
class MomsModel:
    """Minimum-order mass, damping and stiffness model of Eqs. (13)-(20).

    Coordinates are q_hat = [q_m; xi]: the m retained physical DOF (the inputs'
    DOF), then the N - m residual (fixed-interface-like) coordinates, ordered by
    residual frequency ascending. The model is

        Mhat q_hat'' + Dhat q_hat' + Khat q_hat = B_hat u,   y = C_s q_hat'  (velocities)

    and q_hat = Phi_moms eta maps the identified modal coordinates eta.

    Attributes
    ----------
    omega_rad_s : (N,) identified natural frequencies, rad/s.
    n_rigid : number of rigid-body modes (omega < rigid threshold), handled by Eq. (15).
    Kbar : (m, m) reduced (Guyan-like) stiffness, N/m; Eq. (13) or (15).
    Mbar : (m, m) reduced mass, kg; Eq. (14) or (15).
    Dbar : (m, m) reduced damping, N s/m; Eq. (14) (constraint-mode projection of Xi).
    delta_omega : (N, N) dynamic residual matrix, rad^2/s^2; Eq. (16).
    delta_omega_eigenvalues : (N,) its eigenvalues, descending, rad^2/s^2; exactly the
        first N - m are kept (Eq. 17), the last m are the round-off null space.
    P_p : (N, N - m) orthonormal basis of the range of ``delta_omega``; Eq. (17).
    omega_xi_rad_s : (N - m,) residual frequencies, rad/s, ascending; Eq. (19).
    Mc : (m, N - m) mass coupling, kg^(1/2); Eq. (20).
    Khat, Mhat, Dhat : (N, N) MOMS stiffness, mass and damping in q_hat; Eq. (20).
        Khat and Mhat are assembled in the exact block form of Eq. (20).
    Phi_moms : (N, N) mode shapes in MOMS coordinates, q_hat = Phi_moms eta:
        Phi_moms^T Mhat Phi_moms = I, Phi_moms^T Khat Phi_moms = Omega.
    Psi_moms : (N, N) its inverse, eta = Psi_moms q_hat (= Phi_moms^T Mhat).
    B_hat : (N, m) force input matrix [I; 0] (seed Eq. 21).
    C_s : (n_y, N) all sensors in MOMS coordinates, y = C_s q_hat' (and the same matrix
        maps displacements): C_s = phi_s Phi_moms^T Mhat. Collocated rows are [I 0]
        when the identified collocated shapes equal phi_m.
    sensor_is_collocated : (n_y,) bool, True for the collocated sensor rows.
    structure_error : largest relative deviation of the directly transformed matrices
        (T^T Omega T, T^T T with T = Psi_moms) from the block form of Eq. (20):
        off-diagonal stiffness block, residual mass block vs I, and top-left blocks vs
        Kbar, Mbar. A round-off diagnostic, ~1e-12 for well-conditioned data.
    """

    omega_rad_s: np.ndarray
    n_rigid: int
    Kbar: np.ndarray
    Mbar: np.ndarray
    Dbar: np.ndarray
    delta_omega: np.ndarray
    delta_omega_eigenvalues: np.ndarray
    P_p: np.ndarray
    omega_xi_rad_s: np.ndarray
    Mc: np.ndarray
    Khat: np.ndarray
    Mhat: np.ndarray
    Dhat: np.ndarray
    Phi_moms: np.ndarray
    Psi_moms: np.ndarray
    B_hat: np.ndarray
    C_s: np.ndarray
    sensor_is_collocated: np.ndarray
    structure_error: float

    @property
    def n_retained(self) -> int:
        """m, number of retained physical DOF q_m (= number of inputs)."""
        return self.Kbar.shape[0]

    @property
    def n_residual(self) -> int:
        """N - m, number of residual coordinates xi."""
        return self.omega_xi_rad_s.shape[0]

    @property
    def Omega_xi(self) -> np.ndarray:
        """(N - m, N - m) diagonal residual eigenvalues, rad^2/s^2 (Eq. 19)."""
        return np.diag(self.omega_xi_rad_s**2)


def _sym(a: np.ndarray) -> np.ndarray:
    return 0.5 * (a + a.T)


def _checked_inverse(a: np.ndarray, what: str) -> np.ndarray:
    if a.size == 0:
        return a.copy()
    cond = np.linalg.cond(a)
    if not np.isfinite(cond) or cond > MAX_CONDITION:
        raise ValueError(
            f"{what} has condition number {cond:.3g}; must be <= {MAX_CONDITION:.0e}: "
            "the identified mode shapes at q_m (phi_m) must have full row rank "
            "(at least m well-separated modes seen at the m retained DOF)")
    return _sym(np.linalg.inv(a))


def constraint_coordinates(phi_m: np.ndarray, omega_rad_s: np.ndarray, *,
                           rigid_omega_rad_s: float = RIGID_OMEGA_RAD_S
                           ) -> tuple[np.ndarray, np.ndarray, int]:
    """Reduced stiffness and the constraint modes in modal coordinates.

    Without rigid-body modes (Eq. 13)

        Kbar  = (phi_m Omega^-1 phi_m^T)^-1,     Psi_c = Omega^-1 phi_m^T Kbar,

    so that phi_m Psi_c = I and Omega Psi_c = phi_m^T Kbar (Psi_c are the
    constraint modes of Eq. 6 written in modal coordinates, eta = Psi_c q_m).

    With n_r rigid-body modes phi_mr (omega < ``rigid_omega_rad_s``) and flexible
    modes phi_mf, Eq. (15) is used. The printed Eq. (15) writes phi_mf in both
    places; the consistent form, derived from the same two conditions
    phi_m Psi_c = I and Omega Psi_c = phi_m^T Kbar, is

        Kbar_f = (phi_mf Omega_f^-1 phi_mf^T)^-1,   X = phi_mr^T Kbar_f phi_mr,
        Kbar   = Kbar_f - Kbar_f phi_mr X^-1 phi_mr^T Kbar_f            (Kbar phi_mr = 0)
        Psi_c  = [X^-1 phi_mr^T Kbar_f ;  Omega_f^-1 phi_mf^T Kbar]      (rigid; flexible rows)

    and Mbar = Psi_c^T Psi_c is the Eq. (15) mass
    Kbar phi_mf Omega_f^-2 phi_mf^T Kbar + Kbar_f phi_mr X^-2 phi_mr^T Kbar_f
    (phi_mr^T Mbar phi_mr = I). With m = n_r, Kbar is identically zero.

    The subtraction in Eq. (15) cancels badly when Kbar_f is much larger than Kbar,
    so the same matrices are computed from the identity (G SPD, V an orthonormal
    basis of null(phi_mr^T), G_f = Kbar_f^-1 the flexible flexibility)

        G^-1 - G^-1 F (F^T G^-1 F)^-1 F^T G^-1 = V (V^T G V)^-1 V^T,   F = phi_mr,

    i.e. Kbar = V (V^T G_f V)^-1 V^T, and the rigid rows of Psi_c as the exact
    solution Z of phi_mr Z = I - G_f Kbar. This needs only m - n_r flexible modes
    (guaranteed by N >= m), never forms Kbar_f, and reduces to Eq. (13) when n_r = 0 (V = I).

    Parameters
    ----------
    phi_m : (m, N) mass-normalized mode shapes at q_m, 1/sqrt(kg).
    omega_rad_s : (N,) natural frequencies, rad/s, >= 0.
    rigid_omega_rad_s : threshold below which a mode is rigid, rad/s, >= 0.

    Returns
    -------
    Kbar : (m, m), N/m.
    Psi_c : (N, m), modal coordinates of unit q_m displacements (sqrt(kg) per m).
    n_rigid : number of rigid-body modes found.
    """
    omega = np.asarray(omega_rad_s, dtype=float)
    rigid = omega < rigid_omega_rad_s
    n_rigid = int(rigid.sum())
    m = phi_m.shape[0]
    if n_rigid > m:
        raise ValueError(f"{n_rigid} rigid-body modes (omega < {rigid_omega_rad_s} rad/s) but only "
                         f"m = {m} retained DOF: q_m must restrain every rigid-body motion (need n_rigid <= m)")
    flex = ~rigid
    phi_f = phi_m[:, flex]
    inv_lam_f = 1.0 / omega[flex] ** 2
    g_f = _sym((phi_f * inv_lam_f) @ phi_f.T)  # flexible flexibility G_f = Kbar_f^-1 (Eq. 13)
    psi_c = np.zeros((omega.size, m))
    if n_rigid == 0:
        kbar = _checked_inverse(g_f, "flexibility phi_m Omega^-1 phi_m^T (Eq. 13)")  # Eq. (13)
    else:
        phi_r = phi_m[:, rigid]
        q, r = np.linalg.qr(phi_r, mode="complete")
        if np.linalg.cond(r[:n_rigid]) > MAX_CONDITION:
            raise ValueError(f"rigid-body shapes at q_m phi_mr ({m}x{n_rigid}) have condition number "
                             f"{np.linalg.cond(r[:n_rigid]):.3g} > {MAX_CONDITION:.0e}: q_m must restrain "
                             "every rigid-body motion")
        v = q[:, n_rigid:]  # orthonormal basis of null(phi_mr^T)
        kbar = _sym(v @ _checked_inverse(v.T @ g_f @ v, "projected flexibility V^T G_f V (Eq. 15)") @ v.T)  # Eq. (15)
        psi_c[rigid] = np.linalg.lstsq(phi_r, np.eye(m) - g_f @ kbar, rcond=None)[0]  # Eq. (15): X^-1 phi_r^T Kbar_f
    psi_c[flex] = inv_lam_f[:, None] * (phi_f.T @ kbar)
    return kbar, psi_c, n_rigid


def guyan_stiffness(K: np.ndarray, retained) -> np.ndarray:
    """Guyan (static condensation) stiffness at the retained DOF, Eq. (7).

        Kbar = K_mm - K_mi K_ii^-1 K_im

    with m the retained and i the other (omitted) DOF. Kbar is the stiffness seen
    at q_m when the omitted DOF are unloaded (K q = f with f = 0 on them); it is what
    Eq. (13) reconstructs from the identified modes (``kbar_from_shapes``), so on a
    simulated structure it is the truth for the identified Kbar.

    Parameters
    ----------
    K : (n, n) array
        Stiffness matrix, N/m; K_ii must be nonsingular (the omitted DOF restrained).
    retained : (m,) int array-like
        Distinct 0-based indices of the retained DOF q_m, in the order wanted for Kbar.

    Returns
    -------
    (m, m) array
        Kbar, N/m, in the order of ``retained``.
    """
    K = np.asarray(K)
    if K.ndim != 2 or K.shape[0] != K.shape[1]:
        raise ValueError(f"K has shape {K.shape}; must be square (n, n)")
    keep = np.asarray(retained)
    if keep.ndim != 1 or keep.size == 0 or not np.issubdtype(keep.dtype, np.integer):
        raise ValueError(f"retained = {retained!r}: must be a non-empty 1-D sequence of integer DOF indices")
    if keep.min() < 0 or keep.max() >= K.shape[0]:
        raise ValueError(f"retained = {keep.tolist()}: indices must be in [0, {K.shape[0] - 1}]")
    if np.unique(keep).size != keep.size:
        raise ValueError(f"retained = {keep.tolist()}: indices must be distinct")
    other = np.setdiff1d(np.arange(K.shape[0]), keep)
    return K[np.ix_(keep, keep)] - K[np.ix_(keep, other)] @ np.linalg.solve(K[np.ix_(other, other)],
                                                                             K[np.ix_(other, keep)])  # Eq. (7)


def kbar_from_shapes(phi: np.ndarray, omega_rad_s: np.ndarray) -> np.ndarray:
    """Reduced stiffness from mass-normalized mode shapes at a DOF set, Eq. (13).

        Kbar = (phi Omega^-1 phi^T)^-1

    for the DOF whose mode-shape rows are ``phi`` (any set: the actuator DOF
    ``NormalModes.phi_inputs``, or the sensor DOF ``phi_sensors``). With all modes of
    a structure this is the Guyan stiffness of Eq. (7) at that DOF set
    (``guyan_stiffness``); with fewer modes it converges to it as modes are added
    (the model-order study of the seed's Fig. 3). No rigid-body modes (Eq. 15 is
    ``constraint_coordinates``), no conditioning check: for a diagnostic over many
    orders, not for building the MOMS model (use ``build_moms``).

    Parameters
    ----------
    phi : (m, N) array
        Mass-normalized mode shapes at the m DOF, 1/sqrt(kg); rank m (N >= m).
    omega_rad_s : (N,) array
        Natural frequencies, rad/s, > 0.

    Returns
    -------
    (m, m) array
        Kbar, N/m.
    """
    phi = np.asarray(phi)
    omega = np.asarray(omega_rad_s)
    if phi.ndim != 2 or omega.shape != (phi.shape[1],):
        raise ValueError(f"phi {phi.shape} and omega_rad_s {omega.shape} must be (m, N) and (N,)")
    return np.linalg.inv((phi / omega**2) @ phi.T)  # Eq. (13) for any DOF set with rows phi


def build_moms(modes: NormalModes, *, rigid_omega_rad_s: float = RIGID_OMEGA_RAD_S) -> MomsModel:
    """MOMS model from identified normal modes (seed Eqs. 13-20; Eq. 15 if rigid modes).

    q_m are the input DOF: phi_m = ``modes.phi_inputs``. Steps:

    1. Kbar and the constraint coordinates Psi_c (Eqs. 13, 15; see
       ``constraint_coordinates``); Mbar = Psi_c^T Psi_c and Dbar = Psi_c^T Xi Psi_c,
       which are Eq. (14) [K phi Omega^-2 phi^T K and K phi Omega^-1 Xi Omega^-1 phi^T K].
    2. Dynamic residual DeltaOmega = Omega - phi_m^T Kbar phi_m (Eq. 16). Its rank is
       exactly N - m (its null space is range(Psi_c)), so P_p are the eigenvectors of the
       N - m largest eigenvalues from ``eigh``: no threshold (Eq. 17).
    3. Phi_a = [phi_m; P_p^T]; Psi = Phi_a^-1; Eq. (18) blocks
       K_res = Psi_r^T Omega Psi_r, M_res = Psi_r^T Psi_r, Mbar_c = Psi_c^T Psi_r
       (Eq. 18's mass is (Phi_a Phi_a^T)^-1 = Psi^T Psi).
    4. K_res U = M_res U Omega_xi, U^T M_res U = I (Eq. 19); Mc = Mbar_c U and
       Khat = blkdiag(Kbar, Omega_xi), Mhat = [[Mbar, Mc], [Mc^T, I]] (Eq. 20).
    5. Damping by the same transformations (seed Step 3): Dhat = Psi_moms^T Xi Psi_moms.

    Parameters
    ----------
    modes : identified ``NormalModes`` (N modes, m inputs, n_y sensors); N >= m and
        phi_inputs must have full row rank.
    rigid_omega_rad_s : modes with omega below this (rad/s) are rigid-body modes.

    Returns
    -------
    MomsModel

    References
    ----------
    Seed paper Eqs. (13)-(21); methods memo section 3.
    """
    omega = np.asarray(modes.omega_rad_s, dtype=float)
    phi_m = np.asarray(modes.phi_inputs, dtype=float)
    phi_s = np.asarray(modes.phi_sensors, dtype=float)
    xi = np.asarray(modes.Xi, dtype=float)
    m, n = phi_m.shape
    if omega.shape != (n,):
        raise ValueError(f"omega_rad_s has shape {omega.shape}; must be ({n},) to match phi_inputs {phi_m.shape}")
    if n < m:
        raise ValueError(f"N = {n} identified modes < m = {m} retained DOF: need N >= m for Eq. (13)")
    if not np.all(np.isfinite(omega)) or np.any(omega < 0):
        raise ValueError(f"omega_rad_s must be finite and >= 0; got min {omega.min()!r}")
    if not rigid_omega_rad_s >= 0:
        raise ValueError(f"rigid_omega_rad_s = {rigid_omega_rad_s!r}: must be >= 0")
    if xi.shape != (n, n):
        raise ValueError(f"Xi has shape {xi.shape}; must be ({n}, {n})")

    kbar, psi_c, n_rigid = constraint_coordinates(phi_m, omega, rigid_omega_rad_s=rigid_omega_rad_s)
    lam = np.where(omega < rigid_omega_rad_s, 0.0, omega**2)
    mbar = _sym(psi_c.T @ psi_c)  # Eq. (14) / (15)
    dbar = _sym(psi_c.T @ xi @ psi_c)  # Eq. (14)

    delta = _sym(np.diag(lam) - phi_m.T @ kbar @ phi_m)  # Eq. (16)
    ev, vec = np.linalg.eigh(delta)
    ev, vec = ev[::-1], vec[:, ::-1]
    n_res = n - m
    p_p = vec[:, :n_res]  # Eq. (17): rank exactly N - m
    phi_a = np.vstack([phi_m, p_p.T])
    psi = np.linalg.solve(phi_a, np.eye(n))  # Eq. (18): columns [Psi_c, Psi_r]
    psi_r = psi[:, m:]
    k_res = _sym(psi_r.T @ (lam[:, None] * psi_r))  # Eq. (18)
    m_res = _sym(psi_r.T @ psi_r)  # Eq. (18)
    mbar_c = psi_c.T @ psi_r  # Eq. (18)
    if n_res:
        lam_xi, u = scipy.linalg.eigh(k_res, m_res)  # Eq. (19), ascending
    else:
        lam_xi, u = np.zeros(0), np.zeros((0, 0))
    mc = mbar_c @ u  # Eq. (20)
    # Column signs of U are arbitrary: make the largest-magnitude entry of each Mc column positive.
    if n_res and m:
        k = np.argmax(np.abs(mc), axis=0)
        sgn = np.sign(mc[k, np.arange(n_res)])
        sgn[sgn == 0] = 1.0
        u, mc = u * sgn, mc * sgn
    omega_xi = np.sqrt(np.clip(lam_xi, 0.0, None))

    psi_moms = np.hstack([psi_c, psi_r @ u])  # eta = Psi_moms q_hat
    phi_moms = np.vstack([phi_m, u.T @ m_res @ p_p.T])  # = blkdiag(I, U)^-1 Phi_a, U^-1 = U^T M_res

    khat = scipy.linalg.block_diag(kbar, np.diag(lam_xi))  # Eq. (20)
    mhat = np.block([[mbar, mc], [mc.T, np.eye(n_res)]])  # Eq. (20)
    dhat = _sym(psi_moms.T @ xi @ psi_moms)  # seed Step 3: same transformations on Xi

    k_direct = psi_moms.T @ (lam[:, None] * psi_moms)
    m_direct = psi_moms.T @ psi_moms
    scale_k = max(np.abs(k_direct).max(), np.finfo(float).tiny)
    scale_m = max(np.abs(m_direct).max(), np.finfo(float).tiny)
    structure_error = float(max(np.abs(k_direct - khat).max() / scale_k,
                                np.abs(m_direct - mhat).max() / scale_m))

    b_hat = np.vstack([np.eye(m), np.zeros((n_res, m))])  # Eq. (21)
    c_s = phi_s @ psi_moms  # = phi_s Phi_moms^T Mhat
    coll = np.zeros(phi_s.shape[0], dtype=bool)
    coll[np.asarray(modes.collocated, dtype=int)] = True
    return MomsModel(
        omega_rad_s=omega, n_rigid=n_rigid, Kbar=kbar, Mbar=mbar, Dbar=dbar,
        delta_omega=delta, delta_omega_eigenvalues=ev, P_p=p_p, omega_xi_rad_s=omega_xi,
        Mc=mc, Khat=khat, Mhat=mhat, Dhat=dhat, Phi_moms=phi_moms, Psi_moms=psi_moms,
        B_hat=b_hat, C_s=c_s, sensor_is_collocated=coll, structure_error=structure_error,
    )
