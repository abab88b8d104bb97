"""The runner: the configured stages in order, each result written, plotted and reported.

    plant -> impulse -> identify -> control -> closed_loop

Each stage is a function from typed results to a typed result (``harness.stages``);
after it, its artifacts (``harness.io.artifacts``), recordings (``harness.io.stage_recordings``)
and figures (``harness.report.stage_figures``) are written, then the manifest. ``report.md``
is written after ``control`` and again after ``closed_loop``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from harness.cancel import CancelToken, call_interruptible
from harness.config import Config, ConfigError, check_rom_order, parse_case, rng_for, to_toml
from harness.io import artifacts, stage_recordings
from harness.io.ownership import SIMULATIONS
from harness.jsonable import to_json
from harness.parallel import default_workers
from harness.progress import Reporter
from harness.io.rundir import (CONFIG, MANIFEST, PARTIAL, RunDir, RunDirError, RunLock, abandon, as_disk_full,
                               discard_replaced, new_run_dir, read_manifest, release_space, reserve_space,
                               write_manifest, write_text)
from harness.report import stage_figures
from harness.report.tables import write_tables_markdown
from harness.report.markdown import report_markdown
from harness.stages.closed_loop import ClosedLoopResult, closed_loop
from harness.stages.closed_loop_summary import ChecksSummary
from harness.stages.control import control
from harness.sim.faults import NO_FAULTS, LoopFaults
from harness.stages.identify import IdentifiedModel, IdentifyResult, identify, kbar_error_text, required_modes
from harness.stages.impulse import impulse
from harness.stages.plant import PlantResult, plant
from harness.stages.verdicts import FAMILY_ALPHA
from moms.methods import Method

REPORT = "report.md"
#: What ``harness simulate`` (and ``harness sil``) needs in the run it starts from.
SIMULATE_NEEDS = (CONFIG, "truth.npz", "model.xml", "results/identify.npz")
#: ``closed_loop.rerun`` modes with a live viewer: the closed-loop cases then run in this process, serially.
LIVE_VIEWERS = ("spawn", "serve")


@dataclass
class _Progress:
    """Stages done, their wall times and summaries, for the manifest (the runner's own bookkeeping)."""

    run: RunDir
    seed: int
    stages: tuple[str, ...]
    progress: Reporter
    cancel: CancelToken | None = None
    done: list[str] = field(default_factory=list)
    timings_s: dict[str, float] = field(default_factory=dict)
    summary: artifacts.RunSummary = field(default_factory=artifacts.RunSummary)

    def add(self, **summaries: object) -> None:
        """Set the summaries of stages just done (``RunSummary`` fields); the next manifest shows them."""
        self.summary = dataclasses.replace(self.summary, **summaries)

    def manifest(self, status: str, error: str | None = None) -> None:
        artifacts.save_summary(self.run, self.summary)  # before the manifest, which lists it
        write_manifest(self.run, status=status, seed=self.seed, stages=self.stages, done=self.done,
                       timings_s=self.timings_s, summary=to_json(self.summary), error=error)

    @contextlib.contextmanager
    def stage(self, name: str) -> Iterator[None]:
        if self.cancel is not None:  # a signal during a stage's last stretch stops before the next one
            self.cancel.check()
        self.progress.line(f"[{name}] ...")
        t0 = time.perf_counter()
        yield
        self.timings_s[name] = time.perf_counter() - t0
        self.done.append(name)
        self.progress.line(f"[{name}] done in {self.timings_s[name]:.1f} s")
        self.manifest("running")

    @contextlib.contextmanager
    def finalizing(self) -> Iterator[None]:
        """Status ``incomplete`` on an interrupt, ``failed`` on an exception (re-raised), else ``complete``.

        The run holds back ``RESERVE_BYTES`` while it runs and releases them just before its final
        manifest, so that a full disk still gets a manifest saying what failed.
        """
        reserve = reserve_space(self.run.root)
        self.manifest("running")
        try:
            yield
        except KeyboardInterrupt:
            release_space(reserve)
            self.manifest("incomplete", error="interrupted")
            self.progress.line(f"interrupted: {self.run.root} is incomplete; missing stages: "
                     f"{', '.join(s for s in self.stages if s not in self.done)}")
            raise
        except Exception as exc:
            release_space(reserve)
            full = as_disk_full(exc, _newest_partial(self.run.root))
            err = full or exc
            try:  # should the manifest not fit even so, it reads "interrupted" once this process ends
                self.manifest("failed", error=f"{type(err).__name__}: {err}")
            except (OSError, RunDirError):
                self.progress.line(f"could not update {self.run.root / MANIFEST} (the disk is full); "
                                   "it reads 'interrupted' once this process ends")
            if full is not None and full is not exc:
                raise full from exc
            raise
        release_space(reserve)
        self.timings_s["total"] = sum(self.timings_s.values())
        self.manifest("complete")


def _immediate(cancel: CancelToken | None) -> contextlib.AbstractContextManager:
    """``cancel.immediate()``, or nothing without a token."""
    return contextlib.nullcontext() if cancel is None else cancel.immediate()


def _newest_partial(root: Path) -> Path:
    """The most recently written temporary file under ``root`` (the file a full disk cut short), else ``root``."""
    partial = [p for p in root.rglob(f"*{PARTIAL}*") if p.is_file()]
    return max(partial, key=lambda p: p.stat().st_mtime_ns) if partial else root


def run_experiment(cfg: Config, *, out: Path | None = None, force: bool = False,
                   progress: Reporter | None = None, cancel: CancelToken | None = None) -> Path:
    """Run the configured stages into a new run directory and return its path.

    Parameters
    ----------
    cfg : a validated configuration; ``cfg.stages`` is a prefix of the stage order.
    out : run directory (default ``recordings/run-<time>-seed<seed>``).
    force : replace an existing run directory.
    progress : where progress goes (default: stdout, bars on a terminal).
    cancel : checked by the long loops; a cancellation leaves ``status: incomplete``.
    """
    progress = progress or Reporter()
    run, lock, replaced = new_run_dir(out, force=force, seed=cfg.seed)
    try:
        _run_stages(run, cfg, progress=progress, cancel=cancel)
    except BaseException:
        if run.created and read_manifest(run.root) is None:  # nothing recorded (e.g. a full disk): no orphan directory
            abandon(run.root)
        if replaced is not None:
            progress.line(f"the run that --force was to replace is kept at {replaced}")
        raise
    finally:
        lock.release()
    if left := discard_replaced(replaced):
        progress.line(f"the replaced run is kept at {replaced}: it holds what this harness cannot prove it wrote "
                      f"({', '.join(left[:3])}{', ...' if len(left) > 3 else ''})")
    return run.root


def _run_stages(run: RunDir, cfg: Config, *, progress: Reporter, cancel: CancelToken | None) -> None:
    """The stages of ``cfg`` into ``run`` (locked by the caller), manifest after each."""
    write_text(run.path(CONFIG), to_toml(cfg))
    prog = _Progress(run=run, seed=cfg.seed, stages=cfg.stages, progress=progress, cancel=cancel)
    inner = progress.indented()
    say = inner.line
    wanted = set(cfg.stages)
    with prog.finalizing():
        with prog.stage("plant"):
            p = plant(cfg)
            say(f"{p.truss.n_dof} DOF, {len(p.truss.bars)} bars; MuJoCo K vs hand assembly: rel. err "
                f"{p.k_rel_err_vs_hand:.1e}; f = {p.summary().f_min_hz:.2f} .. {p.summary().f_max_hz:.1f} Hz")
            artifacts.write_plant(run, p)
            with _immediate(cancel):  # figures are written atomically: a signal stops them at once
                stage_figures.plot_plant(run, p)
            prog.add(plant=p.summary())
        if "impulse" in wanted:
            with prog.stage("impulse"):
                # cfg.workers bounds the cores a run may use (a campaign cell runs with 1): the rollout threads too;
                # the data do not depend on the thread count
                imp = impulse(p, cfg.impulse, rng=rng_for(cfg, "impulse-noise"), seed=cfg.seed, cancel=cancel,
                              progress=inner, threads=cfg.workers or None)
                say(f"MuJoCo vs exact ZOH: max per-channel rms error {100 * imp.rel_rms_err.max():.3f} % of channel rms")
                artifacts.write_impulse(run, imp)
                with _immediate(cancel):  # figures are written atomically: a signal stops them at once
                    stage_figures.plot_impulse(run, imp)
                stage_recordings.record_impulse(run, imp, p.truss)
                prog.add(impulse=imp.summary())
        if "identify" in wanted:
            with prog.stage("identify"):
                need = required_modes(cfg.control, len(cfg.truss.actuators)) if "control" in wanted else 1
                # pure numpy for seconds inside single LAPACK calls: on a thread, so a signal is honoured at once
                ident = call_interruptible(identify, imp, p, cfg.identification, min_modes=need, cancel=cancel,
                                           progress=inner)
                s = ident.summary()
                say(f"order {s.order}: {s.n_modes_identified} modes (missed truth modes "
                    f"{list(s.missed_truth_modes)}), max |f err| {s.max_abs_freq_err_percent:.3f} %, Kbar err "
                    f"{kbar_error_text(s.Kbar_rel_err_percent)}, static completeness "
                    f"{s.static_completeness_percent_norm_difference:.4f} % / "
                    f"{s.static_completeness_percent_error_norm:.4f} %")
                artifacts.write_identify(run, ident, p, imp)
                with _immediate(cancel):  # figures are written atomically: a signal stops them at once
                    stage_figures.plot_identify(run, ident, p, imp)
                prog.add(identify=s)
        if "control" in wanted:
            with prog.stage("control"):
                ctl = control(ident.model, p, cfg.control, workers=cfg.workers or default_workers(), cancel=cancel,
                              progress=inner)
                artifacts.write_control(run, ctl)
                write_tables_markdown(run, ctl)
                with _immediate(cancel):  # figures are written atomically: a signal stops them at once
                    stage_figures.plot_control(run, ctl, p, cfg)
                write_text(run.path(REPORT), report_markdown(cfg, ident, ctl))
                prog.add(control=ctl.summary())
        if "closed_loop" in wanted:
            with prog.stage("closed_loop"):
                cl = run_closed_loop(run, cfg, ident.model, p, progress=inner, cancel=cancel)
                write_text(run.path(REPORT), report_markdown(cfg, ident, ctl, cl))
                prog.add(closed_loop=cl.summary(), checks=checks_summary(cl))


def run_closed_loop(run: RunDir, cfg: Config, model: IdentifiedModel, p: PlantResult, *,
                    progress: Reporter, cancel: CancelToken | None, faults: LoopFaults = NO_FAULTS) -> ClosedLoopResult:
    """The closed-loop stage with its recordings, covariance.csv after every case, then figures.

    The cases run on ``cfg.workers`` processes (0: one per core; each writes its own MCAP),
    except with a live Rerun viewer (``LIVE_VIEWERS``), which one process feeds, case by case.

    Parameters
    ----------
    run : where the recordings and tables go.
    cfg : the configuration (``closed_loop`` and ``control`` sections, seed).
    model : the identified model.
    p : the plant.
    progress : progress counters and lines.
    cancel : cancellation token.
    faults : injected faults (``harness.sim.faults``; the fault tests), none by default.
    """
    done = []

    def on_case(c):
        done.append(c)
        artifacts.write_covariance_csv(run, tuple(r for x in done for r in x.rows))

    # a live viewer is one stream for the run: its cases then run here, one after the other
    live = cfg.closed_loop.rerun in LIVE_VIEWERS
    cl = closed_loop(model, p, cfg.closed_loop, cfg.control, rngs=lambda s: rng_for(cfg, s), faults=faults,
                     sinks=stage_recordings.case_sinks(run, p.truss, seed=cfg.seed, rerun=cfg.closed_loop.rerun),
                     on_case=on_case, cancel=cancel, progress=progress,
                     workers=1 if live else cfg.workers or default_workers())
    artifacts.write_closed_loop(run, cl)
    with _immediate(cancel):
        stage_figures.plot_closed_loop(run, cl)
    return cl


def checks_summary(cl: ClosedLoopResult) -> ChecksSummary:
    """The run's validation verdict for the manifest: ``verdict`` and the failed ``"<case>:<row>:<check>"``.

    Parameters
    ----------
    cl : the closed-loop stage's result.
    """
    return ChecksSummary(verdict=cl.verdict, family_alpha=FAMILY_ALPHA,
                         failed=tuple(f"{c.name}:{x}" for c in cl.cases for x in c.failed_checks()))


def failed_checks(run_dir: Path) -> list[str] | None:
    """The failed checks recorded in a finished run's summaries (None: no closed-loop verdict there).

    Parameters
    ----------
    run_dir : a run (or simulations) directory of this harness (``harness.io.artifacts.load_summary``).
    """
    checks = artifacts.load_summary(run_dir).checks
    return None if checks is None else list(checks.failed)


def check_cases(cfg: Config, ident: IdentifyResult) -> None:
    """Refuse closed-loop cases the identified model cannot deliver (before any work starts).

    Parameters
    ----------
    cfg : the configuration whose ``closed_loop.cases`` are checked.
    ident : the identified model of the run.
    """
    n_max = 2 * ident.modes.n_modes
    n_u = ident.moms.n_retained
    for text in cfg.closed_loop.cases:
        c = parse_case(text)
        if c.method != Method.FULL.config_name and not (2 <= c.n_c <= n_max):
            raise ConfigError(f"closed-loop case {text!r}: N_C = {c.n_c} exceeds the identified model's order {n_max} "
                              f"({ident.modes.n_modes} modes); choose N_C <= {n_max}")
        if c.method == Method.MOMS.config_name:
            check_rom_order(f"closed-loop case {text!r}: MOMS", c.n_c, n_u=n_u, max_order=n_max,
                            order_name="the identified model's order")


def simulate_from_run(source: Path, cfg: Config, *, progress: Reporter | None = None,
                      cancel: CancelToken | None = None) -> Path:
    """Closed-loop cases of ``cfg`` against the identified model of an earlier run.

    Parameters
    ----------
    source : a run directory that finished ``identify``.
    cfg : its configuration with the closed-loop overrides applied (validated).
    progress : where progress goes (default: stdout, bars on a terminal).
    cancel : cancellation token.

    Returns
    -------
    The new directory ``<source>/simulations/<time>``.
    """
    with reading_run(source):
        p, ident = load_identified(source, cfg)
        out = new_stamped_dir(source / SIMULATIONS)
        run = RunDir(out, created=True)
        lock = RunLock(out)
        lock.acquire()
        try:
            simulate_cases(run, cfg, p, ident.model, progress=progress or Reporter(), cancel=cancel)
        finally:
            lock.release()
    return out


@contextlib.contextmanager
def reading_run(source: Path) -> Iterator[None]:
    """Hold a finished run of this harness with a shared lock, so that no ``--force`` replaces it meanwhile.

    Parameters
    ----------
    source : the run directory; refused (``RunDirError``) if it is not one or is still being written.
    """
    m = read_manifest(source)
    if m is None:
        raise RunDirError(f"--run {str(source)!r} is not a run directory of this harness (no manifest of it)")
    if m["status"] == "running":
        raise RunDirError(f"--run {str(source)!r} is still being written (PID {m.get('pid')}); wait for it")
    reader = RunLock(source, shared=True)
    reader.acquire()
    try:
        yield
    finally:
        reader.release()


def load_identified(source: Path, cfg: Config) -> tuple[PlantResult, IdentifyResult]:
    """Plant and identify result of a finished run (held by ``reading_run``), its closed-loop cases checked.

    Parameters
    ----------
    source : a run directory that finished ``identify`` (not still being written).
    cfg : its configuration with the closed-loop overrides applied (validated).
    """
    p = artifacts.load_plant(source, cfg)
    ident = artifacts.load_result(source, "identify")
    check_cases(cfg, ident)
    return p, ident


def new_stamped_dir(parent: Path) -> Path:
    """A new directory ``parent/<time>`` (``-1``, ``-2``, ... if that exists), created.

    Parameters
    ----------
    parent : where (created if missing).
    """
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = parent / stamp
    k = 1
    while out.exists():
        out = parent / f"{stamp}-{k}"
        k += 1
    out.mkdir(parents=True)
    return out


def simulate_cases(run: RunDir, cfg: Config, p: PlantResult, model: IdentifiedModel, *, progress: Reporter,
                   cancel: CancelToken | None, faults: LoopFaults = NO_FAULTS) -> None:
    """The closed-loop stage alone into ``run`` (locked by the caller): config, recordings, tables, manifest.

    Parameters
    ----------
    run : the (new) directory written into.
    cfg : the configuration with its closed-loop cases.
    p : the plant.
    model : the identified model.
    progress : progress counters and lines.
    cancel : cancellation token.
    faults : injected faults (``harness.sim.faults``; the fault tests), none by default.
    """
    write_text(run.path(CONFIG), to_toml(cfg))
    prog = _Progress(run=run, seed=cfg.seed, stages=("closed_loop",), progress=progress, cancel=cancel)
    with prog.finalizing(), prog.stage("closed_loop"):
        cl = run_closed_loop(run, cfg, model, p, progress=progress.indented(), cancel=cancel, faults=faults)
        prog.add(closed_loop=cl.summary(), checks=checks_summary(cl))
