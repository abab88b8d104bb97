"""Limits of what the harness accepts, checked before any work starts: sizes, counts, paths, files.

The one place for the machine-dependent bounds (cores, open files, memory, file-name
lengths) and for the bounds that keep every phase interruptible within a second. Each
check raises ``LimitError`` (a ``ValueError``; the CLI prints it as one line and exits 2)
naming the key, the value and the limit.
"""

from __future__ import annotations

import errno
import os
import resource
import stat
from pathlib import Path

from harness.parallel import default_workers

#: Largest input file (config, campaign) read, bytes: a TOML experiment description is a few kB.
MAX_INPUT_FILE_BYTES = 1 << 20
#: Worker processes per core at most (cells and sweeps are CPU-bound: more only queue).
WORKERS_PER_CORE = 4
#: Open file descriptors a worker process costs its parent (Dask nanny and worker: pipes,
#: sockets): 11.5 measured here per LocalCluster worker (30 -> 53 for 1 -> 3 workers), with headroom.
FDS_PER_WORKER = 16
#: Descriptors the parent keeps for itself (run files, MCAP, logs).
FDS_RESERVED = 64
#: Largest campaign, in cells (each cell is a whole run; 10^4 cells of ~1 min are a week on 64 cores).
MAX_CELLS = 10_000
#: Fraction of the physical memory one ERA factorization may use.
MEMORY_FRACTION = 0.5
#: Largest ERA order: one eigendecomposition of an order-n realization is a single LAPACK call
#: (nothing can interrupt it); 0.39 s at n = 600 here (1.0 s at 1000, 7.7 s at 2000; one BLAS
#: thread), so at most 600 keeps each call under half a second.
MAX_ERA_ORDER = 600
#: Smallest omega_max h: a physics step 1000 x finer than the stability bound (omega_max h <= 1;
#: the default truss runs at 0.28) adds nothing but time (RK4's error is ~(omega h)^4).
MIN_OMEGA_H = 1e-3
#: Largest and smallest magnitude of a non-zero float in a config: its square, and products of a
#: few such values (weights x rho^2 x intensities), stay finite in double precision (1e308).
MAX_MAGNITUDE = 1e100
MIN_MAGNITUDE = 1e-100
#: Room a run directory's name needs beyond itself (``<name>.replaced-<time>-<pid>``), bytes.
NAME_SUFFIX_BYTES = 40
#: Longest relative path of an artifact inside a run (``simulations/<time>/closed_loop/...``), bytes.
ARTIFACT_PATH_BYTES = 160


class LimitError(ValueError):
    """An input exceeds a limit of this machine or of the harness (one line, exit 2)."""


def input_file(path: str | Path, *, what: str, max_bytes: int | None = MAX_INPUT_FILE_BYTES) -> Path:
    """Refuse anything but a regular file of at most ``max_bytes``, without opening it.

    A FIFO, socket or device would block or never end in ``open()``/``read()``; ``stat``
    tells them apart without opening.

    Parameters
    ----------
    path : the file named on the command line.
    what : how the message names it, e.g. ``"config file"``.
    max_bytes : largest size (``None``: any, e.g. a recording).

    Returns
    -------
    The path.
    """
    p = Path(path)
    check_path(p, what=what)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise LimitError(f"{what} {str(p)!r} does not exist") from None
    except OSError as exc:
        raise LimitError(f"{what} {str(p)!r} cannot be read ({exc.strerror})") from None
    if stat.S_ISDIR(st.st_mode):
        raise LimitError(f"{what} {str(p)!r} is a directory; give a file")
    if not stat.S_ISREG(st.st_mode):
        kind = ("a FIFO (named pipe)" if stat.S_ISFIFO(st.st_mode) else "a socket" if stat.S_ISSOCK(st.st_mode)
                else "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else "not a regular file")
        raise LimitError(f"{what} {str(p)!r} is {kind}; give a regular file")
    if max_bytes is not None and st.st_size > max_bytes:
        raise LimitError(f"{what} {str(p)!r} has {st.st_size} bytes; at most {max_bytes} (a config is a few kB)")
    return p


def _exists(q: Path) -> bool:
    try:
        os.stat(q)
    except OSError:  # ENAMETOOLONG, ENOENT, ELOOP, EACCES, ...: not a usable ancestor
        return False
    return True


def _existing_ancestor(p: Path) -> Path:
    q = p.absolute()
    while not _exists(q) and q != q.parent:
        q = q.parent
    return q


def check_path(p: Path, *, what: str, extra_name_bytes: int = 0, extra_path_bytes: int = 0) -> None:
    """Refuse a path with a component longer than the file system allows, or too long as a whole.

    Parameters
    ----------
    p : the path.
    what : how the message names it, e.g. ``"--out"``.
    extra_name_bytes : bytes its last component must have room for (suffixes this harness adds).
    extra_path_bytes : bytes the whole path must have room for (files inside it).
    """
    if "\0" in str(p):
        raise LimitError(f"{what} {str(p)!r}: a path cannot contain a NUL character")
    anc = _existing_ancestor(p)
    try:
        name_max = os.pathconf(anc, "PC_NAME_MAX")
        path_max = os.pathconf(anc, "PC_PATH_MAX")
    except (OSError, ValueError):
        name_max, path_max = 255, 4096
    parts = p.parts
    for k, part in enumerate(parts):
        room = extra_name_bytes if k == len(parts) - 1 else 0
        if len(os.fsencode(part)) + room > name_max:
            raise LimitError(f"{what}: the path component {part[:40]!r}... has {len(os.fsencode(part))} bytes; "
                             f"this file system allows {name_max}" + (f" (less {room} for the names this harness "
                                                                      "adds)" if room else ""))
    total = len(os.fsencode(str(p.absolute()))) + extra_path_bytes
    if total > path_max:
        raise LimitError(f"{what}: the path is {total - extra_path_bytes} bytes long; at most "
                         f"{path_max - extra_path_bytes} (the file system's {path_max}, less room for the files "
                         "inside it)")


def check_out_dir(p: Path, *, what: str) -> None:
    """A run or campaign directory: ``check_path`` with room for the names and files inside it.

    Parameters
    ----------
    p : the directory.
    what : how the message names it.
    """
    check_path(p, what=what, extra_name_bytes=NAME_SUFFIX_BYTES, extra_path_bytes=ARTIFACT_PATH_BYTES)


def max_workers() -> tuple[int, str]:
    """(largest worker count, why): ``WORKERS_PER_CORE`` per core, and what the open-file limit allows."""
    cores = default_workers()
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    by_cores = WORKERS_PER_CORE * cores
    by_fds = max(1, (soft - FDS_RESERVED) // FDS_PER_WORKER) if soft != resource.RLIM_INFINITY else by_cores
    n = min(by_cores, by_fds)
    why = (f"{WORKERS_PER_CORE} per core on {cores} core(s)" if by_cores <= by_fds else
           f"the open-file limit {soft} allows ({soft} - {FDS_RESERVED}) / {FDS_PER_WORKER} = {by_fds}")
    return n, why


def check_workers(n: int, *, key: str) -> None:
    """Refuse a worker count above ``max_workers()``.

    Parameters
    ----------
    n : the count (0: automatic, always allowed).
    key : how the message names it, e.g. ``"--workers"``.
    """
    top, why = max_workers()
    if n > top:
        raise LimitError(f"{key} = {n}: at most {top} on this machine ({why})")


def memory_bytes() -> int:
    """Physical memory of this machine, bytes (``os.sysconf``)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (OSError, ValueError):
        return 1 << 34


def era_bytes(*, hankel_rows: int, hankel_cols: int, max_order: int) -> int:
    """Peak memory of one ERA factorization estimated from its shapes, bytes.

    The block Hankel matrix H (R x C) and its shifted copy, the Gram matrix of the smaller side
    (m x m, m = min(R, C)) with the eigensolver's copy, and the factors U (R x k), V (k x C)
    for k = max_order: 8 bytes each.

    Parameters
    ----------
    hankel_rows, hankel_cols : R = alpha n_y and C = beta n_u.
    max_order : the largest order realized.
    """
    m = min(hankel_rows, hankel_cols)
    return 8 * (2 * hankel_rows * hankel_cols + 2 * m * m + (hankel_rows + hankel_cols) * max_order)


def check_era(*, hankel_rows: int, hankel_cols: int, max_order: int, key: str) -> None:
    """Refuse an ERA order above ``MAX_ERA_ORDER`` or a Hankel size beyond ``MEMORY_FRACTION`` of memory.

    Parameters
    ----------
    hankel_rows, hankel_cols : R = alpha n_y and C = beta n_u.
    max_order : the largest order realized (the order study's top).
    key : how the message names the setting.
    """
    if max_order > MAX_ERA_ORDER:
        raise LimitError(f"{key}: order {max_order} exceeds {MAX_ERA_ORDER} (each realization is one "
                         "eigendecomposition that no signal can interrupt; 0.4 s at order 600, 7.7 s at 2000)")
    need = era_bytes(hankel_rows=hankel_rows, hankel_cols=hankel_cols, max_order=max_order)
    budget = int(MEMORY_FRACTION * memory_bytes())
    if need > budget:
        raise LimitError(f"{key}: the {hankel_rows} x {hankel_cols} Hankel matrix needs ~{need / 2**30:.1f} GiB; "
                         f"the budget is {budget / 2**30:.1f} GiB ({MEMORY_FRACTION:.0%} of this machine's memory); "
                         "use fewer Hankel block rows/columns")


def check_magnitude(key: str, x: float) -> None:
    """Refuse a non-zero float outside [``MIN_MAGNITUDE``, ``MAX_MAGNITUDE``] (its square would overflow).

    Parameters
    ----------
    key : the config key.
    x : its value.
    """
    if x != 0 and not MIN_MAGNITUDE <= abs(x) <= MAX_MAGNITUDE:
        raise LimitError(f"{key} = {x!r}: a non-zero value must have magnitude in [{MIN_MAGNITUDE:g}, "
                         f"{MAX_MAGNITUDE:g}] (its square and products must stay finite)")


def check_step(*, timestep_s: float, omega_max_rad_s: float, f_max_hz: float) -> None:
    """Refuse a physics step far below what the truss needs (``MIN_OMEGA_H``).

    Parameters
    ----------
    timestep_s : the physics step, s.
    omega_max_rad_s : the truss's top natural frequency, rad/s.
    f_max_hz : the same in Hz (for the message).
    """
    if omega_max_rad_s * timestep_s < MIN_OMEGA_H:
        raise LimitError(f"physics.timestep_s = {timestep_s:g}: far below what the truss needs (top mode "
                         f"{f_max_hz:.1f} Hz); need omega_max h >= {MIN_OMEGA_H:g}, i.e. h >= "
                         f"{MIN_OMEGA_H / omega_max_rad_s:.3g} s (the default 1e-4 s resolves it to ~1e-5)")


#: errno values that mean the disk (or a quota, or the file size limit) is full.
DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


def is_disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` (or an exception it was raised from) is a full disk, quota or file size limit.

    Parameters
    ----------
    exc : any exception.
    """
    seen = 0
    while exc is not None and seen < 10:
        if isinstance(exc, OSError) and exc.errno in DISK_FULL_ERRNOS:
            return True
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return False
