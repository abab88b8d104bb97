"""Config -> run directory, stage by stage.

A run directory holds ``config.toml`` (written first), one set of artifacts per
stage, and ``manifest.json`` (rewritten after every stage, final with
``status: complete``). Every artifact is written to a temporary name and renamed,
so an interrupted run never leaves a half-written file; its manifest says
``status: incomplete`` and lists the stages that are missing.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata as _md
from pathlib import Path

import numpy as np

from harness.sim import truss as truss_mod
from harness.config import STAGES, Config, ConfigError, rng_for, to_toml

#: Packages whose versions go into every manifest.
VERSIONED_PACKAGES = ("numpy", "scipy", "mujoco", "control", "slycot", "mcap", "mcap-protobuf-support",
                      "rerun-sdk", "matplotlib", "moms-harness")
DEFAULT_RECORDINGS = Path("recordings")


def versions() -> dict[str, str]:
    """Python and package versions, for manifests and MCAP metadata."""
    out = {"python": platform.python_version()}
    for p in VERSIONED_PACKAGES:
        try:
            out[p] = _md.version(p)
        except _md.PackageNotFoundError:
            out[p] = "not installed"
    return out


def save_npz(path: Path, **arrays: object) -> None:
    """``np.savez`` to a temporary file, then rename (atomic on POSIX)."""
    tmp = path.with_name(path.name + ".partial.npz")
    try:
        np.savez(tmp, **arrays)
    except BaseException:  # KeyboardInterrupt included: never leave the temporary behind
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


def write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".partial")
    try:
        tmp.write_text(text)
    except BaseException:  # as in save_npz
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


@dataclass
class RunContext:
    """Mutable state of one run: the directory, config and in-memory results of finished stages."""

    cfg: Config
    run_dir: Path
    log: Callable[[str], None]
    results: dict[str, object] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)
    notes: dict[str, object] = field(default_factory=dict)

    def path(self, name: str) -> Path:
        p = self.run_dir / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def rng(self, stream: str) -> np.random.Generator:
        return rng_for(self.cfg, stream)


def new_run_dir(out: Path | None, *, force: bool, seed: int) -> Path:
    """Choose and create the run directory; refuse to overwrite an existing run unless ``force``."""
    if out is None:
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        out = DEFAULT_RECORDINGS / f"run-{stamp}-seed{seed}"
        k = 1
        while out.exists():
            out = DEFAULT_RECORDINGS / f"run-{stamp}-seed{seed}-{k}"
            k += 1
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {str(out)!r} is an existing file, not a directory; choose another --out")
    if out.exists() and any(out.iterdir()):
        if not force:
            raise ConfigError(f"output directory {str(out)!r} already holds a run; choose another --out or pass "
                              "--force to replace it")
        shutil.rmtree(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {str(out)!r}: cannot create the run directory ({exc.strerror})") from None
    return out


def write_manifest(ctx: RunContext, *, status: str, done: list[str], error: str | None = None) -> None:
    missing = [s for s in ctx.cfg.stages if s not in done]
    manifest = {
        "status": status,
        "stages_done": done,
        "stages_missing": missing,
        "seed": ctx.cfg.seed,
        "versions": versions(),
        "timings_s": {k: round(v, 3) for k, v in ctx.timings_s.items()},
        "written_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "command": " ".join(sys.argv),
        "artifacts": sorted(str(p.relative_to(ctx.run_dir)) for p in ctx.run_dir.rglob("*")
                            if p.is_file() and p.name != "manifest.json" and ".partial" not in p.name),
        "summary": ctx.notes,
    }
    if error:
        manifest["error"] = error
    write_text(ctx.run_dir / "manifest.json", json.dumps(manifest, indent=2, default=_json_default) + "\n")


def _json_default(o: object) -> object:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serializable: {type(o)}")


def stage_functions() -> dict[str, Callable[[RunContext], None]]:
    from harness import old_stages as stages  # noqa: PLC0415  (heavy imports only when running)
    return {"plant": stages.stage_plant, "impulse": stages.stage_impulse, "identify": stages.stage_identify,
            "control": stages.stage_control, "closed_loop": stages.stage_closed_loop}


def run_experiment(cfg: Config, *, out: Path | None = None, force: bool = False,
                   log: Callable[[str], None] = print) -> Path:
    """Run the configured stages into a new run directory and return its path.

    On KeyboardInterrupt (Ctrl-C, or SIGTERM turned into it by the CLI) the
    manifest is finalized with ``status: incomplete`` and the exception re-raised.
    """
    order = list(STAGES)
    wanted = list(cfg.stages)
    if wanted != order[: len(wanted)]:
        raise ConfigError(f"stages = {wanted}: must be a prefix of {order} (each stage needs the ones before it)")
    run_dir = new_run_dir(out, force=force, seed=cfg.seed)
    ctx = RunContext(cfg=cfg, run_dir=run_dir, log=log)
    write_text(run_dir / "config.toml", to_toml(cfg))
    done: list[str] = []
    write_manifest(ctx, status="running", done=done)
    funcs = stage_functions()
    try:
        for name in wanted:
            log(f"[{name}] ...")
            t0 = time.perf_counter()
            funcs[name](ctx)
            ctx.timings_s[name] = time.perf_counter() - t0
            done.append(name)
            log(f"[{name}] done in {ctx.timings_s[name]:.1f} s")
            write_manifest(ctx, status="running", done=done)
    except KeyboardInterrupt:
        write_manifest(ctx, status="incomplete", done=done, error="interrupted")
        log(f"interrupted: {run_dir} is incomplete; missing stages: "
            f"{', '.join(s for s in wanted if s not in done)}")
        raise
    except Exception as exc:
        write_manifest(ctx, status="failed", done=done, error=f"{type(exc).__name__}: {exc}")
        raise
    ctx.timings_s["total"] = sum(ctx.timings_s.values())
    write_manifest(ctx, status="complete", done=done)
    return run_dir


def model_for(cfg: Config) -> tuple[truss_mod.Truss, str]:
    """The truss of a config and its generated MJCF text (for the default truss this text is
    byte-identical to the committed ``models/truss36.xml``; a test checks it)."""
    t = truss_mod.build_truss(cfg.truss.spec())
    return t, truss_mod.to_mjcf(t)
