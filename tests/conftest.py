"""Shared fixtures. Fixtures that need MuJoCo import it lazily so ``moms`` tests run without it."""

from __future__ import annotations

import harness  # first: it pins BLAS to one thread before numpy loads (see harness/__init__.py)
import os
from pathlib import Path

import numpy as np
import pytest
import tolerance_audit
from rerun.chunk import RrdReader

from harness.config import ControlConfig
from harness.sim.truss import TrussGeometry, TrussSpec, build_truss, modal_damping_matrix, normal_modes
from moms.lqg import feedback_sets

del harness

if os.environ.get(tolerance_audit.ENV):
    tolerance_audit.install(Path(os.environ[tolerance_audit.ENV]))


def pytest_report_header(config):
    """The BLAS kernels this session runs on: the numbers of ``numerics`` tests depend on them."""
    from harness.io.rundir import blas_kernels

    return f"BLAS: {blas_kernels()} (OPENBLAS_CORETYPE={os.environ.get('OPENBLAS_CORETYPE', 'unset')})"

ZETA = 1e-3
#: The paper's LQG weights (Eqs. 33, 35): Q = 0.25 I per (m/s)^2, R = 0.01 I per N^2,
#: W = 1 N^2 s, V = 0.01 (m/s)^2 s: the defaults of ``harness.config.ControlConfig`` (their one
#: source; tests/harness/test_config.py checks them against the paper's numbers).
PAPER_WEIGHTS = ControlConfig().weights
#: The paper's rho range (the config's default sweep has 41 log-spaced points in it).
PAPER_RHO_MIN = 1e-4
PAPER_RHO_MAX = 1e4
#: Feedback sets of the default truss: collocated sensors in output rows 0-2 of 6.
TRUSS_FEEDBACK = feedback_sets((0, 1, 2), 6)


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


#: A small identified run (2 s of impulse data, a narrow order sweep): the shared input of the CLI
#: bad-input and SIL tests.
IDENTIFY_TOML = """\
stages = ["plant", "impulse", "identify"]
[impulse]
duration_s = 2.0
[identification]
hankel_block_rows = 100
hankel_block_cols = 900
order_sweep_min = 68
order_sweep_max = 70
"""


def rrd_rows(path: Path) -> dict[tuple[str, bool], int]:
    """Rows per (entity path, static) in a Rerun ``.rrd`` file."""
    rows: dict[tuple[str, bool], int] = {}
    for chunk in RrdReader(path).stream().to_chunks():
        key = (chunk.entity_path, chunk.is_static)
        rows[key] = rows.get(key, 0) + chunk.num_rows
    return rows


@pytest.fixture(scope="module")
def geometry(truss):
    """Its ``TrussGeometry``, as a recording stores it."""
    return TrussGeometry.from_truss(truss)
