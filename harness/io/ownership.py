"""What in a directory this harness wrote, and can prove it wrote; the one place that deletes such files.

A run directory proves its files in two records of this harness:

* ``manifest.json`` (format ``MANIFEST_FORMAT``) lists the artifacts that were there when it was
  last written;
* ``.owned``, the journal (first line ``JOURNAL_HEADER``): ``RunDir.path`` appends an artifact's
  relative name *before* the file is created, so the files of a stage that was killed half-way
  are proven too.

A file is the run's own if it is the manifest, the lock, the journal, a listed or journaled
artifact, or the temporary of one (``<name>.partial``, ``<name>.partial.npz``,
``<stem>.partial<suffix>``). A nested run counts only where this harness puts them,
``simulations/<name>/`` (``harness simulate``) and ``sil/<name>/`` (``harness sil``); any other
nested run is another user's work.

Deleting is by name, file by file: ``remove_owned`` unlinks exactly the proven files and then
removes directories that are left empty (``os.rmdir`` refuses a non-empty one), so a file that
appears in the meantime, or that was never proven, survives. No directory is ever removed
wholesale.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from pathlib import Path

MANIFEST = "manifest.json"
#: The lock file of a run directory (an OS file lock held for the writer's life; holds its PID).
LOCK = ".lock"
#: The journal of the files a run is about to create (one relative name per line).
JOURNAL = ".owned"
#: The first line of ``.owned``: how this harness recognizes its own journal.
JOURNAL_HEADER = "# moms-harness-journal/1"
#: ``manifest.json``'s ``format``: how this harness recognizes its own run directories.
MANIFEST_FORMAT = "moms-harness-run/1"
#: Infix of temporary files (never listed as artifacts).
PARTIAL = ".partial"
#: Where ``harness simulate`` nests its runs inside a run directory.
SIMULATIONS = "simulations"
#: Where ``harness sil`` nests its runs inside a run directory.
SIL_RUNS = "sil"
#: Every folder of a run directory whose sub-folders are runs of this harness.
NESTED_RUN_DIRS = (SIMULATIONS, SIL_RUNS)
#: Status a manifest left at ``running`` by a process that no longer holds the lock reads as.
INTERRUPTED = "interrupted"
#: Space a run holds back for its last manifest while it runs (``harness.io.rundir.reserve_space``).
RESERVE = ".reserve"
#: Files of the run's own bookkeeping, always its own.
BOOKKEEPING = (MANIFEST, LOCK, JOURNAL, RESERVE)


def lock_is_held(root: Path) -> bool:
    """Whether a live process holds the lock of run directory ``root`` (exclusively or shared).

    Parameters
    ----------
    root : a directory.
    """
    p = root / LOCK
    if not p.is_file() or p.is_symlink():
        return False
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # exclusive: a shared holder (a reader) conflicts too
    except BlockingIOError:
        return True
    finally:
        os.close(fd)  # closing drops the probe's own lock
    return False


def read_manifest(root: Path) -> dict | None:
    """The manifest of ``root`` (``None`` if it has none that this harness wrote).

    A manifest left at ``status: running`` by a process that no longer holds the run's
    lock (killed, power cut) reads as ``status: interrupted``.

    Parameters
    ----------
    root : a directory.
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


def journal_names(root: Path) -> set[str]:
    """The relative names in ``root/.owned`` (empty if there is none).

    Parameters
    ----------
    root : a run directory.
    """
    try:
        text = (root / JOURNAL).read_text(errors="replace")
    except OSError:
        return set()
    lines = text.splitlines()
    if not lines or lines[0] != JOURNAL_HEADER:
        return set()  # not a journal of this harness
    return {line for line in lines[1:] if line and not line.startswith(("/", "#")) and ".." not in Path(line).parts}


def temporaries(name: str) -> tuple[str, ...]:
    """The names this harness gives ``name`` while writing it.

    Parameters
    ----------
    name : a relative file name, e.g. ``"truth.npz"``.
    """
    p = Path(name)
    return (name + PARTIAL, name + PARTIAL + ".npz", str(p.with_name(p.stem + PARTIAL + p.suffix)))


def _own_names(root: Path, m: dict) -> set[str]:
    listed = {a for a in m.get("artifacts", []) if isinstance(a, str)} | journal_names(root)
    out = set(BOOKKEEPING) | listed
    for a in listed:
        out.update(temporaries(a))
    return out


def nested_runs(root: Path) -> list[Path]:
    """Every directory strictly inside ``root`` that holds a manifest or a lock file of this harness.

    Parameters
    ----------
    root : a directory.
    """
    out = []
    for p in sorted(root.rglob("*")):
        if p.is_dir() and not p.is_symlink() and ((p / LOCK).is_file() or read_manifest(p) is not None):
            out.append(p)
    return out


def held_locks(root: Path) -> list[Path]:
    """``root`` and every directory inside it whose lock a live process holds.

    Parameters
    ----------
    root : a directory.
    """
    return [d for d in [root, *nested_runs(root)] if lock_is_held(d)]


def owned_files(root: Path, *, trust_journal: bool = False) -> set[Path]:
    """The files under ``root`` that the run there (and its ``simulations/`` and ``sil/`` runs) proves its own.

    Parameters
    ----------
    root : a run directory (no manifest of this harness: nothing is proven).
    trust_journal : accept the journal alone (its header checked) as proof when there is no
        manifest: a run killed before its first manifest (a campaign cell), or one abandoned by
        the process that created it.
    """
    m = read_manifest(root)
    if m is None:
        if not trust_journal:
            return set()
        m = {}
    out = {root / n for n in _own_names(root, m)}
    for folder in NESTED_RUN_DIRS:
        sims = root / folder
        if sims.is_dir() and not sims.is_symlink():
            for nest in sims.iterdir():
                if nest.is_dir() and not nest.is_symlink():
                    out |= owned_files(nest)
    return {p for p in out if (p.is_file() or p.is_symlink())}


def foreign_files(root: Path) -> list[str]:
    """Files under ``root`` that no manifest or journal of this harness accounts for (sorted, relative).

    Accounted for: see the module docstring. Without a manifest of this harness every
    file is foreign. A symbolic link is foreign unless it is a listed name (this harness
    writes none).

    Parameters
    ----------
    root : a directory.
    """
    own = owned_files(root)
    return sorted(str(p.relative_to(root)) for p in root.rglob("*")
                  if (not p.is_dir() or p.is_symlink()) and (p not in own or p.is_symlink()))


def foreign_runs(root: Path) -> list[str]:
    """Runs of this harness nested in ``root`` other than its own ``simulations/<name>/``, ``sil/<name>/`` (relative).

    Parameters
    ----------
    root : a run directory.
    """
    out = []
    for d in nested_runs(root):
        rel = d.relative_to(root)
        if not (len(rel.parts) >= 2 and rel.parts[0] in NESTED_RUN_DIRS and _sim_chain_ok(root, rel)):
            out.append(str(rel))
    return out


def _sim_chain_ok(root: Path, rel: Path) -> bool:
    # simulations/<a>/simulations/<b>/... (or sil/<a>/): every second level is a run of this harness
    parts = rel.parts
    for k in range(2, len(parts) + 1, 2):
        if parts[k - 2] not in NESTED_RUN_DIRS or read_manifest(root.joinpath(*parts[:k])) is None:
            return False
    return len(parts) % 2 == 0


def remove_owned(root: Path, *, extra: tuple[str, ...] = (), trust_journal: bool = False) -> list[str]:
    """Delete the files ``owned_files(root)`` proves, then the directories left empty; return what is left.

    Nothing else is touched: a file not proven (or created meanwhile) stays, and so does
    every directory on its path. The caller must have checked ``held_locks`` (and holds
    the top lock, or the run is dead).

    Parameters
    ----------
    root : a run directory of this harness.
    extra : further names the caller proves (it wrote them itself).
    trust_journal : see ``owned_files``.

    Returns
    -------
    The relative paths still under ``root`` (empty when ``root`` itself is gone).
    """
    own = owned_files(root, trust_journal=trust_journal) | {root / n for n in extra if (root / n).is_file()}
    for p in sorted(own, key=lambda q: (q.name == LOCK, str(q))):  # the lock file last
        with contextlib.suppress(FileNotFoundError):
            p.unlink()  # safe: proven by a manifest or journal of this harness (owned_files), by name
    for d in sorted((q for q in root.rglob("*") if q.is_dir() and not q.is_symlink()),
                    key=lambda q: len(q.parts), reverse=True):
        with contextlib.suppress(OSError):
            d.rmdir()  # safe: rmdir removes only an empty directory
    with contextlib.suppress(OSError):
        root.rmdir()  # safe: only if empty
    if not root.exists():
        return []
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))
