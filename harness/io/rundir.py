"""The run directory: atomic writes, the manifest, versions.

A run directory holds ``.lock`` (an OS file lock held by the one process writing it),
``config.toml`` (written first), the artifacts of each stage,
``results/<stage>.npz`` (the complete typed result of each stage, loadable with
``harness.io.artifacts``) and ``manifest.json`` (rewritten after every stage, final with
``status: complete``). Every file is written to a temporary name and renamed, so an
interrupted run never leaves a half-written file under a final name; its manifest says
``status: incomplete`` and lists the stages that are missing. A run killed outright
(SIGKILL, power cut) leaves ``status: running`` behind without a live lock holder:
``read_manifest`` reports it as ``interrupted``.

``--force`` replaces only a directory that is recognizably a run of this harness (its
manifest, nothing foreign, no live writer, not the current directory, a parent of it,
the home directory, a filesystem root or a symbolic link); the old run is moved aside
and deleted only when the new one is complete.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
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
import scipy.linalg  # noqa: F401  (loads scipy's own OpenBLAS, so that blas_kernels lists it too)
import threadpoolctl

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
    """The output directory cannot be used (exists, is a file, cannot be created, is locked)."""


#: ``manifest.json``'s ``format``: how this harness recognizes its own run directories.
MANIFEST_FORMAT = "moms-harness-run/1"
#: The lock file of a run directory (an OS file lock held for the writer's life; holds its PID).
LOCK = ".lock"
#: Status a manifest left at ``running`` by a process that no longer holds the lock reads as.
INTERRUPTED = "interrupted"
#: Sibling name of a run that ``--force`` moved aside until the new run is complete.
REPLACED_INFIX = ".replaced-"



def versions() -> dict[str, str]:
    """Python and package versions, and the BLAS libraries with their kernels, for manifests and MCAP metadata.

    ``blas`` names each BLAS library loaded (numpy's and scipy's each bundle one OpenBLAS) with its
    version and the kernel it runs (``architecture``: chosen from the CPU, or by
    ``OPENBLAS_CORETYPE``): runs on two kernels agree within the tolerances of
    ``tests/test_reference.py``, not bit for bit, so a comparison of two runs needs it.
    """
    out = {"python": platform.python_version()}
    for p in VERSIONED_PACKAGES:
        try:
            out[p] = _md.version(p)
        except _md.PackageNotFoundError:
            out[p] = "not installed"
    out["blas"] = blas_kernels()
    return out


def blas_kernels() -> str:
    """The loaded BLAS libraries as ``"prefix version kernel"``, ``"; "``-separated (threadpoolctl)."""
    libs = sorted({f"{i.get('prefix', '?')} {i.get('version', '?')} {i.get('architecture', '?')}"
                   for i in threadpoolctl.threadpool_info() if i.get("user_api") == "blas"})
    return "; ".join(libs) or "none found"


def save_npz(path: Path, **arrays: object) -> None:
    """``np.savez`` to a temporary file, then rename (atomic on POSIX)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + PARTIAL + ".npz")
    try:
        np.savez(tmp, **arrays)
    except BaseException:  # KeyboardInterrupt included: never leave the temporary behind
        tmp.unlink(missing_ok=True)  # safe: the temporary this call was writing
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
        tmp.unlink(missing_ok=True)  # safe: the temporary this call was writing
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


class RunLock:
    """An exclusive ``flock`` on ``<run>/.lock``, held until ``release()`` (or process death).

    The kernel drops the lock when the holder dies (SIGKILL, power cut), so a stale lock
    file never blocks: only a live holder does.
    """

    def __init__(self, root: Path) -> None:
        self.path = root / LOCK
        self._fd: int | None = None

    def acquire(self) -> None:
        """Take the lock or raise ``RunDirError`` naming the holder's PID."""
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise RunDirError(f"run directory {str(self.path.parent)!r}: cannot create its lock file "
                              f"({exc.strerror})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise RunDirError(f"run directory {str(self.path.parent)!r} is being written by another harness "
                              f"process (PID {holder}); wait for it or choose another --out") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd

    def release(self) -> None:
        """Drop the lock (the file stays: it is part of the run directory)."""
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def lock_is_held(root: Path) -> bool:
    """Whether a live process holds the lock of run directory ``root``."""
    p = root / LOCK
    if not p.is_file():
        return False
    fd = os.open(p, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False


def read_manifest(root: Path) -> dict | None:
    """The manifest of ``root`` (``None`` if it has none that this harness wrote).

    A manifest left at ``status: running`` by a process that no longer holds the run's
    lock (killed, power cut) reads as ``status: interrupted``.
    """
    try:
        m = json.loads((root / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(m, dict) or m.get("format") != MANIFEST_FORMAT:
        return None
    if m.get("status") == "running" and not lock_is_held(root):
        m["status"] = INTERRUPTED
    return m


def foreign_files(root: Path) -> list[str]:
    """Files under ``root`` that its manifest does not account for (empty for a pure harness run).

    Accounted for: the manifest itself, the lock, every listed artifact, this harness's
    temporary files, and the files of nested runs with their own manifests
    (``simulations/<time>/``). Without a manifest of this harness every file is foreign.

    Parameters
    ----------
    root : a directory.
    """
    m = read_manifest(root)
    if m is None:
        return sorted(str(p.relative_to(root)) for p in root.rglob("*") if not p.is_dir() or p.is_symlink())
    known = set(m.get("artifacts", [])) | {MANIFEST, LOCK}
    out = []
    for p in sorted(root.rglob("*")):
        if p.is_dir() and not p.is_symlink():
            continue
        rel = str(p.relative_to(root))
        if rel in known or (PARTIAL in p.name and not p.is_symlink()):
            continue
        nest = next((a for a in p.parents if a != root and root in a.parents and read_manifest(a) is not None), None)
        if nest is not None and str(p.relative_to(nest)) in set(read_manifest(nest).get("artifacts", [])) | {MANIFEST, LOCK}:
            continue
        out.append(rel)
    return out


def _protected(out: Path) -> str | None:
    """Why ``--force`` must never replace ``out`` (or ``None``)."""
    real = out.resolve()
    cwd = Path.cwd().resolve()
    if out.is_symlink():
        return "it is a symbolic link"
    if real == Path(real.anchor):
        return "it is a filesystem root"
    if real == Path.home().resolve():
        return "it is the home directory"
    if real == cwd or real in cwd.parents:
        return "it is the current directory or one of its parents"
    return None


def new_run_dir(out: Path | None, *, force: bool, seed: int) -> tuple[RunDir, RunLock, Path | None]:
    """Choose, create and lock the run directory.

    An existing non-empty ``out`` is refused unless ``force`` and it is recognizably a
    run of this harness (its manifest, nothing foreign, not being written, not a
    protected path); then it is moved aside to ``<out>.replaced-<time>`` and returned as
    the third element, to be deleted by ``discard_replaced`` once the new run is
    complete (a new run that fails leaves the old one there).

    Parameters
    ----------
    out : the requested directory; ``None``: ``recordings/run-<time>-seed<seed>``.
    force : replace an earlier run of this harness at ``out``.
    seed : the run's seed (default name).

    Returns
    -------
    (run directory, its held lock, the moved-aside earlier run or ``None``).
    """
    what = "--out"
    if out is None:
        what = "output directory"
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        out = DEFAULT_RECORDINGS / f"run-{stamp}-seed{seed}"
        k = 1
        while out.exists():
            out = DEFAULT_RECORDINGS / f"run-{stamp}-seed{seed}-{k}"
            k += 1
    if out.exists() and not out.is_dir():
        raise RunDirError(f"{what} {str(out)!r} is an existing file, not a directory; choose another --out")
    replaced = None
    if out.is_dir() and any(out.iterdir()):
        if not force:
            kind = "already holds a run" if read_manifest(out) is not None else "is not empty"
            raise RunDirError(f"{what} {str(out)!r} {kind}; choose another --out"
                              + (" or pass --force to replace it" if kind == "already holds a run" else ""))
        why = _protected(out)
        if why is None and read_manifest(out) is None:
            why = "it is not a run of this harness (no manifest of it)"
        if why is None and (foreign := foreign_files(out)):
            why = f"it holds files this harness did not write ({', '.join(foreign[:3])}{', ...' if len(foreign) > 3 else ''})"
        if why is not None:
            raise RunDirError(f"--force: will not replace {str(out)!r}: {why}; nothing was touched")
        old_lock = RunLock(out)
        old_lock.acquire()  # refuses if a live writer holds it
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        replaced = out.with_name(f"{out.name}{REPLACED_INFIX}{stamp}-{os.getpid()}")
        try:
            os.rename(out, replaced)
        finally:
            old_lock.release()
    elif out.is_symlink() and force:
        raise RunDirError(f"--force: will not replace {str(out)!r}: it is a symbolic link; nothing was touched")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        _restore(replaced, out)
        raise RunDirError(f"{what} {str(out)!r}: cannot create the run directory ({exc.strerror})") from None
    if not os.access(out, os.W_OK | os.X_OK):
        _restore(replaced, out)
        raise RunDirError(f"{what} {str(out)!r}: the directory is not writable")
    lock = RunLock(out)
    try:
        lock.acquire()
    except RunDirError:
        _restore(replaced, out)
        raise
    return RunDir(out), lock, replaced


def _restore(replaced: Path | None, out: Path) -> None:
    """Put a moved-aside run back when the new one could not even start."""
    if replaced is not None:
        with contextlib.suppress(OSError):
            out.rmdir()
        with contextlib.suppress(OSError):
            os.rename(replaced, out)


def discard_replaced(replaced: Path | None) -> None:
    """Delete the earlier run that ``--force`` moved aside, once the new run is complete.

    It is deleted only if it still reads as a run of this harness with nothing foreign.

    Parameters
    ----------
    replaced : the moved-aside directory, or ``None``.
    """
    if replaced is not None and read_manifest(replaced) is not None and not foreign_files(replaced):
        shutil.rmtree(replaced)  # safe: a run of this harness that --force moved aside, nothing foreign in it


def write_manifest(run: RunDir, *, status: str, seed: int, stages: Sequence[str], done: Sequence[str],
                   timings_s: Mapping[str, float], summary: Mapping[str, object], error: str | None = None) -> None:
    """``manifest.json``: status, stages done and missing, seed, versions, timings, artifacts, summaries."""
    manifest = {
        "format": MANIFEST_FORMAT,
        "status": status,
        "pid": os.getpid(),
        "stages_done": list(done),
        "stages_missing": [s for s in stages if s not in done],
        "seed": seed,
        "versions": versions(),
        "timings_s": {k: round(v, 3) for k, v in timings_s.items()},
        "written_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "command": " ".join(sys.argv),
        "artifacts": sorted(str(p.relative_to(run.root)) for p in run.root.rglob("*")
                            if p.is_file() and p.name not in (MANIFEST, LOCK) and PARTIAL not in p.name),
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
