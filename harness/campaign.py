"""Campaigns: grids of whole runs (cells) over seeds and configuration values, on Dask.

``harness campaign [--config FILE] [--out DIR] [--workers N | --scheduler ADDRESS]``

A campaign file is TOML::

    [campaign]
    seeds = 20                       # a count (derived from base.seed, below) or a list of seeds
    stages = ["plant", "impulse", "identify", "control"]
    recordings = false               # false: closed_loop.rerun = "none" in every cell (the default)
    [campaign.grid]                  # dotted run-config keys -> lists (cartesian product)
    "impulse.noise_rms_fraction" = [0.01, 0.02, 0.05, 0.10]

    [[campaign.group]]               # optional further grids; each may set name, seeds, stages, grid
    name = "closed_loop"
    seeds = 3
    stages = ["plant", "impulse", "identify", "control", "closed_loop"]

    [base]                           # any `harness run --config` keys (dotted or as tables)
    control.n_rho = 21

The top-level ``[campaign]`` grid is the group ``main``; every ``[[campaign.group]]`` takes the
top-level ``seeds`` and ``stages`` unless it sets its own, and an empty grid unless it sets one.
A cell is (grid values, seed index); cells of different groups with the same configuration and
seed are one cell, run with the longer stage list (so the closed-loop group above extends the
first three seeds of ``main`` instead of repeating their chain).

Seeds: ``seeds = N`` gives seed index k (0 <= k < N) the seed
``SeedSequence(base.seed).spawn(N)[k].generate_state(2, uint32)`` read as one 64-bit word and
shifted right by one (so it fits the harness's 63-bit range). Seed index k has the same seed
in every group and at every grid value, so statistics can be paired across seeds. A list of
seeds is used as given. Every cell records its seed (``campaign.json``, ``cells.csv``, its
manifest).

Each cell is exactly ``harness run`` of its configuration: ``harness.run.run_experiment`` into
``DIR/cells/<cell-id>/`` with ``workers = 1`` (the cells are the parallelism), its log in
``DIR/logs/<cell-id>.log``. ``DIR/campaign.json`` holds the campaign and every cell's status;
running the same command again skips cells whose manifest is ``complete`` with the same
``config.toml`` and reruns the others. A cell that raises is recorded ``failed`` with its
error; the cell of a killed worker is rescheduled by Dask (``ALLOWED_FAILURES``) and then
recorded failed. Ctrl-C (the first SIGINT/SIGTERM) cancels the outstanding cells, shuts the
embedded cluster down (its running cells then read ``interrupted`` and rerun next time) and
writes the summary of what is done.

Dask. By default an embedded ``distributed.LocalCluster(n_workers=N, threads_per_worker=1,
processes=True)`` (processes, not threads: MuJoCo's callbacks are process-global), started and
shut down by the command. ``--scheduler tcp://HOST:PORT`` submits to an existing cluster; start
one by hand with::

    dask scheduler --host 127.0.0.1 --port 8786 &
    dask worker tcp://127.0.0.1:8786 --nworkers 2 --nthreads 1 &

or on SLURM with dask-jobqueue (``SLURMCluster(cores=1, processes=1, ...)``, ``cluster.scale(n)``,
then pass ``cluster.scheduler_address``). Workers must import this package (``pip install -e .``
on a shared file system) and see ``DIR`` at the same path.

Aggregation: ``DIR/cells.csv`` (one row per cell; the columns are ``cells_csv_columns``) and
``DIR/summary.md`` with figures in ``DIR/figures/``. The LQG effort levels, the claim statistics
and the verdict rule are defined at ``lqg_at_effort`` and ``claim_statistics``.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import csv
import dataclasses
import io
import itertools
import json
import math
import os
import signal
import socket
import sys
import time
import tomllib
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats

from harness import errors, limits
from harness.cancel import CancelToken, call_interruptible, signals_cancel
from harness.config import MAX_SEED, STAGES, Config, ConfigError, config_from_dict, to_toml
from harness.io.artifacts import load_result
from harness.io.ownership import held_locks, remove_owned
from harness.io.rundir import CONFIG, LOCK, PARTIAL, RunDirError, RunLock, read_manifest, write_text
from harness.parallel import default_workers
from harness.progress import Reporter
from harness.report.claims import compare_curves, curve
from harness.run import run_experiment
from moms.reduction import METHOD_LABELS

CAMPAIGN_JSON = "campaign.json"
CELLS_CSV = "cells.csv"
SUMMARY_MD = "summary.md"
CELLS = "cells"
LOGS = "logs"
FIGURES = "figures"
#: ``campaign.json``'s ``format``.
CAMPAIGN_FORMAT = "moms-harness-campaign/1"
#: Default campaign directory.
DEFAULT_OUT = Path("recordings/campaign")
#: The grid's group name of the top-level ``[campaign.grid]``.
MAIN_GROUP = "main"
#: Times a cell is rescheduled after its worker died before it counts as failed (Dask's
#: ``distributed.scheduler.allowed-failures``).
ALLOWED_FAILURES = 2
#: How often the client looks at its cancellation token while cells run, s.
POLL_S = 0.5
#: Confidence level of every interval in the summary.
CONFIDENCE = 0.95
#: Effort levels of the LQG comparison: fractions of each cell's common log10 sigma_u range.
EFFORT_FRACTIONS = {"low": 1.0 / 6.0, "mid": 0.5, "high": 5.0 / 6.0}
#: Fraction of seeds that must cover a sigma_u point for the trade-off band to be drawn there.
BAND_MIN_COVERAGE = 0.5
#: Points of the sigma_u grid of the trade-off bands.
BAND_POINTS = 80
#: Cell statuses (those of the manifest, plus ``pending`` and ``cancelled`` for cells never finished).
PENDING, COMPLETE, FAILED, INTERRUPTED, CANCELLED = "pending", "complete", "failed", "interrupted", "cancelled"
#: Tolerance of "equal static completeness" (MOMS vs the full identified model), percentage points.
EQUAL_TOL_PCT = 1e-6

#: The built-in campaign (``harness campaign`` without ``--config``), sized for <= 30 min on 2 cores:
#: a cell through ``control`` takes ~50 s single-process with the default 41-point rho grid and
#: ~40 s with 21 points, so ``control.n_rho = 21`` (5 points per 2 decades, still resolving the
#: transition); the closed loop runs for 3 seeds at 5 % noise with a fixed 20 s simulated per case.
DEFAULT_CAMPAIGN = """
[campaign]
seeds = 20
stages = ["plant", "impulse", "identify", "control"]
[campaign.grid]
"impulse.noise_rms_fraction" = [0.05]

[[campaign.group]]
name = "noise"
seeds = 8
[campaign.group.grid]
"impulse.noise_rms_fraction" = [0.01, 0.02, 0.10]

[[campaign.group]]
name = "closed_loop"
seeds = 3
stages = ["plant", "impulse", "identify", "control", "closed_loop"]
[campaign.group.grid]
"impulse.noise_rms_fraction" = [0.05]

[base]
control.n_rho = 21
"""


class CampaignError(ConfigError):
    """A campaign file or directory cannot be used (the CLI prints one line and exits 2)."""


# --------------------------------------------------------------------------- the campaign


@dataclass(frozen=True)
class Group:
    """One grid of a campaign: its name, seed indices, stages and (dotted key, values) axes."""

    name: str
    n_seeds: int
    stages: tuple[str, ...]
    grid: tuple[tuple[str, tuple[object, ...]], ...]


@dataclass(frozen=True)
class Cell:
    """One run of a campaign.

    Attributes
    ----------
    cell_id : directory name under ``cells/``.
    group : the group that defined it first.
    values : (dotted key, value) of every grid axis of its group.
    seed_index : k of the seed list. seed : the run's seed.
    config : the validated run configuration (``workers = 1``).
    """

    cell_id: str
    group: str
    values: tuple[tuple[str, object], ...]
    seed_index: int
    seed: int
    config: Config


@dataclass(frozen=True)
class Campaign:
    """A parsed campaign: its groups, seeds, base config dict and the cells they expand to."""

    groups: tuple[Group, ...]
    seeds: tuple[int, ...]
    base: dict
    recordings: bool
    cells: tuple[Cell, ...]
    source: str

    @property
    def grid_keys(self) -> tuple[str, ...]:
        """Every grid axis of every group, in order of first appearance."""
        out: list[str] = []
        for g in self.groups:
            out += [k for k, _ in g.grid if k not in out]
        return tuple(out)


def derive_seeds(base_seed: int, n: int) -> tuple[int, ...]:
    """The seeds of ``seeds = n``: ``SeedSequence(base_seed).spawn(n)[k]``, 63 bits each.

    Parameters
    ----------
    base_seed : ``base.seed`` (the harness default if unset).
    n : number of seeds.
    """
    out = []
    for child in np.random.SeedSequence(base_seed).spawn(n):
        lo, hi = (int(w) for w in child.generate_state(2, np.uint32))
        out.append(((hi << 32) | lo) >> 1)
    return tuple(out)


def expand_dotted(data: Mapping) -> dict:
    """A TOML-shaped dict with ``"a.b" = v`` keys expanded into nested tables (deep copy).

    Parameters
    ----------
    data : keys may be dotted; nested tables are merged.
    """
    out: dict = {}
    for key, value in data.items():
        parts = key.split(".")
        d = out
        for p in parts[:-1]:
            d = d.setdefault(p, {})
            if not isinstance(d, dict):
                raise CampaignError(f"[base] key {key!r}: {p!r} is both a value and a table")
        if isinstance(value, Mapping):
            merged = d.setdefault(parts[-1], {})
            if not isinstance(merged, dict):
                raise CampaignError(f"[base] key {key!r} is both a value and a table")
            for k2, v2 in expand_dotted(value).items():
                merged[k2] = v2
        else:
            d[parts[-1]] = copy.deepcopy(value)
    return out


def _set_dotted(data: dict, key: str, value: object) -> None:
    parts = key.split(".")
    d = data
    for p in parts[:-1]:
        d = d.setdefault(p, {})
        if not isinstance(d, dict):
            raise CampaignError(f"[campaign.grid] key {key!r}: {p!r} is not a table of the run config")
    d[parts[-1]] = value


def _fmt_value(v: object) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, list | tuple):
        return "+".join(_fmt_value(x) for x in v)
    return str(v)


def _cell_id(values: Sequence[tuple[str, object]], seed_index: int) -> str:
    parts = [f"{k.rsplit('.', 1)[-1]}={_fmt_value(v)}" for k, v in values]
    safe = "-".join(parts).replace("/", "_").replace(" ", "")
    return f"{safe + '-' if safe else ''}s{seed_index:03d}"


def _group(raw: Mapping, *, name: str, seeds_default: object, stages_default: object) -> tuple[Group, object]:
    unknown = sorted(set(raw) - {"name", "seeds", "stages", "grid"})
    if unknown:
        raise CampaignError(f"unknown key {unknown[0]!r} in campaign group {name!r}; valid keys: grid, name, seeds, stages")
    seeds = raw.get("seeds", seeds_default)
    stages = raw.get("stages", stages_default)
    if not isinstance(stages, list) or not all(isinstance(s, str) for s in stages):
        raise CampaignError(f"campaign group {name!r}: stages = {stages!r}: must be a list of stage names "
                            f"(a prefix of {list(STAGES)})")
    grid = raw.get("grid", {})
    if not isinstance(grid, Mapping):
        raise CampaignError(f"campaign group {name!r}: grid must be a table of dotted keys -> lists")
    axes = []
    for key, values in _flatten(grid).items():
        if not isinstance(values, list) or not values:
            raise CampaignError(f"[campaign.grid] {key!r} = {values!r}: must be a non-empty list of values")
        axes.append((key, tuple(values)))
    if isinstance(seeds, bool) or not isinstance(seeds, int | list):
        raise CampaignError(f"campaign seeds = {seeds!r}: must be a count (>= 1) or a list of seeds")
    n = seeds if isinstance(seeds, int) else len(seeds)
    if n < 1:
        raise CampaignError(f"campaign seeds = {seeds!r}: need at least one seed")
    return Group(name=name, n_seeds=n, stages=tuple(stages), grid=tuple(axes)), seeds


def _flatten(d: Mapping, prefix: str = "") -> dict:
    """Nested tables back to dotted keys (TOML parses ``a.b = [..]`` in a table as nested)."""
    out = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


#: Run-config keys the campaign sets in every cell itself: a grid over them would be ignored.
OVERRIDDEN_KEYS = {"seed": "the campaign sets each cell's seed from [campaign] seeds; list the seeds there",
                   "workers": "cells always run with workers = 1; use --workers N for cells at once"}
#: Longest cell id, bytes: a directory name (NAME_MAX 255) with room for ``.log`` and ``.replaced-<time>-<pid>``.
MAX_CELL_ID_BYTES = 200


def _check_grid_keys(groups: Sequence[Group], *, recordings: bool) -> None:
    for g in groups:
        for key, _ in g.grid:
            if key in OVERRIDDEN_KEYS:
                raise CampaignError(f"campaign group {g.name!r}: grid key {key!r}: {OVERRIDDEN_KEYS[key]}")
            if key == "closed_loop.rerun" and not recordings:
                raise CampaignError(f"campaign group {g.name!r}: grid key 'closed_loop.rerun': campaign.recordings = "
                                    "false sets it to 'none' in every cell; set campaign.recordings = true")


def _check_size(groups: Sequence[Group]) -> None:
    """Refuse a campaign of more than ``harness.limits.MAX_CELLS`` cells before expanding it."""
    total = 0
    for g in groups:
        n = g.n_seeds
        for _, values in g.grid:
            n *= len(values)
        total += n
        if total > limits.MAX_CELLS:
            raise CampaignError(f"campaign group {g.name!r}: {g.n_seeds} seeds x the grid make the campaign "
                                f"{total}+ cells; at most {limits.MAX_CELLS}")


def parse_campaign(data: Mapping, *, source: str = "<dict>", cancel: CancelToken | None = None) -> Campaign:
    """Validate a campaign (a parsed TOML dict) and expand it into its cells.

    Every cell's configuration is validated here (``harness.config.config_from_dict``), so a bad
    grid value is refused before any work starts.

    Parameters
    ----------
    data : the TOML document: ``[campaign]`` and ``[base]`` tables.
    source : where it came from (for messages and ``campaign.json``).
    cancel : checked before each cell (a large grid validates for seconds).

    Returns
    -------
    ``Campaign``.
    """
    unknown = sorted(set(data) - {"campaign", "base"})
    if unknown:
        raise CampaignError(f"unknown top-level table {unknown[0]!r} in the campaign file; valid: [campaign], [base]")
    camp = data.get("campaign")
    if not isinstance(camp, Mapping):
        raise CampaignError("the campaign file needs a [campaign] table (seeds, stages, [campaign.grid])")
    unknown = sorted(set(camp) - {"seeds", "stages", "grid", "group", "recordings"})
    if unknown:
        raise CampaignError(f"unknown key {unknown[0]!r} in [campaign]; valid keys: grid, group, recordings, seeds, stages")
    base = expand_dotted(data.get("base", {}))
    recordings = camp.get("recordings", False)
    if not isinstance(recordings, bool):
        raise CampaignError(f"campaign.recordings = {recordings!r}: must be true or false")
    seeds_default = camp.get("seeds", 1)
    stages_default = camp.get("stages", list(STAGES[:4]))
    main, seeds_raw = _group({k: camp[k] for k in ("seeds", "stages", "grid") if k in camp}, name=MAIN_GROUP,
                             seeds_default=seeds_default, stages_default=stages_default)
    groups = [main]
    raw_groups = camp.get("group", [])
    if not isinstance(raw_groups, list):
        raise CampaignError("campaign.group must be an array of tables ([[campaign.group]])")
    for i, raw in enumerate(raw_groups):
        if not isinstance(raw, Mapping):
            raise CampaignError(f"campaign.group[{i}] = {raw!r}: must be a table ([[campaign.group]] with name, seeds, "
                                "stages, grid)")
        name = raw.get("name", f"group{i + 1}")
        g, s = _group(raw, name=str(name), seeds_default=seeds_default, stages_default=stages_default)
        if isinstance(s, list):
            raise CampaignError(f"campaign group {name!r}: give seeds as a count; seed lists go in [campaign] only, "
                                "so that seed index k means one seed everywhere")
        groups.append(g)
    if len({g.name for g in groups}) != len(groups):
        raise CampaignError(f"campaign groups need distinct names; got {[g.name for g in groups]}")
    _check_grid_keys(groups, recordings=recordings)
    _check_size(groups)
    base_seed = base.get("seed", Config().seed)
    if isinstance(base_seed, bool) or not isinstance(base_seed, int) or not 0 <= base_seed <= MAX_SEED:
        raise CampaignError(f"[base] seed = {base_seed!r}: must be an integer in 0 .. 2**63 - 1")
    if isinstance(seeds_raw, list):
        for s in seeds_raw:
            if isinstance(s, bool) or not isinstance(s, int) or not 0 <= s <= MAX_SEED:
                raise CampaignError(f"campaign seeds: {s!r} is not a seed (an integer in 0 .. 2**63 - 1)")
        if len(set(seeds_raw)) != len(seeds_raw):
            dup = next(x for x in seeds_raw if seeds_raw.count(x) > 1)
            raise CampaignError(f"campaign seeds: {dup} is listed more than once; every seed index needs its own seed "
                                "(two would be one cell)")
        seeds = tuple(seeds_raw)
    else:
        seeds = derive_seeds(base_seed, max(g.n_seeds for g in groups))
    if any(g.n_seeds > len(seeds) for g in groups):
        raise CampaignError(f"a campaign group asks for more seeds than the {len(seeds)} listed in [campaign] seeds")
    if "workers" in base:
        raise CampaignError("[base] workers: cells always run with workers = 1 (the cells are the parallelism); "
                            "use --workers N for the number of cells at once")
    if "seed" in base and not isinstance(seeds_raw, int):
        raise CampaignError("[base] seed with a list of [campaign] seeds: the list is used as given and base.seed "
                            "would be ignored; drop one of them")
    cells: dict[str, Cell] = {}
    by_key: dict[str, str] = {}
    for g in groups:
        keys = [k for k, _ in g.grid]
        for combo in itertools.product(*(v for _, v in g.grid)):
            values = tuple(zip(keys, combo, strict=True))
            for k in range(g.n_seeds):
                if cancel is not None:
                    cancel.check()
                cid = _cell_id(values, k)
                if len(cid.encode()) > MAX_CELL_ID_BYTES:
                    raise CampaignError(f"campaign group {g.name!r}: the cell id {cid[:40]!r}... has {len(cid.encode())} "
                                        f"bytes; at most {MAX_CELL_ID_BYTES} (a directory name, with room for "
                                        "'.log' and the names --force adds); use shorter grid values")
                d = copy.deepcopy(base)
                for key, v in values:
                    _set_dotted(d, key, v)
                d["seed"] = seeds[k]
                d["workers"] = 1
                if not recordings:
                    d.setdefault("closed_loop", {})["rerun"] = "none"
                try:
                    cfg = config_from_dict(d, stages=g.stages)
                except ConfigError as exc:
                    where = ", ".join(f"{key} = {_fmt_value(v)}" for key, v in values) or "the base"
                    raise CampaignError(f"campaign group {g.name!r} ({where}): {exc}") from None
                ident = json.dumps({**_flatten(d), "stages": None}, sort_keys=True, default=str)
                if ident in by_key:  # same run as an earlier group's cell: keep the longer stage list
                    prev = cells[by_key[ident]]
                    if len(cfg.stages) > len(prev.config.stages):
                        cells[prev.cell_id] = dataclasses.replace(prev, config=cfg)
                    continue
                if cid in cells:
                    cid = f"{g.name}-{cid}"
                if cid in cells:
                    raise CampaignError(f"two campaign cells would share the directory {cid!r}; rename a group")
                by_key[ident] = cid
                cells[cid] = Cell(cell_id=cid, group=g.name, values=values, seed_index=k, seed=seeds[k], config=cfg)
    return Campaign(groups=tuple(groups), seeds=seeds, base=base, recordings=recordings, cells=tuple(cells.values()),
                    source=source)


def load_campaign(path: str | Path | None, *, cancel: CancelToken | None = None) -> Campaign:
    """Parse a campaign TOML file (``None``: the built-in ``DEFAULT_CAMPAIGN``).

    Parameters
    ----------
    path : the campaign file (a regular file; a FIFO, socket or device is refused unopened).
    cancel : checked between cells while they are validated.
    """
    if path is None:
        return parse_campaign(tomllib.loads(DEFAULT_CAMPAIGN), source="built-in default campaign", cancel=cancel)
    try:
        p = limits.input_file(path, what="campaign file")
    except limits.LimitError as exc:
        raise CampaignError(str(exc)) from None
    try:
        data = tomllib.loads(p.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise CampaignError(f"campaign file {str(p)!r} cannot be read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise CampaignError(f"campaign file {str(p)!r} is not valid TOML: {exc}") from None
    return parse_campaign(data, source=str(p), cancel=cancel)


# --------------------------------------------------------------------------- one cell (in a worker)


@dataclass(frozen=True)
class CellOutcome:
    """What a worker reports of one cell: status, error (or ``None``), wall time in s, where it ran."""

    cell_id: str
    status: str
    error: str | None
    wall_s: float
    pid: int
    host: str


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


# --------------------------------------------------------------------------- the campaign directory

#: What a campaign directory holds besides temporaries (``harness.io.rundir.PARTIAL``): anything else is not ours.
CAMPAIGN_ENTRIES = (CAMPAIGN_JSON, CELLS_CSV, SUMMARY_MD, CELLS, LOGS, FIGURES, LOCK)


def reset_cell_dir(d: Path) -> None:
    """Clear an unfinished earlier attempt of a cell: its proven files only (``harness.io.ownership``).

    Parameters
    ----------
    d : the cell's run directory (may not exist).

    Raises
    ------
    RunDirError : a live process holds a lock in it, or files remain that this harness cannot
        prove it wrote (they are left where they are).
    """
    if not d.exists():
        return
    if live := held_locks(d):
        raise RunDirError(f"cell directory {str(d)!r}: a live harness process holds the lock of {live[0]}; "
                          "wait for it")
    if read_manifest(d) is None and not any(d.iterdir()):
        return
    # no manifest yet (killed before its first one): the journal, whose header it checks, is the proof
    left = remove_owned(d, trust_journal=True)
    if left:
        raise RunDirError(f"cell directory {str(d)!r} holds files this harness did not write "
                          f"({', '.join(left[:3])}{', ...' if len(left) > 3 else ''}); move them away and resume")


def check_campaign_dir(out: Path) -> None:
    """Refuse a ``--out`` that is not new, empty, or a campaign of this harness (nothing is touched).

    A campaign of this harness has its state file (``campaign.json`` with ``CAMPAIGN_FORMAT``)
    and nothing at its top level but ``CAMPAIGN_ENTRIES`` and temporaries.

    Parameters
    ----------
    out : the campaign directory.
    """
    where = f"campaign --out {str(out)!r}"
    if out.is_symlink():
        raise CampaignError(f"{where} is a symbolic link; give the directory itself")
    if out.exists() and not out.is_dir():
        raise CampaignError(f"{where} is an existing file, not a directory; choose another --out")
    if not out.exists():
        return
    try:
        names = sorted(p.name for p in out.iterdir())
    except OSError as exc:
        raise CampaignError(f"{where}: cannot be listed ({exc.strerror})") from None
    if not names or names == [LOCK]:
        return
    if _read_json(out / CAMPAIGN_JSON).get("format") != CAMPAIGN_FORMAT:
        kind = ("is a run directory of `harness run`" if read_manifest(out) is not None
                else "is not empty and is not a campaign of this harness (no campaign.json of it)")
        raise CampaignError(f"{where} {kind}; give a new or empty directory, or an earlier campaign's to resume it")
    foreign = [n for n in names if n not in CAMPAIGN_ENTRIES and PARTIAL not in n]
    if foreign:
        raise CampaignError(f"{where} holds {', '.join(foreign[:3])}, which this harness did not write; "
                            "move it away or choose another --out")


def cell_is_done(cell_dir: Path, cfg: Config) -> bool:
    """Whether ``cell_dir`` holds a complete run of exactly ``cfg`` (then it is not run again).

    Parameters
    ----------
    cell_dir : the cell's run directory. cfg : the configuration it must have run.
    """
    m = read_manifest(cell_dir)
    if m is None or m.get("status") != COMPLETE:
        return False
    try:
        return (cell_dir / CONFIG).read_text() == to_toml(cfg)
    except OSError:
        return False


def _cell_status(cell_dir: Path) -> str:
    m = read_manifest(cell_dir)
    return PENDING if m is None else str(m.get("status"))


class CampaignState:
    """``campaign.json``: the campaign and every cell's status, rewritten atomically after each change."""

    def __init__(self, root: Path, camp: Campaign) -> None:
        self.root, self.camp = root, camp
        old = _read_json(root / CAMPAIGN_JSON)
        old_cells = old.get("cells", {}) if old.get("format") == CAMPAIGN_FORMAT else {}
        self.cells: dict[str, dict] = {}
        for c in camp.cells:
            prev = old_cells.get(c.cell_id, {})
            self.cells[c.cell_id] = {
                "group": c.group, "values": {k: v for k, v in c.values}, "seed_index": c.seed_index, "seed": c.seed,
                "stages": list(c.config.stages), "status": _cell_status(root / CELLS / c.cell_id),
                "error": prev.get("error"), "wall_s": prev.get("wall_s"), "attempts": prev.get("attempts", 0),
                "pid": prev.get("pid"), "host": prev.get("host")}
        self.started = time.time()
        self.write()

    def record(self, o: CellOutcome) -> None:
        """Store a finished cell's outcome (its manifest's status wins over the reported one)."""
        c = self.cells[o.cell_id]
        status = _cell_status(self.root / CELLS / o.cell_id)
        c.update(status=status if status in (COMPLETE, FAILED) else o.status, error=o.error,
                 wall_s=round(o.wall_s, 3), pid=o.pid, host=o.host, attempts=c["attempts"] + 1)
        self.write()

    def mark(self, cell_id: str, status: str, error: str | None = None) -> None:
        """Set a cell's status (e.g. ``failed`` after its worker died too often, ``cancelled``)."""
        c = self.cells[cell_id]
        c.update(status=status, error=error)
        if status == FAILED:
            c["attempts"] += 1
        self.write()

    def write(self) -> None:
        """Rewrite ``campaign.json``."""
        camp = self.camp
        doc = {"format": CAMPAIGN_FORMAT, "source": camp.source, "updated": time.strftime("%Y-%m-%dT%H:%M:%S"),
               "seeds": list(camp.seeds), "recordings": camp.recordings, "base": camp.base,
               "groups": [{"name": g.name, "seeds": g.n_seeds, "stages": list(g.stages),
                           "grid": {k: list(v) for k, v in g.grid}} for g in camp.groups],
               "counts": self.counts(), "cells": self.cells}
        write_text(self.root / CAMPAIGN_JSON, json.dumps(doc, indent=1, default=str) + "\n")

    def counts(self) -> dict[str, int]:
        """Number of cells per status."""
        out: dict[str, int] = {}
        for c in self.cells.values():
            out[c["status"]] = out.get(c["status"], 0) + 1
        return out


def _read_json(p: Path) -> dict:
    try:
        d = json.loads(p.read_text())
    except (OSError, ValueError):
        return {}
    return d if isinstance(d, dict) else {}


# --------------------------------------------------------------------------- running on Dask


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
    from distributed import CancelledError  # lazy: start-up time, as in _client

    # start-up takes seconds (spawning workers): on a thread, so a signal is honoured at once; an abandoned
    # embedded cluster's worker processes are daemonic children and end with this process
    progress.line(f"dask: connecting to {scheduler}" if scheduler else f"dask: starting an embedded LocalCluster "
                  f"of {workers} worker(s)")
    client, cluster = call_interruptible(_client, workers, scheduler, cancel=cancel)
    cancelled = False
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
        pending = set(futures)
        t0 = time.perf_counter()
        n_done = 0
        with progress.counter("campaign cells", len(todo), unit="cells") as update:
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
                        state.mark(cid, _cell_status(out / CELLS / cid) if cancelled else CANCELLED)
                        continue
                    except Exception as exc:  # noqa: BLE001 (KilledWorker after ALLOWED_FAILURES, ...)
                        o = CellOutcome(cell_id=cid, status=FAILED, error=f"{type(exc).__name__}: {exc}",
                                        wall_s=float("nan"), pid=-1, host="")
                        state.mark(cid, FAILED, o.error)
                    ran.append(cid)
                    n_done += 1
                    update(n_done)
                    el = time.perf_counter() - t0
                    rate_h = 3600.0 * n_done / el
                    eta = (len(todo) - n_done) / rate_h * 3600.0
                    progress.line(f"[{n_done}/{len(todo)}] {cid}: {state.cells[cid]['status']}"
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
                        st = _cell_status(out / CELLS / cid)
                        state.mark(cid, st if st not in (PENDING, "running") else CANCELLED)
                    pending = set()
            if cancel is not None and cancel.requested:
                cancelled = True
    finally:
        if cluster is not None and cancel is not None and cancel.requested:
            _stop_workers(cluster)
        client.close()
        if cluster is not None:
            cluster.close()
    if cancelled:  # the embedded cluster's workers are gone: their cells read "interrupted" now
        for cid, c in state.cells.items():
            if c["status"] in ("running", CANCELLED):
                st = _cell_status(out / CELLS / cid)
                c["status"] = st if st != "running" else INTERRUPTED
        state.write()
    return cancelled


# --------------------------------------------------------------------------- aggregation


def lqg_at_effort(rows: Sequence, *, methods: Sequence[str], n_c: int, feedback: str) -> dict | None:
    """sigma_y of each method at three control efforts common to all of them.

    Each method's stable designs form a curve sigma_y(sigma_u) (``harness.report.claims.curve``).
    The common range is [max of the curves' smallest sigma_u, min of their largest]; the efforts
    ``EFFORT_FRACTIONS`` (low 1/6, mid 1/2, high 5/6) are points at those fractions of that range
    in log10 sigma_u, and each curve is interpolated there linearly in log-log.

    Parameters
    ----------
    rows : the LQG sweep rows of one cell. methods : method labels (as in the rows).
    n_c : ROM order. feedback : feedback set name.

    Returns
    -------
    ``{"sigma_u": {level: N^2}, "sigma_y": {method: {level: (m/s)^2}}}``, or ``None`` without a common range.
    """
    curves = {m: curve(rows, m, n_c, feedback) for m in methods}
    if any(len(u) < 2 for u, _ in curves.values()):
        return None
    lo = max(np.log10(u[0]) for u, _ in curves.values())
    hi = min(np.log10(u[-1]) for u, _ in curves.values())
    if not hi > lo:
        return None
    at = {lvl: lo + f * (hi - lo) for lvl, f in EFFORT_FRACTIONS.items()}
    sy = {m: {lvl: float(10 ** np.interp(x, np.log10(u), np.log10(y))) for lvl, x in at.items()}
          for m, (u, y) in curves.items()}
    return {"sigma_u": {lvl: float(10**x) for lvl, x in at.items()}, "sigma_y": sy}


def _slug(text: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in text).strip("_")


@dataclass(frozen=True)
class CellData:
    """What aggregation reads of one complete cell: its manifest summary and LQG sweep rows."""

    cell: Cell
    status: str
    summary: dict
    sweep: tuple
    table2: tuple


def _load_cell(root: Path, cell: Cell) -> CellData:
    d = root / CELLS / cell.cell_id
    m = read_manifest(d) or {}
    status = m.get("status", PENDING)
    sweep, t2 = (), ()
    if status == COMPLETE and "control" in cell.config.stages:
        ctl = load_result(d, "control")
        sweep, t2 = ctl.sweep, ctl.table2
    return CellData(cell=cell, status=status, summary=m.get("summary", {}) or {}, sweep=sweep, table2=t2)


def cell_row(data: CellData, state: Mapping, camp: Campaign) -> dict[str, object]:
    """One ``cells.csv`` row: grid values, seed, status, wall time and the key figures of a cell.

    Columns: ``cell_id, group, <grid keys>, seed_index, seed, stages, status, wall_s, error``;
    identification ``modes_kept`` (identified modes), ``modes_spurious`` (poles ERA/CBSI rejected),
    ``modes_missed`` (truth modes without a match), ``missed_truth_modes``,
    ``max_abs_freq_err_percent``, ``Kbar_rel_err_percent``, ``static_completeness_percent`` (error
    norm) and ``static_completeness_percent_norm_difference``; Table 2 as
    ``t2_<model>_<n_c>_pct`` (error norm, %); LQG as ``lqg_<feedback>_nc<n_c>_sigma_u_<level>`` (N^2)
    and ``lqg_<feedback>_nc<n_c>_<method>_sigma_y_<level>`` ((m/s)^2), see ``lqg_at_effort``;
    closed loop as ``cl_<case>_z_sigma_y`` / ``_z_sigma_u``: (simulated - analytic sampled) / standard error,
    ``cl_<case>_verdict`` and the cell's closed-loop ``verdict`` ("passed" / "failed", ``harness.stages.verdicts``)
    with its ``failed_checks`` (``<case>:<row>:<check>`` joined by "+").
    """
    c = data.cell
    values = dict(c.values)
    row: dict[str, object] = {"cell_id": c.cell_id, "group": c.group}
    for k in camp.grid_keys:
        row[k] = values.get(k, _config_value(c.config, k))
    row.update(seed_index=c.seed_index, seed=c.seed, stages="+".join(c.config.stages), status=data.status,
               wall_s=state.get("wall_s"), error=state.get("error") if data.status != COMPLETE else None)
    if data.status != COMPLETE:
        return row
    ident = data.summary.get("identify")
    if ident:
        row.update(modes_kept=ident["n_modes_identified"], modes_spurious=ident["n_rejected_poles"],
                   modes_missed=len(ident["missed_truth_modes"]),
                   missed_truth_modes=";".join(str(i) for i in ident["missed_truth_modes"]),
                   max_abs_freq_err_percent=ident["max_abs_freq_err_percent"],
                   Kbar_rel_err_percent=ident["Kbar_rel_err_percent"],
                   static_completeness_percent=ident["static_completeness_percent_error_norm"],
                   static_completeness_percent_norm_difference=ident["static_completeness_percent_norm_difference"])
    for r in data.table2:
        row[f"t2_{_slug(r.model)}{_t2_size(r)}_pct"] = r.percent_error_norm
    if data.sweep:
        ctl = c.config.control
        labels = [METHOD_LABELS[m] for m in ctl.methods]
        for fb in ctl.feedback_sets:
            for n_c in ctl.rom_sizes:
                e = lqg_at_effort(data.sweep, methods=labels, n_c=n_c, feedback=fb)
                if e is None:
                    continue
                for lvl in EFFORT_FRACTIONS:
                    row[f"lqg_{fb}_nc{n_c}_sigma_u_{lvl}"] = e["sigma_u"][lvl]
                for m in labels:
                    for lvl in EFFORT_FRACTIONS:
                        row[f"lqg_{fb}_nc{n_c}_{_slug(m)}_sigma_y_{lvl}"] = e["sigma_y"][m][lvl]
    for case in data.summary.get("closed_loop", []) or []:
        if case.get("status") != "ok" and "sigma_y" not in case:
            continue
        name = f"cl_{_slug(case['method'])}_{case['n_c']}_{case['feedback']}"
        for key in ("sigma_y", "sigma_u"):
            s = case[key]
            row[f"{name}_z_{key}"] = (s["simulated"] - s["analytic_sampled"]) / s["std_error"]
        if "verdict" in case:
            row[f"{name}_verdict"] = case["verdict"]
    checks = data.summary.get("checks")
    if checks is not None:
        row.update(verdict=checks["verdict"], failed_checks="+".join(checks["failed"]))
    return row


def _t2_size(r) -> str:
    """Column suffix of a Table 2 row: its N_C, none for the full-order model (its order varies by cell)."""
    return "" if r.model == "Full order" else f"_{r.n_c}"


def _t2_key(r) -> tuple[str, int | None]:
    return (r.model, None if r.model == "Full order" else r.n_c)


def _config_value(cfg: Config, key: str) -> object:
    v: object = cfg
    for p in key.split("."):
        v = getattr(v, p)
    return list(v) if isinstance(v, tuple) else v


def _csv_text(rows: list[dict]) -> str:
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: _csv_cell(r.get(k)) for k in cols})
    return buf.getvalue()


def _csv_cell(v: object) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    if isinstance(v, list | tuple):
        return "+".join(_fmt_value(x) for x in v)
    return str(v)


def aggregate(root: Path, camp: Campaign, *, progress: Reporter | None = None) -> Path:
    """Write ``cells.csv``, ``summary.md`` and its figures from every cell's run directory.

    Parameters
    ----------
    root : the campaign directory. camp : the campaign.
    progress : gets one line.

    Returns
    -------
    The path of ``summary.md``.
    """
    datas = [_load_cell(root, c) for c in camp.cells]
    state = _read_json(root / CAMPAIGN_JSON).get("cells", {})
    rows = [cell_row(d, state.get(d.cell.cell_id, {}), camp) for d in datas]
    write_text(root / CELLS_CSV, _csv_text(rows))
    path = root / SUMMARY_MD
    write_text(path, summary_markdown(root, camp, datas, rows))
    if progress is not None:
        progress.line(f"wrote {root / CELLS_CSV} ({len(rows)} cells) and {path}")
    return path


# --------------------------------------------------------------------------- statistics across seeds


def t_interval(x: Sequence[float], *, confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """(mean, lower, upper): Student-t interval of the mean of ``x`` (NaN bounds for fewer than 2 values).

    Parameters
    ----------
    x : one value per seed (NaN values are dropped).
    confidence : two-sided level.
    """
    a = np.asarray([v for v in x if np.isfinite(v)], dtype=float)
    if len(a) == 0:
        return math.nan, math.nan, math.nan
    m = float(a.mean())
    if len(a) < 2:
        return m, math.nan, math.nan
    hw = float(stats.t.ppf(0.5 + confidence / 2, len(a) - 1) * a.std(ddof=1) / math.sqrt(len(a)))
    return m, m - hw, m + hw


def verdict(lower: float, upper: float, *, side: str, threshold: float) -> str:
    """The verdict on a claim from the CI of its per-seed statistic.

    ``side`` is where the claim puts the statistic: ``"below"`` (statistic < threshold) or ``"above"``.
    CI entirely on the claim's side: **reproduced**; entirely on the other side: **not reproduced**;
    otherwise (or with fewer than 2 seeds) **inconclusive at this N**.

    Parameters
    ----------
    lower, upper : the CI. side : ``"below"`` or ``"above"``. threshold : the claim's boundary.
    """
    if not (np.isfinite(lower) and np.isfinite(upper)):
        return "inconclusive"
    below, above = upper < threshold, lower > threshold
    if side == "below":
        return "reproduced" if below else "not reproduced" if above else "inconclusive"
    return "reproduced" if above else "not reproduced" if below else "inconclusive"


@dataclass(frozen=True)
class ClaimStat:
    """A paper claim at one setting: the per-seed statistic, its mean and CI, how often it holds, the verdict.

    ``log_ratio``: the statistic is a log10 ratio, reported as the ratio 10**x (geometric mean and CI).
    """

    statement: str
    statistic: str
    values: tuple[float, ...]
    side: str
    threshold: float
    log_ratio: bool

    @property
    def interval(self) -> tuple[float, float, float]:
        """(mean, lower, upper) of the statistic (log10 for ratios)."""
        return t_interval(self.values)

    @property
    def fraction_holding(self) -> float:
        """Fraction of seeds in which the claim holds."""
        v = np.asarray([x for x in self.values if np.isfinite(x)])
        if len(v) == 0:
            return math.nan
        return float(np.mean(v < self.threshold if self.side == "below" else v > self.threshold))

    @property
    def verdict(self) -> str:
        """``reproduced`` / ``not reproduced`` / ``inconclusive`` (see ``verdict``)."""
        _, lo, hi = self.interval
        return verdict(lo, hi, side=self.side, threshold=self.threshold)


def claim_statistics(datas: Sequence[CellData]) -> list[ClaimStat]:
    """The paper's claims (as in ``harness.report.claims.claims``) as paired statistics over the seeds of one setting.

    One value per seed (cell) and claim:

    * Table 2, MOMS = full order: max over N_C of abs(err(MOMS) - err(full)), percentage points; holds below 1e-6.
    * Table 2, each other ROM and N_C: err(ROM) - err(MOMS), percentage points; holds above 0.
    * Collocated, each N_C, other in (BR, MT-MSV): log10 sigma_y(MOMS)/sigma_y(other) at equal sigma_u
      (``compare_curves``) at low/mid effort (holds above 0: the other is better), the same at high
      effort (above 0: still better there), and high minus low/mid (below 0: MOMS closes the gap at high effort).
    * MOMS vs MT-MSM ordered by Eq. 27: mean log10 ratio over the common range; holds below 0.
    * Hybrid vs collocated: mean log ratio of MOMS to the others, hybrid minus collocated; holds below 0.
    * Noncollocated robustness: unstable designs noncollocated minus collocated; holds above 0.

    Ratios are averaged in log10 and reported as ratios (geometric mean, CI transformed).

    Parameters
    ----------
    datas : the complete cells (with ``control``) of one setting, one per seed.
    """
    datas = [d for d in datas if d.sweep]
    if not datas:
        return []
    out: list[ClaimStat] = []
    sizes = datas[0].cell.config.control.rom_sizes

    def t2(d: CellData, model: str, n_c: int | None) -> float:
        return next((r.percent_error_norm for r in d.table2 if r.model == model and (n_c is None or r.n_c == n_c)),
                    math.nan)

    out.append(ClaimStat("MOMS static completeness equals the full-order identified model's (Table 2)",
                         "max over N_C of abs(err(MOMS) - err(full)), percentage points",
                         tuple(max(abs(t2(d, "MOMS", n) - t2(d, "Full order", None)) for n in sizes) for d in datas),
                         "below", EQUAL_TOL_PCT, False))
    others = sorted({(r.model, r.n_c) for r in datas[0].table2 if r.model not in ("Full order", "MOMS")},
                    key=lambda x: (x[0], -x[1]))
    for model, n_c in others:
        out.append(ClaimStat(f"{model} {n_c} has a larger static-completeness error than MOMS (Table 2)",
                             f"err({model} {n_c}) - err(MOMS {n_c}), percentage points",
                             tuple(t2(d, model, n_c) - t2(d, "MOMS", n_c) for d in datas), "above", 0.0, False))
    labels = {r.method for r in datas[0].sweep}
    for n_c in sizes:
        for other in ("Balanced Reduction", "MT-MSV"):
            if other not in labels:
                continue
            cs = [compare_curves(d.sweep, "MOMS", other, n_c=n_c, feedback="collocated") for d in datas]
            if all(c is None for c in cs):
                continue

            def get(c: dict | None, k: str) -> float:
                return math.nan if c is None else c[k]

            out.append(ClaimStat(f"Collocated, N_C = {n_c}: {other} outperforms MOMS at low/mid effort (Figs. 6-7)",
                                 f"sigma_y(MOMS)/sigma_y({other}) at equal sigma_u, low/mid effort",
                                 tuple(get(c, "low_mid_effort_log_ratio") for c in cs), "above", 0.0, True))
            out.append(ClaimStat(f"Collocated, N_C = {n_c}: {other} still outperforms MOMS at high effort "
                                 "(the report: by 2-4 %)",
                                 f"sigma_y(MOMS)/sigma_y({other}) at equal sigma_u, high effort",
                                 tuple(get(c, "high_effort_log_ratio") for c in cs), "above", 0.0, True))
            out.append(ClaimStat(f"Collocated, N_C = {n_c}: MOMS closes the gap to {other} at high effort (Figs. 6-7)",
                                 "ratio at high effort / ratio at low/mid effort",
                                 tuple(get(c, "high_effort_log_ratio") - get(c, "low_mid_effort_log_ratio")
                                       for c in cs), "below", 0.0, True))
        if "MT-MSM (Eq. 27)" in labels:
            cs = [compare_curves(d.sweep, "MOMS", "MT-MSM (Eq. 27)", n_c=n_c, feedback="collocated") for d in datas]
            out.append(ClaimStat(f"Collocated, N_C = {n_c}: MOMS outperforms MT-MSM ordered by Eq. 27",
                                 "sigma_y(MOMS)/sigma_y(MT-MSM Eq. 27) at equal sigma_u, mean over the range",
                                 tuple(math.nan if c is None else c["mean_log_ratio"] for c in cs), "below", 0.0, True))
        fbs = {r.feedback for r in datas[0].sweep}
        if {"collocated", "hybrid"} <= fbs:
            vals = []
            for d in datas:
                g = {}
                for fb in ("collocated", "hybrid"):
                    cs = [compare_curves(d.sweep, "MOMS", o, n_c=n_c, feedback=fb)
                          for o in ("Balanced Reduction", "MT-MSV", "MT-MSM") if o in labels]
                    cs = [c["mean_log_ratio"] for c in cs if c is not None]
                    g[fb] = float(np.mean(cs)) if cs else math.nan
                vals.append(g["hybrid"] - g["collocated"])
            out.append(ClaimStat(f"Hybrid, N_C = {n_c}: MOMS improves more over the others than collocated (Figs. 10-11)",
                                 "mean sigma_y(MOMS)/sigma_y(others), hybrid / collocated", tuple(vals), "below", 0.0,
                                 True))
    fbs = {r.feedback for r in datas[0].sweep}
    if {"collocated", "noncollocated"} <= fbs:
        out.append(ClaimStat("Noncollocated feedback is much less robust (Figs. 8-9)",
                             "unstable designs: noncollocated - collocated",
                             tuple(float(sum(1 for r in d.sweep if r.feedback == "noncollocated" and not r.stable)
                                         - sum(1 for r in d.sweep if r.feedback == "collocated" and not r.stable))
                                   for d in datas), "above", 0.0, False))
    return out


# --------------------------------------------------------------------------- summary.md and figures


def _setting_key(row: Mapping, camp: Campaign) -> tuple:
    return tuple((k, _fmt_value(row.get(k))) for k in camp.grid_keys)


def _setting_name(key: tuple) -> str:
    return ", ".join(f"{k} = {v}" for k, v in key) or "all cells"


def _fmt_num(x: float, digits: int = 4) -> str:
    return "n/a" if not np.isfinite(x) else f"{x:.{digits}g}"


def claims_table(stats: Sequence[ClaimStat]) -> str:
    """Markdown table of claim statistics: statistic, N, mean, 95 % CI, fraction of seeds holding, verdict.

    Parameters
    ----------
    stats : the claims of one setting.
    """
    lines = ["| paper's statement | statistic | N | mean | 95 % CI | holds in | verdict |",
             "|---|---|---|---|---|---|---|"]
    for s in stats:
        m, lo, hi = s.interval
        n = sum(1 for v in s.values if np.isfinite(v))
        if s.log_ratio:
            m, lo, hi = (10**x if np.isfinite(x) else math.nan for x in (m, lo, hi))
        lines.append(f"| {s.statement} | {s.statistic} | {n} | {_fmt_num(m)} | [{_fmt_num(lo)}, {_fmt_num(hi)}] | "
                     f"{100 * s.fraction_holding:.0f} % | **{s.verdict}** |")
    return "\n".join(lines) + "\n"


def _noise(row: Mapping, cell: Cell) -> float:
    return float(cell.config.impulse.noise_rms_fraction)


def _verdict_counts(rows: Sequence[Mapping]) -> str:
    """The closed-loop validation verdicts of the cells, counted (a sentence for summary.md)."""
    v = [str(r["verdict"]) for r in rows if r.get("verdict") not in (None, "")]
    if not v:
        return "Closed-loop validation: no cell has a verdict (no closed loop ran).\n"
    failed = [str(r["cell_id"]) for r in rows if r.get("verdict") == "failed"]
    return (f"Closed-loop validation: {v.count('passed')} cells passed every check, {len(failed)} failed"
            + (f" ({', '.join(failed)}; see `failed_checks` in cells.csv)" if failed else "")
            + f", {len(rows) - len(v)} without a verdict.\n")


def summary_markdown(root: Path, camp: Campaign, datas: Sequence[CellData], rows: Sequence[Mapping]) -> str:
    """``summary.md``: cell counts, Table 2 and identification errors per noise level, LQG bands, claims.

    Parameters
    ----------
    root : the campaign directory (figures go to ``figures/``).
    camp : the campaign. datas : every cell's data. rows : their ``cells.csv`` rows.
    """
    counts: dict[str, int] = {}
    for r in rows:
        counts[str(r["status"])] = counts.get(str(r["status"]), 0) + 1
    done = [d for d in datas if d.status == COMPLETE]
    walls = [float(r["wall_s"]) for r in rows if r.get("wall_s") not in (None, "") and r["status"] == COMPLETE]
    out = [f"# Campaign summary\n",
           f"Campaign: {camp.source}; {len(rows)} cells: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
           + (f"; median cell wall time {np.median(walls):.0f} s" if walls else "") + ".\n",
           _verdict_counts(rows),
           "Intervals are 95 % Student-t intervals of the mean over seeds (ratios: of the mean log10 ratio, "
           "shown as ratios). Verdict: the CI entirely on the claim's side -> **reproduced**; entirely on the "
           "other side -> **not reproduced**; otherwise **inconclusive** at this N. "
           f"LQG efforts: points at {', '.join(f'{k} {v:.3g}' for k, v in EFFORT_FRACTIONS.items())} of each "
           "cell's common log10 sigma_u range (`cells.csv`); claims use `harness.report.claims.compare_curves`.\n"]
    failed = [r for r in rows if r["status"] not in (COMPLETE,)]
    if failed:
        out.append("## Cells not complete\n")
        out.append("| cell | status | error |\n|---|---|---|")
        out += [f"| {r['cell_id']} | {r['status']} | {r.get('error') or ''} |" for r in failed]
        out.append("")
    if not done:
        out.append("No complete cell yet.\n")
        return "\n".join(out)
    fig_dir = root / FIGURES
    fig_dir.mkdir(parents=True, exist_ok=True)
    by_noise: dict[float, list[CellData]] = {}
    for d in done:
        by_noise.setdefault(_noise({}, d.cell), []).append(d)
    noises = sorted(by_noise)
    out.append("## Table 2 (static completeness error, %, error norm): mean ± 95 % CI half-width (N) per noise level\n")
    models = []
    for d in done:
        models += [_t2_key(r) for r in d.table2 if _t2_key(r) not in models]
    if models:
        out.append("| model | N_C | " + " | ".join(f"noise {100 * n:g} %" for n in noises) + " |")
        out.append("|---|---|" + "---|" * len(noises))
        for model, n_c in models:
            cells_txt = []
            for n in noises:
                v = [r.percent_error_norm for d in by_noise[n] for r in d.table2 if _t2_key(r) == (model, n_c)]
                m, lo, hi = t_interval(v)
                cells_txt.append(f"{_fmt_num(m)} ± {_fmt_num((hi - lo) / 2, 2)} ({len(v)})")
            out.append(f"| {model} | {'identified order' if n_c is None else n_c} | " + " | ".join(cells_txt) + " |")
        out.append("")
        _plot_table2(fig_dir / "table2_vs_noise.png", by_noise, models)
        out.append("![Table 2 vs noise](figures/table2_vs_noise.png)\n")
    out.append("## Identification errors against noise level\n")
    keys = (("max_abs_freq_err_percent", "max abs freq err, %"), ("Kbar_rel_err_percent", "Kbar error, %"),
            ("static_completeness_percent_error_norm", "static completeness, %"))
    out.append("| noise | N | modes kept | modes missed | " + " | ".join(k[1] for k in keys) + " |")
    out.append("|---|---|---|---|" + "---|" * len(keys))
    for n in noises:
        ids = [d.summary["identify"] for d in by_noise[n] if "identify" in d.summary]
        txt = []
        for k, _ in keys:
            m, lo, hi = t_interval([float(i[k]) for i in ids])
            txt.append(f"{_fmt_num(m)} ± {_fmt_num((hi - lo) / 2, 2)}")
        kept = np.mean([i["n_modes_identified"] for i in ids]) if ids else math.nan
        missed = np.mean([len(i["missed_truth_modes"]) for i in ids]) if ids else math.nan
        out.append(f"| {100 * n:g} % | {len(ids)} | {kept:.2f} | {missed:.2f} | " + " | ".join(txt) + " |")
    out.append("")
    _plot_identification(fig_dir / "identification_vs_noise.png", by_noise, keys)
    out.append("![identification errors vs noise](figures/identification_vs_noise.png)\n")
    settings: dict[tuple, list[CellData]] = {}
    for d, r in zip(datas, rows, strict=True):
        if d.status == COMPLETE:
            settings.setdefault(_setting_key(r, camp), []).append(d)
    for key, ds in settings.items():
        name = _setting_name(key)
        out.append(f"## {name} ({len(ds)} seeds)\n")
        with_ctl = [d for d in ds if d.sweep]
        if with_ctl:
            ctl = with_ctl[0].cell.config.control
            for fb in ctl.feedback_sets:
                for n_c in ctl.rom_sizes:
                    fname = f"lqg_bands_{_slug(name)}_{fb}_nc{n_c}.png"
                    if _plot_bands(fig_dir / fname, with_ctl, n_c=n_c, feedback=fb, title=f"{name}: {fb}, N_C = {n_c}"):
                        out.append(f"![LQG bands {fb} N_C {n_c}](figures/{fname})\n")
            out.append("### The paper's claims across seeds\n")
            out.append(claims_table(claim_statistics(with_ctl)))
        z = [(r, c) for r in rows for c in r if c.startswith("cl_") and _setting_key(r, camp) == key
             and r.get(c) is not None]
        if z:
            out.append("### Closed loop: z = (simulated - analytic sampled) / standard error\n")
            out.append("| cell | case | z |\n|---|---|---|")
            out += [f"| {r['cell_id']} | {c.removeprefix('cl_')} | {float(r[c]):+.2f} |" for r, c in z]
            out.append("")
    return "\n".join(out) + "\n"


def _plt():
    import matplotlib  # lazy: start-up time (only the summary draws)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: as above

    return plt


def _plot_table2(path: Path, by_noise: Mapping[float, list[CellData]], models: Sequence[tuple[str, int]]) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    noises = sorted(by_noise)
    for model, n_c in models:
        ms, hws = [], []
        for n in noises:
            m, lo, hi = t_interval([r.percent_error_norm for d in by_noise[n] for r in d.table2
                                    if _t2_key(r) == (model, n_c)])
            ms.append(m)
            hws.append((hi - lo) / 2 if np.isfinite(hi) else 0.0)
        ax.errorbar([100 * n for n in noises], ms, yerr=hws, marker="o", capsize=3, label=f"{model} {'' if n_c is None else n_c}")
    ax.set_xlabel("impulse noise, % rms")
    ax.set_ylabel("static completeness error, % (mean ± 95 % CI)")
    ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_identification(path: Path, by_noise: Mapping[float, list[CellData]], keys) -> None:
    plt = _plt()
    fig, axs = plt.subplots(1, len(keys), figsize=(4 * len(keys), 3.6))
    noises = sorted(by_noise)
    for ax, (k, label) in zip(axs, keys, strict=True):
        for n in noises:
            v = [float(d.summary["identify"][k]) for d in by_noise[n] if "identify" in d.summary]
            ax.plot([100 * n] * len(v), v, ".", color="0.6")
        ms = [t_interval([float(d.summary["identify"][k]) for d in by_noise[n] if "identify" in d.summary])
              for n in noises]
        ax.errorbar([100 * n for n in noises], [m[0] for m in ms],
                    yerr=[(m[2] - m[1]) / 2 if np.isfinite(m[2]) else 0.0 for m in ms], marker="o", capsize=3)
        ax.set_xlabel("impulse noise, % rms")
        ax.set_title(label, fontsize=9)
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_bands(path: Path, datas: Sequence[CellData], *, n_c: int, feedback: str, title: str) -> bool:
    """Median and 5-95 % band across seeds of each method's sigma_y(sigma_u), on a common log sigma_u grid."""
    ctl = datas[0].cell.config.control
    labels = [METHOD_LABELS[m] for m in ctl.methods]
    curves = {m: [curve(d.sweep, m, n_c, feedback) for d in datas] for m in labels}
    all_u = [u for cs in curves.values() for u, _ in cs if len(u) >= 2]
    if not all_u:
        return False
    g = np.logspace(np.log10(min(u[0] for u in all_u)), np.log10(max(u[-1] for u in all_u)), BAND_POINTS)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for m, cs in curves.items():
        ys = np.full((len(cs), len(g)), np.nan)
        for i, (u, y) in enumerate(cs):
            if len(u) < 2:
                continue
            inside = (g >= u[0]) & (g <= u[-1])
            ys[i, inside] = 10 ** np.interp(np.log10(g[inside]), np.log10(u), np.log10(y))
        ok = np.isfinite(ys).mean(axis=0) >= BAND_MIN_COVERAGE
        if not ok.any():
            continue
        q = np.nanpercentile(ys[:, ok], [5, 50, 95], axis=0)
        line, = ax.loglog(g[ok], q[1], label=f"{m} (median, {len(cs)} seeds)")
        ax.fill_between(g[ok], q[0], q[2], color=line.get_color(), alpha=0.25)
    ax.set_xlabel("sigma_u, N^2")
    ax.set_ylabel("sigma_y, (m/s)^2 (median, 5-95 %)")
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


# --------------------------------------------------------------------------- command line


def add_parser(sub) -> None:
    """Add the ``campaign`` subcommand to an argparse subparsers object (``func=cmd_campaign``).

    Parameters
    ----------
    sub : the object ``ArgumentParser.add_subparsers()`` returned.
    """
    p = sub.add_parser("campaign", help="a grid of runs over seeds and config values on Dask (resumable)",
                       description=__doc__.splitlines()[0])
    p.add_argument("--config", help="campaign TOML file (default: the built-in campaign, harness.campaign.DEFAULT_CAMPAIGN)")
    p.add_argument("--out", help=f"campaign directory (default: {DEFAULT_OUT}); rerunning resumes it")
    grp = p.add_mutually_exclusive_group()
    grp.add_argument("--workers", type=int, help="worker processes of the embedded Dask cluster (default: one per core)")
    grp.add_argument("--scheduler", help="address of an existing Dask scheduler, e.g. tcp://127.0.0.1:8786")
    p.set_defaults(func=cmd_campaign)


#: Schemes of a Dask scheduler address this command connects to.
SCHEDULER_SCHEMES = ("tcp", "tls")
#: How long the scheduler's port may take to accept a connection before the campaign is refused, s.
SCHEDULER_PROBE_S = 3.0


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


def cmd_campaign(args: argparse.Namespace) -> int:
    """``harness campaign``: run (or resume) a campaign and write its summary; 130 if cancelled."""
    cancel = getattr(args, "cancel", None)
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
    camp = load_campaign(args.config, cancel=cancel)
    if args.scheduler is not None:
        check_scheduler(args.scheduler, cancel=cancel)
    res = run_campaign(camp, out, workers=args.workers, scheduler=args.scheduler, cancel=cancel)
    if res.cancelled:
        print("harness: campaign cancelled; run the same command again to resume", file=sys.stderr)
        return 130
    return 0 if res.counts.get(COMPLETE, 0) == len(camp.cells) else 1


def main(argv: list[str] | None = None) -> int:
    """``python -m harness.campaign ...``: the ``harness campaign`` command on its own.

    Parameters
    ----------
    argv : arguments after the command name.
    """
    parser = argparse.ArgumentParser(prog="harness")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["campaign", *(sys.argv[1:] if argv is None else argv)])
    try:
        with signals_cancel() as token:
            args.cancel = token
            return args.func(args)
    except KeyboardInterrupt:
        print("harness: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 (one line, as harness.cli.main)
        line = errors.expected_line(exc, path=args.out or DEFAULT_OUT)
        print(line or errors.unexpected(exc, argv=sys.argv), file=sys.stderr)
        return 2 if line else 1


if __name__ == "__main__":
    sys.exit(main())
