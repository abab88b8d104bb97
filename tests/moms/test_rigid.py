"""Rigid-body modes from an ERA realization (``moms.rigid``) and the free-free ROM / LQG chain.

Oracles: the exact free-free truss (hand-assembled M, K; ``harness.sim.truss``, pure numpy):
its rigid-body residue sum_r phi_y phi_u^T (any mass-normalized basis of the rigid subspace
gives the same), the Guyan Mbar, Kbar at the actuator DOF, the spectral elastic receptance
sum_e phi phi^T / omega^2, the transfer function (unchanged by removing rigid displacements),
and the Riccati / Lyapunov equations themselves.

Tolerances. Noise-free ERA of the exact ZOH Markov parameters at the minimal order
(2 x 37 elastic + 3 rigid velocity states) reproduces the data to ~1e-12 relative; the
measured residue error is 3e-12, so 1e-8 leaves margin for BLAS differences while any
algebraic error is O(1). MOMS of the ERA modes against Guyan: ERA's elastic modes carry
~1e-9 relative errors amplified by the flexibility's conditioning (measured 1e-8), 1e-6.
Riccati residuals (relative): the free-free designs measured <= 8e-9 (3e-8 for the
noncollocated full model), so 1e-6; Lyapunov residuals measured ~1e-16, so 1e-12.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from harness.sim.truss import TrussSpec, build_truss, modal_damping_matrix, normal_modes
from moms import era, lqg, reduction, rigid
from moms.mass_stiffness import RIGID_OMEGA_RAD_S, build_moms, guyan_stiffness
from moms.discretize import discretize_zoh, markov_parameters
from moms.types import NormalModes, SecondOrderModel, StateSpace

pytestmark = pytest.mark.numerics

ZETA = 1e-3
DT_S = 1e-3
N_T = 3001
ACTUATORS = (("t9", "z"), ("b6", "z"), ("t3", "z"), ("b9", "x"))
SENSORS = (("t0", "x"), ("t7", "z"), ("b4", "z"))
RTOL_RESIDUE = 1e-8
RTOL_MOMS_ERA = 1e-6
RICCATI_TOL = 1e-6
LYAPUNOV_TOL = 1e-12
#: Rounding allowance of a transfer function evaluated by a linear solve, in units of cond(sI - A) eps.
COND_ULPS = 1.0
WEIGHTS = lqg.LqgWeights(q_weight=0.25, r_weight=0.01, w_intensity=1.0, v_intensity=0.01)


def rel(a, b):
    return np.linalg.norm(a - b) / np.linalg.norm(b)


@pytest.fixture(scope="module")
def ff():
    """The free-free truss, its exact modes, truth state space and noise-free ERA at the minimal order."""
    t = build_truss(TrussSpec(fixed_nodes=(), actuators=ACTUATORS, extra_sensors=SENSORS))
    w, phi = normal_modes(t.M, t.K)
    is_rigid = w < RIGID_OMEGA_RAD_S
    zeta = np.where(is_rigid, 0.0, ZETA)
    D = modal_damping_matrix(t.M, phi, w, zeta)
    truth = SecondOrderModel(M=t.M, D=D, K=t.K, B=t.B_force, C_vel=t.C_vel).state_space()
    omega = np.where(is_rigid, 0.0, w)
    modes = NormalModes(omega_rad_s=omega, zeta=zeta, phi_sensors=t.C_vel @ phi, phi_inputs=t.B_force.T @ phi,
                        Xi=np.diag(2 * zeta * omega), collocated=np.array(t.collocated_rows),
                        complexity=np.zeros(w.size))
    y = markov_parameters(discretize_zoh(truth, DT_S), N_T)
    n_el = int((~is_rigid).sum())
    real = era.era(y, DT_S, order=2 * n_el + 3, n_block_rows=200, n_block_cols=1000)
    r_true = t.C_vel @ phi[:, is_rigid] @ phi[:, is_rigid].T @ t.B_force
    return dict(truss=t, truth=truth, modes=modes, real=real, r_true=r_true, phi=phi, rigid=is_rigid)


def test_cluster_residue_exact_on_noise_free_data(ff):
    cl = rigid.rigid_cluster(ff["real"].discrete)
    assert cl.n_poles == 3
    assert cl.freq_hz.max() < 0.01  # acceptance: rigid-body modes identified below 0.01 Hz
    assert rel(cl.residue, ff["r_true"]) < RTOL_RESIDUE


def test_rigid_modes_mass_normalized_through_driving_points(ff):
    t = ff["truss"]
    rm = rigid.rigid_modes(rigid.rigid_cluster(ff["real"].discrete), collocated=t.collocated_rows, n_rigid=3)
    md = rm.modes
    assert np.all(md.omega_rad_s == 0) and md.n_modes == 3
    pr = ff["phi"][:, ff["rigid"]]
    # The rigid subspace's basis is free up to an orthogonal Q: compare the invariant products.
    pu_true, py_true = t.B_force.T @ pr, t.C_vel @ pr
    assert rel(md.phi_inputs @ md.phi_inputs.T, pu_true @ pu_true.T) < RTOL_RESIDUE
    assert rel(md.phi_sensors @ md.phi_inputs.T, py_true @ pu_true.T) < RTOL_RESIDUE
    q = np.linalg.lstsq(pu_true, md.phi_inputs, rcond=None)[0]  # md = truth Q
    assert np.abs(q.T @ q - np.eye(3)).max() < RTOL_RESIDUE
    assert rm.rank_ratio < 1e-9 and rm.truncation_error < 1e-9


def test_rigid_modes_need_the_cluster_and_the_driving_points(ff):
    t = ff["truss"]
    cl = rigid.rigid_cluster(ff["real"].discrete)
    with pytest.raises(ValueError, match="poles below"):
        rigid.rigid_modes(cl, collocated=t.collocated_rows, n_rigid=4)
    with pytest.raises(ValueError, match="collocated pairs"):
        rigid.rigid_modes(cl, collocated=[0, 1, -1, -1], n_rigid=3)
    far = rigid.rigid_cluster(ff["real"].discrete, max_hz=1e-12)
    assert far.n_poles == 0 and not np.any(far.residue)


def test_moms_from_era_modes_matches_guyan_of_truth(ff):
    """ERA (noise free) elastic modes -> CBSI, rigid cluster -> moms.rigid, merged -> Eq. (15)."""
    from moms import cbsi

    t, real = ff["truss"], ff["real"]
    keep = np.flatnonzero(real.modes.freq_hz >= rigid.RIGID_MAX_HZ)
    elastic = cbsi.cbsi(era.continuous_subset(real, keep), collocated=np.array(t.collocated_rows)) \
        if hasattr(era, "continuous_subset") else cbsi.cbsi(real.continuous, collocated=np.array(t.collocated_rows))
    rm = rigid.rigid_modes(rigid.rigid_cluster(real.discrete), collocated=t.collocated_rows, n_rigid=3)
    modes = rigid.merge_modes(rm.modes, elastic)
    mm = build_moms(modes)
    assert mm.n_rigid == 3
    ret = t.actuator_dof
    K, M = t.K, t.M
    oth = np.setdiff1d(np.arange(K.shape[0]), ret)
    T = np.zeros((K.shape[0], ret.size))
    T[ret] = np.eye(ret.size)
    T[oth] = -np.linalg.solve(K[np.ix_(oth, oth)], K[np.ix_(oth, ret)])
    assert rel(mm.Mbar, T.T @ M @ T) < RTOL_MOMS_ERA
    kg = guyan_stiffness(K, ret)
    assert np.linalg.matrix_rank(kg, tol=1e-9 * np.abs(kg).max()) == 1  # 4 DOF - 3 rigid motions
    assert rel(mm.Kbar, kg) < RTOL_MOMS_ERA


def test_planar_rigid_shapes_and_reach(ff):
    t = ff["truss"]
    shapes = rigid.planar_rigid_shapes(t.node_xy, t.dof_node, t.dof_dir)
    assert np.abs(t.K @ shapes).max() < 1e-12 * np.abs(t.K).max()  # zero strain energy: rigid motions
    centre = t.node_xy.mean(axis=0)
    assert rigid.unreached_rigid_motion(shapes[t.actuator_dof], centre) is None
    dof = [t.dof_names.index(n) for n in ("t9_z", "b6_z", "t3_z")]
    assert rigid.unreached_rigid_motion(shapes[dof], centre) == "x translation"
    dof = [t.dof_names.index(n) for n in ("t3_z", "b3_z", "t5_x")]  # pinned at (3, 1) against these
    assert rigid.unreached_rigid_motion(shapes[dof], centre) == "rotation about (x, z) = (3, 1) m"


def test_elastic_receptance(ff):
    modes, truth = ff["modes"], ff["truth"]
    el = modes.omega_rad_s > 0
    h_ref = (modes.phi_sensors[:, el] / modes.omega_rad_s[el] ** 2) @ modes.phi_inputs[:, el].T
    h_modal = reduction.static_receptance(reduction.full_order_model(modes).system)
    h_truth = reduction.static_receptance(truth)
    assert rel(h_modal, h_ref) < 1e-10
    assert rel(h_truth, h_ref) < 1e-8  # physical coordinates: the Sylvester decoupling loses a few digits


def test_roms_keep_rigid_modes(ff):
    modes = ff["modes"]
    mm = build_moms(modes)
    msv = np.r_[np.full(3, np.nan), np.linspace(1, 0.1, modes.n_modes - 3)]
    for method in ("MOMS", "MT-MSV", "MT-MSM", "BR"):
        rom = reduction.build_rom(method, 12, modes=modes, msv=msv, moms=mm, msm_equation=28)
        assert rom.system.n_states == 12
        # The rigid part of G(s) = C (sI - A)^-1 B is R_rigid / s: s G(s) -> R_rigid as s -> 0; at
        # s = 0.05j rad/s the elastic part adds (s / omega_1)^2 ~ 4e-7 relative (omega_1 = 82 rad/s).
        s = 0.05j
        g = rom.system.c @ np.linalg.solve(s * np.eye(12) - rom.system.a, rom.system.b)
        r_rig = modes.phi_sensors[:, :3] @ modes.phi_inputs[:, :3].T
        assert rel(s * g, r_rig) < 1e-5, method
    with pytest.raises(ValueError, match="rigid-body modes first"):
        reduction.modal_truncation(modes, 12, ranking=reduction.rank_by("x", np.arange(1.0, modes.n_modes + 1)),
                                   method="bad")


def test_remove_rigid_displacements_keeps_transfer_function(ff):
    """G(s) of the velocity-minimal model equals the full one's to the rounding of the solve.

    Tolerance: a linear solve's forward error is ~cond(sI - A) eps (Higham, *Accuracy and Stability
    of Numerical Algorithms*, 2nd ed., Sec. 7.1), and the neglected rigid-body stiffness W^T A N is
    the rounding of K q_r, ~eps ||A||; both scale as cond(sI - A) eps (4.0e7 eps = 8.9e-9 at s =
    0.3j, where the rigid poles at 0 make the solve worst). Bound: ``COND_ULPS`` x that, per s.
    Measured on OpenBLAS's Haswell, SkylakeX, Sandybridge and Nehalem kernels: at most 0.125 cond eps
    (1.1e-9, Haswell, s = 0.3j), 8x inside; a wrong reduction (a rigid displacement left in, a state
    lost) is off by O(1)."""
    truth = ff["truth"]
    red = lqg.remove_rigid_displacements(truth)
    assert red.n_states == truth.n_states - 3
    for s in (0.3j, 5.0 + 40j, 1e3j):
        pencil = s * np.eye(truth.n_states) - truth.a
        g = truth.c @ np.linalg.solve(pencil, truth.b)
        g_r = red.c @ np.linalg.solve(s * np.eye(red.n_states) - red.a, red.b)
        assert rel(g_r, g) < COND_ULPS * np.linalg.cond(pencil) * np.finfo(float).eps
    cant = build_truss(TrussSpec())
    fixed = SecondOrderModel(M=cant.M, D=1e-3 * cant.K, K=cant.K, B=cant.B_force, C_vel=cant.C_vel).state_space()
    assert lqg.remove_rigid_displacements(fixed) is fixed  # no rigid-body modes: the same object


@pytest.mark.parametrize("method", ["MOMS", "BR", "full"])
def test_lqg_on_free_free_rom_and_truth(ff, method):
    t, modes, truth = ff["truss"], ff["modes"], ff["truth"]
    mm = build_moms(modes)
    rom = reduction.build_rom(method, 12, modes=modes, msv=np.ones(modes.n_modes), moms=mm, msm_equation=28)
    fb = lqg.feedback_sets(t.collocated_rows, t.C_vel.shape[0])["collocated"]
    design = lqg.design_lqg(rom.system, feedback=fb, rho=0.1, weights=WEIGHTS)
    assert design.ok and design.rom.n_states == rom.system.n_states - 3
    assert max(design.regulator_residual, design.estimator_residual) < RICCATI_TOL
    cov = lqg.evaluate_closed_loop(truth, design)
    assert cov.stable and np.isfinite(cov.sigma_y) and np.isfinite(cov.sigma_u) and cov.sigma_u > 0
    assert cov.lyapunov_residual < LYAPUNOV_TOL
    # Independent Lyapunov solve (scipy) on the assembled loop of the velocity-minimal truth.
    loop = lqg.assemble_closed_loop(lqg.remove_rigid_displacements(truth), design)
    w_c = scipy.linalg.block_diag(np.eye(t.B_force.shape[1]), 0.01 * np.eye(len(fb.rows)))
    x = scipy.linalg.solve_continuous_lyapunov(loop.a, -loop.b @ w_c @ loop.b.T)
    y_cov = (loop.c @ x @ loop.c.T)[:t.C_vel.shape[0], :t.C_vel.shape[0]]
    assert abs(np.trace(y_cov) - cov.sigma_y) < 1e-6 * cov.sigma_y
