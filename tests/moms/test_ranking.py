"""Controllability rankings: effective interface mass (Eq. 23), MSM (Eqs. 27-28), MSV.

Oracles: the defining equations evaluated element by element, the effective-mass sum
rule M_c M_c^T = Mbar - M_mm for a lumped-mass model with all modes identified
(Kammer & Triller's "effective masses sum to the interface mass"), and invariances
(column signs of Mc, scale of the measure).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from harness.sim.truss import TrussSpec, build_truss, normal_modes
from moms.mass_stiffness import build_moms
from moms.ranking import effective_interface_mass, mode_shape_magnitude, msv_ranking, rank_by
from moms.types import NormalModes

pytestmark = pytest.mark.numerics

#: Sums of O(N) positive terms of size <= 1: round-off <= N eps ~ 1e-14.
RTOL_SUM = 1e-12


@pytest.fixture(scope="module")
def truss_moms():
    t = build_truss(TrussSpec())
    omega, phi = normal_modes(t.M, t.K)
    z = np.full(omega.size, 1e-3)
    ret = [t.dof_names.index(a[2:]) for a in t.actuator_names]
    modes = NormalModes(omega_rad_s=omega, zeta=z, phi_sensors=t.C_vel @ phi, phi_inputs=t.B_force.T @ phi,
                        Xi=np.diag(2 * z * omega), collocated=np.arange(3), complexity=np.zeros(omega.size))
    return t, ret, modes, build_moms(modes)


def test_effective_interface_mass_eq23_and_sum_rule(truss_moms):
    t, ret, modes, mm = truss_moms
    r = effective_interface_mass(mm.Mc)
    n_res = mm.n_residual
    expected = np.array([sum(mm.Mc[j, i] ** 2 for j in range(3)) for i in range(n_res)])  # Eq. (23) numerator
    expected /= np.trace(mm.Mc @ mm.Mc.T)  # Eq. (23) denominator (trace reading)
    np.testing.assert_allclose(r.measure, expected, rtol=RTOL_SUM, atol=0)
    assert abs(r.measure.sum() - 1.0) < RTOL_SUM
    # Sum rule: sum_i Mc(:, i) Mc(:, i)^T = Mbar - M_mm for a lumped mass (all modes identified).
    # Both sides are O(1) kg; MOMS reproduces Mbar to ~1e-14 relative, so 1e-10 is generous.
    m_mm = t.M[np.ix_(ret, ret)]
    np.testing.assert_allclose(mm.Mc @ mm.Mc.T, mm.Mbar - m_mm, rtol=0, atol=1e-10 * np.abs(mm.Mbar).max())
    # Normalized to max 1 (Table 1), ordered descending.
    assert r.normalized.max() == 1.0 and r.normalized[r.order[0]] == 1.0
    assert np.all(np.diff(r.measure[r.order]) <= 0)
    assert sorted(r.order.tolist()) == list(range(n_res))


def test_effective_interface_mass_invariances():
    rng = np.random.default_rng(20240611)
    mc = rng.standard_normal((3, 12))
    base = effective_interface_mass(mc)
    flipped = effective_interface_mass(mc * rng.choice([-1.0, 1.0], size=12))  # column signs are arbitrary
    scaled = effective_interface_mass(7.5 * mc)  # any scalar normalization: same measure
    for r in (flipped, scaled):
        np.testing.assert_allclose(r.measure, base.measure, rtol=RTOL_SUM)
        assert np.array_equal(r.order, base.order)


def test_mode_shape_magnitude_eq27_eq28(truss_moms):
    t, ret, modes, mm = truss_moms
    phi_u, w = modes.phi_inputs, modes.omega_rad_s
    r27 = mode_shape_magnitude(phi_u, w, equation=27)
    r28 = mode_shape_magnitude(phi_u, w)  # default is Eq. (28)
    g27 = np.array([phi_u[:, i] @ phi_u[:, i] for i in range(w.size)])  # Eq. (27)
    np.testing.assert_allclose(r27.measure, g27, rtol=RTOL_SUM)
    np.testing.assert_allclose(r28.measure, g27 / w**2, rtol=RTOL_SUM)  # Eq. (28)
    assert "28" in r28.name and "27" in r27.name
    # Eq. (28) = static (zero-frequency) contribution of each mode: sum over modes is the
    # trace of the interface flexibility, tr(Kbar^-1) (Eq. 13).
    np.testing.assert_allclose(r28.measure.sum(), np.trace(np.linalg.inv(mm.Kbar)), rtol=1e-10)
    for r in (r27, r28):
        assert np.all(np.diff(r.measure[r.order]) <= 0)


def test_msv_ranking_orders_given_values():
    msv = np.array([0.5, 2.0, 2.0, 1.0, 0.0])
    r = msv_ranking(msv)
    assert r.order.tolist() == [1, 2, 3, 0, 4]  # ties keep the lower mode index first
    np.testing.assert_array_equal(r.normalized, msv / 2.0)
    assert r.top(2).tolist() == [1, 2]


def test_invalid_inputs_raise():
    with pytest.raises(ValueError, match="equation"):
        mode_shape_magnitude(np.ones((2, 3)), np.ones(3), equation=26)
    with pytest.raises(ValueError, match="omega"):
        mode_shape_magnitude(np.ones((2, 3)), np.array([0.0, 1.0, 2.0]), equation=28)
    with pytest.raises(ValueError, match=">= 0"):
        msv_ranking(np.array([1.0, -0.1]))
    with pytest.raises(ValueError, match="identically zero"):
        effective_interface_mass(np.zeros((2, 4)))
    with pytest.raises(ValueError, match="k = 5"):
        rank_by("x", np.ones(3)).top(5)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(1, 6), n=st.integers(1, 40))
def test_effective_interface_mass_properties(seed, m, n):
    rng = np.random.default_rng(seed)
    mc = rng.standard_normal((m, n)) * rng.uniform(0.01, 10.0, n)
    r = effective_interface_mass(mc)
    assert abs(r.measure.sum() - 1.0) < RTOL_SUM  # Eq. (23) with the trace: sums to 1
    assert np.all(r.measure >= 0) and r.normalized.max() == 1.0
    assert np.all(np.diff(r.measure[r.order]) <= 0)
    # The top-k set maximizes the captured interface mass trace among all k-subsets:
    # equivalently, every kept measure >= every dropped one.
    k = n // 2
    if 0 < k < n:
        assert r.measure[r.top(k)].min() >= r.measure[r.order[k:]].max()
