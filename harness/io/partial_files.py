"""Partial and final names of the files a run writes (MCAP, .rrd), and publishing a finished one.

Crash consistency: a file under its final name is always finished. A writer writes
``partial_path(path)`` (``run.mcap`` is ``run.partial.mcap`` until closed) and only
after the footer is written, flushed and fsync'ed renames it to ``path``
(``rename_finished``: ``os.replace``, then an fsync of the directory so the rename
survives a power cut). SIGKILL, a power cut or a failing finish leave only the
``.partial.mcap``; ``harness.io.mcap_reader.read_recording`` refuses it with one line
naming ``harness recover``. A writer refuses to start while either name exists.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from harness.io.mcap_schema import RecordingError, RecordingExistsError
from harness.io.rundir import PARTIAL

#: Infix of the name a file has while it is written (``run.mcap`` is ``run.partial.mcap``,
#: ``view.rrd`` is ``view.partial.rrd``): the run directory's temporary infix, so a
#: manifest never lists an unfinished file.
PARTIAL_INFIX = PARTIAL


def partial_path(path: str | Path) -> Path:
    """The name a file has while it is written: ``<stem>.partial<suffix>`` beside ``path``.

    Parameters
    ----------
    path : the final name, e.g. ``run.mcap`` (whose partial name is ``run.partial.mcap``).
    """
    path = Path(path)
    return path.with_name(path.stem + PARTIAL_INFIX + path.suffix)


def is_partial_path(path: str | Path) -> bool:
    """Whether ``path`` is named like an unfinished file (``<stem>.partial<suffix>``).

    Parameters
    ----------
    path : any file name.
    """
    return Path(path).stem.endswith(PARTIAL_INFIX)


def final_path(partial: str | Path) -> Path:
    """The final name of a partial file: ``run.partial.mcap`` -> ``run.mcap``.

    Parameters
    ----------
    partial : a name for which ``is_partial_path`` holds.

    Raises
    ------
    ValueError : ``partial`` is not a partial name.
    """
    partial = Path(partial)
    if not is_partial_path(partial):
        raise ValueError(f"{partial}: not a partial name (<stem>{PARTIAL_INFIX}<suffix>)")
    return partial.with_name(partial.stem[: -len(PARTIAL_INFIX)] + partial.suffix)


def _fsync_dir(directory: Path) -> None:
    """Make a rename in ``directory`` durable (POSIX; Windows has no directory fsync)."""
    if os.name != "posix":
        return
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def rename_finished(partial: str | Path, final: str | Path) -> None:
    """Publish a finished file: fsync it, rename it to its final name, fsync the directory.

    The data reach the disk before the rename does, so after a power cut the final
    name holds either nothing or the whole file.

    Parameters
    ----------
    partial : the finished file (closed by its writer).
    final : its final name, in the same directory; must not exist.

    Raises
    ------
    RecordingExistsError : ``final`` appeared while the file was written (it is not
        overwritten; the finished file stays at ``partial``).
    """
    partial, final = Path(partial), Path(final)
    with open(partial, "rb") as f:
        os.fsync(f.fileno())
    if final.exists():
        raise RecordingExistsError(f"{final}: file appeared while it was written; it is not overwritten "
                                   f"(the finished file is {partial})")
    os.replace(partial, final)
    _fsync_dir(final.parent)


def _check_new(path: Path, what: str) -> None:
    """Refuse a final name that is a partial name, exists, or whose partial file exists."""
    if is_partial_path(path):
        raise RecordingError(f"{path}: a {what}'s name must not end in {PARTIAL_INFIX}{path.suffix} "
                             "(reserved for unfinished files)")
    if path.exists():
        raise RecordingExistsError(f"{path}: file exists; a {what} is never overwritten "
                                   "(choose a new path or delete it)")
    if partial_path(path).exists():
        raise partial_exists_error(path, what)


def partial_exists_error(path: Path, what: str) -> RecordingExistsError:
    """The error for a final name whose partial file exists (an unfinished file, or a live writer's)."""
    tmp = partial_path(path)
    return RecordingExistsError(f"{path}: {tmp.name} exists, an unfinished {what} of this path (was a run "
                                f"killed?); recover it with `harness recover {tmp} {path}` or delete it")


def create_partial(path: Path, what: str) -> Any:
    """Open ``partial_path(path)`` for writing, refusing as ``_check_new`` does."""
    _check_new(path, what)
    try:
        return open(partial_path(path), "xb")  # noqa: SIM115 (closed by the caller)
    except FileExistsError:  # created since the check
        raise partial_exists_error(path, what) from None
    except OSError as e:
        raise RecordingError(f"{path}: cannot create the {what} ({e.strerror})") from e
