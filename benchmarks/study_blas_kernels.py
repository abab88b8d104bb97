"""Study: how far the reference run's numbers move between OpenBLAS kernels (issue 16).

``tests/test_reference.py`` compares a short run (``tests/data/capture_reference.py``)
with arrays stored on one machine. Bits are a property of one machine and one BLAS
build: another OpenBLAS kernel (``OPENBLAS_CORETYPE``, chosen at run time by the CPU or
by the environment) sums dot products in another order, every rounding then differs by
about one ulp, and the difference propagates through the chain. This study measures
that propagation: it runs the reference configuration once per kernel, each in a fresh
process (the kernel is fixed when OpenBLAS loads), and prints, per array, the largest
relative difference (Frobenius norm of the difference over the norm of the stored
array) against the stored reference.

The tolerances in ``tests/test_reference.py`` (``TOLERANCES``) are this study's largest
measured difference per group, times a safety factor, rounded up to a power of ten;
its docstring states the measurement.

Usage::

    python benchmarks/study_blas_kernels.py --kernels Haswell,SkylakeX,Sandybridge,Nehalem,Prescott \
        --json /tmp/kernels.json

Each kernel takes about as long as the reference run (~40 s on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "tests" / "data" / "reference_short.npz"
#: The kernels of OpenBLAS's DYNAMIC_ARCH x86-64 build that differ in their dgemv/dgemm code.
DEFAULT_KERNELS = ("Haswell", "SkylakeX", "Sandybridge", "Nehalem", "Prescott")

CHILD = """
import harness  # first: pins BLAS to one thread before numpy loads
import sys
from pathlib import Path
sys.path.insert(0, {data!r})
sys.path.insert(0, {tests!r})
import numpy as np
from capture_reference import artifacts, run_reference
from test_reference import TODAY_TOML
np.savez(sys.argv[1], **artifacts(run_reference(Path(sys.argv[2]), TODAY_TOML)))
"""


def relative_differences(ref: dict[str, np.ndarray], now: dict[str, np.ndarray]) -> dict[str, float]:
    """Per key: ||now - ref||_F / ||ref||_F over the finite entries (the test's measure)."""
    out = {}
    for k, a in ref.items():
        b = now[k]
        fin = np.isfinite(a) & np.isfinite(b)
        scale = max(np.linalg.norm(a[fin]), 1e-300)
        out[k] = float(np.linalg.norm(a[fin] - b[fin]) / scale)
    return out


def run_kernel(kernel: str | None, tmp: Path) -> dict[str, np.ndarray]:
    """The reference arrays of one run under ``OPENBLAS_CORETYPE=kernel`` (None: unset)."""
    env = dict(os.environ)
    env.pop("OPENBLAS_CORETYPE", None)
    if kernel:
        env["OPENBLAS_CORETYPE"] = kernel
    out = tmp / f"{kernel or 'native'}.npz"
    work = tmp / (kernel or "native")
    work.mkdir()
    code = CHILD.format(data=str(ROOT / "tests" / "data"), tests=str(ROOT / "tests"))
    subprocess.run([sys.executable, "-c", code, str(out), str(work)], env=env, check=True, cwd=ROOT,
                   stdout=subprocess.DEVNULL)
    with np.load(out) as f:
        return {k: f[k] for k in f.files}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kernels", default=",".join(DEFAULT_KERNELS),
                    help="comma-separated OPENBLAS_CORETYPE values; 'native' for unset")
    ap.add_argument("--json", type=Path, help="write {kernel: {key: rel diff}} here")
    args = ap.parse_args(argv)
    with np.load(REFERENCE) as f:
        ref = {k: f[k] for k in f.files}
    results: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as d:
        for kernel in args.kernels.split(","):
            t0 = time.perf_counter()
            now = run_kernel(None if kernel == "native" else kernel, Path(d))
            results[kernel] = relative_differences(ref, now)
            worst = max(results[kernel].items(), key=lambda kv: kv[1])
            print(f"{kernel:12s} {time.perf_counter() - t0:6.1f} s  worst {worst[0]} {worst[1]:.2e}", flush=True)
    keys = sorted(ref)
    print(f"\n{'array':45s} " + " ".join(f"{k[:11]:>11s}" for k in results) + "         max")
    for key in keys:
        row = [results[k][key] for k in results]
        print(f"{key:45s} " + " ".join(f"{v:11.1e}" for v in row) + f" {max(row):11.1e}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
