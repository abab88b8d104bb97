"""Running a campaign's cells on Dask: one cell in a worker, the cluster, resume, cancellation.

Each cell is exactly ``harness run`` of its configuration (``run_cell``: ``harness.run.run_experiment``
into ``DIR/cells/<cell-id>/`` with ``workers = 1``). By default an embedded
``distributed.LocalCluster(n_workers=N, threads_per_worker=1, processes=True)`` (processes, not
threads: MuJoCo's callbacks are process-global), started and shut down here; with a scheduler
address, an existing cluster. A cell that raises is recorded ``failed`` with its error; the cell of
a killed worker is rescheduled by Dask (``ALLOWED_FAILURES``) and then recorded failed. A cancel
(the first SIGINT/SIGTERM) cancels the outstanding cells and kills the embedded cluster's workers
(their cells read ``interrupted`` and rerun next time); the summary of what is done is written.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from harness.campaign.aggregate import aggregate
from harness.campaign.spec import Campaign, CampaignError, Cell
from harness.campaign.state import (
    CANCELLED, CELLS, COMPLETE, FAILED, INTERRUPTED, LOGS, PENDING, RUNNING, SUMMARY_MD, CampaignState, CellOutcome,
    cell_is_done, cell_status, check_campaign_dir, reset_cell_dir)
from harness.cancel import CancelToken, call_interruptible
from harness.config import Config
from harness.io.rundir import RunDirError, RunLock
from harness.parallel import default_workers
from harness.progress import Reporter
from harness.run import run_experiment

#: Times a cell is rescheduled after its worker died before it counts as failed (Dask's
#: ``distributed.scheduler.allowed-failures``).
ALLOWED_FAILURES = 2
#: How often the client looks at its cancellation token while cells run, s.
POLL_S = 0.5
#: Schemes of a Dask scheduler address this command connects to.
SCHEDULER_SCHEMES = ("tcp", "tls")
#: How long the scheduler's port may take to accept a connection before the campaign is refused, s.
SCHEDULER_PROBE_S = 3.0


def run_cell(cell_id: str, cfg: Config, cell_dir: str, log_path: str) -> CellOutcome:
    """Run one cell: ``harness.run.run_experiment(cfg, out=cell_dir)`` (module level, for Dask).

    An earlier attempt in ``cell_dir`` (failed, or interrupted) is cleared first by
    ``reset_cell_dir``: only the files its manifest and journal prove are deleted, by name;
    anything else there makes the cell fail with one line naming it (and stays). An exception
    is caught and reported (the manifest says ``failed`` too); it never stops the campaign.

    Parameters
    ----------
    cell_id : the cell's name. cfg : its configuration.
    cell_dir : its run directory. log_path : where its progress lines go (appended).
    """
    t0 = time.perf_counter()
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "a", buffering=1) as log:
        log.write(f"--- cell {cell_id}: pid {os.getpid()} on {socket.gethostname()}, {time.ctime()}\n")

        def write(line: str) -> None:
            log.write(line + "\n")

        try:
            d = Path(cell_dir)
            reset_cell_dir(d)
            run_experiment(cfg, out=d, progress=Reporter(write))
            status, error = COMPLETE, None
        except Exception as exc:  # noqa: BLE001 (a cell's failure is data: recorded, never fatal)
            status, error = FAILED, f"{type(exc).__name__}: {exc}"
            log.write(traceback.format_exc())
    return CellOutcome(cell_id=cell_id, status=status, error=error, wall_s=time.perf_counter() - t0,
                       pid=os.getpid(), host=socket.gethostname())



@dataclass(frozen=True)
class CampaignRun:
    """What ``run_campaign`` did: the directory, cells run now, cells skipped as complete, final counts."""

    root: Path
    ran: tuple[str, ...]
    skipped: tuple[str, ...]
    counts: dict
    cancelled: bool
    wall_s: float


def _client(workers: int | None, scheduler: str | None):
    """(client, cluster or None): an embedded LocalCluster of single-threaded processes, or a connection."""
    import dask  # lazy: start-up time (distributed takes ~1 s to import; only a running campaign needs it)
    from distributed import Client, LocalCluster  # lazy: as above

    dask.config.set({"distributed.scheduler.allowed-failures": ALLOWED_FAILURES})
    if scheduler is not None:
        try:
            return Client(scheduler, timeout="20s"), None
        except OSError as exc:
            raise CampaignError(f"--scheduler {scheduler!r}: cannot connect ({exc})") from None
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                           host="127.0.0.1")
    return Client(cluster), cluster


def _stop_workers(cluster) -> None:
    """SIGKILL the embedded cluster's worker processes (this process's children) so that closing it is immediate.

    A graceful close waits for the running cells, which may take minutes; a killed cell leaves
    whole files (atomic writes) and a manifest that reads ``interrupted``, and reruns on resume.
    """
    for w in list(getattr(cluster, "workers", {}).values()):
        pid = getattr(getattr(getattr(w, "process", None), "process", None), "pid", None)
        if isinstance(pid, int) and pid > 0:
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)  # a worker process the embedded cluster spawned, by its id


def run_campaign(camp: Campaign, out: Path, *, workers: int | None = None, scheduler: str | None = None,
                 cancel: CancelToken | None = None, progress: Reporter | None = None,
                 on_outcome: Callable[[CellOutcome], None] | None = None) -> CampaignRun:
    """Run the cells of ``camp`` that are not complete into ``out``, then aggregate everything done.

    Parameters
    ----------
    camp : the parsed campaign.
    out : the campaign directory (created; locked while the campaign runs).
    workers : worker processes of the embedded cluster (default one per core); ignored with ``scheduler``.
    scheduler : address of an existing Dask scheduler, e.g. ``tcp://127.0.0.1:8786``.
    cancel : checked every ``POLL_S``; once requested, the outstanding cells are cancelled.
    progress : where progress goes (default stdout).
    on_outcome : called after each finished cell (tests use it to cancel mid-campaign).

    Returns
    -------
    ``CampaignRun``.
    """
    progress = progress or Reporter()
    t0 = time.perf_counter()
    check_campaign_dir(out)
    out.mkdir(parents=True, exist_ok=True)
    lock = RunLock(out)
    try:
        lock.acquire()
    except RunDirError:
        raise CampaignError(f"campaign directory {str(out)!r} is being run by another harness process") from None
    try:
        state = CampaignState(out, camp)
        todo = [c for c in camp.cells if not cell_is_done(out / CELLS / c.cell_id, c.config)]
        skipped = tuple(c.cell_id for c in camp.cells if c not in todo)
        for c in camp.cells:
            if c not in todo:
                state.cells[c.cell_id]["status"] = COMPLETE
        state.write()
        progress.line(f"campaign {camp.source}: {len(camp.cells)} cells, {len(skipped)} complete already, "
                      f"{len(todo)} to run -> {out}")
        ran: list[str] = []
        cancelled = False
        if todo:
            cancelled = _run_cells(todo, out, state, ran, workers=workers or default_workers(), scheduler=scheduler,
                                   cancel=cancel, progress=progress, on_outcome=on_outcome)
        aggregate(out, camp, progress=progress)
        counts = state.counts()
        wall = time.perf_counter() - t0
        progress.line(f"campaign {'cancelled' if cancelled else 'done'} in {wall:.0f} s: "
                      + ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
                      + f"; {out / SUMMARY_MD}")
        return CampaignRun(root=out, ran=tuple(ran), skipped=skipped, counts=counts, cancelled=cancelled, wall_s=wall)
    finally:
        lock.release()


def _run_cells(todo: list[Cell], out: Path, state: CampaignState, ran: list[str], *, workers: int,
               scheduler: str | None, cancel: CancelToken | None, progress: Reporter,
               on_outcome: Callable[[CellOutcome], None] | None) -> bool:
    """Submit ``todo`` and collect the outcomes; return whether the campaign was cancelled."""
    # start-up takes seconds (spawning workers): on a thread, so a signal is honoured at once; an abandoned
    # embedded cluster's worker processes are daemonic children and end with this process
    progress.line(f"dask: connecting to {scheduler}" if scheduler else f"dask: starting an embedded LocalCluster "
                  f"of {workers} worker(s)")
    client, cluster = call_interruptible(_client, workers, scheduler, cancel=cancel)
    try:
        n_workers = len(client.scheduler_info(n_workers=-1).get("workers", {}))
        progress.line(f"dask: {'scheduler ' + scheduler if scheduler else 'embedded LocalCluster'} with "
                      f"{n_workers} worker(s)")
        futures = {}
        token = f"{os.getpid()}-{time.time_ns()}"  # a new key per invocation: an old run's task is never reused
        for c in todo:
            f = client.submit(run_cell, c.cell_id, c.config, str(out / CELLS / c.cell_id),
                              str(out / LOGS / f"{c.cell_id}.log"), key=f"cell-{c.cell_id}-{token}",
                              pure=False)
            futures[f] = c.cell_id
        cancelled = _collect(client, futures, out, state, ran, cancel=cancel, progress=progress,
                             on_outcome=on_outcome)
    finally:
        if cluster is not None and cancel is not None and cancel.requested:
            _stop_workers(cluster)
        client.close()
        if cluster is not None:
            cluster.close()
    if cancelled:  # the embedded cluster's workers are gone: their cells read "interrupted" now
        for cid, c in state.cells.items():
            if c["status"] in (RUNNING, CANCELLED):
                st = cell_status(out / CELLS / cid)
                c["status"] = st if st != RUNNING else INTERRUPTED
        state.write()
    return cancelled


def _collect(client, futures: dict, out: Path, state: CampaignState, ran: list[str], *, cancel: CancelToken | None,
             progress: Reporter, on_outcome: Callable[[CellOutcome], None] | None) -> bool:
    """Wait for the cells' futures, record each outcome; on a cancel, cancel the rest. Return whether cancelled."""
    from distributed import CancelledError  # lazy: start-up time, as in _client

    pending = set(futures)
    t0 = time.perf_counter()
    n_done = 0
    cancelled = False
    with progress.counter("campaign cells", len(futures), unit="cells") as update:
        while pending:
            done = {f for f in pending if f.done()}
            pending -= done
            if not done:
                time.sleep(POLL_S)
            for f in done:
                cid = futures[f]
                try:
                    o = f.result()
                    state.record(o)
                except CancelledError:
                    state.mark(cid, cell_status(out / CELLS / cid) if cancelled else CANCELLED)
                    continue
                except Exception as exc:  # noqa: BLE001 (KilledWorker after ALLOWED_FAILURES, ...)
                    o = CellOutcome(cell_id=cid, status=FAILED, error=f"{type(exc).__name__}: {exc}",
                                    wall_s=float("nan"), pid=-1, host="")
                    state.mark(cid, FAILED, o.error)
                ran.append(cid)
                n_done += 1
                update(n_done)
                rate_h = 3600.0 * n_done / (time.perf_counter() - t0)
                eta = (len(futures) - n_done) / rate_h * 3600.0
                progress.line(f"[{n_done}/{len(futures)}] {cid}: {state.cells[cid]['status']}"
                              + (f" ({o.error})" if o.error else f" in {o.wall_s:.0f} s")
                              + f"; {rate_h:.1f} cells/h, ETA {eta / 60:.1f} min")
                if on_outcome is not None:
                    on_outcome(o)
            if cancel is not None and cancel.requested and pending:
                cancelled = True
                progress.line(f"cancelling {len(pending)} outstanding cell(s)")
                client.cancel(list(pending))
                for f in pending:
                    cid = futures[f]
                    st = cell_status(out / CELLS / cid)
                    state.mark(cid, st if st not in (PENDING, RUNNING) else CANCELLED)
                pending = set()
        if cancel is not None and cancel.requested:
            cancelled = True
    return cancelled


def parse_scheduler(address: str) -> tuple[str, int]:
    """(host, port) of ``[tcp|tls]://HOST:PORT``; ``CampaignError`` naming what is wrong.

    Parameters
    ----------
    address : the ``--scheduler`` value.
    """
    scheme, sep, rest = address.partition("://")
    if not sep:
        scheme, rest = "tcp", address
    host, colon, port_s = rest.rpartition(":")
    host = host.strip("[]")
    if scheme not in SCHEDULER_SCHEMES or not colon or not host or "/" in rest:
        raise CampaignError(f"--scheduler {address!r}: write tcp://HOST:PORT (or tls://), e.g. tcp://127.0.0.1:8786")
    if not port_s.isdigit() or not 1 <= int(port_s) <= 65535:
        raise CampaignError(f"--scheduler {address!r}: port {port_s!r} must be an integer in 1 .. 65535")
    return host, int(port_s)


def check_scheduler(address: str, *, cancel: CancelToken | None = None) -> None:
    """Refuse a scheduler address that is malformed (at once) or does not accept a connection
    within ``SCHEDULER_PROBE_S`` (before anything is written).

    Parameters
    ----------
    address : the ``--scheduler`` value.
    cancel : a signal ends the wait at once.
    """
    host, port = parse_scheduler(address)

    def probe() -> str | None:
        try:
            with socket.create_connection((host, port), timeout=SCHEDULER_PROBE_S):
                return None
        except OSError as exc:
            return exc.strerror or type(exc).__name__

    why = call_interruptible(probe, cancel=cancel)
    if why is not None:
        raise CampaignError(f"--scheduler {address!r}: cannot connect within {SCHEDULER_PROBE_S:g} s ({why}); "
                            "start the scheduler first (dask scheduler --host HOST --port PORT)")


