"""Two kinds of reproducibility, each tested where it holds (issue 16).

**Same machine, same build: the same bits.** ``test_same_config_and_seed_give_the_same_bits``
runs the short reference configuration twice in this session and compares every array of
every ``.npz`` artifact, every CSV table byte for byte and every recorded MCAP signal,
exactly. This is what "same config + seed -> same bits" promises, and it holds on every
machine and kernel (``.ci/run`` runs it under two OpenBLAS kernels).

**Across machines and BLAS kernels: the same numbers within stated tolerances.**
``tests/data/reference_short.npz`` was written by ``tests/data/capture_reference.py`` at
commit e564b59 on this kind of machine, with OpenBLAS running its SkylakeX kernel
(``OPENBLAS_CORETYPE`` unset on an AVX-512 CPU) and single-threaded BLAS. Another kernel
sums dot products in another order, so every rounding differs by about an ulp and the
difference propagates: through the tendon-length rounding of the MuJoCo bars (a bar's force
k (L - L0) is rounded at ulp(L) ~ 2e-16 m against deflections ~1e-8 m, so an ulp in the
damping matrix soon flips a rounding) into the impulse data (~1e-8), through ERA's SVD into
the identified modes, and through the Riccati and Lyapunov solves into the LQG points.
``MEASURED`` holds, per array, the largest relative difference measured against the stored
reference over the kernels SkylakeX, Haswell, Sandybridge, Nehalem and Prescott
(``benchmarks/study_blas_kernels.py``, 2026-12-20), and ``tolerance`` gives ``SAFETY`` (10)
times it, never below ``FLOOR`` (1e-12, the old same-build bound, for arrays that no kernel
moves). What the measurement shows, per stage: the truth ~1e-14 (eigh), the MuJoCo impulse
data 6.8e-9 (the tendon roundings above), the identified frequencies 5.7e-11, damping and
modal shapes 3e-8 (ERA's SVD on data differing at 1e-8), MOMS matrices 1e-11 to 5e-8, the
LQG sweep points 4.7e-7 (Riccati solves over five decades of rho), the closed-loop rows
3e-10. On SkylakeX, the reference's own kernel, every array is bit for bit the stored one
except the sampled-data closed-loop rows (<= 1.1e-10): this issue symmetrizes the Riccati
weights before python-control sees them (``moms.lqg._symmetric``; the Nehalem kernel made
C^T C asymmetric by an ulp and python-control refused it), which moves one rounding there.
Measure: ||now - ref||_F / ||ref||_F over the finite entries; the non-finite entries must
be the same. The factor 10 covers kernels not tried: a kernel is one more draw of the same
ulp-level perturbation, and the four non-native draws spread by at most 4x per array.

The refactor since e564b59 moved code without changing any operation, except that the
exact ZOH Markov parameters of the truth now come from the one second-order state-space
assembly (``solve(M, [K D B])`` instead of ``inv(M) @ K``): with a diagonal M the two differ
by one rounding per entry, ~1e-16 relative.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent / "data"))
from capture_reference import REFERENCE_TOML, artifacts, run_reference  # noqa: E402

from harness.io.mcap_reader import read_recording  # noqa: E402

pytestmark = [pytest.mark.numerics, pytest.mark.mujoco, pytest.mark.slow]
REFERENCE = Path(__file__).parent / "data" / "reference_short.npz"
#: Lowest tolerance: arrays that no kernel moves (exact inputs, integer-valued tables).
FLOOR = 1e-12
#: Tolerance over the largest measured cross-kernel difference.
SAFETY = 10.0

#: Largest relative difference from the stored reference over the OpenBLAS kernels SkylakeX (the
#: reference's own), Haswell, Sandybridge, Nehalem and Prescott, rounded up to two digits
#: (``benchmarks/study_blas_kernels.py``, 2026-12-20, AMD EPYC, OpenBLAS 0.3.31 / 0.3.30).
MEASURED = {
    "closed_loop/covariance.csv:analytic_continuous": 3.1e-10,
    "closed_loop/covariance.csv:analytic_sampled": 2.5e-10,
    "closed_loop/covariance.csv:rho": 0.0,
    "closed_loop/covariance.csv:simulated": 1.6e-10,
    "closed_loop/covariance.csv:std_error": 1.8e-10,
    "lqg.csv:max_real_pole": 1.2e-07,
    "lqg.csv:rho": 0.0,
    "lqg.csv:sigma_u": 1.4e-07,
    "lqg.csv:sigma_y": 4.8e-07,
    "markov.npz:Y_clean": 6.9e-09,
    "markov.npz:Y_exact_zoh": 3.8e-12,
    "markov.npz:Y_noisy": 6.9e-09,
    "markov.npz:noise_rms": 2.4e-10,
    "modal.npz:Xi": 4.5e-08,
    "modal.npz:complexity": 7.6e-08,
    "modal.npz:emac": 6.5e-08,
    "modal.npz:freq_err": 3.3e-07,
    "modal.npz:mpc": 2.2e-09,
    "modal.npz:msv": 2.2e-09,
    "modal.npz:omega_rad_s": 5.7e-11,
    "modal.npz:phi_inputs": 2.6e-09,
    "modal.npz:phi_sensors": 3.4e-09,
    "modal.npz:shape_err": 1.4e-07,
    "modal.npz:truth_mode": 0.0,
    "modal.npz:zeta": 3.2e-08,
    "moms.npz:Dbar": 5.2e-10,
    "moms.npz:Dhat": 4.6e-08,
    "moms.npz:Kbar": 1.4e-11,
    "moms.npz:Kbar_truth": 3.5e-15,
    "moms.npz:Khat": 1.6e-10,
    "moms.npz:Mbar": 2.2e-11,
    "moms.npz:Mc": 7.4e-10,
    "moms.npz:Mhat": 3.1e-10,
    "moms.npz:Sigma": 1.3e-10,
    "table2.csv:n_c": 0.0,
    "table2.csv:percent_error_norm": 2.1e-09,
    "table2.csv:percent_norm_difference": 1.6e-08,
    "truth.npz:B_force": 0.0,
    "truth.npz:C_vel": 0.0,
    "truth.npz:D": 3.5e-15,
    "truth.npz:K": 0.0,
    "truth.npz:M": 0.0,
    "truth.npz:Phi": 5.2e-14,
    "truth.npz:omega_rad_s": 4.8e-15,
    "truth.npz:zeta": 4.6e-13,
}


def tolerance(key: str) -> float:
    """``SAFETY`` x the measured difference of ``key``, at least ``FLOOR``."""
    return max(FLOOR, SAFETY * MEASURED[key])


#: The reference configuration as today's harness reads it: the old main knew one closed-loop start (from
#: rest, with a burn-in); today's default is a draw of the stationary distribution, so the test asks for rest.
TODAY_TOML = REFERENCE_TOML.replace("[closed_loop]\n", '[closed_loop]\nstart = "rest"\n')


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    assert TODAY_TOML != REFERENCE_TOML
    return run_reference(tmp_path_factory.mktemp("reference"), TODAY_TOML)


@pytest.fixture(scope="module")
def now(first_run):
    return artifacts(first_run)


def test_every_reference_array_is_reproduced_within_its_kernel_tolerance(now):
    with np.load(REFERENCE) as f:
        ref = {k: f[k] for k in f.files}
    assert set(ref) == set(now), f"keys differ: {sorted(set(ref) ^ set(now))}"
    assert set(MEASURED) == set(ref), f"keys without a measured tolerance: {sorted(set(ref) ^ set(MEASURED))}"
    bad = {}
    for k, a in ref.items():
        b = now[k]
        assert a.shape == b.shape, f"{k}: shape {b.shape}, reference {a.shape}"
        fin = np.isfinite(a)
        assert np.array_equal(fin, np.isfinite(b)), f"{k}: non-finite entries differ"
        scale = max(np.linalg.norm(a[fin]), 1e-300)
        err = np.linalg.norm(a[fin] - b[fin]) / scale
        if err > tolerance(k):
            bad[k] = f"{err:.2g} > {tolerance(k):g} (measured across kernels: {MEASURED[k]:.2g})"
    assert not bad, f"changed beyond the cross-kernel tolerance: {bad}"


def test_tolerances_are_the_measurement_times_the_safety_factor():
    for k, m in MEASURED.items():
        assert tolerance(k) == max(FLOOR, SAFETY * m), k
    # the scale: impulse data ~1e-8, identified modes and LQG points ~1e-6
    assert tolerance("markov.npz:Y_clean") <= 1e-7 and tolerance("lqg.csv:sigma_y") <= 1e-5


#: Suffixes of stored fields that measure the machine, not the numbers (wall-clock timings: ``wall_s``,
#: ``twin_wall_s``, ``long_twin_wall_s``, ``ticks_per_s`` of the closed-loop cases).
WALL_CLOCK_SUFFIXES = ("wall_s", "ticks_per_s")


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def test_same_config_and_seed_give_the_same_bits(first_run, tmp_path):
    """A second run of the reference configuration in this process: every artifact array (but the
    wall-clock timings), table and recorded signal is bitwise the first run's (~25 s on 2 cores: one
    more short run)."""
    second = run_reference(tmp_path, TODAY_TOML)
    compared = 0
    for path in sorted(first_run.rglob("*.npz")):
        other = second / path.relative_to(first_run)
        with np.load(path) as fa, np.load(other) as fb:
            assert set(fa.files) == set(fb.files), path.name
            for k in fa.files:
                if k.endswith(WALL_CLOCK_SUFFIXES):
                    continue
                assert _same_bits(fa[k], fb[k]), f"{path.relative_to(first_run)}:{k} differs"
                compared += 1
    for path in sorted(first_run.rglob("*.csv")):
        assert path.read_bytes() == (second / path.relative_to(first_run)).read_bytes(), path.name
        compared += 1
    mcaps = sorted(first_run.rglob("*.mcap"))
    assert mcaps, "the reference run records its closed-loop cases"
    for path in mcaps:
        ra, rb = read_recording(path), read_recording(second / path.relative_to(first_run))
        assert set(ra.signals) == set(rb.signals), path.name
        for topic, s in ra.signals.items():
            assert _same_bits(s.t_s, rb.signals[topic].t_s) and _same_bits(s.values, rb.signals[topic].values), topic
            compared += 1
    assert compared > 50
