"""The ``harness`` command: run the experiment, regenerate models, simulate, replay, recover, run campaigns.

Expected errors (bad config, existing output, bad MCAP file, a full disk, the environment
refusing) print one line ``harness: error: ...`` and exit with code 2; an interrupted run
exits 130; an unexpected error prints one line naming the log file that holds its
traceback (``harness.errors``) and exits 1. No traceback reaches the terminal.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import typing
from pathlib import Path

from harness import campaign, errors, limits
from harness.cancel import signals_cancel
from harness.config import RERUN_MODES, STAGES, ConfigError, load_config, validate
from harness.io.rundir import CONFIG, write_text
from harness.io.record import recover_main
from harness.io.view import replay_main
from harness.run import run_experiment, simulate_from_run
from harness.sim import truss

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
#: An unexpected error (a defect): one line naming the log file with its traceback.
EXIT_INTERNAL = 1
#: Expected errors: one line and exit 2, no traceback (``harness.errors`` adds the environment's).
EXPECTED_ERRORS = errors.EXPECTED_ERRORS
#: What ``harness simulate`` needs in the run it starts from.
SIMULATE_NEEDS = (CONFIG, "truth.npz", "model.xml", "results/identify.npz")


def cmd_run(args: argparse.Namespace) -> int:
    """``harness run``: the configured stages into a new run directory."""
    # "" is an error (no stage), not "all stages"
    cfg = load_config(args.config, stages=None if args.stages is None else tuple(args.stages.split(",")))
    run_dir = run_experiment(cfg, out=Path(args.out) if args.out else None, force=args.force, cancel=args.cancel)
    print(f"run complete: {run_dir}")
    return 0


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
    for key in ("rho", "duration_s", "rerun"):
        if getattr(args, key) is not None:
            over[key] = getattr(args, key)
    # validated as a config that runs the closed loop (the source run may have stopped after identify)
    cfg = dataclasses.replace(cfg, stages=STAGES, closed_loop=dataclasses.replace(cfg.closed_loop, **over))
    validate(cfg)
    out = simulate_from_run(run, cfg, cancel=args.cancel)
    print(f"simulations written to {out}")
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
    campaign.add_parser(sub)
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
