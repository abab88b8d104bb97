"""MOMS (seed Eqs. 13-20, 15) against Guyan / Craig-Bampton computed from M and K.

Oracle: the seed's asymptotic-equivalence statement (Sec. III.B, IV): with *all* modes
of a model identified at q_m, MOMS reproduces the Guyan Kbar, Mbar, Dbar (Eqs. 6-7) and
the Craig-Bampton Omega_xi and Mc (Eqs. 8-12) exactly. The CB matrices are computed
here directly from M, K (independent of the modal route).

Tolerances: all quantities are O(1)-conditioned rational functions of the eigen-
decomposition; observed errors are 1e-15..1e-13 relative, so 1e-10 relative leaves
three orders of margin for condition numbers ~1e3 of the flexibility matrix while
still catching any algebraic mistake (which gives O(1) errors).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from harness.sim.truss import TrussSpec, build_truss, modal_damping_matrix, normal_modes
from moms.mass_stiffness import build_moms, constraint_coordinates, guyan_stiffness, kbar_from_shapes
from moms.types import NormalModes

pytestmark = pytest.mark.numerics

ZETA = 1e-3
#: Relative tolerance for MOMS vs Guyan/CB on the truss (see module docstring).
RTOL_TRUSS = 1e-10
#: Random SPD matrices (cond up to ~1e3): same reasoning, one more order of margin.
RTOL_RANDOM = 1e-9


def guyan_cb(M, K, D, ret):
    """Guyan (Eqs. 6-7) and Craig-Bampton (Eqs. 8-12) matrices for retained DOF ``ret``."""
    n = M.shape[0]
    ret = np.asarray(ret)
    oth = np.setdiff1d(np.arange(n), ret)
    kii, kmi = K[np.ix_(oth, oth)], K[np.ix_(ret, oth)]
    mii, mmi = M[np.ix_(oth, oth)], M[np.ix_(ret, oth)]
    phic = np.zeros((n, ret.size))
    phic[ret] = np.eye(ret.size)
    phic[oth] = -np.linalg.solve(kii, kmi.T)  # Eq. (6)
    lam_xi, t_xi = scipy.linalg.eigh(kii, mii)  # Eq. (10)
    mc = mmi @ t_xi - kmi @ np.linalg.solve(kii, mii @ t_xi)  # Eq. (12)
    T = np.zeros((n, n))
    T[:, : ret.size] = phic
    T[oth, ret.size:] = t_xi  # Eq. (8)
    return dict(Kbar=phic.T @ K @ phic, Mbar=phic.T @ M @ phic, Dbar=phic.T @ D @ phic,
                lam_xi=lam_xi, Mc=mc, T=T)


def exact_modes(M, K, ret, *, sensors=None, zeta=ZETA, rigid_omega=1e-3):
    """Exact NormalModes with q_m = ``ret`` (inputs) and sensors = ``ret`` + ``sensors`` rows."""
    omega, phi = normal_modes(M, K)
    z = np.where(omega < rigid_omega, 0.0, zeta)
    rows = list(ret) + list(sensors or [])
    return NormalModes(omega_rad_s=omega, zeta=z, phi_sensors=phi[rows], phi_inputs=phi[list(ret)],
                       Xi=np.diag(2 * z * omega), collocated=np.arange(len(ret)),
                       complexity=np.zeros(omega.size)), phi


def rel(a, b):
    return np.abs(a - b).max() / np.abs(b).max()


def sign_align(a, ref):
    """Flip columns of ``a`` to match ``ref`` (mode-shape column signs are arbitrary)."""
    s = np.sign(np.sum(a * ref, axis=0))
    s[s == 0] = 1.0
    return a * s


@pytest.fixture(scope="module")
def cantilever():
    t = build_truss(TrussSpec())
    ret = [t.dof_names.index(a[2:]) for a in t.actuator_names]
    extra = [t.dof_names.index(s[2:]) for s in t.sensor_names[3:]]
    modes, phi = exact_modes(t.M, t.K, ret, sensors=extra)
    D = modal_damping_matrix(t.M, phi, modes.omega_rad_s, modes.zeta)
    return t, ret, modes, build_moms(modes), guyan_cb(t.M, t.K, D, ret), D


def test_cantilever_matches_guyan_and_craig_bampton(cantilever):
    t, ret, modes, mm, cb, D = cantilever
    assert mm.n_rigid == 0 and mm.n_retained == 3 and mm.n_residual == 33
    assert rel(mm.Kbar, cb["Kbar"]) < RTOL_TRUSS  # Eq. (13) = Eq. (7)
    assert rel(mm.Mbar, cb["Mbar"]) < RTOL_TRUSS  # Eq. (14) = Eq. (7)
    assert rel(mm.Dbar, cb["Dbar"]) < RTOL_TRUSS  # Eq. (14) damping = Guyan damping
    assert rel(mm.omega_xi_rad_s**2, cb["lam_xi"]) < RTOL_TRUSS  # Eq. (19) = Eq. (10)
    assert rel(sign_align(mm.Mc, cb["Mc"]), cb["Mc"]) < RTOL_TRUSS  # Eq. (20) = Eq. (12), up to column sign
    # Residual coordinates are ordered by residual frequency.
    assert np.all(np.diff(mm.omega_xi_rad_s) >= 0)


def test_cantilever_full_transformation_is_craig_bampton(cantilever):
    """MOMS coordinates are the CB coordinates: Dhat = T^T D T and C_s = C T (column signs free)."""
    t, ret, modes, mm, cb, D = cantilever
    T = cb["T"].copy()
    # Align the sign of each fixed-interface column with the MOMS residual coordinate.
    s = np.sign(np.sum(mm.Mc * cb["Mc"], axis=0))
    T[:, 3:] *= s
    assert rel(mm.Dhat, T.T @ D @ T) < RTOL_TRUSS  # seed Step 3: same transformations on Xi
    assert rel(mm.Mhat, T.T @ t.M @ T) < RTOL_TRUSS  # Eq. (11)
    assert rel(mm.Khat, T.T @ t.K @ T) < RTOL_TRUSS  # Eq. (11)
    rows = ret + [t.dof_names.index(s[2:]) for s in t.sensor_names[3:]]
    assert rel(mm.C_s, T[rows]) < RTOL_TRUSS  # physical sensor DOF = rows of T


def test_mode_shapes_in_moms_coordinates(cantilever):
    t, ret, modes, mm, cb, D = cantilever
    n = modes.n_modes
    P = mm.Phi_moms
    # Mass/stiffness/damping orthogonality of the identified modes in MOMS coordinates;
    # errors scale with ||Khat|| ~ omega_max^2, hence the comparison relative to the max entry.
    assert np.abs(P.T @ mm.Mhat @ P - np.eye(n)).max() < RTOL_TRUSS
    assert rel(P.T @ mm.Khat @ P, modes.Omega) < RTOL_TRUSS
    assert rel(P.T @ mm.Dhat @ P, modes.Xi) < RTOL_TRUSS
    assert np.abs(mm.Psi_moms @ P - np.eye(n)).max() < RTOL_TRUSS  # Psi = Phi^-1
    assert np.abs(mm.Psi_moms - P.T @ mm.Mhat).max() < RTOL_TRUSS * np.abs(mm.Psi_moms).max()
    # Output matrix reproduces the identified sensor shapes; collocated rows are [I 0].
    assert rel(mm.C_s @ P, modes.phi_sensors) < RTOL_TRUSS
    assert np.abs(mm.C_s[:3] - np.eye(3, n)).max() < RTOL_TRUSS
    assert mm.sensor_is_collocated.tolist() == [True] * 3 + [False] * 3
    # Input matrix Eq. (21): Phi^T B_hat = phi_m^T.
    assert np.array_equal(mm.B_hat, np.eye(n, 3))
    assert mm.structure_error < RTOL_TRUSS


def test_dynamic_residual_rank_is_exactly_n_minus_m(cantilever):
    t, ret, modes, mm, cb, D = cantilever
    ev = mm.delta_omega_eigenvalues
    # Eq. (16) is Omega^1/2 (I - Pi) Omega^1/2: PSD with an m-dimensional null space
    # spanned by the constraint coordinates. Round-off null eigenvalues are ~eps ||Omega||.
    scale = modes.omega_rad_s.max() ** 2
    assert np.all(np.abs(ev[-3:]) < 1e-12 * scale)
    assert ev[-4] > 1e-6 * scale
    _, psi_c, _ = constraint_coordinates(modes.phi_inputs, modes.omega_rad_s)
    assert np.abs(mm.delta_omega @ psi_c).max() < 1e-12 * scale * np.abs(psi_c).max()
    assert np.abs(mm.P_p.T @ mm.P_p - np.eye(33)).max() < 1e-12  # orthonormal basis


@pytest.mark.parametrize("ret_names", [
    ("b0_x", "b0_z", "b9_z", "t9_z", "b6_z", "t3_z"),
    ("t0_x", "b0_z", "t0_z", "b4_x", "t5_z", "b9_x", "t9_z", "b7_z"),
])
def test_free_free_eq15_matches_guyan_and_cb(ret_names):
    t = build_truss(TrussSpec(fixed_nodes=()))
    ret = [t.dof_names.index(r) for r in ret_names]
    modes, phi = exact_modes(t.M, t.K, ret)
    D = modal_damping_matrix(t.M, phi, modes.omega_rad_s, modes.zeta)
    mm = build_moms(modes)
    cb = guyan_cb(t.M, t.K, D, ret)
    assert mm.n_rigid == 3  # planar free-free: 2 translations + 1 rotation
    assert np.abs(cb["Kbar"]).max() > 1e3  # > 3 DOF retained: Kbar is not identically zero
    assert rel(mm.Kbar, cb["Kbar"]) < RTOL_TRUSS  # Eq. (15) stiffness = Guyan
    assert rel(mm.Mbar, cb["Mbar"]) < RTOL_TRUSS  # Eq. (15) mass = Guyan
    assert rel(mm.Dbar, cb["Dbar"]) < RTOL_TRUSS
    assert rel(mm.omega_xi_rad_s**2, cb["lam_xi"]) < RTOL_TRUSS
    assert rel(sign_align(mm.Mc, cb["Mc"]), cb["Mc"]) < RTOL_TRUSS
    phi_mr = modes.phi_inputs[:, :3]
    # Rigid-body modes preserved: Kbar phi_mr = 0 (relative to ||Kbar|| ||phi_mr||), mass-orthonormal.
    assert np.abs(mm.Kbar @ phi_mr).max() < RTOL_TRUSS * np.abs(mm.Kbar).max() * np.abs(phi_mr).max()
    assert np.abs(phi_mr.T @ mm.Mbar @ phi_mr - np.eye(3)).max() < RTOL_TRUSS
    # The implementation uses a cancellation-free projected form; it must equal the
    # literal (typo-corrected) Eq. (15) on this well-conditioned case.
    phi_mf, lam_f = modes.phi_inputs[:, 3:], modes.omega_rad_s[3:] ** 2
    kbar_f = np.linalg.inv(phi_mf @ np.diag(1 / lam_f) @ phi_mf.T)
    x = phi_mr.T @ kbar_f @ phi_mr
    kbar_15 = kbar_f - kbar_f @ phi_mr @ np.linalg.solve(x, phi_mr.T @ kbar_f)  # Eq. (15)
    x_inv = np.linalg.inv(x)
    mbar_15 = (kbar_15 @ phi_mf @ np.diag(lam_f**-2) @ phi_mf.T @ kbar_15
               + kbar_f @ phi_mr @ x_inv @ x_inv @ phi_mr.T @ kbar_f)  # Eq. (15)
    # ||Kbar_f|| / ||Kbar|| ~ 1.5 here, so the literal subtraction loses no digits.
    assert rel(mm.Kbar, kbar_15) < RTOL_TRUSS
    assert rel(mm.Mbar, mbar_15) < RTOL_TRUSS
    P = mm.Phi_moms
    assert np.abs(P.T @ mm.Mhat @ P - np.eye(modes.n_modes)).max() < RTOL_TRUSS
    assert np.abs(P.T @ mm.Khat @ P - modes.Omega).max() < RTOL_TRUSS * modes.omega_rad_s.max() ** 2


def test_free_free_interface_must_restrain_rigid_motion():
    """The default vertical actuators do not restrain x translation: phi_mr is rank deficient."""
    t = build_truss(TrussSpec(fixed_nodes=()))
    ret = [t.dof_names.index(a[2:]) for a in t.actuator_names]
    modes, _ = exact_modes(t.M, t.K, ret)
    with pytest.raises(ValueError, match="restrain every rigid-body motion"):
        build_moms(modes)


def test_free_free_statically_determinate_interface_gives_zero_kbar():
    """3 retained DOF restraining the 3 planar rigid-body motions: Kbar == 0, Mbar = rigid mass."""
    t = build_truss(TrussSpec(fixed_nodes=()))
    ret = [t.dof_names.index(r) for r in ("b0_x", "b0_z", "b9_z")]
    modes, phi = exact_modes(t.M, t.K, ret)
    mm = build_moms(modes)
    cb = guyan_cb(t.M, t.K, np.zeros_like(t.K), ret)
    kscale = np.abs(t.K).max()
    # Eq. (15) with m = n_rigid: Kbar_f - Kbar_f phi_r X^-1 phi_r^T Kbar_f = 0 identically;
    # round-off is eps * ||Kbar_f|| ~ eps * ||K||.
    assert np.abs(mm.Kbar).max() < 1e-12 * kscale
    assert np.abs(cb["Kbar"]).max() < 1e-12 * kscale  # the FE Guyan stiffness is zero too
    phi_r = modes.phi_inputs[:, :3]
    rigid_mass = np.linalg.inv(phi_r @ phi_r.T)  # phi_r^-T phi_r^-1
    assert rel(mm.Mbar, rigid_mass) < RTOL_TRUSS
    assert rel(mm.Mbar, cb["Mbar"]) < RTOL_TRUSS
    assert rel(mm.omega_xi_rad_s**2, cb["lam_xi"]) < RTOL_TRUSS


def _random_spd(rng, n, scale):
    a = rng.standard_normal((n, n))
    return scale * (a @ a.T / n + np.eye(n))  # eigenvalues in [scale, ~5 scale]: well conditioned


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(5, 10), data=st.data())
def test_random_spd_matches_guyan_and_cb(seed, n, data):
    rng = np.random.default_rng(seed)
    M = _random_spd(rng, n, 1.0)  # consistent (full) mass matrix
    K = _random_spd(rng, n, 100.0)
    m = data.draw(st.integers(1, n - 1), label="m")
    ret = sorted(rng.choice(n, size=m, replace=False).tolist())
    modes, phi = exact_modes(M, K, ret)
    cb = guyan_cb(M, K, np.zeros_like(K), ret)
    lam = cb["lam_xi"]
    # Mc columns are compared individually: needs simple fixed-interface eigenvalues.
    assume(lam.size < 2 or np.min(np.diff(lam)) > 1e-4 * lam.max())
    mm = build_moms(modes)
    assert rel(mm.Kbar, cb["Kbar"]) < RTOL_RANDOM
    assert rel(mm.Mbar, cb["Mbar"]) < RTOL_RANDOM
    assert rel(mm.omega_xi_rad_s**2, lam) < RTOL_RANDOM
    assert rel(sign_align(mm.Mc, cb["Mc"]), cb["Mc"]) < RTOL_RANDOM
    P = mm.Phi_moms
    assert np.abs(P.T @ mm.Mhat @ P - np.eye(n)).max() < RTOL_RANDOM
    assert rel(P.T @ mm.Khat @ P, modes.Omega) < RTOL_RANDOM


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(5, 10), data=st.data())
def test_random_semidefinite_k_eq15(seed, n, data):
    """K = R^T R with R (n - n_rb, n): n_rb rigid-body modes; Eq. (15) = Guyan.

    Eq. (15) inverts the flexible flexibility, so it needs m <= n - n_rb flexible modes,
    and m > n_rb so that Kbar is not identically zero.
    """
    n_rb = data.draw(st.integers(1, min(3, (n - 1) // 2)), label="n_rb")
    rng = np.random.default_rng(seed)
    M = _random_spd(rng, n, 1.0)
    R = rng.standard_normal((n - n_rb, n))
    K = 100.0 * R.T @ R
    m = data.draw(st.integers(n_rb + 1, n - n_rb), label="m")
    ret = sorted(rng.choice(n, size=m, replace=False).tolist())
    modes, phi = exact_modes(M, K, ret, rigid_omega=1e-3)
    w = modes.omega_rad_s
    assume(np.sum(w < 1e-3) == n_rb and w[n_rb] > 1e-1)  # rigid modes separated from flexible
    cb = guyan_cb(M, K, np.zeros_like(K), ret)
    lam = cb["lam_xi"]
    assume(lam.size < 2 or np.min(np.diff(lam)) > 1e-4 * lam.max())
    mm = build_moms(modes)
    assert mm.n_rigid == n_rb
    assert rel(mm.Kbar, cb["Kbar"]) < RTOL_RANDOM
    assert rel(mm.Mbar, cb["Mbar"]) < RTOL_RANDOM
    assert rel(mm.omega_xi_rad_s**2, lam) < RTOL_RANDOM
    assert rel(sign_align(mm.Mc, cb["Mc"]), cb["Mc"]) < RTOL_RANDOM
    phi_mr = modes.phi_inputs[:, :n_rb]
    assert np.abs(mm.Kbar @ phi_mr).max() < RTOL_RANDOM * np.abs(mm.Kbar).max() * np.abs(phi_mr).max()
    assert np.abs(phi_mr.T @ mm.Mbar @ phi_mr - np.eye(n_rb)).max() < RTOL_RANDOM


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(4, 12), data=st.data())
def test_arbitrary_modal_data_identities(seed, n, data):
    """For any (noisy-like) modal data, not from an FE model, the MOMS algebra holds:
    the modes are mass-orthonormal in MOMS coordinates and Kbar^-1 is the identified flexibility."""
    rng = np.random.default_rng(seed)
    m = data.draw(st.integers(1, min(4, n)), label="m")
    omega = np.sort(rng.uniform(1.0, 30.0, n))
    phi_m = rng.standard_normal((m, n))
    phi_s = np.vstack([phi_m, rng.standard_normal((2, n))])
    xi = np.diag(2e-2 * omega)
    modes = NormalModes(omega_rad_s=omega, zeta=np.full(n, 1e-2), phi_sensors=phi_s, phi_inputs=phi_m,
                        Xi=xi, collocated=np.arange(m), complexity=np.zeros(n))
    flex = phi_m @ np.diag(omega**-2) @ phi_m.T
    assume(np.linalg.cond(flex) < 1e6)
    mm = build_moms(modes)
    P = mm.Phi_moms
    tol = RTOL_RANDOM * np.linalg.cond(flex)  # inverse of the flexibility amplifies round-off by its cond
    assert np.abs(P.T @ mm.Mhat @ P - np.eye(n)).max() < tol
    assert rel(P.T @ mm.Khat @ P, np.diag(omega**2)) < tol
    assert rel(P.T @ mm.Dhat @ P, xi) < tol
    assert rel(np.linalg.inv(mm.Kbar), flex) < tol  # Eq. (13)
    assert rel(mm.C_s @ P, phi_s) < tol


def test_invalid_inputs_raise():
    omega = np.array([1.0, 2.0])
    ok = dict(zeta=np.zeros(2), phi_sensors=np.ones((1, 2)), Xi=np.zeros((2, 2)),
              collocated=np.array([0]), complexity=np.zeros(2))
    with pytest.raises(ValueError, match="N >= m"):
        build_moms(NormalModes(omega_rad_s=omega, phi_inputs=np.eye(3, 2), **ok))
    with pytest.raises(ValueError, match="condition number"):  # phi_m rank deficient
        build_moms(NormalModes(omega_rad_s=omega, phi_inputs=np.array([[1.0, 1.0], [2.0, 2.0]]),
                               **{**ok, "phi_sensors": np.ones((2, 2)), "collocated": np.arange(2)}))
    with pytest.raises(ValueError, match="rigid-body"):  # more rigid modes than retained DOF
        build_moms(NormalModes(omega_rad_s=np.array([0.0, 0.0]), phi_inputs=np.ones((1, 2)), **ok))
    with pytest.raises(ValueError, match="omega_rad_s"):
        build_moms(NormalModes(omega_rad_s=np.array([-1.0, 2.0]), phi_inputs=np.ones((1, 2)), **ok))


# --------------------------------------------------------------------------- Eq. (7) and Eq. (13) diagnostics


def static_condensation(K, ret):
    """Stiffness at ``ret`` by its definition: solve K x = f with f nonzero only at ``ret``.

    Column j of the flexibility at ``ret`` is x[ret] for f = e_j at ret[j] (no partitioned
    formula, no Schur complement); the reduced stiffness is its inverse.
    """
    ret = list(ret)
    f = np.zeros((K.shape[0], len(ret)))
    f[ret, np.arange(len(ret))] = 1.0
    return np.linalg.inv(np.linalg.solve(K, f)[ret])


def test_guyan_stiffness_is_static_condensation(cantilever):
    t, ret, modes, mm, cb, D = cantilever
    kbar = guyan_stiffness(t.K, ret)
    # cond(K) ~ 1e4 on the truss: two solves agree to ~1e-12 relative.
    assert rel(kbar, static_condensation(t.K, ret)) < RTOL_TRUSS
    assert rel(kbar, cb["Kbar"]) < RTOL_TRUSS  # Phi_c^T K Phi_c of Eq. (6)
    # Order follows ``retained``.
    perm = [ret[2], ret[0], ret[1]]
    np.testing.assert_allclose(guyan_stiffness(t.K, perm), kbar[np.ix_([2, 0, 1], [2, 0, 1])], rtol=1e-12)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 10), data=st.data())
def test_guyan_stiffness_random_spd(seed, n, data):
    rng = np.random.default_rng(seed)
    K = _random_spd(rng, n, 100.0)
    m = data.draw(st.integers(1, n), label="m")
    ret = rng.choice(n, size=m, replace=False).tolist()
    assert rel(guyan_stiffness(K, ret), static_condensation(K, ret)) < RTOL_RANDOM


def test_kbar_from_all_shapes_is_guyan_stiffness():
    """Eq. (13) with every mode of the hand-assembled truss = Eq. (7) of its K, at any DOF set."""
    t = build_truss(TrussSpec())
    omega, phi = normal_modes(t.M, t.K)
    for dofs in (t.actuator_dof, t.sensor_dof, np.arange(t.n_dof)):
        kbar = kbar_from_shapes(phi[dofs], omega)
        ref = guyan_stiffness(t.K, dofs) if dofs.size < t.n_dof else t.K
        assert rel(kbar, ref) < RTOL_TRUSS, dofs
    # Fewer modes: their flexibility is missing, so Kbar is stiffer than the truth.
    partial = kbar_from_shapes(phi[t.actuator_dof, :12], omega[:12])
    assert rel(partial, guyan_stiffness(t.K, t.actuator_dof)) > 1e-4


def test_guyan_and_kbar_validate_inputs():
    K = np.diag([1.0, 2.0, 3.0])
    for bad, match in (([], "non-empty"), ([0, 3], r"\[0, 2\]"), ([1, 1], "distinct"), ([0.5], "integer")):
        with pytest.raises(ValueError, match=match):
            guyan_stiffness(K, bad)
    with pytest.raises(ValueError, match="square"):
        guyan_stiffness(np.ones((2, 3)), [0])
    with pytest.raises(ValueError, match="omega_rad_s"):
        kbar_from_shapes(np.ones((2, 3)), np.ones(2))


def test_free_free_rigid_basis_rotated_and_omega_zero_gives_the_same_guyan():
    """moms.rigid returns omega = 0 and *some* orthonormal rotation of the rigid basis: Eq. (15) is
    invariant under both (Mbar, Kbar depend on phi_mr only through its column space and
    phi_mr phi_mr^T)."""
    t = build_truss(TrussSpec(fixed_nodes=()))
    ret = [t.dof_names.index(r) for r in ("t9_z", "b6_z", "t3_z", "b9_x")]
    modes, phi = exact_modes(t.M, t.K, ret)
    q, _ = np.linalg.qr(np.random.default_rng(3).standard_normal((3, 3)))
    rot = np.eye(modes.n_modes)
    rot[:3, :3] = q
    omega = modes.omega_rad_s.copy()
    omega[:3] = 0.0
    turned = NormalModes(omega_rad_s=omega, zeta=modes.zeta, phi_sensors=modes.phi_sensors @ rot,
                         phi_inputs=modes.phi_inputs @ rot, Xi=modes.Xi, collocated=modes.collocated,
                         complexity=modes.complexity)
    D = modal_damping_matrix(t.M, phi, modes.omega_rad_s, modes.zeta)
    cb = guyan_cb(t.M, t.K, D, ret)
    mm = build_moms(turned)
    assert mm.n_rigid == 3
    assert rel(mm.Kbar, cb["Kbar"]) < RTOL_TRUSS
    assert rel(mm.Mbar, cb["Mbar"]) < RTOL_TRUSS
    assert rel(mm.omega_xi_rad_s**2, cb["lam_xi"]) < RTOL_TRUSS
