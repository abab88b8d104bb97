"""harness.sim.truss: hand assembly, validation, committed MJCF (no MuJoCo needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from harness.sim.truss import MODEL_FILES, TrussSpec, build_truss, normal_modes, to_mjcf

pytestmark = pytest.mark.numerics

ROOT = Path(__file__).resolve().parents[3]


def test_default_truss_is_36_dof_with_36_bars(truss):
    assert truss.n_dof == 36
    assert len(truss.bars) == 36  # 9 + 9 chords, 9 verticals (x = 1..9), 9 diagonals
    assert truss.B_force.shape == (36, 3) and truss.C_vel.shape == (6, 36)
    # collocated sensors come first: C_vel[:3] @ B_force = I
    np.testing.assert_array_equal(truss.C_vel[:3] @ truss.B_force, np.eye(3))


def test_frequencies_within_1_to_400_hz(truss):
    omega, phi = normal_modes(truss.M, truss.K)
    f = omega / (2 * np.pi)
    assert 1.0 < f.min() and f.max() < 400.0
    # mass normalization and orthogonality to roundoff (eigh on a 36x36 SPD pencil)
    np.testing.assert_allclose(phi.T @ truss.M @ phi, np.eye(36), atol=1e-12)
    np.testing.assert_allclose(phi.T @ truss.K @ phi, np.diag(omega**2), atol=1e-8 * omega.max() ** 2)


def test_stiffness_is_sum_of_bar_contributions(truss):
    # independent check: K q for a rigid translation of the free nodes is the reaction at the
    # fixed nodes only, so strain energy of a uniform x-translation equals that of the bars
    # attached to the fixed nodes: each bar's elongation is e . (u_j - u_i).
    u = np.zeros((len(truss.node_names), 2))
    free = [k for k, n in enumerate(truss.node_names) if n not in truss.spec.fixed_nodes]
    u[free, 0] = 1.0
    q = np.array([u[truss.dof_node[k], truss.dof_dir[k]] for k in range(truss.n_dof)])
    energy = 0.0
    for b, (i, j) in enumerate(truss.bars):
        d = truss.node_xy[j] - truss.node_xy[i]
        e = d / np.linalg.norm(d)
        energy += 0.5 * truss.bar_stiffness_n_m[b] * (e @ (u[j] - u[i])) ** 2
    assert 0.5 * q @ truss.K @ q == pytest.approx(energy, rel=1e-12)


def test_free_free_has_three_rigid_body_modes():
    t = build_truss(TrussSpec(fixed_nodes=()))
    omega, _ = normal_modes(t.M, t.K)
    # rigid modes: omega^2 ~ roundoff of eigh, |lambda| <~ 1e-12 * max(lambda)
    assert np.sum(omega**2 < 1e-10 * omega.max() ** 2) == 3
    assert omega[3] / (2 * np.pi) > 1.0


@pytest.mark.parametrize("name", sorted(MODEL_FILES))
def test_committed_mjcf_regenerates_byte_identical(name):
    spec = MODEL_FILES[name]
    text = to_mjcf(build_truss(spec), model_name=name.removesuffix(".xml"))
    assert (ROOT / "models" / name).read_text() == text


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"n_bays": 0}, "n_bays"),
    ({"ea_n": -1.0}, "ea_n"),
    ({"pattern": "k-braced"}, "pattern"),
    ({"fixed_nodes": ("b0", "zz")}, "fixed_nodes"),
    ({"actuators": (("b0", "z"),)}, "is fixed"),
    ({"actuators": (("t9", "y"),)}, "direction"),
    ({"extra_sensors": (("t9", "z"),)}, "used twice"),
    ({"actuators": ()}, "empty"),
])
def test_bad_spec_is_rejected_with_the_field_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        build_truss(TrussSpec(**kwargs))
