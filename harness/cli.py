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
    from harness.config import load_config, validate  # noqa: PLC0415
    from harness.experiment import run_experiment  # noqa: PLC0415

    cfg = load_config(args.config)
    if args.stages:
        cfg = dataclasses.replace(cfg, stages=tuple(args.stages.split(",")))
        validate(cfg)
    run_dir = run_experiment(cfg, out=Path(args.out) if args.out else None, force=args.force)
    print(f"run complete: {run_dir}")
    return 0


def cmd_generate_models(args: argparse.Namespace) -> int:
    from harness import truss  # noqa: PLC0415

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
