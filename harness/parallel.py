"""Independent jobs on the machine's cores, in separate processes (the one mechanism for it).

``process_map(fn, items, workers=N)`` returns ``[fn(x) for x in items]`` in order, computed
by ``N`` worker processes started with ``spawn`` (fresh interpreters: MuJoCo's callbacks
and BLAS settings are process-global, and forking a process that runs threads is unsafe).
Workers ignore SIGINT/SIGTERM: the parent's ``harness.cancel`` token decides, and a
cancellation stops handing out work and drops what has not started. With ``workers <= 1``
everything runs in this process, with the same results (each job is deterministic).
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import TypeVar

from harness.cancel import CancelToken

T = TypeVar("T")
R = TypeVar("R")
#: How often the parent looks at its cancellation token while jobs run, s.
POLL_S = 0.2


def default_workers() -> int:
    """One worker per core this process may use."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


def _ignore_signals() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def process_map(fn: Callable[[T], R], items: Sequence[T], *, workers: int, cancel: CancelToken | None = None,
                done: Callable[[int], None] | None = None) -> list[R]:
    """``[fn(x) for x in items]``, in order, on ``workers`` processes.

    Parameters
    ----------
    fn : a module-level function (picklable), deterministic in its argument.
    items : its arguments (picklable).
    workers : number of worker processes; ``<= 1`` runs in this process.
    cancel : checked between jobs (in-process) or every ``POLL_S`` (workers).
    done : called with the number of jobs finished so far, after each one.

    Returns
    -------
    The results, in the order of ``items``.
    """
    n_workers = min(workers, len(items))
    if n_workers <= 1:
        out = []
        for k, x in enumerate(items):
            out.append(fn(x))
            if done is not None:
                done(k + 1)
            if cancel is not None:
                cancel.check()
        return out
    ctx = multiprocessing.get_context("spawn")
    results: dict[int, R] = {}
    with ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx, initializer=_ignore_signals) as pool:
        futures: dict[Future, int] = {pool.submit(fn, x): k for k, x in enumerate(items)}
        pending = set(futures)
        try:
            while pending:
                finished, pending = wait(pending, timeout=POLL_S, return_when=FIRST_COMPLETED)
                for f in finished:
                    results[futures[f]] = f.result()
                if finished and done is not None:
                    done(len(results))
                if cancel is not None:
                    cancel.check()
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    return [results[k] for k in range(len(items))]
