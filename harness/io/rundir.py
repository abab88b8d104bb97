"""The run directory: atomic writes, the manifest, versions.

A run directory holds ``config.toml`` (written first), the artifacts of each stage,
``results/<stage>.npz`` (the complete typed result of each stage, loadable with
``harness.io.artifacts``) and ``manifest.json`` (rewritten after every stage, final with
``status: complete``). Every file is written to a temporary name and renamed, so an
interrupted run never leaves a half-written file under a final name; its manifest says
``status: incomplete`` and lists the stages that are missing.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import shutil
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import metadata as _md
from pathlib import Path

import numpy as np

#: Packages whose versions go into every manifest and recording.
VERSIONED_PACKAGES = ("numpy", "scipy", "mujoco", "control", "slycot", "mcap", "mcap-protobuf-support",
                      "rerun-sdk", "matplotlib", "moms-harness")
#: Where runs go when no ``--out`` is given.
DEFAULT_RECORDINGS = Path("recordings")
MANIFEST = "manifest.json"
CONFIG = "config.toml"
#: Infix of temporary files (never listed as artifacts).
PARTIAL = ".partial"


class RunDirError(ValueError):
    """The output directory cannot be used (exists, is a file, cannot be created)."""


def versions() -> dict[str, str]:
    """Python and package versions, for manifests and MCAP metadata."""
    out = {"python": platform.python_version()}
    for p in VERSIONED_PACKAGES:
        try:
            out[p] = _md.version(p)
        except _md.PackageNotFoundError:
            out[p] = "not installed"
    return out


def save_npz(path: Path, **arrays: object) -> None:
    """``np.savez`` to a temporary file, then rename (atomic on POSIX)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + PARTIAL + ".npz")
    try:
        np.savez(tmp, **arrays)
    except BaseException:  # KeyboardInterrupt included: never leave the temporary behind
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


def write_text(path: Path, text: str) -> None:
    """Write ``text`` to a temporary file, then rename (atomic on POSIX)."""
    write_bytes(path, text.encode())


def write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to a temporary file, then rename (atomic on POSIX)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + PARTIAL)
    try:
        tmp.write_bytes(data)
    except BaseException:  # as in save_npz
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


@dataclass(frozen=True)
class RunDir:
    """A run directory; ``path(name)`` creates the parent folders of an artifact."""

    root: Path

    def path(self, name: str) -> Path:
        p = self.root / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p


def new_run_dir(out: Path | None, *, force: bool, seed: int) -> RunDir:
    """Choose and create the run directory; refuse to overwrite an existing run unless ``force``."""
    if out is None:
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        out = DEFAULT_RECORDINGS / f"run-{stamp}-seed{seed}"
        k = 1
        while out.exists():
            out = DEFAULT_RECORDINGS / f"run-{stamp}-seed{seed}-{k}"
            k += 1
    if out.exists() and not out.is_dir():
        raise RunDirError(f"--out {str(out)!r} is an existing file, not a directory; choose another --out")
    if out.exists() and any(out.iterdir()):
        if not force:
            raise RunDirError(f"output directory {str(out)!r} already holds a run; choose another --out or pass "
                              "--force to replace it")
        shutil.rmtree(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunDirError(f"--out {str(out)!r}: cannot create the run directory ({exc.strerror})") from None
    return RunDir(out)


def write_manifest(run: RunDir, *, status: str, seed: int, stages: Sequence[str], done: Sequence[str],
                   timings_s: Mapping[str, float], summary: Mapping[str, object], error: str | None = None) -> None:
    """``manifest.json``: status, stages done and missing, seed, versions, timings, artifacts, summaries."""
    manifest = {
        "status": status,
        "stages_done": list(done),
        "stages_missing": [s for s in stages if s not in done],
        "seed": seed,
        "versions": versions(),
        "timings_s": {k: round(v, 3) for k, v in timings_s.items()},
        "written_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "command": " ".join(sys.argv),
        "artifacts": sorted(str(p.relative_to(run.root)) for p in run.root.rglob("*")
                            if p.is_file() and p.name != MANIFEST and PARTIAL not in p.name),
        "summary": dict(summary),
    }
    if error:
        manifest["error"] = error
    write_text(run.root / MANIFEST, json.dumps(manifest, indent=2, default=_json_default) + "\n")


def _json_default(o: object) -> object:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serializable: {type(o)}")
