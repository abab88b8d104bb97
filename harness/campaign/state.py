"""A campaign directory: its layout, cell statuses, ``campaign.json`` and what may be deleted in it.

``DIR/campaign.json`` holds the campaign and every cell's status; ``DIR/cells/<cell-id>/`` is each
cell's run directory and ``DIR/logs/<cell-id>.log`` its log; ``DIR/cells.csv``, ``DIR/summary.md``
and ``DIR/figures/`` are the aggregation (``harness.campaign.aggregate``). A ``--out`` that is not
new, empty or a campaign of this harness is refused before anything is written.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

from harness.campaign.spec import Campaign, CampaignError
from harness.config import Config, to_toml
from harness.io.ownership import held_locks, remove_owned
from harness.io.rundir import CONFIG, LOCK, PARTIAL, RunDirError, read_manifest, write_text

CAMPAIGN_JSON = "campaign.json"
CELLS_CSV = "cells.csv"
SUMMARY_MD = "summary.md"
#: The claims x setting matrix (``harness.report.geometry.matrix_csv``), beside ``cells.csv``.
CLAIMS_MATRIX_CSV = "claims_matrix.csv"
CELLS = "cells"
LOGS = "logs"
FIGURES = "figures"
#: ``campaign.json``'s ``format``.
CAMPAIGN_FORMAT = "moms-harness-campaign/1"
#: Default campaign directory.
DEFAULT_OUT = Path("recordings/campaign")
#: Cell statuses (those of the manifest, plus ``pending`` and ``cancelled`` for cells never finished).
PENDING, COMPLETE, FAILED, INTERRUPTED, CANCELLED = "pending", "complete", "failed", "interrupted", "cancelled"
#: A cell's manifest status while its run is under way.
RUNNING = "running"


@dataclass(frozen=True)
class CellOutcome:
    """What a worker reports of one cell: status, error (or ``None``), wall time in s, where it ran."""

    cell_id: str
    status: str
    error: str | None
    wall_s: float
    pid: int
    host: str


#: What a campaign directory holds besides temporaries (``harness.io.rundir.PARTIAL``): anything else is not ours.
CAMPAIGN_ENTRIES = (CAMPAIGN_JSON, CELLS_CSV, SUMMARY_MD, CLAIMS_MATRIX_CSV, CELLS, LOGS, FIGURES, LOCK)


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
    if read_json(out / CAMPAIGN_JSON).get("format") != CAMPAIGN_FORMAT:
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


def cell_status(cell_dir: Path) -> str:
    """A cell's status from its manifest (``pending`` without one).

    Parameters
    ----------
    cell_dir : the cell's run directory.
    """
    m = read_manifest(cell_dir)
    return PENDING if m is None else str(m.get("status"))


class CampaignState:
    """``campaign.json``: the campaign and every cell's status, rewritten atomically after each change."""

    def __init__(self, root: Path, camp: Campaign) -> None:
        self.root, self.camp = root, camp
        old = read_json(root / CAMPAIGN_JSON)
        old_cells = old.get("cells", {}) if old.get("format") == CAMPAIGN_FORMAT else {}
        self.cells: dict[str, dict] = {}
        for c in camp.cells:
            prev = old_cells.get(c.cell_id, {})
            self.cells[c.cell_id] = {
                "group": c.group, "values": {k: v for k, v in c.values}, "seed_index": c.seed_index, "seed": c.seed,
                "stages": list(c.config.stages), "status": cell_status(root / CELLS / c.cell_id),
                "error": prev.get("error"), "wall_s": prev.get("wall_s"), "attempts": prev.get("attempts", 0),
                "pid": prev.get("pid"), "host": prev.get("host")}
        self.started = time.time()
        self.write()

    def record(self, o: CellOutcome) -> None:
        """Store a finished cell's outcome (its manifest's status wins over the reported one)."""
        c = self.cells[o.cell_id]
        status = cell_status(self.root / CELLS / o.cell_id)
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
                           "grid": {k: list(v) for k, v in g.grid},
                           **({} if g.geometries is None else {"geometries": list(g.geometries)})} for g in camp.groups],
               **({"geometries": [{"name": x.name, "description": x.description, "overrides": x.overrides}
                                  for x in camp.geometries]} if camp.geometries else {}),
               "counts": self.counts(), "cells": self.cells}
        write_text(self.root / CAMPAIGN_JSON, json.dumps(doc, indent=1, default=str) + "\n")

    def counts(self) -> dict[str, int]:
        """Number of cells per status."""
        out: dict[str, int] = {}
        for c in self.cells.values():
            out[c["status"]] = out.get(c["status"], 0) + 1
        return out


def read_json(p: Path) -> dict:
    """The JSON object in ``p``, or ``{}`` if it is missing, unreadable or not an object.

    Parameters
    ----------
    p : the file.
    """
    try:
        d = json.loads(p.read_text())
    except (OSError, ValueError):
        return {}
    return d if isinstance(d, dict) else {}

