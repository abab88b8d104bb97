"""Not one number changed: a short run against values stored from main before the typed-stages refactor.

``tests/data/reference_short.npz`` was written by ``tests/data/capture_reference.py`` at
commit e564b59 (the last commit before the harness was reshaped into typed stages),
on this kind of machine with single-threaded BLAS. The same configuration run through
today's ``harness run`` must give the same arrays.

Tolerance: 1e-12 relative in the Frobenius norm of each array (absolute 1e-300 for
all-zero arrays). The refactor moved code without changing any operation, except that
the exact ZOH Markov parameters of the truth now come from the one second-order
state-space assembly (``solve(M, [K D B])`` instead of ``inv(M) @ K``): with a diagonal
M the two differ by one rounding per entry, ~1e-16 relative, far below the tolerance.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent / "data"))
from capture_reference import REFERENCE_TOML, artifacts, run_reference  # noqa: E402

pytestmark = [pytest.mark.mujoco, pytest.mark.slow]
REFERENCE = Path(__file__).parent / "data" / "reference_short.npz"
RTOL = 1e-12


#: The reference configuration as today's harness reads it: the old main knew one closed-loop start (from
#: rest, with a burn-in); today's default is a draw of the stationary distribution, so the test asks for rest.
TODAY_TOML = REFERENCE_TOML.replace("[closed_loop]\n", '[closed_loop]\nstart = "rest"\n')


@pytest.fixture(scope="module")
def now(tmp_path_factory):
    assert TODAY_TOML != REFERENCE_TOML
    return artifacts(run_reference(tmp_path_factory.mktemp("reference"), TODAY_TOML))


def test_every_reference_array_is_reproduced(now):
    with np.load(REFERENCE) as f:
        ref = {k: f[k] for k in f.files}
    assert set(ref) == set(now), f"keys differ: {sorted(set(ref) ^ set(now))}"
    bad = {}
    for k, a in ref.items():
        b = now[k]
        assert a.shape == b.shape, f"{k}: shape {b.shape}, reference {a.shape}"
        fin = np.isfinite(a)
        assert np.array_equal(fin, np.isfinite(b)), f"{k}: non-finite entries differ"
        scale = max(np.linalg.norm(a[fin]), 1e-300)
        err = np.linalg.norm(a[fin] - b[fin]) / scale
        if err > RTOL:
            bad[k] = err
    assert not bad, f"changed beyond {RTOL:g} relative: {bad}"
