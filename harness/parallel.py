"""Independent jobs on the machine's cores, in separate processes (the one mechanism for it).

``process_map(fn, items, workers=N)`` returns ``[fn(x) for x in items]`` in order, computed
by ``N`` worker processes started with ``spawn`` (fresh interpreters: MuJoCo's callbacks
and BLAS settings are process-global, and forking a process that runs threads is unsafe).
Workers ignore SIGINT/SIGTERM: the parent's ``harness.cancel`` token decides, and a
cancellation stops handing out work and drops what has not started. With ``workers <= 1``
everything runs in this process, with the same results (each job is deterministic).

Long jobs (the closed-loop cases) pass ``on_message``: then ``fn(x, context)`` gets a
``JobContext`` whose ``send`` delivers messages (progress lines) to ``on_message`` in the
parent while the job runs, and whose ``cancel`` token is set when the parent's is, so a
running job stops at its next ``check()`` and closes its files whole (the parent waits
for it). A worker whose parent has died (SIGKILL) exits at once, as the parent did,
leaving its partial files (``harness recover``) rather than writing on after its run ended.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import queue as queue_mod
import signal
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Any, TypeVar

from harness.cancel import CancelToken

T = TypeVar("T")
R = TypeVar("R")
#: How often the parent looks at its cancellation token and messages while jobs run, and a
#: worker at the parent's cancellation and liveness, s.
POLL_S = 0.2
#: Exit status of a worker that found its parent dead.
ORPHAN_EXIT_STATUS = 70


@dataclass(frozen=True)
class JobContext:
    """What a job of ``process_map(..., on_message=...)`` gets besides its argument.

    Attributes
    ----------
    send : delivers one picklable message to the parent's ``on_message`` (in order per job).
    cancel : set when the parent's token is; pass it to the job's long loops.
    """

    send: Callable[[object], None]
    cancel: CancelToken | None


def default_workers() -> int:
    """One worker per core this process may use."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


def _ignore_signals() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def _watch(stop: threading.Event, token: CancelToken, event: Any, parent_pid: int) -> None:
    """Worker side: cancel the job's token when the parent's event is set; exit if the parent died."""
    while not stop.wait(POLL_S):
        try:
            alive = os.getppid() == parent_pid
            requested = alive and event.is_set()
        except (OSError, EOFError):  # the parent's manager is gone with the parent
            alive = False
        if not alive:
            os._exit(ORPHAN_EXIT_STATUS)  # as if killed with the parent: no further writes
        if requested:
            token.cancel(signal.SIGINT)


def _run_with_context(fn: Callable[[Any, JobContext], Any], x: Any, messages: Any, event: Any,
                      parent_pid: int) -> Any:
    token = CancelToken()
    stop = threading.Event()
    watcher = threading.Thread(target=_watch, args=(stop, token, event, parent_pid), daemon=True)
    watcher.start()
    try:
        return fn(x, JobContext(send=messages.put, cancel=token))
    finally:
        stop.set()
        watcher.join()


def _drain(messages: Any, on_message: Callable[[object], None]) -> None:
    while True:
        try:
            m = messages.get_nowait()
        except queue_mod.Empty:
            return
        on_message(m)


def _end_workers(pool: ProcessPoolExecutor) -> None:
    """SIGKILL the pool's worker processes (this process's children; they ignore SIGINT and SIGTERM).

    For jobs that only compute (no ``JobContext``, so no files): a cancelled map then returns
    at once instead of after its running jobs (an LQG sweep takes seconds).
    """
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        with contextlib.suppress(OSError, ValueError, AttributeError):
            proc.kill()  # a worker process this pool spawned, by its handle


def process_map(fn: Callable[..., R], items: Sequence[T], *, workers: int, cancel: CancelToken | None = None,
                done: Callable[[int], None] | None = None,
                on_result: Callable[[int, R], None] | None = None,
                on_message: Callable[[object], None] | None = None) -> list[R]:
    """``[fn(x) for x in items]``, in order, on ``workers`` processes.

    Parameters
    ----------
    fn : a module-level function (picklable), deterministic in its argument; called as
        ``fn(x)``, or ``fn(x, context)`` (a ``JobContext``) if ``on_message`` is given.
    items : its arguments (picklable).
    workers : number of worker processes; ``<= 1`` runs in this process.
    cancel : checked between jobs (in-process) or every ``POLL_S`` (workers); with
        ``on_message``, running jobs get it (their context's token) and stop too.
    done : called with the number of jobs finished so far, after each one.
    on_result : called with (index, result) of each job as it finishes.
    on_message : receives the jobs' messages in this process (in-process: at once).

    Returns
    -------
    The results, in the order of ``items``.
    """
    n_workers = min(workers, len(items))
    if n_workers <= 1:
        out = []
        for k, x in enumerate(items):
            out.append(fn(x) if on_message is None else fn(x, JobContext(send=on_message, cancel=cancel)))
            if on_result is not None:
                on_result(k, out[-1])
            if done is not None:
                done(k + 1)
            if cancel is not None:
                cancel.check()
        return out
    ctx = multiprocessing.get_context("spawn")
    results: dict[int, R] = {}
    manager = ctx.Manager() if on_message is not None else None
    try:
        messages = manager.Queue() if manager is not None else None
        event = manager.Event() if manager is not None else None
        with ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx, initializer=_ignore_signals) as pool:
            if manager is None:
                futures: dict[Future, int] = {pool.submit(fn, x): k for k, x in enumerate(items)}
            else:
                futures = {pool.submit(_run_with_context, fn, x, messages, event, os.getpid()): k
                           for k, x in enumerate(items)}
            pending = set(futures)
            try:
                while pending:
                    finished, pending = wait(pending, timeout=POLL_S, return_when=FIRST_COMPLETED)
                    if messages is not None:
                        _drain(messages, on_message)
                    for f in sorted(finished, key=futures.get):
                        results[futures[f]] = f.result()
                        if on_result is not None:
                            on_result(futures[f], results[futures[f]])
                    if finished and done is not None:
                        done(len(results))
                    if cancel is not None:
                        cancel.check()
            except BaseException:
                if event is not None:
                    event.set()  # running jobs stop at their next check and close their files
                else:
                    _end_workers(pool)  # jobs without a context write nothing: end them rather than wait for them
                pool.shutdown(wait=True, cancel_futures=True)
                if messages is not None:
                    _drain(messages, on_message)
                raise
    finally:
        if manager is not None:
            manager.shutdown()
    return [results[k] for k in range(len(items))]
