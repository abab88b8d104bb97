"""ROM builders, static completeness (Eq. 29) and Tables 1-2.

Oracles:
* the seed's central claim (Sec. IV, Table 2): the MOMS ROM's zero-frequency receptance
  equals the full identified model's, phi_s Omega^-1 phi_u^T, for any truncation; this is
  algebraic, so it must hold for perturbed (noisy-like) modes too;
* the full MOMS model (no truncation) is a realization of the identified modes: same
  transfer function and poles as the normal-mode model;
* modal truncation = sum of the retained modes' partial fractions;
* balanced truncation: Hankel singular values from an independent gramian computation,
  the ROM is balanced with the leading HSVs, and ||G - G_r||_inf <= 2 sum(tail HSV).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from harness.sim.truss import TrussSpec, build_truss, modal_damping_matrix, normal_modes
from moms.mass_stiffness import build_moms
from moms.ranking import effective_interface_mass, mode_shape_magnitude, msv_ranking
from conftest import hand_state_space
from moms.reduction import (
    METHOD_BR, METHOD_FULL, METHOD_LABELS, METHOD_MOMS, METHOD_MT_MSM, METHOD_MT_MSV, ROM_METHODS, Table1Row,
    Table2Row, balanced_rom, build_rom, full_order_model, moms_rom, mt_msm_rom, mt_msv_rom,
    normal_mode_state_space, static_completeness, static_receptance, table1_rows, table2_rows,
)
from moms.types import NormalModes, SecondOrderModel, StateSpace

pytestmark = pytest.mark.numerics

ZETA = 1e-3
ORDERS = (24, 12)
#: Largest ROM order of the seed's Table 1 (15 second-order DOF).
TABLE1_N_C = 30
#: Static receptance agreement: two linear solves with A (cond(A) ~ omega_max/omega_min
#: ~ 1e2 per solve for the second-order forms); observed 1e-12, claim checked at 1e-9.
RTOL_STATIC = 1e-9
#: Transfer-function agreement of two realizations of the same model, at frequencies
#: away from resonance (|G| resolved to ~cond(sI - A) eps ~ 1e-11).
RTOL_TF = 1e-8


def _modes(t, omega, phi, zeta=ZETA):
    z = np.full(omega.size, zeta)
    return NormalModes(omega_rad_s=omega, zeta=z, phi_sensors=t.C_vel @ phi, phi_inputs=t.B_force.T @ phi,
                       Xi=np.diag(2 * z * omega), collocated=np.arange(3), complexity=np.zeros(omega.size))


@pytest.fixture(scope="module")
def case():
    t = build_truss(TrussSpec())
    omega, phi = normal_modes(t.M, t.K)
    modes = _modes(t, omega, phi)
    D = modal_damping_matrix(t.M, phi, omega, modes.zeta)
    truth = SecondOrderModel(M=t.M, D=D, K=t.K, B=t.B_force, C_vel=t.C_vel).state_space()
    # An MSV-like ranking (any positive array is a valid input): |phi_s||phi_u| / (zeta omega).
    msv = np.linalg.norm(modes.phi_sensors, axis=0) * np.linalg.norm(modes.phi_inputs, axis=0) / omega
    return t, modes, build_moms(modes), truth, msv


@pytest.fixture(scope="module")
def perturbed(case):
    """Noisy-like identified modes: 1 % errors in omega, zeta and every mode-shape entry."""
    t, modes, _, _, _ = case
    rng = np.random.default_rng(7)
    n = modes.n_modes
    omega = np.sort(modes.omega_rad_s * (1 + 0.01 * rng.standard_normal(n)))
    zeta = modes.zeta * (1 + 0.01 * rng.standard_normal(n))
    p_u = modes.phi_inputs * (1 + 0.01 * rng.standard_normal(modes.phi_inputs.shape))
    p_s = modes.phi_sensors * (1 + 0.01 * rng.standard_normal(modes.phi_sensors.shape))
    return NormalModes(omega_rad_s=omega, zeta=zeta, phi_sensors=p_s, phi_inputs=p_u,
                       Xi=np.diag(2 * zeta * omega), collocated=np.arange(3), complexity=np.zeros(n))


def tf(sys: StateSpace, s: complex) -> np.ndarray:
    return sys.c @ np.linalg.solve(s * np.eye(sys.n_states) - sys.a, sys.b) + sys.d


def test_second_order_state_space_is_the_hand_assembly(case):
    """``SecondOrderModel.state_space`` against an independent assembly (explicit M^-1) and the equation."""
    t = case[0]
    omega, phi = normal_modes(t.M, t.K)
    D = modal_damping_matrix(t.M, phi, omega, np.full(omega.size, ZETA))
    model = SecondOrderModel(M=t.M, D=D, K=t.K, B=t.B_force, C_vel=t.C_vel)
    assert (model.n_dof, model.n_inputs, model.n_outputs) == (t.n_dof, 3, 6)
    ss = model.state_space()
    a, b, c = hand_state_space(t, ZETA)
    # inv(M) vs solve(M, .) on a diagonal M: equal to rounding of K entries (~1e6 N/m).
    np.testing.assert_allclose(ss.a, a, rtol=0, atol=1e-12 * np.abs(a).max())
    np.testing.assert_allclose(ss.b, b, rtol=0, atol=1e-15 * np.abs(b).max())
    np.testing.assert_array_equal(ss.c, c)
    np.testing.assert_array_equal(ss.d, np.zeros((6, 3)))
    # The equation itself: M q'' = -K q - D q' + B u for x = [q; q'].
    rng = np.random.default_rng(3)
    x, u = rng.standard_normal(2 * t.n_dof), rng.standard_normal(3)
    q, qd = x[:t.n_dof], x[t.n_dof:]
    xd = ss.a @ x + ss.b @ u
    np.testing.assert_array_equal(xd[:t.n_dof], qd)
    rhs = -t.K @ q - D @ qd + t.B_force @ u
    np.testing.assert_allclose(t.M @ xd[t.n_dof:], rhs, rtol=0, atol=1e-12 * np.abs(t.K).max() * np.abs(q).max())


@pytest.mark.parametrize("bad, match", [
    (dict(M=np.eye(3), D=np.eye(2), K=np.eye(3), B=np.ones((3, 1)), C_vel=np.ones((1, 3))), "D has shape"),
    (dict(M=np.eye(3), D=np.eye(3), K=np.eye(3), B=np.ones((2, 1)), C_vel=np.ones((1, 3))), "B"),
    (dict(M=np.eye(3), D=np.eye(3), K=np.eye(3), B=np.ones((3, 1)), C_vel=np.ones((1, 2))), "C_vel"),
    (dict(M=np.ones((3, 2)), D=np.eye(3), K=np.eye(3), B=np.ones((3, 1)), C_vel=np.ones((1, 3))), "square"),
    (dict(M=np.eye(3), D=np.eye(3), K=np.ones(3), B=np.ones((3, 1)), C_vel=np.ones((1, 3))), "K has shape"),
])
def test_second_order_model_checks_shapes(bad, match):
    with pytest.raises(ValueError, match=match):
        SecondOrderModel(**bad)


@pytest.mark.parametrize("n_c", ORDERS)
def test_every_rom_has_exactly_the_requested_order(case, n_c):
    t, modes, mm, truth, msv = case
    roms = [build_rom(m, n_c, modes=modes, msv=msv, moms=mm, msm_equation=28) for m in ROM_METHODS]
    assert [r.method for r in roms] == [METHOD_MOMS, METHOD_MT_MSV, METHOD_MT_MSM, METHOD_BR]
    assert [r.method for r in roms] == [METHOD_LABELS[m] for m in ROM_METHODS]
    for r in roms:
        s = r.system
        assert r.n_c == n_c and s.n_states == n_c, r.method
        assert s.b.shape == (n_c, 3) and s.c.shape == (6, n_c) and np.array_equal(s.d, np.zeros((6, 3)))
        assert s.dt_s is None
        assert np.all(np.linalg.eigvals(s.a).real < 0), r.method  # all ROMs of a stable model are stable
    # MOMS keeps the 3 physical DOF + n_r = N_C/2 - 3 residual coordinates (Eq. 24).
    assert roms[0].retained.size == n_c // 2 - 3


def test_build_rom_dispatches_to_the_builders(case):
    """Same numbers as calling each builder directly (bitwise: the same code path)."""
    t, modes, mm, truth, msv = case
    direct = {"MOMS": moms_rom(mm, 12), "MT-MSV": mt_msv_rom(modes, 12, msv=msv),
              "MT-MSM": mt_msm_rom(modes, 12, equation=27), "BR": balanced_rom(modes, 12),
              "full": full_order_model(modes)}
    for name, ref in direct.items():
        rom = build_rom(name, 12, modes=modes, msv=msv, moms=mm, msm_equation=27)
        assert rom.method == ref.method == METHOD_LABELS[name]
        for f in ("a", "b", "c", "d"):
            np.testing.assert_array_equal(getattr(rom.system, f), getattr(ref.system, f), err_msg=f"{name} {f}")
        np.testing.assert_array_equal(rom.retained, ref.retained)
    assert build_rom("full", 999, modes=modes, msv=msv, moms=mm, msm_equation=28).n_c == 72  # n_c ignored
    assert build_rom("MT-MSM", 12, modes=modes, msv=msv, moms=mm, msm_equation=27).ranking.name.endswith("(Eq. 27)")
    with pytest.raises(ValueError, match="'MT-MSV'.*'full'"):
        build_rom("Balanced Reduction", 12, modes=modes, msv=msv, moms=mm, msm_equation=28)


@pytest.mark.parametrize("which", ["exact", "perturbed"])
@pytest.mark.parametrize("n_c", ORDERS + (8, 6))
def test_moms_rom_is_statically_complete(case, perturbed, which, n_c):
    """Seed Table 2: MOMS ROM static receptance == full identified model's, for every N_C."""
    modes = case[1] if which == "exact" else perturbed
    mm = build_moms(modes)
    h_full = static_receptance(full_order_model(modes).system)
    # Independent closed form of the identified static flexibility: sum_i phi_s,i phi_u,i^T / omega_i^2.
    h_formula = modes.phi_sensors @ np.diag(modes.omega_rad_s**-2) @ modes.phi_inputs.T
    np.testing.assert_allclose(h_full, h_formula, rtol=0, atol=RTOL_STATIC * np.abs(h_formula).max())
    h_rom = static_receptance(moms_rom(mm, n_c).system)
    np.testing.assert_allclose(h_rom, h_full, rtol=0, atol=RTOL_STATIC * np.abs(h_full).max())


def test_modal_truncation_is_not_statically_complete(case):
    """Contrast (Table 2): dropping normal modes loses their 1/omega^2 static contribution."""
    t, modes, mm, truth, msv = case
    for n_c in ORDERS:
        rom = mt_msm_rom(modes, n_c)
        dropped = np.setdiff1d(np.arange(modes.n_modes), rom.retained)
        h_missing = modes.phi_sensors[:, dropped] @ np.diag(modes.omega_rad_s[dropped] ** -2) \
            @ modes.phi_inputs[:, dropped].T
        h_full = static_receptance(full_order_model(modes).system)
        np.testing.assert_allclose(static_receptance(rom.system), h_full - h_missing,
                                   rtol=0, atol=RTOL_STATIC * np.abs(h_full).max())
        assert np.abs(h_missing).max() > 1e-6 * np.abs(h_full).max()  # the difference is real


def test_full_moms_model_realizes_the_identified_modes(case, perturbed):
    for modes in (case[1], perturbed):
        mm = build_moms(modes)
        n = modes.n_modes
        rom = moms_rom(mm, 2 * n)  # keep every residual coordinate
        full = normal_mode_state_space(modes)
        # Poles: the damped identified modes (Dhat is the transformed Xi). Compare sorted
        # by imaginary part; |lambda| up to 2e3, so 1e-9 relative is ~1e-6 rad/s.
        p_rom = np.sort_complex(np.linalg.eigvals(rom.system.a))
        p_full = np.sort_complex(np.linalg.eigvals(full.a))
        np.testing.assert_allclose(p_rom, p_full, rtol=1e-9)
        for w in (0.3, 55.0, 777.0, 5000.0):  # rad/s, between resonances
            g = tf(full, 1j * w)
            np.testing.assert_allclose(tf(rom.system, 1j * w), g, rtol=0, atol=RTOL_TF * np.abs(g).max())


def test_moms_rom_keeps_largest_effective_interface_mass(case):
    t, modes, mm, truth, msv = case
    r = effective_interface_mass(mm.Mc)
    for n_c in ORDERS:
        rom = moms_rom(mm, n_c)
        k = n_c // 2 - 3
        assert set(rom.retained.tolist()) == set(r.order[:k].tolist())
        assert rom.measure.min() >= r.normalized[r.order[k:]].max()
        # ROM matrices are the retained partitions of Mhat, Khat: check A_R's lower-left block.
        idx = np.concatenate([np.arange(3), 3 + rom.retained])
        m_r, k_r = mm.Mhat[np.ix_(idx, idx)], mm.Khat[np.ix_(idx, idx)]
        n2 = n_c // 2
        np.testing.assert_allclose(m_r @ rom.system.a[n2:, :n2], -k_r, rtol=0, atol=1e-9 * np.abs(k_r).max())
        np.testing.assert_allclose(rom.system.c[:, n2:], mm.C_s[:, idx], rtol=0, atol=0)


def test_moms_rom_eq25_n_z():
    t = build_truss(TrussSpec())
    omega, phi = normal_modes(t.M, t.K)
    mm = build_moms(_modes(t, omega, phi))
    rom = moms_rom(mm, 12, n_z=3)  # Eq. (25): n_r = 12/2 - 3 + 3 = 6
    assert rom.retained.size == 6 and rom.system.n_states == 12 + 2 * 3 and rom.n_c == 12
    with pytest.raises(ValueError, match="n_z"):
        moms_rom(mm, 12, n_z=4)


@pytest.mark.parametrize("n_c", ORDERS)
def test_modal_truncation_roms(case, n_c):
    t, modes, mm, truth, msv = case
    for rom, ranking in ((mt_msv_rom(modes, n_c, msv=msv), msv_ranking(msv)),
                         (mt_msm_rom(modes, n_c), mode_shape_magnitude(modes.phi_inputs, modes.omega_rad_s)),
                         (mt_msm_rom(modes, n_c, equation=27),
                          mode_shape_magnitude(modes.phi_inputs, modes.omega_rad_s, equation=27))):
        assert set(rom.retained.tolist()) == set(ranking.order[: n_c // 2].tolist())
        np.testing.assert_array_equal(rom.measure, ranking.normalized[rom.retained])
        # Transfer function = sum of the retained modes' partial fractions (velocity outputs).
        s = 1j * 123.0
        g = sum(np.outer(modes.phi_sensors[:, i], modes.phi_inputs[:, i]) * s
                / (s**2 + 2 * modes.zeta[i] * modes.omega_rad_s[i] * s + modes.omega_rad_s[i] ** 2)
                for i in rom.retained)
        np.testing.assert_allclose(tf(rom.system, s), g, rtol=0, atol=RTOL_TF * np.abs(g).max())


def test_balanced_truncation_hsv_and_error_bound(case):
    t, modes, mm, truth, msv = case
    full = normal_mode_state_space(modes)
    # Independent HSVs: sqrt(eig(Wc Wo)) from scipy's Lyapunov solver (A W + W A^T = -B B^T).
    wc = scipy.linalg.solve_continuous_lyapunov(full.a, -full.b @ full.b.T)
    wo = scipy.linalg.solve_continuous_lyapunov(full.a.T, -full.c.T @ full.c)
    hsv_ref = np.sqrt(np.sort(np.abs(np.linalg.eigvals(wc @ wo)))[::-1])
    # Pairs of nearly equal HSVs (0.1 % damping) make eig(Wc Wo) conditioning ~1e-8; observed 1e-10.
    grid = np.unique(np.concatenate([np.geomspace(1.0, 4e3, 3000),
                                     modes.omega_rad_s * np.sqrt(1 - modes.zeta**2)]))
    for n_c in ORDERS:
        br = balanced_rom(modes, n_c)
        hsv = br.ranking.measure
        np.testing.assert_allclose(hsv, hsv_ref, rtol=1e-7)
        # The truncated balanced ROM is balanced, with the leading N_C HSVs on both gramians.
        r = br.system
        wc_r = scipy.linalg.solve_continuous_lyapunov(r.a, -r.b @ r.b.T)
        wo_r = scipy.linalg.solve_continuous_lyapunov(r.a.T, -r.c.T @ r.c)
        for w in (wc_r, wo_r):
            np.testing.assert_allclose(w, np.diag(hsv[:n_c]), rtol=0, atol=1e-9 * hsv[0])
        # Error bound (Glover/Enns): sigma_{r+1} <= ||G - G_r||_inf <= 2 sum_{i>r} sigma_i.
        # The grid gives a lower estimate of the H-inf norm, so the upper bound must hold on it;
        # the grid contains the damped natural frequencies where the error peaks, so it also
        # reaches the theorem's lower bound sigma_{r+1} (observed 2x above it).
        err = max(np.linalg.norm(tf(full, 1j * w) - tf(r, 1j * w), 2) for w in grid)
        assert err <= 2 * hsv[n_c:].sum()
        assert err >= hsv[n_c]


def test_balanced_truncation_errors():
    t = build_truss(TrussSpec())
    omega, phi = normal_modes(t.M, t.K)
    modes = _modes(t, omega, phi)
    # Modes 10..36 not seen by the inputs: the minimal order is 18 < N_C = 24.
    p_u = modes.phi_inputs.copy()
    p_u[:, 9:] = 0.0
    unctrb = NormalModes(omega_rad_s=omega, zeta=modes.zeta, phi_sensors=modes.phi_sensors, phi_inputs=p_u,
                         Xi=modes.Xi, collocated=modes.collocated, complexity=modes.complexity)
    with pytest.raises(ValueError, match="n_c = 24"):
        balanced_rom(unctrb, 24)
    unstable = NormalModes(omega_rad_s=omega, zeta=modes.zeta, phi_sensors=modes.phi_sensors,
                           phi_inputs=modes.phi_inputs, Xi=-modes.Xi, collocated=modes.collocated,
                           complexity=modes.complexity)
    with pytest.raises(ValueError, match="stable"):
        balanced_rom(unstable, 24)
    for bad in (13, 0, 74):
        with pytest.raises(ValueError, match=f"n_c = {bad}"):
            balanced_rom(modes, bad)


def test_static_receptance_and_completeness_metrics(case):
    t, modes, mm, truth, msv = case
    # Eq. (29) with C_d = C_v A^-1 is the physical displacement receptance C K^-1 B.
    h_true = static_receptance(truth)
    h_phys = t.C_vel @ np.linalg.solve(t.K, t.B_force)
    np.testing.assert_allclose(h_true, h_phys, rtol=0, atol=RTOL_STATIC * np.abs(h_phys).max())
    # Exact modes: the full identified model is the truth.
    e = static_completeness(full_order_model(modes).system, truth)
    assert e.percent_error_norm < 100 * RTOL_STATIC and e.percent_norm_difference < 100 * RTOL_STATIC
    # Scaling B by 2 doubles H(0): both metrics are exactly 100 %.
    twice = StateSpace(a=truth.a, b=2 * truth.b, c=truth.c, d=truth.d)
    e2 = static_completeness(twice, truth)
    assert abs(e2.percent_norm_difference - 100) < 1e-9 and abs(e2.percent_error_norm - 100) < 1e-9
    # Flipping the sign keeps the norm (0 % norm difference) but the error norm is 200 %.
    neg = StateSpace(a=truth.a, b=-truth.b, c=truth.c, d=truth.d)
    e3 = static_completeness(neg, truth)
    assert e3.percent_norm_difference < 1e-9 and abs(e3.percent_error_norm - 200) < 1e-9
    with pytest.raises(ValueError, match="must match"):
        static_completeness(StateSpace(a=truth.a, b=truth.b[:, :2], c=truth.c, d=truth.d[:, :2]), truth)


def test_table1_rows(case):
    t, modes, mm, truth, msv = case
    rows = table1_rows(mm, modes, msv=msv, n_c=TABLE1_N_C)
    assert len(rows) == 15 and [r.rom_dof for r in rows] == list(range(1, 16))
    assert all(r.moms_residual_mode is None and r.moms_measure is None for r in rows[:3])  # physical DOF
    eim = effective_interface_mass(mm.Mc)
    assert [r.moms_residual_mode for r in rows[3:]] == (eim.order[:12] + 1).tolist()
    np.testing.assert_array_equal([r.moms_measure for r in rows[3:]], eim.normalized[eim.order[:12]])
    assert rows[3].moms_measure == 1.0 and rows[0].msv_measure == 1.0 and rows[0].msm_measure == 1.0
    msm = mode_shape_magnitude(modes.phi_inputs, modes.omega_rad_s)
    assert [r.msm_mode for r in rows] == (msm.order[:15] + 1).tolist()
    assert [r.msv_mode for r in rows] == (msv_ranking(msv).order[:15] + 1).tolist()
    for col in ("moms_measure", "msv_measure", "msm_measure"):
        vals = [getattr(r, col) for r in rows if getattr(r, col) is not None]
        assert np.all(np.diff(vals) <= 0), col
    assert len(table1_rows(mm, modes, msv=msv, n_c=12)) == 6
    with pytest.raises(ValueError, match="n_c = 4"):
        table1_rows(mm, modes, msv=msv, n_c=4)  # below 2 n_u


def test_table2_rows(case, perturbed):
    t, modes, mm, truth, msv = case
    rows = table2_rows(modes, truth, msv=msv, moms=mm, orders=ORDERS)
    assert [(r.model, r.n_c) for r in rows] == [(METHOD_FULL, 72)] + [
        (m, n) for m in (METHOD_MOMS, METHOD_MT_MSV, METHOD_BR, METHOD_MT_MSM) for n in ORDERS]
    for r in rows:
        rom_error = r.percent_error_norm
        assert r.percent_norm_difference <= rom_error + 1e-12  # | ||a|| - ||b|| | <= ||a - b||
    # Perturbed modes: MOMS rows equal the full-order row (the seed's 0.0499 = 0.0499).
    rows_p = table2_rows(perturbed, truth, msv=msv, orders=ORDERS)
    full = rows_p[0]
    assert full.percent_error_norm > 0.1  # 1 % perturbations give a visible error
    for r in rows_p[1:3]:
        assert r.model == METHOD_MOMS
        # Both percentages are computed from receptances equal to RTOL_STATIC relative.
        assert abs(r.percent_norm_difference - full.percent_norm_difference) < 100 * RTOL_STATIC
        assert abs(r.percent_error_norm - full.percent_error_norm) < 100 * RTOL_STATIC
    assert Table2Row.COLUMNS[0] == ("model", "Model") and Table1Row.COLUMNS[0][0] == "rom_dof"
    # One order only: the full row, then one row per method.
    assert [r.n_c for r in table2_rows(modes, truth, msv=msv, moms=mm, orders=(12,))] == [72, 12, 12, 12, 12]


def test_order_validation(case):
    t, modes, mm, truth, msv = case
    for bad in (5, 4, 74):  # odd; below 2 n_u; above 2 N
        with pytest.raises(ValueError, match=f"n_c = {bad}"):
            moms_rom(mm, bad)
    with pytest.raises(ValueError, match="n_c = 73"):
        mt_msm_rom(modes, 73)
    with pytest.raises(ValueError, match="msv has shape"):
        mt_msv_rom(modes, 24, msv=msv[:10])
