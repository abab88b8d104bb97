"""CBSI (moms.cbsi): mass-normalized normal modes from a continuous realization.

Truth: ``harness.sim.truss`` (pure numpy) M, K, 0.1 % modal damping; mass-normalized Phi from
``normal_modes``; sensors C_vel (3 collocated first), inputs B_force. No MuJoCo.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from conftest import ZETA, hand_state_space
from harness.sim.truss import modal_damping_matrix, normal_modes
from moms.cbsi import NO_COLLOCATED_SENSOR, POSITIVE_DRIVING_POINT_RTOL, _residues, cbsi, complexity, normalize_modes
from moms.era import continuous_subset, era
from moms.discretize import discretize_zoh, markov_parameters
from moms.types import StateSpace

pytestmark = pytest.mark.numerics

DT_S = 1e-3
N_T = 10_001
COLLOCATED = (0, 1, 2)  # sensors v_t9_z, v_b6_z, v_t3_z are at the three actuator DOF


@pytest.fixture(scope="module")
def exact(truss):
    omega, phi = normal_modes(truss.M, truss.K)
    a, b, c = hand_state_space(truss)
    ss = StateSpace(a=a, b=b, c=c, d=np.zeros((c.shape[0], b.shape[1])))
    return dict(omega=omega, phi_y=truss.C_vel @ phi, phi_u=truss.B_force.T @ phi, ss=ss)


def shape_errors(nm, phi_y, phi_u):
    """Per-mode relative errors of phi_inputs and phi_sensors, up to the per-mode sign."""
    sign = np.sign(np.sum(nm.phi_inputs * phi_u, axis=0))
    e_u = np.linalg.norm(nm.phi_inputs - sign * phi_u, axis=0) / np.linalg.norm(phi_u, axis=0)
    e_y = np.linalg.norm(nm.phi_sensors - sign * phi_y, axis=0) / np.linalg.norm(phi_y, axis=0)
    return e_u, e_y


def check_against_truth(nm, exact, tol):
    np.testing.assert_allclose(nm.omega_rad_s, exact["omega"], rtol=tol)
    np.testing.assert_allclose(nm.zeta, ZETA, rtol=tol)
    np.testing.assert_allclose(nm.Xi, np.diag(2 * ZETA * exact["omega"]), rtol=tol, atol=0)
    e_u, e_y = shape_errors(nm, exact["phi_y"], exact["phi_u"])
    assert e_u.max() <= tol and e_y.max() <= tol
    assert nm.complexity.max() <= tol  # proportional damping: real residues


def test_exact_model_gives_truth_modes(exact):
    # CBSI of the exact (physical-coordinate) model: mass normalization from the driving
    # points must reproduce phi_y = C_vel Phi and phi_u = B^T Phi of the mass-normalized
    # eigenvectors; only rounding of eig on a 72x72 matrix (~1e-12) separates them.
    nm = cbsi(exact["ss"], collocated=COLLOCATED)
    assert nm.phi_sensors.shape == (6, 36) and nm.phi_inputs.shape == (3, 36)
    check_against_truth(nm, exact, 1e-9)
    # collocated constraint: the collocated sensor rows equal the input rows
    np.testing.assert_allclose(nm.phi_sensors[list(COLLOCATED)], nm.phi_inputs, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(nm.collocated, COLLOCATED)
    # sign convention: the largest |phi_u| entry of each mode is positive
    big = np.argmax(np.abs(nm.phi_inputs), axis=0)
    assert np.all(nm.phi_inputs[big, np.arange(36)] > 0)


def test_era_then_cbsi_noise_free(exact):
    # Step 1 + Step 2 on noise-free Markov data: the 1e-6 (measured 1e-12).
    y = markov_parameters(discretize_zoh(exact["ss"], DT_S), N_T)
    real = era(y, DT_S, order=72)
    nm = cbsi(real.continuous, collocated=COLLOCATED)
    check_against_truth(nm, exact, 1e-6)
    # same mode order as the ERA table (its MSV/EMAC/MPC apply row by row)
    np.testing.assert_allclose(nm.omega_rad_s, real.modes.omega_rad_s, rtol=1e-12)


def test_partial_collocation_gives_same_modes(exact):
    # Inputs without a collocated sensor get phi_u by least squares over all sensors;
    # with exact data any single driving point fixes the same mass normalization.
    for coll in ((0, NO_COLLOCATED_SENSOR, 2), (NO_COLLOCATED_SENSOR, NO_COLLOCATED_SENSOR, 2)):
        nm = cbsi(exact["ss"], collocated=coll)
        check_against_truth(nm, exact, 1e-9)


def test_invariant_to_state_coordinates(exact):
    # Residues are invariant under x -> T x, so CBSI of a similarity-transformed model is the same.
    rng = np.random.default_rng(3)
    n = exact["ss"].n_states
    q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    t = q * rng.uniform(0.5, 2.0, n)  # cond(T) <= 4
    ss = exact["ss"]
    ss_t = StateSpace(a=np.linalg.solve(t, ss.a @ t), b=np.linalg.solve(t, ss.b), c=ss.c @ t, d=ss.d)
    nm, nm_t = cbsi(ss, collocated=COLLOCATED), cbsi(ss_t, collocated=COLLOCATED)
    # Eigenvectors of the pair 228.20 / 228.34 Hz (gap 0.87 rad/s) against ||A|| ~ 3e6 s^-2
    # are conditioned ~ ||A|| / gap: eps * 4e6 ~ 1e-9, times cond(T) and the
    # non-normality of A in physical coordinates; allowed 1e-6.
    np.testing.assert_allclose(nm_t.phi_inputs, nm.phi_inputs, rtol=0, atol=1e-6)
    np.testing.assert_allclose(nm_t.phi_sensors, nm.phi_sensors, rtol=0, atol=1e-6)
    # eig backward error eps ||A|| ~ 7e-10 rad/s against omega_1 = 15.6 rad/s, times cond
    np.testing.assert_allclose(nm_t.omega_rad_s, nm.omega_rad_s, rtol=1e-8)


def test_complexity_flags_nonproportional_damping(truss, exact):
    # A discrete dashpot at one actuator DOF makes the damping non-proportional: residues
    # become complex; with proportional damping (above) the diagnostic is at rounding level.
    omega, phi = normal_modes(truss.M, truss.K)
    dmp = modal_damping_matrix(truss.M, phi, omega, np.full(omega.size, ZETA))
    j = truss.dof_index("t9", "z")
    dmp[j, j] += 20.0  # N s/m, ~ 2 zeta omega m for the upper modes
    n = truss.n_dof
    minv = np.linalg.inv(truss.M)
    a = np.block([[np.zeros((n, n)), np.eye(n)], [-minv @ truss.K, -minv @ dmp]])
    ss = StateSpace(a=a, b=exact["ss"].b, c=exact["ss"].c, d=exact["ss"].d)
    nm = cbsi(ss, collocated=COLLOCATED)
    assert nm.complexity.max() > 1e-3  # >= 1e6 x the proportional case
    assert np.all(np.isfinite(nm.phi_sensors))


@pytest.mark.parametrize("flip", [0, 1, 2])
def test_wrong_sign_driving_point_raises(exact, flip):
    # A sensor with the wrong sign: every driving-point residue of that pair is -phi_u^2.
    c = exact["ss"].c.copy()
    c[flip] *= -1
    ss = StateSpace(a=exact["ss"].a, b=exact["ss"].b, c=c, d=exact["ss"].d)
    with pytest.raises(ValueError, match=rf"input {flip} / sensor {flip}: 100.0 %.*not a physical collocated pair"):
        cbsi(ss, collocated=COLLOCATED)


def test_swapped_pairing_raises(exact):
    # Sensor rows 0 and 1 given for the wrong inputs: the "driving points" are transfer
    # terms phi_t9 phi_b6 of mixed sign (about half of their magnitude negative).
    with pytest.raises(ValueError, match=r"negative driving-point residue \(input 0 / sensor 1: \d+\.\d %, "
                                         r"input 1 / sensor 0"):
        cbsi(exact["ss"], collocated=(1, 0, 2))


@pytest.mark.parametrize("coll, match", [
    ((NO_COLLOCATED_SENSOR,) * 3, r"no collocated force/sensor pair"),
    ((), r"must be 3 integers"),
    ((0, 1), r"must be 3 integers"),
    ((0, 1, 6), r"sensor rows must be in \[0, 5\]"),
    ((0, 0, 2), r"a sensor is paired with two inputs"),
    ((0.0, 1.0, 2.0), r"must be 3 integers"),
])
def test_bad_collocation_raises(exact, coll, match):
    with pytest.raises(ValueError, match=match):
        cbsi(exact["ss"], collocated=coll)


def test_bad_models_raise(exact):
    ss = exact["ss"]
    with pytest.raises(ValueError, match=r"needs a continuous model; got dt_s = 0.001"):
        cbsi(discretize_zoh(ss, DT_S), collocated=COLLOCATED)
    with pytest.raises(ValueError, match=r"sensor_type = 'strain'"):
        cbsi(ss, collocated=COLLOCATED, sensor_type="strain")
    with pytest.raises(ValueError, match=r"unstable poles"):  # -A: spectrum mirrored to Re > 0
        cbsi(StateSpace(a=-ss.a, b=ss.b, c=ss.c, d=ss.d), collocated=COLLOCATED)
    real = StateSpace(a=np.diag([-1.0, -2.0]), b=np.ones((2, 1)), c=np.ones((1, 2)), d=np.zeros((1, 1)))
    with pytest.raises(ValueError, match=r"real \(non-oscillatory\) poles \[-1.0, -2.0\]"):
        cbsi(real, collocated=(0,))


@pytest.fixture(scope="module")
def exact_realization(exact):
    """ERA of the noise-free Markov parameters at order 72: the 36 truss modes."""
    return era(markov_parameters(discretize_zoh(exact["ss"], DT_S), 2001), DT_S, order=72, n_block_rows=100,
               n_block_cols=600)


def test_a_mode_without_positive_driving_point_residue_is_dropped(exact, exact_realization):
    """Flip one weak mode's residue: its driving-point block becomes -phi_u phi_u^T, while each pair's
    negative share stays below MAX_NEGATIVE_DRIVING_POINT_FRACTION.

    The flipped block's largest eigenvalue is rounding, +-1e-16 of its largest |eigenvalue| with a sign
    set by the BLAS kernel; the test checks it is at least 1000x below POSITIVE_DRIVING_POINT_RTOL
    (1e-12), so the mode is clearly on the "not normalizable" side on every kernel."""
    real = exact_realization
    m = real.modes
    k = int(np.argmin(np.abs(m.b_modal).sum(axis=1) * np.abs(m.c_modal[:3]).sum(axis=0)))
    flipped = dataclasses.replace(real, modes=dataclasses.replace(m, b_modal=m.b_modal * np.where(
        np.arange(m.n_modes) == k, -1.0, 1.0)[:, None]))
    _, g_re, _ = _residues(continuous_subset(flipped, np.arange(m.n_modes)), "velocity")
    block = g_re[k][np.ix_(COLLOCATED, COLLOCATED)]
    mu = np.linalg.eigvalsh(0.5 * (block + block.T))  # as normalize_modes reads it
    assert mu[-1] <= 1e-3 * POSITIVE_DRIVING_POINT_RTOL * np.abs(mu).max()
    res = normalize_modes(continuous_subset(flipped, np.arange(m.n_modes)), collocated=COLLOCATED)
    assert [d.index for d in res.dropped] == [k]
    assert "cannot be mass-normalized" in res.dropped[0].reason
    assert res.dropped[0].omega_rad_s == pytest.approx(m.omega_rad_s[k], rel=1e-12)
    keep = np.delete(np.arange(m.n_modes), k)
    np.testing.assert_array_equal(res.source_index, keep)
    # the others are exactly CBSI of the model without mode k
    ref = cbsi(continuous_subset(real, keep), collocated=COLLOCATED)
    for f in ("omega_rad_s", "zeta", "phi_sensors", "phi_inputs", "complexity"):
        np.testing.assert_allclose(getattr(res.modes, f), getattr(ref, f), rtol=1e-12, atol=1e-14)
    assert res.complexity.shape == (m.n_modes,)
    with pytest.raises(ValueError, match=rf"modes \[{k}\] .* cannot be mass-normalized .*normalize_modes drops them"):
        cbsi(continuous_subset(flipped, np.arange(m.n_modes)), collocated=COLLOCATED)


def test_complexity_is_the_one_normalize_modes_reports(exact_realization):
    ss = exact_realization.continuous
    np.testing.assert_array_equal(complexity(ss), normalize_modes(ss, collocated=COLLOCATED).complexity)
    assert complexity(ss).max() < 1e-6  # noise-free, proportional damping
