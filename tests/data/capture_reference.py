"""Capture the reference numbers of a short run, for ``tests/test_reference.py``.

Runs ``harness run`` (the CLI, the only interface both the old and the new layout share)
on ``REFERENCE_TOML`` and stores the numerical artifacts in ``reference_short.npz``.
The committed file was captured from main at e564b59 (before the typed-stages
refactor), so the test checks that the refactor changed no number.

Usage: python tests/data/capture_reference.py OUT.npz
"""

from __future__ import annotations

import csv
import sys
import tempfile
from pathlib import Path

import numpy as np

#: Short configuration: every stage, small sizes (about 40 s on a 2-core machine).
REFERENCE_TOML = """\
seed = 11
[impulse]
duration_s = 2.5
[identification]
hankel_block_rows = 150
hankel_block_cols = 1000
order_sweep_min = 66
order_sweep_max = 70
[control]
n_rho = 5
[closed_loop]
cases = ["MOMS:12:collocated", "BR:12:hybrid"]
duration_s = 0.5
burn_in_s = 0.2
n_batches = 5
rerun = "none"
"""
#: Arrays taken from each artifact (markov.npz: every 5th sample keeps the file small).
NPZ_KEYS = {
    "truth.npz": ("M", "K", "D", "B_force", "C_vel", "omega_rad_s", "Phi", "zeta"),
    "markov.npz": ("Y_clean", "Y_noisy", "Y_exact_zoh", "noise_rms"),
    "modal.npz": ("omega_rad_s", "zeta", "phi_sensors", "phi_inputs", "Xi", "complexity", "msv", "emac", "mpc",
                  "truth_mode", "freq_err", "shape_err"),
    "moms.npz": ("Kbar", "Mbar", "Dbar", "Khat", "Mhat", "Dhat", "Mc", "Sigma", "Kbar_truth"),
}
MARKOV_STRIDE = 5
#: Numeric columns of the CSV artifacts.
CSV_NUMERIC = {
    "lqg.csv": ("rho", "sigma_y", "sigma_u", "max_real_pole"),
    "table2.csv": None,  # every column that parses as a float
    "closed_loop/covariance.csv": ("rho", "analytic_continuous", "analytic_sampled", "simulated", "std_error"),
}


def csv_arrays(path: Path, columns: tuple[str, ...] | None) -> dict[str, np.ndarray]:
    """Numeric columns of a CSV file as float arrays (non-numeric cells -> NaN)."""
    with path.open() as f:
        rows = list(csv.DictReader(f))

    def num(s: str) -> float:
        try:
            return float(s)
        except ValueError:
            return np.nan

    cols = columns or tuple(k for k in rows[0] if not np.isnan(num(rows[0][k])))
    return {c: np.array([num(r[c]) for r in rows]) for c in cols}


def artifacts(run_dir: Path) -> dict[str, np.ndarray]:
    """The reference arrays of a finished run directory, keyed ``<file>:<name>``."""
    out: dict[str, np.ndarray] = {}
    for name, keys in NPZ_KEYS.items():
        with np.load(run_dir / name) as f:
            for k in keys:
                a = f[k]
                out[f"{name}:{k}"] = a[::MARKOV_STRIDE] if name == "markov.npz" else a
    for name, cols in CSV_NUMERIC.items():
        for k, a in csv_arrays(run_dir / name, cols).items():
            out[f"{name}:{k}"] = a
    return out


def run_reference(tmp: Path, toml: str = REFERENCE_TOML) -> Path:
    """``harness run`` of ``toml`` (default ``REFERENCE_TOML``) into ``tmp/run``; returns the run directory."""
    from harness import cli

    cfg = tmp / "reference.toml"
    cfg.write_text(toml)
    out = tmp / "run"
    rc = cli.main(["run", "--config", str(cfg), "--out", str(out)])
    if rc != 0:
        raise RuntimeError(f"harness run exited {rc}")
    return out


if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as d:
        arrays = artifacts(run_reference(Path(d)))
    np.savez_compressed(sys.argv[1], **arrays)
    print(f"wrote {sys.argv[1]}: {len(arrays)} arrays")
