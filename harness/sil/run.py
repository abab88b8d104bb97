"""``harness export-controller`` and ``harness sil``: a case of a run, its controller outside the harness.

``sil_from_run`` runs one closed-loop case of an identified run exactly as ``harness simulate``
does (same plan, noise streams, initial state, twin, statistics and MCAP), except that u comes
from an external process over the SIL protocol (``harness.sil.protocol``). Its outputs go to
``<run>/sil/<time>/``: ``config.toml``, ``closed_loop/<case>.mcap`` (with the ``/sil/timing``
signal: per tick the plant's send and receive monotonic times, the client's compute time and the
misses), ``closed_loop/covariance.csv`` and ``results/closed_loop.npz`` (rows as for an in-process
run), ``sil.json`` (mode, delay, client, latency percentiles, misses, real-time factor),
``closed_loop/sil.csv`` (the rows with those on each), ``report.md``
(those and the rows), ``closed_loop/latency.png`` (histogram) and the manifest. A client fault ends the loop: the MCAP keeps every whole block, the manifest says
``failed`` with the reason, and ``ControllerFault`` propagates (the CLI prints one line).
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import fcntl
import io
import json
import os
import shlex
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from harness.cancel import CancelToken
from harness.config import STAGES, Config, ConfigError, load_config, parse_case, rng_for, to_toml, validate
from harness.io import artifacts, stage_recordings, view
from harness.io.mcap_schema import MESSAGES_PREFIX
from harness.io.mcap_writer import McapRecorder
from harness.io import ownership
from harness.io.rundir import CONFIG, RunDir, RunLock, write_manifest, write_text
from harness.jsonable import to_json
from harness.progress import Reporter
from harness.report import charts
from harness.report.sil import sil_markdown
from harness.run import SIMULATE_NEEDS, load_identified, new_stamped_dir, reading_run
from harness.sil import export, merge, protocol as pb, server
from harness.sim.closed_loop import LoopBlock
from harness.stages.closed_loop import (INITIAL_STATE_STREAM, LONG_TWIN_STREAM, CasePlan, CaseResult, ClosedLoopResult,
                                       plan_case, run_case)
from harness.stages.closed_loop_summary import CaseSummary
from harness.stages.identify import IdentifyResult
from harness.stages.plant import PlantResult
from moms import lqg

#: Where SIL runs go inside the source run.
SIL_DIR = ownership.SIL_RUNS
SIL_JSON = "sil.json"
#: The case's covariance rows with the session's mode, delay, misses and latency percentiles on each.
SIL_CSV = "closed_loop/sil.csv"
SIL_COLUMNS = ("case", "mode", "delay_ticks", "client", "quantity", "analytic_continuous", "analytic_sampled",
               "simulated", "estimate", "estimate_se", "within_3se", "within_3se_difference", "ticks", "misses",
               "round_trip_p50_us", "round_trip_p99_us", "round_trip_max_us", "compute_p50_us", "compute_p99_us",
               "realtime_factor")
REPORT = "report.md"
LATENCY_PNG = "closed_loop/latency.png"
#: Per-tick timing signals in the case's MCAP (and the Rerun view's latency panel): the interval since
#: the previous tick's Sensor was sent (the jitter of the pacing in real time; the time a tick takes in
#: lockstep), the round trip and the client's compute time, s (NaN: no answer by the end of the block);
#: and the misses (0 / 1).
TOPIC_TIMING = "/sil/timing"
TIMING_COLUMNS = ("tick_interval_s", "round_trip_s", "compute_s")
TOPIC_MISSED = "/sil/missed"
#: The wire messages, as sent and received (the protocol's own protobuf schemas): log time = the
#: simulated time of the tick they belong to, publish time = the plant's monotonic send / receive time.
TOPIC_SENSOR = MESSAGES_PREFIX + "sil/sensor"
TOPIC_ACTUATOR = MESSAGES_PREFIX + "sil/actuator"
#: Environment variable giving a ``--controller-cmd`` child the server's address (``unix:PATH`` or
#: ``tcp:HOST:PORT``); ``{address}`` in the command is replaced by it too.
ADDRESS_ENV = "MOMS_SIL_ADDRESS"
#: Seconds a child gets to exit after the Goodbye, then SIGTERM, then as long again before SIGKILL.
CHILD_EXIT_S = 5.0
#: The same after a fault or an interrupt (the child may be the one that hangs).
FAULT_EXIT_S = 0.5


@dataclass(frozen=True, eq=False)
class SilSummary:
    """The SIL session of a run (``sil.json``, the manifest's ``summary.sil``), filled as the session goes.

    Attributes
    ----------
    mode : ``"realtime"`` or ``"lockstep"``.
    delay_ticks : the computational delay, ticks.
    case : the closed-loop case's name.
    client : the controller's name from its handshake; ``None`` before it connected.
    client_exit_status : the started controller process's exit status; ``None`` if none was started
        (or it has not ended yet).
    timing : the session's latency statistics; ``None`` before the session ran.
    """

    mode: str
    delay_ticks: int
    case: str
    client: str | None = None
    client_exit_status: int | None = None
    timing: server.TimingSummary | None = None


@dataclass(frozen=True)
class SilRequest:
    """What ``harness sil`` was asked for.

    Attributes
    ----------
    case : ``METHOD:N_C[:FEEDBACK]``.
    address : where to listen (None: a Unix socket in a new temporary directory).
    settings : lockstep / real time, delay, deadline, miss policy, per-tick timeout.
    controller_cmd : command starting the client as a child process ("" : none; connect yourself).
    connect_timeout_s : seconds to wait for the client to connect and say Hello.
    """

    case: str
    address: server.Address | None
    settings: server.SessionSettings
    controller_cmd: str = ""
    connect_timeout_s: float = server.DEFAULT_CONNECT_TIMEOUT_S


#: Feedback set of a ``--case METHOD:N_C`` without one.
DEFAULT_FEEDBACK = "collocated"
#: Longest Unix socket path, bytes (sockaddr_un.sun_path on Linux, less its terminating NUL).
MAX_SOCKET_PATH_B = 107


def check_request(request: SilRequest) -> None:
    """Refuse what cannot work before anything is created: a socket path in use, missing or too long,
    a controller command that does not parse or whose program is not found.

    Parameters
    ----------
    request : the request to check.
    """
    a = request.address
    if a is not None and a.kind == "unix":
        path = Path(a.path)
        if os.path.lexists(path):
            raise ConfigError(f"--socket {a.path!r} exists; give a path that does not (the server creates the socket "
                              "and removes it at the end)")
        if not path.parent.is_dir():
            raise ConfigError(f"--socket {a.path!r}: directory {str(path.parent)!r} does not exist")
        if len(os.fsencode(a.path)) > MAX_SOCKET_PATH_B:
            raise ConfigError(f"--socket {a.path!r} is {len(os.fsencode(a.path))} bytes long; a Unix socket path "
                              f"must be at most {MAX_SOCKET_PATH_B}")
    if request.controller_cmd:
        try:
            argv = shlex.split(request.controller_cmd)
        except ValueError as exc:
            raise ConfigError(f"--controller-cmd {request.controller_cmd!r}: {exc}") from None
        if not argv:
            raise ConfigError("--controller-cmd is empty; give the command that starts the controller")
        if shutil.which(argv[0]) is None:
            raise ConfigError(f"--controller-cmd: program {argv[0]!r} not found (not on PATH, or not executable)")


def load_source(source: Path, cfg: Config) -> tuple[PlantResult, IdentifyResult]:
    """Plant and identify result of a finished run, checked as ``harness simulate`` checks them.

    Parameters
    ----------
    source : the run directory.
    cfg : its configuration with the overrides applied (validated).
    """
    for need in SIMULATE_NEEDS:
        if not (source / need).is_file():
            raise ConfigError(f"--run {str(source)!r}: no {need} there; give a run directory that finished the "
                              "'identify' stage (harness run)")
    with reading_run(source):
        return load_identified(source, cfg)


def case_config(source: Path, case: str, **closed_loop: object) -> Config:
    """The source run's configuration with one closed-loop case and the given overrides, validated.

    Parameters
    ----------
    source : the run directory (its config.toml).
    case : ``METHOD:N_C[:FEEDBACK]`` (feedback ``DEFAULT_FEEDBACK`` if left out).
    closed_loop : ``ClosedLoopConfig`` fields to override (None values are ignored).
    """
    if case.count(":") == 1:
        case = f"{case}:{DEFAULT_FEEDBACK}"
    if not (source / CONFIG).is_file():
        raise ConfigError(f"--run {str(source)!r}: no {CONFIG} there; give a run directory (harness run)")
    cfg = load_config(source / CONFIG)
    over = {k: v for k, v in closed_loop.items() if v is not None}
    cfg = dataclasses.replace(cfg, stages=STAGES, closed_loop=dataclasses.replace(cfg.closed_loop, cases=(case,),
                                                                                  **over))
    validate(cfg)
    return cfg


def plan_one(cfg: Config, p: PlantResult, ident) -> CasePlan:
    """The plan of the configuration's one case, as the closed-loop stage makes it.

    Parameters
    ----------
    cfg : a configuration with one closed-loop case.
    p : the plant.
    ident : the identify result.
    """
    text = cfg.closed_loop.cases[0]
    truth_modal = lqg.to_modal_coordinates(p.truth.second_order.state_space())
    plan = plan_case(parse_case(text), ident.model, p, cfg.closed_loop, cfg.control, truth_modal=truth_modal)
    if isinstance(plan, CaseResult):
        why = plan.failure or f"spectral radius {plan.spectral_radius:.6f}"
        raise ConfigError(f"--case {text!r}: the controller cannot run ({plan.status}: {why}); choose another case "
                          "or rho")
    return plan


def export_from_run(source: Path, cfg: Config, out: Path) -> Path:
    """``harness export-controller``: write the case's controller document to ``out`` (never replaced).

    Parameters
    ----------
    source : the identified run.
    cfg : from ``case_config``.
    out : the JSON file to create.
    """
    if out.exists():
        raise ConfigError(f"--out {str(out)!r} exists; the export never overwrites a file")
    if not out.parent.is_dir():
        raise ConfigError(f"--out {str(out)!r}: directory {str(out.parent)!r} does not exist")
    p, ident = load_source(source, cfg)
    plan = plan_one(cfg, p, ident)
    doc = export.controller_document(plan, p, seed=cfg.seed, delay_aware=cfg.closed_loop.delay_aware_design)
    write_text(out, export.dumps(doc))
    return out


def sil_csv(info: SilSummary, res: CaseResult) -> str:
    """``closed_loop/sil.csv``: each covariance row of the case with the session's mode, delay and timing.

    Parameters
    ----------
    info : the session (mode, delay_ticks, client, timing; ``sil.json``).
    res : the case's result.
    """
    timing = {f.name for f in dataclasses.fields(info.timing)}
    fixed = {"case": res.name, "mode": info.mode, "delay_ticks": info.delay_ticks, "client": info.client or "",
             **{k: getattr(info.timing, k) for k in SIL_COLUMNS if k in timing}}
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(SIL_COLUMNS)
    for r in res.rows:
        w.writerow([fixed[c] if c in fixed else getattr(r, c) for c in SIL_COLUMNS])
    return out.getvalue()


def _write_outputs(run: RunDir, sil: SilSummary, res: CaseResult) -> tuple[CaseSummary, ...]:
    """A finished SIL run's summaries, closed-loop result, ``sil.json``, ``report.md`` and ``sil.csv``.

    Parameters
    ----------
    run : the SIL run's directory.
    sil : the finished session.
    res : the case's result.

    Returns
    -------
    The case's summary (for the manifest).
    """
    cases = ClosedLoopResult(cases=(res,)).summary()
    artifacts.save_summary(run, artifacts.RunSummary(closed_loop=cases))
    artifacts.write_closed_loop(run, ClosedLoopResult(cases=(res,)))
    write_text(run.path(SIL_JSON), json.dumps(to_json(sil), indent=2) + "\n")
    write_text(run.path(REPORT), sil_markdown(sil, res))
    write_text(run.path(SIL_CSV), sil_csv(sil, res))
    return cases


@dataclass(frozen=True)
class TimingHook:
    """Block hook of the case's recording: the ticks' send / round-trip / compute / miss record."""

    session: server.SilSession
    period_s: float

    def __call__(self, rec: McapRecorder, rv: view.RunView, b: LoopBlock) -> None:
        log = self.session.log
        k = np.rint(b.t_s / self.period_s).astype(np.int64)
        ok = log.recv_ns[k] > 0
        previous = log.send_ns[np.maximum(k - 1, 0)]
        interval = np.where(k > 0, (log.send_ns[k] - previous) * 1e-9, np.nan)
        values = np.column_stack([interval, np.where(ok, (log.recv_ns[k] - log.send_ns[k]) * 1e-9, np.nan),
                                  np.where(ok, log.compute_ns[k] * 1e-9, np.nan)])
        missed = log.missed[k].astype(float)[:, None]
        for topic, data, names, unit in ((TOPIC_TIMING, values, list(TIMING_COLUMNS), "s"),
                                         (TOPIC_MISSED, missed, ["missed"], "1")):
            rec.add_signal_block(topic, b.t_s, data, names=names, units=unit)
            rv.log_signal(topic, b.t_s, data, names=names, units=unit)
        for topic, cls, queue in ((TOPIC_SENSOR, pb.Sensor, log.sent), (TOPIC_ACTUATOR, pb.Actuator, log.received)):
            ticks, wall, data = zip(*queue) if queue else ((), (), ())
            rec.add_messages(topic, cls, [round(k * self.period_s * 1e9) for k in ticks], wall, data)
            queue.clear()


class _Child:
    """The ``--controller-cmd`` process: started after the socket listens, ended with the run."""

    def __init__(self, cmd: str, address: server.Address) -> None:
        argv = shlex.split(cmd.replace("{address}", str(address)))
        if not argv:
            raise ConfigError("--controller-cmd is empty; give the command that starts the controller")
        try:
            self.proc = subprocess.Popen(argv, env={**os.environ, ADDRESS_ENV: str(address)}, stdin=subprocess.DEVNULL)
        except OSError as exc:
            raise ConfigError(f"--controller-cmd {cmd!r}: cannot start {argv[0]!r} ({exc.strerror})") from None

    def exited(self) -> str | None:
        rc = self.proc.poll()
        return None if rc is None else f"process exited with status {rc}"

    def end(self, *, grace_s: float = CHILD_EXIT_S) -> int | None:
        """Wait ``grace_s`` for it to exit; then SIGTERM, then SIGKILL, this child only. Its exit status."""
        try:
            return self.proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            self.proc.terminate()
        try:
            return self.proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


@contextmanager
def _listening(address: server.Address | None) -> Iterator[server.Listener]:
    """A listener on ``address``, or on a Unix socket in a new temporary directory (removed after)."""
    tmp = None
    if address is None:
        tmp = tempfile.mkdtemp(prefix="moms-sil-")
        address = server.Address(kind="unix", path=os.path.join(tmp, "sil.sock"))
    try:
        listener = server.Listener(address)
    except OSError as exc:
        if tmp is not None:
            os.rmdir(tmp)  # safe: the empty temporary directory mkdtemp made above for this socket
        why = str(exc) if isinstance(exc, FileExistsError) else f"cannot listen on {address}: {exc.strerror}"
        raise ConfigError(why) from None
    try:
        yield listener
    finally:
        listener.close()
        if tmp is not None:
            os.rmdir(tmp)  # safe: the empty temporary directory mkdtemp made for this socket


def sil_from_run(source: Path, cfg: Config, request: SilRequest, *, progress: Reporter | None = None,
                 cancel: CancelToken | None = None) -> Path:
    """Run the case of ``cfg`` with an external controller (module docstring); the output directory.

    Parameters
    ----------
    source : the identified run.
    cfg : from ``case_config`` (its ``closed_loop.delay_ticks`` is the session's).
    request : address, mode, child command.
    progress : progress lines (default stdout).
    cancel : the Ctrl-C token.

    Raises
    ------
    harness.sil.protocol.ControllerFault : what the client did wrong (after every file is finished).
    """
    progress = progress or Reporter()
    check_request(request)
    p, ident = load_source(source, cfg)
    plan = plan_one(cfg, p, ident)
    # a socket that cannot be bound is refused before the output exists; the source run is held (shared) meanwhile
    with reading_run(source), _listening(request.address) as listener:
        out = new_stamped_dir(source / SIL_DIR)
        run = RunDir(out, created=True)
        lock = RunLock(out)
        lock.acquire()
        try:
            _sil(run, cfg, p, plan, request, listener, progress=progress, cancel=cancel)
        finally:
            lock.release()
        merge_source(source, p, ident, progress=progress)
    return out


def merge_source(source: Path, p: PlantResult, ident: IdentifyResult, *, progress: Reporter) -> None:
    """The source run's covariance.csv, report.md and delay figure with every complete SIL run
    (``harness.sil.merge``).

    Parameters
    ----------
    source : the identified run.
    p : its plant.
    ident : its identify result.
    progress : where a file left alone is reported.
    """
    cfg = load_config(source / CONFIG)
    # two SIL runs of one source merge one after the other: write_text's temporary name is per target file
    lock = os.open(source / SIL_DIR, os.O_RDONLY)
    try:
        fcntl.flock(lock, fcntl.LOCK_EX)
        merged = merge.merge_into_source(source, cfg, sil_dir=SIL_DIR, sil_json=SIL_JSON,
                                         analytic=delay_analysis(source, cfg, p, ident))
    finally:
        os.close(lock)  # releases the lock
    if not merged:
        progress.line(f"SIL: {source / artifacts.COVARIANCE_CSV} has columns of neither known form: left alone "
                      "(the SIL rows are in this run's closed_loop/sil.csv)")


def delay_analysis(source: Path, cfg: Config, p: PlantResult, ident: IdentifyResult) -> Callable[[str, int], float]:
    """(case, delay ticks) -> the sampled-data sigma_y, (m/s)^2, of the case planned as ``harness sil`` plans it
    (NaN if it cannot run; the delay-aware design at 1 tick if the source's configuration asks for it).

    Parameters
    ----------
    source : the identified run.
    cfg : its configuration.
    p : its plant.
    ident : its identify result.
    """
    def analytic(case: str, ticks: int) -> float:
        try:
            aware = cfg.closed_loop.delay_aware_design and ticks == 1
            return plan_one(case_config(source, case, delay_ticks=ticks, delay_aware_design=aware), p,
                            ident).sampled.sigma_y
        except ConfigError:
            return float("nan")  # the case cannot run at that delay: no point

    return analytic


def _welcome(plan: CasePlan, p: PlantResult, settings: server.SessionSettings, x0: np.ndarray):
    k = plan.design.controller
    return pb.Welcome(protocol_version=pb.PROTOCOL_VERSION, n_z=k.b.shape[1], n_u=k.c.shape[0],
                      period_s=plan.period_s, sensor_names=[p.truss.sensor_names[i] for i in plan.feedback_rows],
                      actuator_names=list(p.truss.actuator_names), case=export.case_text(plan),
                      delay_ticks=plan.delay_ticks, realtime=settings.realtime, controller_x0=x0,
                      n_ticks=plan.n_ticks + plan.burn_ticks, deadline_s=settings.deadline_s)


@dataclass
class _Outcome:
    """What the session left for the files: its summary (``sil.json``), the case's summaries, timings, the
    client's process, the session and its connection."""

    sil: SilSummary
    timings: dict[str, float]
    cases: tuple[CaseSummary, ...] | None = None
    child: _Child | None = None
    session: server.SilSession | None = None
    conn: object = None


def _sil(run: RunDir, cfg: Config, p: PlantResult, plan: CasePlan, request: SilRequest, listener: server.Listener,
         *, progress: Reporter, cancel: CancelToken | None) -> None:
    write_text(run.path(CONFIG), to_toml(cfg))
    mode = "realtime" if request.settings.realtime else "lockstep"
    o = _Outcome(sil=SilSummary(mode=mode, delay_ticks=plan.delay_ticks, case=plan.case.name), timings={})

    def manifest(status: str, error: str | None = None) -> None:
        summary = {"sil": to_json(o.sil)} | ({} if o.cases is None else {"closed_loop": to_json(o.cases)})
        write_manifest(run, status=status, seed=cfg.seed, stages=("closed_loop",),
                       done=("closed_loop",) if status == "complete" else (), timings_s=o.timings,
                       summary=summary, error=error)

    manifest("running")
    t_start = time.perf_counter()
    try:
        res, timing = _session(run, cfg, p, plan, request, listener, o, progress=progress, cancel=cancel)
    except BaseException as exc:
        interrupted = isinstance(exc, KeyboardInterrupt) or (cancel is not None and cancel.requested)
        reason = "interrupted" if interrupted else str(exc)
        _end_after_fault(o, plan, reason)
        o.timings["closed_loop"] = time.perf_counter() - t_start
        if interrupted:
            manifest("incomplete", error="interrupted")
            if isinstance(exc, KeyboardInterrupt):
                raise
            raise KeyboardInterrupt("interrupted") from exc  # the client's EOF was the Ctrl-C reaching it too
        manifest("failed", error=f"{type(exc).__name__}: {reason}")
        raise
    if o.child is not None:
        o.sil = dataclasses.replace(o.sil, client_exit_status=o.child.end())
    o.timings["closed_loop"] = time.perf_counter() - t_start
    o.sil = dataclasses.replace(o.sil, timing=timing)
    o.cases = _write_outputs(run, o.sil, res)
    _plot_latency(run, plan, request.settings, o, timing)
    t = timing
    progress.line(f"SIL {mode}: {t.ticks} ticks, round trip p50 / p99 / max {t.round_trip_p50_us:.1f} / "
                  f"{t.round_trip_p99_us:.1f} / {t.round_trip_max_us:.1f} us, client compute p50 "
                  f"{t.compute_p50_us:.1f} us, misses {t.misses}, real-time factor {t.realtime_factor:.3g}")
    manifest("complete")


def _session(run: RunDir, cfg: Config, p: PlantResult, plan: CasePlan, request: SilRequest,
             listener: server.Listener, o: _Outcome, *, progress: Reporter, cancel: CancelToken | None
             ) -> tuple[CaseResult, server.TimingSummary]:
    """Connect the client, hand it the Welcome, run the case with it, say goodbye; ``o`` is filled as it goes."""
    settings, mode = request.settings, o.sil.mode
    stream = f"closed-loop/{plan.case.name}"
    rng, initial_rng = rng_for(cfg, stream), rng_for(cfg, f"{stream}/{INITIAL_STATE_STREAM}")
    # the initial state as the closed-loop stage draws it; the client gets the exported controller's part
    n_x = plan.design.controller.n_states
    # a copy of the stream: run_case then draws the same bits from the original
    xi0 = plan.physical_state(plan.initial_state(copy.deepcopy(initial_rng)))[2]
    progress.line(f"SIL {mode}, delay {plan.delay_ticks} tick(s): case {plan.case.name}, listening on "
                  f"{listener.address}")
    if request.controller_cmd:
        o.child = _Child(request.controller_cmd, listener.address)
    o.conn = conn = listener.accept(timeout_s=request.connect_timeout_s,
                                    alive=o.child.exited if o.child else (lambda: None), cancel=cancel)
    reader = server.FrameReader(conn, cancel=cancel)
    name = server.handshake(conn, reader, _welcome(plan, p, settings, xi0[:n_x]), timeout_s=request.connect_timeout_s)
    o.sil = dataclasses.replace(o.sil, client=name)
    progress.line(f"controller {name!r} connected")
    o.session = session = server.SilSession(conn, reader, settings, n_u=p.truss.B_force.shape[1],
                                            n_ticks=plan.n_ticks + plan.burn_ticks, period_s=plan.period_s,
                                            held0=xi0[n_x:] if plan.delay_ticks else np.zeros(0))
    sinks = stage_recordings.CaseSinks(run=run, truss=p.truss, seed=cfg.seed, rerun=cfg.closed_loop.rerun,
                                metadata={"sil": {"mode": mode, "delay_ticks": str(plan.delay_ticks), "client": name,
                                                  "protocol_version": str(pb.PROTOCOL_VERSION)}},
                                block_hook=TimingHook(session, plan.period_s),
                                extra_signal_topics=(TOPIC_TIMING, TOPIC_MISSED))
    with sinks(plan) as sink:
        res = run_case(plan, p, cfg.closed_loop, rng=rng, initial_rng=initial_rng, sink=sink, cancel=cancel,
                       progress=progress.indented(), external=session,
                       long_rng=rng_for(cfg, f"{stream}/{LONG_TWIN_STREAM}"))
    timing = server.summarize(session, period_s=plan.period_s)
    server.goodbye(conn, reason="run complete", ticks=timing.ticks, ok=True)
    conn.close()
    o.conn = None
    return res, timing


def _end_after_fault(o: _Outcome, plan: CasePlan, reason: str) -> None:
    """Tell the client why (if still connected), end its process, keep the timing of what ran."""
    if o.conn is not None:
        server.goodbye(o.conn, reason=f"the plant server stopped: {reason}",
                       ticks=o.session.log.ticks if o.session else 0, ok=False)
        o.conn.close()
    if o.child is not None:
        o.sil = dataclasses.replace(o.sil, client_exit_status=o.child.end(grace_s=FAULT_EXIT_S))
    if o.session is not None:
        o.sil = dataclasses.replace(o.sil, timing=server.summarize(o.session, period_s=plan.period_s))


def _plot_latency(run: RunDir, plan: CasePlan, settings: server.SessionSettings, o: _Outcome,
                  timing: server.TimingSummary) -> None:
    """The latency histogram of a complete session (``LATENCY_PNG``)."""
    log, n = o.session.log, o.session.log.ticks
    ok = log.recv_ns[:n] > 0
    charts.plot_latency_histogram((log.recv_ns[:n][ok] - log.send_ns[:n][ok]) * 1e-3, log.compute_ns[:n][ok] * 1e-3,
                                  deadline_us=settings.deadline_s * 1e6 if settings.realtime else None,
                                  misses=timing.misses, title=f"{plan.case.name}: SIL {o.sil.mode}, delay "
                                  f"{plan.delay_ticks}", path=run.path(LATENCY_PNG))
