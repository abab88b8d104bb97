"""Tolerance audit (issue 16): how close each tight ``assert_allclose`` comes to its bound.

A pytest plugin, off unless ``HARNESS_TOLERANCE_AUDIT=FILE`` is set (``tests/conftest.py``
loads it then). It wraps ``numpy.testing.assert_allclose`` and ``pytest.approx`` of a scalar
and appends one JSON line per comparison whose relative or absolute tolerance is below
``TIGHT`` (1e-9), or exact: the test, both tolerances and the *use* of the bound,
max |a - b| / (atol + rtol |b|) (1 fails). Bare ``assert err < tol`` comparisons are not
seen; they are reviewed by hand (the closing note of issue 16 lists them). Run the suite under
several OpenBLAS kernels and read the largest use per call site::

    HARNESS_TOLERANCE_AUDIT=/tmp/audit-haswell.jsonl OPENBLAS_CORETYPE=Haswell python3 -m pytest -m numerics
    python3 tests/tolerance_audit.py /tmp/audit-*.jsonl

A bound used above ``WARN_USE`` (0.1) on any kernel leaves less than 10x of headroom for a
kernel not tried: it is listed, to be derived again or given a stated margin.
"""

from __future__ import annotations

import inspect
import json
import os
import sys
from pathlib import Path

import numpy as np

#: Tolerances at or below this are audited (the issue's "tighter than 1e-9", and 1e-9 itself).
TIGHT = 1e-9
#: A bound used more than this on any kernel is reported.
WARN_USE = 0.1
ENV = "HARNESS_TOLERANCE_AUDIT"


def install(path: Path) -> None:
    """Wrap ``numpy.testing.assert_allclose`` so that tight calls are logged to ``path``."""
    original = np.testing.assert_allclose
    kernel = os.environ.get("OPENBLAS_CORETYPE", "native")

    def audited(actual, desired, rtol=1e-7, atol=0, *args, **kwargs):
        if (0 < rtol <= TIGHT) or (0 < atol <= TIGHT) or rtol == atol == 0:
            a = np.asarray(actual, dtype=complex if np.iscomplexobj(actual) else float)
            b = np.broadcast_to(np.asarray(desired, dtype=a.dtype), a.shape)
            fin = np.isfinite(a) & np.isfinite(b)
            bound = atol + rtol * np.abs(b[fin])
            err = np.abs(a[fin] - b[fin])
            use = float(np.max(np.where(bound > 0, err / np.where(bound > 0, bound, 1), np.where(err > 0, np.inf, 0)),
                               initial=0.0))
            caller = inspect.stack()[1]
            with path.open("a") as f:
                f.write(json.dumps({"kernel": kernel, "site": f"{Path(caller.filename).name}:{caller.lineno}",
                                    "test": os.environ.get("PYTEST_CURRENT_TEST", "").split(" ")[0],
                                    "rtol": rtol, "atol": atol, "use": use}) + "\n")
        return original(actual, desired, rtol, atol, *args, **kwargs)

    np.testing.assert_allclose = audited

    from _pytest.python_api import ApproxScalar  # pytest.approx(x, rel=..., abs=...) of one number

    original_eq = ApproxScalar.__eq__

    def audited_eq(self, actual):
        rel, abs_ = self.rel, self.abs
        tight = (rel is not None and 0 < rel <= TIGHT) or (abs_ is not None and 0 < abs_ <= TIGHT)
        if tight and isinstance(actual, (int, float, np.floating)) and np.isfinite(actual) and np.isfinite(self.expected):
            tol = self.tolerance
            err = abs(float(actual) - float(self.expected))
            use = err / tol if tol > 0 else (np.inf if err else 0.0)
            caller = inspect.stack()[1]
            with path.open("a") as f:
                f.write(json.dumps({"kernel": kernel, "site": f"{Path(caller.filename).name}:{caller.lineno}",
                                    "test": os.environ.get("PYTEST_CURRENT_TEST", "").split(" ")[0],
                                    "rtol": rel if rel is not None else 0.0, "atol": abs_ or 0.0,
                                    "use": float(use)}) + "\n")
        return original_eq(self, actual)

    ApproxScalar.__eq__ = audited_eq


def summarize(files: list[str]) -> int:
    """Print the largest use per call site over all files; the sites above ``WARN_USE`` first."""
    worst: dict[str, dict] = {}
    for name in files:
        for line in Path(name).read_text().splitlines():
            r = json.loads(line)
            w = worst.setdefault(r["site"], {"use": -1.0, "kernels": set(), "rtol": r["rtol"], "atol": r["atol"]})
            w["kernels"].add(r["kernel"])
            if r["use"] > w["use"]:
                w.update(use=r["use"], kernel=r["kernel"], test=r["test"])
    rows = sorted(worst.items(), key=lambda kv: -kv[1]["use"])
    print(f"{len(rows)} call sites with a tolerance below {TIGHT:g}; use = max |a - b| / bound (1 fails)")
    for site, w in rows:
        flag = "  <-- less than 10x headroom" if w["use"] > WARN_USE else ""
        print(f"{w['use']:9.2e}  rtol {w['rtol']:<8.0e} atol {w['atol']:<8.0e} {site:32s} "
              f"({w['kernel']}; {len(w['kernels'])} kernels){flag}")
    return 0


if __name__ == "__main__":
    sys.exit(summarize(sys.argv[1:]))
