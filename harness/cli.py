"""The ``harness`` command: run the experiment, regenerate models, simulate, replay, recover, run campaigns.

Expected errors (bad config, existing output, bad MCAP file, a full disk, the environment
refusing) print one line ``harness: error: ...`` and exit with code 2; an interrupted run
exits 130; a run whose closed-loop validation check failed exits 3 after writing everything
(unless ``closed_loop.fail_on_check = false`` or ``--no-fail-on-check``); an external
controller that misbehaves in ``harness sil`` prints ``harness: controller fault: ...`` and
exits 4; an unexpected error prints one line naming the log file that holds its traceback
(``harness.errors``) and exits 1. No traceback reaches the terminal.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
import typing
from pathlib import Path

from harness import errors, limits
from harness.campaign.execute import check_scheduler, parse_scheduler, run_campaign
from harness.campaign.spec import CampaignError, load_campaign
from harness.campaign.state import COMPLETE, DEFAULT_OUT, check_campaign_dir
from harness.cancel import CancelToken, signals_cancel
from harness.config import RERUN_MODES, STAGES, ConfigError, load_config, validate
from harness.io import view
from harness.io.mcap_recovery import recover_mcap
from harness.io.mcap_schema import RecordingError
from harness.io.rundir import CONFIG, write_text
from harness.io.viewer import DEFAULT_GRPC_PORT, DEFAULT_WEB_PORT, ViewerError
from harness.run import SIMULATE_NEEDS, failed_checks, run_experiment, simulate_from_run
from harness.sil import run as sil_run
from harness.sil import server as sil_server
from harness.sil.protocol import ControllerFault
from harness.sim import truss

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
#: A closed-loop validation check failed (``harness.stages.verdicts``); everything was written.
EXIT_CHECK_FAILED = 3
#: ``harness sil``: the external controller crashed, hung, or sent something invalid.
EXIT_CONTROLLER_FAULT = 4
#: An unexpected error (a defect): one line naming the log file with its traceback.
EXIT_INTERNAL = 1
#: ``harness campaign``: some cells did not complete (each is recorded with its error); everything was written.
EXIT_INCOMPLETE = 1
#: Expected errors: one line and exit 2, no traceback (``harness.errors`` adds the environment's).
EXPECTED_ERRORS = errors.EXPECTED_ERRORS
#: ``replay_main --serve``: how often to check that the server is still running and
#: whether Ctrl-C/SIGTERM asked to stop, s.
SERVE_POLL_S = 0.5


def cmd_run(args: argparse.Namespace) -> int:
    """``harness run``: the configured stages into a new run directory."""
    # "" is an error (no stage), not "all stages"
    cfg = load_config(args.config, stages=None if args.stages is None else tuple(args.stages.split(",")))
    if args.no_fail_on_check:
        cfg = dataclasses.replace(cfg, closed_loop=dataclasses.replace(cfg.closed_loop, fail_on_check=False))
    run_dir = run_experiment(cfg, out=Path(args.out) if args.out else None, force=args.force, cancel=args.cancel)
    print(f"run complete: {run_dir}")
    return _check_status(run_dir, fail=cfg.closed_loop.fail_on_check)


def _check_status(run_dir: Path, *, fail: bool) -> int:
    """EXIT_CHECK_FAILED (with one line naming the failed checks) if the run's manifest records one, else 0."""
    failed = failed_checks(run_dir)
    if not failed:
        if failed is not None:
            print("closed-loop validation: every check passed")
        return 0
    shown = ", ".join(failed[:6]) + (f" and {len(failed) - 6} more" if len(failed) > 6 else "")
    print(f"harness: validation failed: {len(failed)} check(s): {shown} (see {run_dir / 'report.md'} or "
          f"closed_loop/covariance.csv)", file=sys.stderr)
    return EXIT_CHECK_FAILED if fail else 0


def _generated_here(p: Path) -> bool:
    try:
        with open(p, errors="replace") as f:
            return p.is_file() and truss.GENERATED_MARK in f.read(4096)
    except OSError:
        return False


def cmd_generate_models(args: argparse.Namespace) -> int:
    """``harness generate-models``: write (or ``--check``) the committed MJCF files."""
    root = Path(args.dir)
    limits.check_path(root, what="--dir")
    if not root.is_dir():
        raise ConfigError(f"--dir {str(root)!r} is not a directory; run from the repository root (where models/ is) "
                          "or pass --dir")
    texts = {root / name: truss.to_mjcf(truss.build_truss(spec), model_name=name.removesuffix(".xml"))
             for name, spec in truss.MODEL_FILES.items()}
    if args.check:
        stale = [str(p) for p, text in texts.items() if not p.is_file() or p.read_text(errors="replace") != text]
    else:
        stale = []
        foreign = [p.name for p in texts if p.exists() and not _generated_here(p)]
        if foreign:  # checked for every file before any is written
            raise ConfigError(f"--dir {str(root)!r}: {', '.join(foreign)} there was not written by harness "
                              f"generate-models (no {truss.GENERATED_MARK!r} line); nothing was written")
        for p, text in texts.items():
            write_text(p, text)
            print(f"wrote {p}")
    if stale:
        print(f"harness: error: out of date: {', '.join(stale)} (run 'harness generate-models')", file=sys.stderr)
        return 1
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    """``harness simulate``: closed-loop cases against the MuJoCo truss from the identified model of a run."""
    run = Path(args.run)
    limits.check_path(run, what="--run")
    for need in SIMULATE_NEEDS:
        if not (run / need).is_file():
            raise ConfigError(f"--run {str(run)!r}: no {need} there; give a run directory that finished the "
                              "'identify' stage (harness run)")
    cfg = load_config(run / CONFIG)
    over = {}
    if args.case:
        over["cases"] = tuple(args.case)
    for key in ("rho", "duration_s", "rerun", "delay_ticks"):
        if getattr(args, key) is not None:
            over[key] = getattr(args, key)
    if args.no_fail_on_check:
        over["fail_on_check"] = False
    # validated as a config that runs the closed loop (the source run may have stopped after identify)
    cfg = dataclasses.replace(cfg, stages=STAGES, closed_loop=dataclasses.replace(cfg.closed_loop, **over))
    validate(cfg)
    out = simulate_from_run(run, cfg, cancel=args.cancel)
    print(f"simulations written to {out}")
    return _check_status(out, fail=cfg.closed_loop.fail_on_check)


def cmd_campaign(args: argparse.Namespace) -> int:
    """``harness campaign``: run (or resume) a campaign and write its summary (``harness.campaign``)."""
    if args.workers is not None and args.workers < 1:
        raise CampaignError(f"--workers {args.workers}: must be >= 1")
    if args.workers is not None:
        try:
            limits.check_workers(args.workers, key="--workers")
        except limits.LimitError as exc:
            raise CampaignError(str(exc)) from None
    if args.scheduler is not None:
        parse_scheduler(args.scheduler)  # the syntax at once, before the campaign is even read
    out = Path(args.out) if args.out else DEFAULT_OUT
    try:
        limits.check_out_dir(out, what="campaign --out")
    except limits.LimitError as exc:
        raise CampaignError(str(exc)) from None
    check_campaign_dir(out)
    print(f"reading campaign {args.config or 'built-in default campaign'} (every cell is validated)")
    camp = load_campaign(args.config, cancel=args.cancel)
    if args.scheduler is not None:
        check_scheduler(args.scheduler, cancel=args.cancel)
    res = run_campaign(camp, out, workers=args.workers, scheduler=args.scheduler, cancel=args.cancel)
    if res.cancelled:
        print("harness: campaign cancelled; run the same command again to resume", file=sys.stderr)
        return EXIT_INTERRUPTED
    return 0 if res.counts.get(COMPLETE, 0) == len(camp.cells) else EXIT_INCOMPLETE


def _add_campaign_parser(sub) -> None:
    p = sub.add_parser("campaign", help="a grid of runs over seeds and config values on Dask (resumable)",
                       description="Campaigns: grids of whole runs (cells) over seeds and configuration values, "
                                   "on Dask.")
    p.add_argument("--config", help="campaign TOML file (default: the built-in campaign, "
                                    "harness.campaign.spec.DEFAULT_CAMPAIGN)")
    p.add_argument("--out", help=f"campaign directory (default: {DEFAULT_OUT}); rerunning resumes it")
    grp = p.add_mutually_exclusive_group()
    grp.add_argument("--workers", type=int, help="worker processes of the embedded Dask cluster (default: one per core)")
    grp.add_argument("--scheduler", help="address of an existing Dask scheduler, e.g. tcp://127.0.0.1:8786")
    p.set_defaults(func=cmd_campaign)


def _sil_config(args: argparse.Namespace):
    delay = args.delay_ticks if args.delay_ticks is not None else (1 if args.delay_aware else None)
    return sil_run.case_config(Path(args.run), args.case, delay_ticks=delay,
                               delay_aware_design=True if args.delay_aware else None, rho=args.rho,
                               duration_s=args.duration_s)


def cmd_export_controller(args: argparse.Namespace) -> int:
    """``harness export-controller``: the case's discrete controller as a JSON document."""
    out = sil_run.export_from_run(Path(args.run), _sil_config(args), Path(args.out))
    print(f"controller written to {out}")
    return 0


def cmd_sil(args: argparse.Namespace) -> int:
    """``harness sil``: the case against the MuJoCo truss with its controller in another process."""
    if args.socket and args.tcp:
        raise ConfigError("give --socket PATH or --tcp HOST:PORT, not both")
    try:
        address = (sil_server.Address(kind="unix", path=args.socket) if args.socket
                   else sil_server.parse_tcp(args.tcp) if args.tcp else None)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    for key in ("tick_timeout_s", "connect_timeout_s"):
        if not getattr(args, key) > 0:
            raise ConfigError(f"--{key.replace('_', '-')} = {getattr(args, key)}: must be > 0 s")
    cfg = _sil_config(args)
    period = 1.0 / cfg.closed_loop.controller_rate_hz
    deadline = args.deadline_s if args.deadline_s is not None else \
        sil_server.DEFAULT_DEADLINE_FRACTION[cfg.closed_loop.delay_ticks] * period
    if not 0 < deadline <= 2 * period:
        raise ConfigError(f"--deadline-s = {deadline}: must be in (0, {2 * period:g}] s (two periods)")
    settings = sil_server.SessionSettings(realtime=args.realtime, delay_ticks=cfg.closed_loop.delay_ticks,
                                          deadline_s=deadline, miss_policy=args.on_miss,
                                          tick_timeout_s=args.tick_timeout_s)
    request = sil_run.SilRequest(case=args.case, address=address, settings=settings,
                                 controller_cmd=args.controller_cmd or "", connect_timeout_s=args.connect_timeout_s)
    out = sil_run.sil_from_run(Path(args.run), cfg, request, cancel=args.cancel)
    print(f"SIL run written to {out}")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    """``harness replay``: rebuild the Rerun view of a recorded MCAP file."""
    limits.input_file(args.file, what="recording", max_bytes=None)  # a FIFO or device would block in open()
    if args.save is not None:
        save = Path(args.save)
        limits.check_path(save, what="--save")
        parent = save.parent
        if not parent.is_dir():
            raise ConfigError(f"--save {args.save!r}: the directory {str(parent)!r} does not exist")
        if not os.access(parent, os.W_OK | os.X_OK):  # EROFS too: Rerun would fail inside its writer thread
            raise ConfigError(f"--save {args.save!r}: the directory {str(parent)!r} is not writable "
                              "(permissions or a read-only file system)")
    return replay_main(args.file, save=args.save, spawn=args.spawn, serve=args.serve, cancel=args.cancel)


def cmd_recover(args: argparse.Namespace) -> int:
    """``harness recover``: a valid MCAP from the complete chunks of a partial one (a killed run)."""
    limits.input_file(args.partial, what="partial recording", max_bytes=None)
    limits.check_path(Path(args.out), what="recover OUT")
    return recover_main(args.partial, args.out)


def replay_main(path: str | Path, *, save: str | Path | None = None, spawn: bool = False,
                serve: bool = False, grpc_port: int = DEFAULT_GRPC_PORT, web_port: int = DEFAULT_WEB_PORT,
                cancel: CancelToken | None = None) -> int:
    """``harness replay FILE.mcap [--save OUT.rrd | --spawn | --serve]``: returns the exit code.

    Exactly one of ``save``, ``spawn``, ``serve`` must be given. Expected errors
    print one line to stderr and return 2. ``--serve`` keeps serving until SIGINT
    (Ctrl-C) or SIGTERM (through ``signals_cancel``), or until the server exits,
    then stops the server and returns 0.

    Parameters
    ----------
    path : the MCAP recording.
    save : write the view to this .rrd file.
    spawn : open a native viewer.
    serve : serve the view on localhost (``grpc_port``, ``web_port``) until stopped.
    grpc_port, web_port : as ``harness.io.viewer.open_viewer``.
    cancel : the token that stops ``serve`` (the CLI's); default a new one.
    """
    chosen = [m for m, on in (("save", save is not None), ("spawn", spawn), ("serve", serve)) if on]
    if len(chosen) != 1:
        print("harness: error: replay: choose exactly one of --save OUT.rrd, --spawn, --serve", file=sys.stderr)
        return EXIT_USAGE
    try:
        viewer = view.replay(path, mode=chosen[0], rrd_path=save, grpc_port=grpc_port, web_port=web_port)
    except (RecordingError, ViewerError, OSError) as e:
        print(f"harness: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    if chosen[0] == "save":
        print(f"wrote {viewer.rrd_path}")
    elif chosen[0] == "serve":
        print("serving; press Ctrl-C to stop", flush=True)
        try:
            with signals_cancel(cancel) as token:
                while viewer.server.poll() is None and not token.requested:
                    time.sleep(SERVE_POLL_S)
        finally:
            viewer.close()
    return 0


def recover_main(partial: str | Path, out: str | Path) -> int:
    """``harness recover PARTIAL OUT.mcap``: recover, print the report, return the exit code.

    Expected errors (missing or foreign file, nothing to recover, ``out`` exists)
    print one line to stderr and return 2.

    Parameters
    ----------
    partial : the unfinished recording (``<stem>.partial.mcap``).
    out : the recovered recording to create.
    """
    try:
        report = recover_mcap(partial, out)
    except (RecordingError, OSError) as e:
        print(f"harness: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    print(report.describe())
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse with its errors as one line (``harness: error: ...``), exit 2."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(EXIT_USAGE, f"harness: error: {self.prog}: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every command."""
    p = _Parser(prog="harness", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run the whole experiment (default config unless --config)")
    r.add_argument("--config", help="TOML file overriding any default")
    r.add_argument("--out", help="run directory (default: recordings/run-<time>-seed<seed>)")
    r.add_argument("--force", action="store_true", help="replace an existing run directory")
    r.add_argument("--stages", help="comma-separated prefix of: plant,impulse,identify,control,closed_loop")
    r.add_argument("--no-fail-on-check", action="store_true",
                   help=f"exit 0 even if a validation check failed (default: exit {EXIT_CHECK_FAILED})")
    r.set_defaults(func=cmd_run)
    g = sub.add_parser("generate-models", help="write the committed MJCF files from the truss generator")
    g.add_argument("--dir", default="models")
    g.add_argument("--check", action="store_true", help="only check that the files are up to date")
    g.set_defaults(func=cmd_generate_models)
    s = sub.add_parser("simulate", help="closed-loop cases in MuJoCo from the identified model of a run")
    s.add_argument("--run", required=True, help="a run directory that has finished 'identify'")
    s.add_argument("--case", action="append", help="<method>:<n_c>:<feedback>, e.g. MOMS:24:hybrid (repeatable)")
    s.add_argument("--rho", type=float)
    s.add_argument("--duration-s", dest="duration_s", type=float, help="simulated time after burn-in (0: auto)")
    s.add_argument("--rerun", choices=RERUN_MODES)
    s.add_argument("--no-fail-on-check", action="store_true",
                   help=f"exit 0 even if a validation check failed (default: exit {EXIT_CHECK_FAILED})")
    s.add_argument("--delay-ticks", dest="delay_ticks", type=int, choices=(0, 1),
                   help="computational delay: u computed from z[k] is applied at tick k+1")
    s.set_defaults(func=cmd_simulate)
    rp = sub.add_parser("replay", help="rebuild the Rerun view of a recorded MCAP file")
    rp.add_argument("file")
    grp = rp.add_mutually_exclusive_group()
    grp.add_argument("--save", metavar="OUT.rrd")
    grp.add_argument("--spawn", action="store_true")
    grp.add_argument("--serve", action="store_true")
    rp.set_defaults(func=cmd_replay)
    rc = sub.add_parser("recover", help="write a valid MCAP from what a killed run's .partial.mcap holds")
    rc.add_argument("partial", help="the <name>.partial.mcap a killed run left")
    rc.add_argument("out", help="the MCAP file to write (never overwritten)")
    rc.set_defaults(func=cmd_recover)
    _add_campaign_parser(sub)
    for name, helptext, func in (("export-controller", "write a case's discrete controller as JSON (for SIL)",
                                  cmd_export_controller),
                                 ("sil", "run a case with its controller in another process (software in the loop)",
                                  cmd_sil)):
        x = sub.add_parser(name, help=helptext)
        x.add_argument("run", help="a run directory that has finished 'identify'")
        x.add_argument("--case", required=True, help="<method>:<n_c>[:<feedback>], e.g. MOMS:24:collocated")
        x.add_argument("--delay-ticks", dest="delay_ticks", type=int, choices=(0, 1),
                       help="computational delay: u computed from z[k] is applied at tick k+1")
        x.add_argument("--delay-aware", dest="delay_aware", action="store_true",
                       help="the LQG design for the one-tick delay (implies --delay-ticks 1)")
        x.add_argument("--rho", type=float)
        x.set_defaults(func=func)
        if name == "export-controller":
            x.add_argument("--out", required=True, help="the JSON file to write (never overwritten)")
            x.add_argument("--duration-s", dest="duration_s", type=float, help=argparse.SUPPRESS)
            continue
        x.add_argument("--socket", help="Unix socket path to listen on (default: a new temporary one)")
        x.add_argument("--tcp", help="HOST:PORT to listen on instead (for a controller on another machine)")
        x.add_argument("--realtime", action="store_true", help="pace the ticks to the wall clock")
        x.add_argument("--deadline-s", dest="deadline_s", type=float,
                       help="real time: answer deadline after each Sensor, s (default 0.5 period, 0.9 with delay)")
        x.add_argument("--on-miss", dest="on_miss", choices=sil_server.MISS_POLICIES, default="hold",
                       help="real time: what a missed deadline applies")
        x.add_argument("--duration-s", dest="duration_s", type=float, help="simulated time after burn-in (0: auto)")
        x.add_argument("--controller-cmd", dest="controller_cmd",
                       help=f"start the controller as a child ({{address}} and ${sil_run.ADDRESS_ENV} give it "
                            "the address); it is ended with the run")
        x.add_argument("--tick-timeout-s", dest="tick_timeout_s", type=float,
                       default=sil_server.DEFAULT_TICK_TIMEOUT_S, help="lockstep: seconds before a silent "
                                                                       "controller is taken to hang")
        x.add_argument("--connect-timeout-s", dest="connect_timeout_s", type=float,
                       default=sil_server.DEFAULT_CONNECT_TIMEOUT_S)
    return p


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv``, run the command with ``args.cancel`` set, return the exit code.

    The first SIGINT/SIGTERM sets ``args.cancel`` (``harness.cancel.signals_cancel``);
    the command's loops stop at their next check. Cancelled or interrupted: exit 130.

    Parameters
    ----------
    argv : the arguments after ``harness``; default ``sys.argv[1:]``.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if not sys.stdout.isatty() and hasattr(sys.stdout, "reconfigure"):
        sys.stdout.reconfigure(line_buffering=True)  # a log file sees each line as it is written
    try:
        with signals_cancel() as token:
            args.cancel = token
            return args.func(args)
    except ControllerFault as exc:
        print(f"harness: controller fault: {exc}", file=sys.stderr)
        return EXIT_CONTROLLER_FAULT
    except KeyboardInterrupt:  # harness.cancel.Cancelled included
        print("harness: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:  # noqa: BLE001 (every error becomes one line: expected ones exit 2, others name a log)
        line = errors.expected_line(exc, path=getattr(args, "out", None) or ".")
        if line is not None:
            print(line, file=sys.stderr)
            return EXIT_USAGE
        print(errors.unexpected(exc, argv=sys.argv[1:] if argv is None else argv), file=sys.stderr)
        return EXIT_INTERNAL

if __name__ == "__main__":
    sys.exit(main())
