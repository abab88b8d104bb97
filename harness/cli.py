"""The ``harness`` command: run the experiment, regenerate models, simulate, replay.

Expected errors (bad config, existing output, bad MCAP file) print one line
``harness: error: ...`` and exit with code 2; an interrupted run exits 130.
"""

from __future__ import annotations

import os

# Small dense problems (36-100 states) run 10-20x slower with OpenBLAS threads contending
# on 2 cores (measured: the 1230-design rho sweep took 128 s threaded vs 6.4 s single-threaded).
# Must be set before numpy is first imported; an explicit user setting wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import signal  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

from harness.config import ConfigError  # noqa: E402

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


def _sigterm_to_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def cmd_run(args: argparse.Namespace) -> int:
    from harness.config import load_config  # noqa: PLC0415
    from harness.experiment import run_experiment  # noqa: PLC0415

    # "" is an error (no stage), not "all stages"
    cfg = load_config(args.config, stages=None if args.stages is None else tuple(args.stages.split(",")))
    run_dir = run_experiment(cfg, out=Path(args.out) if args.out else None, force=args.force)
    print(f"run complete: {run_dir}")
    return 0


def cmd_generate_models(args: argparse.Namespace) -> int:
    from harness.sim import truss  # noqa: PLC0415

    root = Path(args.dir)
    stale = []
    for name, spec in truss.MODEL_FILES.items():
        text = truss.to_mjcf(truss.build_truss(spec), model_name=name.removesuffix(".xml"))
        p = root / name
        if args.check:
            if not p.is_file() or p.read_text() != text:
                stale.append(str(p))
        else:
            p.write_text(text)
            print(f"wrote {p}")
    if stale:
        print(f"harness: error: out of date: {', '.join(stale)} (run 'harness generate-models')", file=sys.stderr)
        return 1
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    """Closed-loop cases against the MuJoCo truss, using the identified model of an earlier run."""
    import datetime  # noqa: PLC0415

    from harness import closed_loop_stage, old_stages as stages  # noqa: PLC0415
    from harness.config import load_config, validate  # noqa: PLC0415
    from harness.experiment import RunContext, write_manifest, write_text  # noqa: PLC0415
    from harness.config import to_toml  # noqa: PLC0415

    run = Path(args.run)
    for need in ("config.toml", "modal.npz"):
        if not (run / need).is_file():
            raise ConfigError(f"--run {str(run)!r}: no {need} there; give a run directory that finished the "
                              "'identify' stage (harness run)")
    cfg = load_config(run / "config.toml")
    over = {}
    if args.case:
        over["cases"] = tuple(args.case)
    for key in ("rho", "duration_s", "rerun"):
        if getattr(args, key) is not None:
            over[key] = getattr(args, key)
    cfg = dataclasses.replace(cfg, closed_loop=dataclasses.replace(cfg.closed_loop, **over))
    validate(cfg)
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = run / "simulations" / stamp
    k = 1
    while out.exists():
        out = run / "simulations" / f"{stamp}-{k}"
        k += 1
    out.mkdir(parents=True)
    ctx = RunContext(cfg=cfg, run_dir=out, log=print)
    write_text(out / "config.toml", to_toml(cfg))
    truss, _, plant, truth = stages.build_plant(cfg)
    ctx.results.update(truss=truss, plant=plant, truth=truth)
    stages.load_identified(ctx, run)
    try:
        closed_loop_stage.run_cases(ctx, cfg.closed_loop.cases)
    except KeyboardInterrupt:
        write_manifest(ctx, status="incomplete", done=[], error="interrupted")
        raise
    write_manifest(ctx, status="complete", done=["closed_loop"])
    print(f"simulations written to {out}")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from harness.io.view import replay_main  # noqa: PLC0415

    return replay_main(args.file, save=args.save, spawn=args.spawn, serve=args.serve)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="harness", description=__doc__.splitlines()[0])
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
    s.add_argument("--rerun", choices=("none", "save", "spawn", "serve"))
    s.set_defaults(func=cmd_simulate)
    rp = sub.add_parser("replay", help="rebuild the Rerun view of a recorded MCAP file")
    rp.add_argument("file")
    grp = rp.add_mutually_exclusive_group()
    grp.add_argument("--save", metavar="OUT.rrd")
    grp.add_argument("--spawn", action="store_true")
    grp.add_argument("--serve", action="store_true")
    rp.set_defaults(func=cmd_replay)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    old = signal.signal(signal.SIGTERM, _sigterm_to_interrupt)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"harness: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("harness: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        signal.signal(signal.SIGTERM, old)


if __name__ == "__main__":
    sys.exit(main())
