"""harness.sim.plant: MuJoCo's linearization vs the hand-assembled truss (the truth check)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from harness.sim.plant import linearize, load_plant, modal_damping
from harness.sim.truss import TrussSpec, build_truss, to_mjcf

pytestmark = pytest.mark.mujoco

#: K from central differences of qfrc_passive with step 1e-6 m: truncation ~(q/L)^2 ~ 1e-12,
#: rounding ~ eps * |f| / step ~ 1e-10 relative. The issue asks < 1e-8.
K_RTOL = 1e-8


def test_mass_and_stiffness_match_hand_assembly(truss, truth):
    assert np.linalg.norm(truth.K - truss.K) / np.linalg.norm(truss.K) < K_RTOL
    np.testing.assert_allclose(truth.M, truss.M, rtol=1e-14, atol=0)  # mj_fullM of point masses: exact
    np.testing.assert_array_equal(truth.B_force, truss.B_force)
    np.testing.assert_array_equal(truth.C_vel, truss.C_vel)


def test_eigenfrequencies_match_hand_assembly(truss, truth):
    lam_hand = np.sort(np.linalg.eigvals(np.linalg.solve(truss.M, truss.K)).real)
    np.testing.assert_allclose(truth.omega_rad_s**2, lam_hand, rtol=1e-8)


def test_modal_damping_is_0p1_percent_on_every_mode(truth):
    # Phi^T D Phi = diag(2 zeta omega) exactly (D is built from the same modes; roundoff only)
    modal = truth.Phi.T @ truth.D @ truth.Phi
    np.testing.assert_allclose(np.diag(modal), 2e-3 * truth.omega_rad_s, rtol=1e-8)
    off = modal - np.diag(np.diag(modal))
    assert np.abs(off).max() < 1e-10 * np.abs(modal).max()


def test_damping_callback_is_removed_after_use(plant):
    d = mujoco.MjData(plant.model)
    with modal_damping(plant):
        assert mujoco.get_mjcb_passive() is not None
        with pytest.raises(RuntimeError, match="cannot nest"), modal_damping(plant):
            pass
        mujoco.mj_step(plant.model, d)
    assert mujoco.get_mjcb_passive() is None


def test_free_decay_of_mode_one_has_the_damping_ratio(plant, truth):
    # Start in mode 1 with unit modal velocity; after n periods the modal amplitude decays by
    # exp(-zeta omega t). RK4 at h = 1e-4 s: the damping error ~ (omega h)^4 is < 1e-9.
    m = plant.model
    d = mujoco.MjData(m)
    phi1, w1 = truth.Phi[:, 0], truth.omega_rad_s[0]
    d.qvel[:] = phi1
    period = 2 * np.pi / w1
    n_steps = int(round(5 * period / m.opt.timestep))
    with modal_damping(plant):
        mujoco.mj_step(m, d, nstep=n_steps)
    t = n_steps * m.opt.timestep
    eta = phi1 @ truth.M @ d.qpos
    eta_dot = phi1 @ truth.M @ d.qvel
    amplitude = np.hypot(eta * w1, eta_dot)  # conserved up to damping for a free mode
    wd = w1 * np.sqrt(1 - 1e-6)
    expected = np.exp(-1e-3 * w1 * t) * np.hypot(np.sin(wd * t) * w1 / wd, np.cos(wd * t))
    assert amplitude == pytest.approx(expected, rel=2e-3)  # sqrt(1 - zeta^2) phase terms: O(zeta)


def test_free_free_variant_linearizes_and_simulates():
    t = build_truss(TrussSpec(fixed_nodes=()))
    p = load_plant(to_mjcf(t), t, zeta=1e-3, timestep_s=1e-4)
    tm = linearize(p)
    assert tm.n_dof == 40
    # three rigid-body modes at 0 Hz to numerical precision (FD K: ~1e-10 relative)
    assert np.all(tm.omega_rad_s[:3] < 1e-3) and tm.omega_rad_s[3] > 2 * np.pi
    assert np.all(tm.zeta[:3] == 0)
    # a force pulse gives rigid translation: total z-momentum = impulse (1 N x 1 ms)
    d = mujoco.MjData(p.model)
    d.ctrl[0] = 1.0
    with modal_damping(p):
        mujoco.mj_step(p.model, d, nstep=10)
        d.ctrl[:] = 0
        mujoco.mj_step(p.model, d, nstep=2000)
    masses = np.diag(tm.M)
    pz = masses[1::2] @ d.qvel[1::2]
    assert pz == pytest.approx(1e-3, rel=1e-9)
    assert np.all(np.isfinite(d.qpos))


def test_bad_integrator_is_a_clear_error(truss):
    with pytest.raises(ValueError, match="integrator"):
        load_plant(to_mjcf(truss), truss, zeta=1e-3, timestep_s=1e-4, integrator="leapfrog")
