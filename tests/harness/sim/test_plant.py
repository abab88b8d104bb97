"""harness.sim.plant: MuJoCo's linearization vs the hand-assembled truss (the truth check)."""

from __future__ import annotations

import ctypes
import sys
from fractions import Fraction
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest

import harness.sim
from harness.sim.plant import NATIVE_DAMPING, linearize, load_plant, load_native_damping, modal_damping
from harness.sim.truss import TrussSpec, build_truss, to_mjcf

pytestmark = [pytest.mark.numerics, pytest.mark.mujoco]

#: Native vs Python damping callback, one RK4 step: the same products summed in a possibly
#: different order (numpy's BLAS kernel is CPU-dependent), a few ulp of qacc.
NATIVE_RTOL = 1e-14
#: Sizes for the summation-order oracle: every residue mod 4 (OpenBLAS's row and column
#: remainders) and the two truss sizes (36 cantilevered, 40 free-free).
ORDER_SIZES = (1, 2, 3, 5, 6, 7, 9, 36, 40)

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


def test_linearized_damping_is_the_applied_matrix(plant, truth):
    # D = -d qfrc_passive / dq' read back through the native callback: exact up to the
    # symmetrization 0.5 (D + D^T) of a D that is symmetric to roundoff
    D = plant.damping_n_s_m
    assert np.linalg.norm(truth.D - D) <= 1e-12 * np.linalg.norm(D)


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


def python_damping_callback(D):
    """The reference: the pure-Python mjcb_passive the native one replaced (qfrc_passive -= D q')."""
    def passive(m, d):
        d.qfrc_passive[:] = d.qfrc_passive - D @ d.qvel
    return passive


def slide_chain(n):
    """A model with n slide joints, unit masses, no springs: qfrc_passive is the callback's alone."""
    bodies = '<body><joint type="slide" axis="1 0 0"/><inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>' * n
    return mujoco.MjModel.from_xml_string(f"<mujoco><worldbody>{bodies}{'</body>' * n}</worldbody></mujoco>")


def exact_fma(a, b, c):
    """a b + c rounded once (the oracle's fused multiply-add, in rational arithmetic)."""
    return float(Fraction(a) * Fraction(b) + Fraction(c))


def openblas_dgemv_t_order(D, v):
    """D v summed as _damping.c documents (OpenBLAS's x86-64 dgemv_t order), in plain Python."""
    n = len(v)
    nb = n - n % 4
    y = []
    for i, row in enumerate(D):
        fused = i < nb
        lanes = 2 if (not fused and n - nb >= 2 and i < nb + 2) else 4
        s = [0.0] * lanes
        for j in range(nb):
            s[j % lanes] = exact_fma(row[j], v[j], s[j % lanes]) if fused else s[j % lanes] + row[j] * v[j]
        yi = 0.0 + (s[0] + s[1] if lanes == 2 else (s[0] + s[2]) + (s[1] + s[3]))
        tail = [(row[j], v[j]) for j in range(nb, n)]
        if len(tail) == 1:
            yi = exact_fma(*tail[0], yi)
        elif len(tail) >= 2:
            t = exact_fma(*tail[0], tail[1][0] * tail[1][1])
            yi += exact_fma(*tail[2], t) if len(tail) == 3 else t
        y.append(yi)
    return np.array(y)


def test_package_has_the_native_damping_extension(plant):
    from harness.sim import _damping  # the compiled module itself, built by pip install

    assert _damping.__file__.endswith((".so", ".pyd"))
    assert ctypes.cast(NATIVE_DAMPING.passive, ctypes.c_void_p).value  # a non-null C function
    with modal_damping(plant):
        # the bindings keep the ctypes object and install its address as the raw C callback
        assert mujoco.get_mjcb_passive() is NATIVE_DAMPING.passive


def test_native_step_equals_the_python_callback_step(plant):
    # at q = 0 the bars are at rest length: the passive force is -D q' alone, so the damping
    # dominates qacc at the first RK4 stage and is 1/4 of the update
    m, D = plant.model, plant.damping_n_s_m
    v0 = np.random.default_rng(3).standard_normal(m.nv)
    native, python = mujoco.MjData(m), mujoco.MjData(m)
    for d in native, python:
        d.qvel[:] = v0
    with modal_damping(plant):
        mujoco.mj_step(m, native)
    mujoco.set_mjcb_passive(python_damping_callback(D))
    try:
        mujoco.mj_step(m, python)
    finally:
        mujoco.set_mjcb_passive(None)
    assert np.linalg.norm(python.qacc) > 0
    for name in ("qacc", "qvel", "qpos"):
        a, b = getattr(native, name), getattr(python, name)
        assert np.linalg.norm(a - b) <= NATIVE_RTOL * np.linalg.norm(b), name


@pytest.mark.parametrize("n", ORDER_SIZES)
def test_native_damping_force_has_the_documented_summation_order(n):
    # bitwise: the order _damping.c promises, checked against an independent rational-arithmetic
    # computation; it is the order of numpy's D @ v on x86-64 with AVX2 (OpenBLAS dgemv_t)
    rng = np.random.default_rng(n)
    m = slide_chain(n)
    d = mujoco.MjData(m)
    D = rng.standard_normal((n, n))
    v = rng.standard_normal(n) * 10.0 ** rng.uniform(-4, 4, n)  # spread magnitudes: order matters
    d.qvel[:] = v
    with modal_damping(SimpleNamespace(damping_n_s_m=D)):  # all modal_damping reads of a Plant
        mujoco.mj_forward(m, d)
    np.testing.assert_array_equal(d.qfrc_passive, 0.0 - openblas_dgemv_t_order(D, v))


def test_native_damping_refuses_a_model_of_another_size(plant):
    other = slide_chain(3)
    with modal_damping(plant), pytest.raises(mujoco.FatalError, match="nv = 3 but the damping matrix is 36 x 36"):
        mujoco.mj_step(other, mujoco.MjData(other))
    assert mujoco.get_mjcb_passive() is None


def test_missing_extension_is_an_import_error_naming_the_install(monkeypatch):
    monkeypatch.delattr(harness.sim, "_damping")
    monkeypatch.setitem(sys.modules, "harness.sim._damping", None)  # importing it now raises ImportError
    with pytest.raises(ImportError, match=r"pip install -e \."):
        load_native_damping()
