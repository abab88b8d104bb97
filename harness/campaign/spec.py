"""Campaign files -> cells: parsing, validation, seeds and the cell grid (``harness.campaign``).

A campaign file is TOML (``[campaign]`` with seeds, stages, a grid and ``[[campaign.group]]``
grids, and ``[base]`` run-config keys; the package docstring has the format). Every cell's
configuration is validated here (``harness.config.config_from_dict``), before any work starts.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import json
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from harness import limits
from harness.cancel import CancelToken
from harness.config import MAX_SEED, STAGES, Config, ConfigError, config_from_dict

#: The grid's group name of the top-level ``[campaign.grid]``.
MAIN_GROUP = "main"
#: The cell value (and ``cells.csv`` column) naming a cell's ``[[campaign.geometry]]``.
GEOMETRY_KEY = "geometry"
#: Characters of a geometry name (it is part of the cell directory names).
GEOMETRY_NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_+.-")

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
    geometries: tuple[str, ...] | None = None


@dataclass(frozen=True)
class Geometry:
    """One entry of ``[[campaign.geometry]]``: a name, a description and run-config overrides (a nested dict)."""

    name: str
    description: str
    overrides: dict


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
    geometries: tuple[Geometry, ...] = ()

    @property
    def grid_keys(self) -> tuple[str, ...]:
        """Every grid axis of every group, in order of first appearance (``geometry`` first if listed)."""
        out: list[str] = [GEOMETRY_KEY] if self.geometries else []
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
        d, last = _parent_table(out, key, why=lambda p, k=key: f"[base] key {k!r}: {p!r} is both a value and a table")
        if isinstance(value, Mapping):
            merged = d.setdefault(last, {})
            if not isinstance(merged, dict):
                raise CampaignError(f"[base] key {key!r} is both a value and a table")
            for k2, v2 in expand_dotted(value).items():
                merged[k2] = v2
        else:
            d[last] = copy.deepcopy(value)
    return out


def _parent_table(data: dict, key: str, *, why) -> tuple[dict, str]:
    """(the table that holds dotted ``key``, created as needed; its last part).

    ``why(part)`` is the message when a part of ``key`` is a value, not a table.
    """
    parts = key.split(".")
    d = data
    for p in parts[:-1]:
        d = d.setdefault(p, {})
        if not isinstance(d, dict):
            raise CampaignError(why(p))
    return d, parts[-1]


def _set_dotted(data: dict, key: str, value: object) -> None:
    d, last = _parent_table(data, key,
                            why=lambda p: f"[campaign.grid] key {key!r}: {p!r} is not a table of the run config")
    d[last] = value


def fmt_value(v: object) -> str:
    """A grid value as it appears in a cell id and in messages (floats with ``%g``, lists joined by '+')."""
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, list | tuple):
        return "+".join(fmt_value(x) for x in v)
    return str(v)


def _cell_id(values: Sequence[tuple[str, object]], seed_index: int) -> str:
    parts = [f"{k.rsplit('.', 1)[-1]}={fmt_value(v)}" for k, v in values]
    safe = "-".join(parts).replace("/", "_").replace(" ", "")
    return f"{safe + '-' if safe else ''}s{seed_index:03d}"


def _group(raw: Mapping, *, name: str, seeds_default: object, stages_default: object) -> tuple[Group, object]:
    unknown = sorted(set(raw) - {"name", "seeds", "stages", "grid", "geometries"})
    if unknown:
        raise CampaignError(f"unknown key {unknown[0]!r} in campaign group {name!r}; valid keys: geometries, grid, name, "
                            "seeds, stages")
    geometries = raw.get("geometries")
    if geometries is not None and (not isinstance(geometries, list) or not geometries
                                   or not all(isinstance(x, str) for x in geometries)):
        raise CampaignError(f"campaign group {name!r}: geometries = {geometries!r}: must be a non-empty list of "
                            "[[campaign.geometry]] names")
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
    return Group(name=name, n_seeds=n, stages=tuple(stages), grid=tuple(axes),
                 geometries=None if geometries is None else tuple(geometries)), seeds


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


def _check_size(groups: Sequence[Group], geometries: Sequence[Geometry] = ()) -> None:
    """Refuse a campaign of more than ``harness.limits.MAX_CELLS`` cells before expanding it."""
    total = 0
    for g in groups:
        n = g.n_seeds * max(1, len(g.geometries or geometries))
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
    unknown = sorted(set(camp) - {"seeds", "stages", "grid", "group", "recordings", "geometry"})
    if unknown:
        raise CampaignError(f"unknown key {unknown[0]!r} in [campaign]; valid keys: geometry, grid, group, recordings, "
                            "seeds, stages")
    base = expand_dotted(data.get("base", {}))
    recordings = camp.get("recordings", False)
    if not isinstance(recordings, bool):
        raise CampaignError(f"campaign.recordings = {recordings!r}: must be true or false")
    groups, seeds_raw = _groups(camp)
    geometries = _geometries(camp.get("geometry", []), groups)
    _check_grid_keys(groups, recordings=recordings)
    _check_size(groups, geometries)
    seeds = _seeds(base, seeds_raw, groups)
    cells = _cells(groups, base, seeds, geometries, recordings=recordings, cancel=cancel)
    return Campaign(groups=tuple(groups), seeds=seeds, base=base, recordings=recordings, cells=tuple(cells.values()),
                    source=source, geometries=geometries)


def _geometries(raw: object, groups: Sequence[Group]) -> tuple[Geometry, ...]:
    """The ``[[campaign.geometry]]`` list, validated: names, overrides, the groups' ``geometries`` subsets."""
    if not isinstance(raw, list):
        raise CampaignError("campaign.geometry must be an array of tables ([[campaign.geometry]] with name and "
                            "run-config keys)")
    out: list[Geometry] = []
    for i, entry in enumerate(raw):
        if not isinstance(entry, Mapping):
            raise CampaignError(f"campaign.geometry[{i}] = {entry!r}: must be a table ([[campaign.geometry]])")
        name = entry.get("name")
        if not isinstance(name, str) or not name or not set(name) <= GEOMETRY_NAME_CHARS:
            raise CampaignError(f"campaign.geometry[{i}] name = {name!r}: must be a non-empty string of letters, "
                                "digits and _ + . - (it names the cell directories)")
        if any(g.name == name for g in out):
            raise CampaignError(f"campaign.geometry name {name!r} is listed more than once; names must be distinct")
        description = entry.get("description", "")
        if not isinstance(description, str):
            raise CampaignError(f"campaign.geometry {name!r}: description = {description!r}: must be a string")
        overrides = expand_dotted({k: v for k, v in entry.items() if k not in ("name", "description")})
        for key in _flatten(overrides):
            top = key.split(".", 1)[0]
            if top in OVERRIDDEN_KEYS:
                raise CampaignError(f"campaign.geometry {name!r}: key {key!r}: {OVERRIDDEN_KEYS[top]}")
            if top == "stages":
                raise CampaignError(f"campaign.geometry {name!r}: key 'stages': stages are set in [campaign] or a "
                                    "[[campaign.group]] (whose geometries = [...] picks the geometries)")
            for g in groups:
                if any(key == k or key.startswith(k + ".") or k.startswith(key + ".") for k, _ in g.grid):
                    raise CampaignError(f"campaign.geometry {name!r}: key {key!r} is also a grid axis of campaign group "
                                        f"{g.name!r}; set it in one place")
        out.append(Geometry(name=name, description=description, overrides=overrides))
    names = [g.name for g in out]
    for g in groups:
        for n in g.geometries or ():
            if n not in names:
                raise CampaignError(f"campaign group {g.name!r}: geometries: {n!r} is not a [[campaign.geometry]] name"
                                    + (f"; names: {', '.join(names)}" if names else " (the campaign lists none)"))
    return tuple(out)


def _merge(dst: dict, src: Mapping) -> None:
    """Deep-merge the nested dict ``src`` into ``dst`` (values of ``src`` win)."""
    for k, v in src.items():
        if isinstance(v, Mapping) and isinstance(dst.get(k), dict):
            _merge(dst[k], v)
        else:
            dst[k] = copy.deepcopy(v)


def _groups(camp: Mapping) -> tuple[list[Group], object]:
    """The groups of ``[campaign]`` (``main`` first) and the top-level seeds as written."""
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
    return groups, seeds_raw


def _seeds(base: Mapping, seeds_raw: object, groups: Sequence[Group]) -> tuple[int, ...]:
    """The seed list: as given, or derived from ``base.seed``; ``[base]`` keys the campaign sets refused."""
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
    return seeds


def _cell_config(g: Group, base: Mapping, values: Sequence[tuple[str, object]], seed: int, *,
                 recordings: bool, geometry: Geometry | None = None) -> tuple[Config, dict]:
    """(validated config, its dict) of the cell of group ``g`` at ``geometry``, grid ``values`` and ``seed``."""
    d = copy.deepcopy(dict(base))
    if geometry is not None:
        _merge(d, geometry.overrides)
    for key, v in values:
        if key != GEOMETRY_KEY:
            _set_dotted(d, key, v)
    d["seed"] = seed
    d["workers"] = 1
    if not recordings:
        d.setdefault("closed_loop", {})["rerun"] = "none"
    try:
        return config_from_dict(d, stages=g.stages), d
    except ConfigError as exc:
        where = ", ".join(f"{key} = {fmt_value(v)}" for key, v in values) or "the base"
        raise CampaignError(f"campaign group {g.name!r} ({where}): {exc}") from None


def _cells(groups: Sequence[Group], base: Mapping, seeds: Sequence[int], geometries: Sequence[Geometry] = (), *,
           recordings: bool, cancel: CancelToken | None) -> dict[str, Cell]:
    """Every cell by id; a cell equal to an earlier group's (same config and seed) extends its stage list.

    With ``[[campaign.geometry]]`` entries every group is crossed with its geometries (all, or the
    group's ``geometries``); the geometry is the cell's first value (``geometry = <name>``).
    """
    cells: dict[str, Cell] = {}
    by_key: dict[str, str] = {}
    by_name = {geo.name: geo for geo in geometries}
    resolved_geo: dict[str, str] = {}  # resolved config (without stages) -> the geometry that gave it
    for g in groups:
        keys = [k for k, _ in g.grid]
        geos = [by_name[n] for n in g.geometries] if g.geometries else list(geometries) or [None]
        for geo, combo in itertools.product(geos, itertools.product(*(v for _, v in g.grid))):
            values = ((() if geo is None else ((GEOMETRY_KEY, geo.name),))
                      + tuple(zip(keys, combo, strict=True)))
            for k in range(g.n_seeds):
                if cancel is not None:
                    cancel.check()
                cid = _cell_id(values, k)
                if len(cid.encode()) > MAX_CELL_ID_BYTES:
                    raise CampaignError(f"campaign group {g.name!r}: the cell id {cid[:40]!r}... has {len(cid.encode())} "
                                        f"bytes; at most {MAX_CELL_ID_BYTES} (a directory name, with room for "
                                        "'.log' and the names --force adds); use shorter grid values")
                cfg, d = _cell_config(g, base, values, seeds[k], recordings=recordings, geometry=geo)
                if geo is not None:
                    resolved = repr(dataclasses.replace(cfg, stages=()))
                    if resolved_geo.setdefault(resolved, geo.name) != geo.name:
                        raise CampaignError(f"campaign.geometry {geo.name!r} gives the same run configuration as "
                                            f"{resolved_geo[resolved]!r}; drop one of them")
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
    return cells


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
