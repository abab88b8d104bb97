"""Shared fixtures. Fixtures that need MuJoCo import it lazily so ``moms`` tests run without it."""

from __future__ import annotations

import os

# Same single-threaded BLAS as the CLI (see harness/cli.py): small dense problems run far faster.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from harness.sim.truss import TrussSpec, build_truss, modal_damping_matrix, normal_modes  # noqa: E402

ZETA = 1e-3


@pytest.fixture(scope="session")
def truss():
    return build_truss(TrussSpec())


@pytest.fixture(scope="session")
def plant(truss):
    from harness.sim.plant import load_plant
    from harness.sim.truss import to_mjcf

    return load_plant(to_mjcf(truss), truss, zeta=ZETA, timestep_s=1e-4)


@pytest.fixture(scope="session")
def truth(plant):
    from harness.sim.plant import linearize

    return linearize(plant)


def hand_state_space(t, zeta: float = ZETA):
    """Continuous (A, B, C) of the hand-assembled truss with modal damping (no MuJoCo)."""
    omega, phi = normal_modes(t.M, t.K)
    D = modal_damping_matrix(t.M, phi, omega, np.full(len(omega), zeta))
    n = t.n_dof
    minv = np.linalg.inv(t.M)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-minv @ t.K, -minv @ D]])
    B = np.vstack([np.zeros_like(t.B_force), minv @ t.B_force])
    C = np.hstack([np.zeros_like(t.C_vel), t.C_vel])
    return A, B, C


def exact_modes(truth):
    """NormalModes of the exact MuJoCo truth (what a perfect identification would give)."""
    from moms.types import NormalModes

    n = truth.omega_rad_s.size
    return NormalModes(omega_rad_s=truth.omega_rad_s, zeta=truth.zeta, phi_sensors=truth.C_vel @ truth.Phi,
                       phi_inputs=truth.B_force.T @ truth.Phi, Xi=np.diag(2 * truth.zeta * truth.omega_rad_s),
                       collocated=np.arange(truth.B_force.shape[1]), complexity=np.zeros(n))
