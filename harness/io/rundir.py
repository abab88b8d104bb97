"""The run directory: atomic writes, the manifest, versions.

A run directory holds ``.lock`` (an OS file lock held by the one process writing it),
``config.toml`` (written first), the artifacts of each stage,
``results/<stage>.npz`` (the complete typed result of each stage, loadable with
``harness.io.artifacts``) and ``manifest.json`` (rewritten after every stage, final with
``status: complete``). Every file is written to a temporary name and renamed, so an
interrupted run never leaves a half-written file under a final name; its manifest says
``status: incomplete`` and lists the stages that are missing. A run killed outright
(SIGKILL, power cut) leaves ``status: running`` behind without a live lock holder:
``read_manifest`` reports it as ``interrupted``. ``.owned`` journals every artifact
before it is created (``harness.io.ownership``). ``harness simulate`` holds a shared lock
on its source run for its life.

``--force`` replaces only a directory that is recognizably a run of this harness (its
manifest, every file proven its own, no live lock anywhere inside it, no other run
nested in it, not the current directory, a parent of it, the home directory, a
filesystem root or a symbolic link); the old run is moved aside and, once the new one is
complete, its proven files are deleted by name (never the directory wholesale).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import fcntl
import json
import os
import platform
import shutil
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import metadata as _md
from pathlib import Path

import numpy as np
import scipy.linalg  # noqa: F401  (loads scipy's own OpenBLAS, so that blas_kernels lists it too)
import threadpoolctl

from harness import limits
from harness.io.ownership import (INTERRUPTED, JOURNAL, JOURNAL_HEADER, LOCK, MANIFEST, MANIFEST_FORMAT,  # noqa: F401
                                  PARTIAL, RESERVE, foreign_files, foreign_runs, held_locks, journal_names,
                                  lock_is_held, read_manifest, remove_owned)

#: Packages whose versions go into every manifest and recording.
VERSIONED_PACKAGES = ("numpy", "scipy", "mujoco", "control", "slycot", "mcap", "mcap-protobuf-support",
                      "rerun-sdk", "matplotlib", "moms-harness")
#: Where runs go when no ``--out`` is given.
DEFAULT_RECORDINGS = Path("recordings")
CONFIG = "config.toml"


class RunDirError(ValueError):
    """The output directory cannot be used (exists, is a file, cannot be created, is locked)."""


class DiskFullError(RunDirError):
    """A write failed because the disk, a quota or the file size limit is full (one line, exit 2)."""


def disk_full_message(path: str | Path, exc: OSError) -> str:
    """``"no space left on device while writing PATH; the run is incomplete, N MB free"``.

    Parameters
    ----------
    path : the file that was being written.
    exc : the error (ENOSPC, EDQUOT or EFBIG).
    """
    kind = {errno.EDQUOT: "disk quota exceeded", errno.EFBIG: "file size limit reached"}.get(
        exc.errno, "no space left on device")
    q = Path(path).absolute()
    while not q.exists() and q != q.parent:
        q = q.parent
    try:
        free = f"{shutil.disk_usage(q).free / 1e6:.1f} MB free"
    except OSError:
        free = "free space unknown"
    return f"{kind} while writing {path}; the run is incomplete, {free}"


def _disk_full_path(exc: BaseException, default: str | Path) -> str | Path:
    """The file name an OSError of the chain carries, else ``default``."""
    while exc is not None:
        if isinstance(exc, OSError) and exc.filename:
            return exc.filename
        exc = exc.__cause__ or exc.__context__
    return default


def as_disk_full(exc: BaseException, default_path: str | Path) -> DiskFullError | None:
    """A ``DiskFullError`` with the one-line message for ``exc`` if it is a full disk, else ``None``.

    Parameters
    ----------
    exc : any exception (its chain is searched).
    default_path : the file or directory to name when the error does not carry one.
    """
    if isinstance(exc, DiskFullError):
        return exc
    if not limits.is_disk_full(exc):
        return None
    cause = exc
    while not (isinstance(cause, OSError) and cause.errno in limits.DISK_FULL_ERRNOS):
        cause = cause.__cause__ or cause.__context__
    return DiskFullError(disk_full_message(_disk_full_path(exc, default_path), cause))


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
    except BaseException as exc:  # KeyboardInterrupt included: never leave the temporary behind
        tmp.unlink(missing_ok=True)  # safe: the temporary this call was writing
        if (full := as_disk_full(exc, path)) is not None:
            raise full from exc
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
    except BaseException as exc:  # as in save_npz
        tmp.unlink(missing_ok=True)  # safe: the temporary this call was writing
        if (full := as_disk_full(exc, path)) is not None:
            raise full from exc
        raise
    os.replace(tmp, path)


@dataclass(frozen=True)
class RunDir:
    """A run directory; ``path(name)`` journals the artifact (``.owned``) and creates its parent folders.

    The journal entry is written *before* the file, so every file a run creates is proven its
    own even if the run is killed before its manifest lists it (``harness.io.ownership``).
    """

    root: Path
    #: Whether this process created ``root`` (then it may remove it again if the run never starts).
    created: bool = False
    _journaled: set = field(default_factory=set, compare=False, repr=False)

    def path(self, name: str) -> Path:
        p = self.root / name
        p.parent.mkdir(parents=True, exist_ok=True)
        if name not in self._journaled:
            with open(self.root / JOURNAL, "a") as f:  # one short line per write: O_APPEND keeps workers' lines whole
                f.write((JOURNAL_HEADER + "\n" if f.tell() == 0 else "") + name + "\n")
            self._journaled.add(name)
        return p


class RunLock:
    """An exclusive ``flock`` on ``<run>/.lock``, held until ``release()`` (or process death).

    The kernel drops the lock when the holder dies (SIGKILL, power cut), so a stale lock
    file never blocks: only a live holder does.
    """

    def __init__(self, root: Path, *, shared: bool = False) -> None:
        self.path = root / LOCK
        self.shared = shared
        self._fd: int | None = None

    def acquire(self) -> None:
        """Take the lock or raise ``RunDirError`` naming the holder's PID.

        ``shared``: a reader's lock (``harness simulate`` on its source run): many readers
        at once, but no ``--force`` replaces the run while one holds it. A shared lock
        does not write its PID (the file names the run's writer).
        """
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            if (full := as_disk_full(exc, self.path)) is not None:
                raise full from None
            raise RunDirError(f"run directory {str(self.path.parent)!r}: cannot create its lock file "
                              f"({exc.strerror})") from None
        try:
            fcntl.flock(fd, (fcntl.LOCK_SH if self.shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            what = "written" if self.shared else "written (or simulated from)"
            raise RunDirError(f"run directory {str(self.path.parent)!r} is being {what} by another harness "
                              f"process (PID {holder}); wait for it or choose another --out") from None
        self._fd = fd
        if not self.shared:
            try:
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            except OSError as exc:
                self.release()
                if (full := as_disk_full(exc, self.path)) is not None:
                    raise full from None
                raise

    def release(self) -> None:
        """Drop the lock (the file stays: it is part of the run directory)."""
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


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


def _vacant(out: Path) -> bool:
    """Whether ``out`` is empty but for a dead run's bare lock file (an already-full disk's leftover)."""
    names = {p.name for p in out.iterdir()}
    if not names <= {LOCK}:
        return False
    if not names:
        return True
    lock = out / LOCK
    try:
        text = lock.read_text()
    except (OSError, UnicodeDecodeError):
        return False
    return not lock.is_symlink() and (not text.strip() or text.strip().isdigit()) and not lock_is_held(out)


def new_run_dir(out: Path | None, *, force: bool, seed: int) -> tuple[RunDir, RunLock, Path | None]:
    """Choose, create and lock the run directory.

    An existing non-empty ``out`` is refused unless ``force`` and it is recognizably a
    run of this harness: its manifest, every file proven its own (``harness.io.ownership``),
    no live process holding a lock anywhere inside it (its ``simulations/`` included),
    no other run nested in it, not a protected path. Then it is moved aside to
    ``<out>.replaced-<time>`` under its exclusive lock and returned as the third element,
    to be deleted by ``discard_replaced`` once the new run is complete (a new run that
    fails leaves the old one there). A directory this call created is removed again if
    the run cannot start (no orphan lock file).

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
    try:
        limits.check_out_dir(out, what=what)
    except limits.LimitError as exc:
        raise RunDirError(str(exc)) from None
    if out.exists() and not out.is_dir():
        raise RunDirError(f"{what} {str(out)!r} is an existing file, not a directory; choose another --out")
    replaced = None
    if out.is_dir() and not _vacant(out):
        if not force:
            kind = "already holds a run" if read_manifest(out) is not None else "is not empty"
            raise RunDirError(f"{what} {str(out)!r} {kind}; choose another --out"
                              + (" or pass --force to replace it" if kind == "already holds a run" else ""))
        replaced = _move_aside(out)
    elif out.is_symlink() and force:
        raise RunDirError(f"--force: will not replace {str(out)!r}: it is a symbolic link; nothing was touched")
    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        _restore(replaced, out)
        if (full := as_disk_full(exc, out)) is not None:
            raise full from None
        raise RunDirError(f"{what} {str(out)!r}: cannot create the run directory ({exc.strerror})") from None
    lock = RunLock(out)
    try:
        if not os.access(out, os.W_OK | os.X_OK):
            raise RunDirError(f"{what} {str(out)!r}: the directory is not writable")
        lock.acquire()
    except BaseException:
        if created:
            abandon(out)
        _restore(replaced, out)
        raise
    return RunDir(out, created=created), lock, replaced


def _why_not_replace(out: Path) -> str | None:
    """Why ``--force`` must not replace ``out`` now (``None``: it may)."""
    why = _protected(out)
    if why is None and read_manifest(out) is None:
        why = "it is not a run of this harness (no manifest of it)"
    if why is None and (live := held_locks(out)):
        why = f"{_holders(live)}; wait for it"
    if why is None and (nested := foreign_runs(out)):
        why = f"it holds another run of this harness ({', '.join(nested[:3])}); replace or move that one on its own"
    if why is None and (foreign := foreign_files(out)):
        why = f"it holds files this harness did not write ({', '.join(foreign[:3])}{', ...' if len(foreign) > 3 else ''})"
    return why


def _holders(live: Sequence[Path]) -> str:
    """``"a live harness process holds the lock of X (PID n)"`` for the first few held locks."""
    def one(d: Path) -> str:
        if (read_manifest(d) or {}).get("status") != "running":  # a reader's shared lock: the file names the writer
            return f"{d} (a `harness simulate` reading it)"
        try:
            pid = (d / LOCK).read_text().strip() or "unknown"
        except OSError:
            pid = "unknown"
        return f"{d} (PID {pid})"
    more = f" and {len(live) - 2} more" if len(live) > 2 else ""
    return f"a live harness process holds the lock of {', '.join(one(d) for d in live[:2])}{more}"


def _move_aside(out: Path) -> Path:
    """Check that ``--force`` may replace ``out``, then rename it aside under its exclusive lock."""
    why = _why_not_replace(out)
    if why is not None:
        raise RunDirError(f"--force: will not replace {str(out)!r}: {why}; nothing was touched")
    old_lock = RunLock(out)
    try:
        old_lock.acquire()  # refuses a live writer, and a live `harness simulate` (its shared lock)
    except RunDirError as exc:
        raise RunDirError(f"--force: will not replace {str(out)!r}: {exc}; nothing was touched") from None
    try:
        # again under the lock: a nested run may have started since the first look
        live = [p for p in held_locks(out) if p != out]
        if live:
            raise RunDirError(f"--force: will not replace {str(out)!r}: {_holders(live)}; nothing was touched")
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        replaced = out.with_name(f"{out.name}{REPLACED_INFIX}{stamp}-{os.getpid()}")
        os.rename(out, replaced)
    finally:
        old_lock.release()
    return replaced


def _restore(replaced: Path | None, out: Path) -> None:
    """Put a moved-aside run back when the new one could not even start."""
    if replaced is not None:
        with contextlib.suppress(OSError):
            out.rmdir()  # safe: rmdir removes only an empty directory
        with contextlib.suppress(OSError):
            os.rename(replaced, out)


def abandon(root: Path) -> list[str]:
    """Remove a run directory this process created whose run could not start or record anything.

    Deletes only the files its journal, lock and config prove (``remove_owned`` with the
    journal as proof) and the directories left empty; returns what is left.

    Parameters
    ----------
    root : a directory this process created (``new_run_dir``).
    """
    return remove_owned(root, extra=(CONFIG,), trust_journal=True)


def discard_replaced(replaced: Path | None) -> list[str]:
    """Delete the earlier run that ``--force`` moved aside, once the new run is complete.

    Only its proven files are deleted, and only if no live process holds a lock in it
    (``harness.io.ownership.remove_owned``); anything else stays where it is.

    Parameters
    ----------
    replaced : the moved-aside directory, or ``None``.

    Returns
    -------
    The relative paths left in ``replaced`` (empty: it is gone).
    """
    if replaced is None:
        return []
    if read_manifest(replaced) is None or held_locks(replaced):
        return sorted(str(p.relative_to(replaced)) for p in replaced.rglob("*"))
    return remove_owned(replaced)


#: Bytes a run holds back (``RESERVE``) so that its final manifest can be written on a full disk
#: (a full run's manifest is ~3 kB; temporary and final copy both need blocks).
RESERVE_BYTES = 64 * 1024


def reserve_space(root: Path) -> Path:
    """Create ``root/.reserve`` (``RESERVE_BYTES``), to be released just before the final manifest.

    Parameters
    ----------
    root : the run directory (locked by this process).

    Returns
    -------
    Its path.
    """
    p = root / RESERVE  # a new run directory (or one cleared of its proven files): it cannot exist yet
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        os.write(fd, bytes(RESERVE_BYTES))
        os.fsync(fd)  # allocate the blocks now
    except OSError as exc:
        os.close(fd)
        p.unlink()  # safe: created by the exclusive open above
        if (full := as_disk_full(exc, p)) is not None:
            raise full from exc
        raise
    os.close(fd)
    return p


def release_space(reserve: Path | None) -> None:
    """Delete the reserve file (missing is fine).

    Parameters
    ----------
    reserve : what ``reserve_space`` returned.
    """
    if reserve is not None:
        reserve.unlink(missing_ok=True)  # safe: created by reserve_space (O_EXCL) in this run's locked directory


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
        # only what this run journaled: a file someone else drops in never becomes "ours"
        "artifacts": sorted(n for n in journal_names(run.root) if (run.root / n).is_file() and PARTIAL not in n),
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
