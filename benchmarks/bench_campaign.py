"""Campaign throughput: one small campaign with 1 and with 2 embedded Dask workers, cells per hour.

Run: ``python benchmarks/bench_campaign.py [--cells N] [--out DIR]``. The cells are small chains
(plant, impulse, identify, control with a 3 s record and a reduced Hankel matrix and rho grid)
so the benchmark takes a few minutes; throughput is complete cells / wall time of
``run_campaign`` (cluster start and shutdown and aggregation included). Target: 2 workers >= 1.8x one.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

from harness.campaign import execute, spec, state
from harness.progress import Reporter

#: The benchmark's cells (seed index x this one grid point).
BASE = {
    "impulse": {"duration_s": 3.0},
    "identification": {"hankel_block_rows": 200, "hankel_block_cols": 1200, "order_sweep_min": 60,
                       "order_sweep_max": 72},
    "control": {"n_rho": 11, "methods": ["MOMS", "BR", "MT-MSV"], "feedback_sets": ["collocated"]},
}


def bench(n_cells: int, workers: int, root: Path) -> float:
    """Cells per hour of an ``n_cells`` campaign on ``workers`` embedded workers."""
    camp = spec.parse_campaign({"campaign": {"seeds": n_cells, "stages": ["plant", "impulse", "identify", "control"]},
                              "base": BASE}, source=f"benchmark, {workers} worker(s)")
    out = root / f"w{workers}"
    shutil.rmtree(out, ignore_errors=True)
    res = execute.run_campaign(camp, out, workers=workers, progress=Reporter(lambda line: None))
    n = res.counts.get(state.COMPLETE, 0)
    assert n == n_cells, res.counts
    return 3600.0 * n / res.wall_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, default=6)
    ap.add_argument("--out", help="where the campaigns go (default: a temporary directory)")
    a = ap.parse_args()
    root = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="bench-campaign-"))
    one = bench(a.cells, 1, root)
    print(f"1 worker : {one:.1f} cells/h", flush=True)
    two = bench(a.cells, 2, root)
    print(f"2 workers: {two:.1f} cells/h", flush=True)
    print(f"ratio    : {two / one:.2f} (target >= 1.8)")


if __name__ == "__main__":
    main()
