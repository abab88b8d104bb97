"""The README's numbers of the default run, rendered from a stored extract of that run's summaries.

``docs/default_run.json`` is written from a finished default run (``write_extract``; the command is
``python -m harness.report.readme RUN_DIR``, which also rewrites the README's marked blocks). The
README's blocks between ``<!-- default-run:NAME -->`` and ``<!-- /default-run:NAME -->`` are exactly
``render_blocks`` of that file (tests/harness/report/test_readme.py), and the file records the hash of the default
configuration it was made with, so a changed default, a hand-edited README number or a stale
extract fails the test until the run is redone. The extract is a ``DefaultRunExtract`` (typed
summaries, ``harness.io.artifacts.load_summary``), stored as JSON (``harness.jsonable``) and read
back by ``load_extract``.
"""

from __future__ import annotations

import hashlib
import json
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

from harness.config import Config, to_toml
from harness.io.artifacts import load_summary
from harness.io.rundir import read_manifest, write_text
from harness.jsonable import JSON_FORM, KEYED, from_json, to_json
from harness.stages.paper import PAPER_TABLE2
from harness.stages.closed_loop_summary import CaseSummary, ChecksSummary
from harness.stages.identify import IdentifySummary
from moms.methods import Method
from moms.reduction import Table2Row

#: Where the extract lives, relative to the repository root.
EXTRACT = Path("docs") / "default_run.json"
README = Path("README.md")
#: The README's generated blocks, in order.
BLOCKS = ("identification", "table2", "closed-loop")
#: Table 2's rows as the README shows them: (manifest model name, README label).
TABLE2_ROWS = ((Method.FULL.label, "full order"), (Method.MOMS.label, "MOMS"), (Method.MT_MSV.label, "MT-MSV"),
               (Method.BR.label, "balanced reduction"), (Method.MT_MSM.label, "MT-MSM (Eq. 28)"))


@dataclass(frozen=True, eq=False)
class PackageVersion:
    """One entry of the manifest's ``versions`` (``{package: version}`` in JSON).

    Attributes
    ----------
    package : the package's name.
    version : its version text.
    """

    package: str
    version: str


@dataclass(frozen=True, eq=False)
class DefaultRunExtract:
    """What the README shows of the default run (``docs/default_run.json``).

    Attributes
    ----------
    checks : the run's closed-loop verdict.
    closed_loop : its cases' summaries.
    config_sha256 : SHA-256 of the configuration the run was made with (``default_config_hash``).
    identify : the identification's summary.
    seed : the run's seed.
    table2 : Table 2's rows.
    versions : the versions of the packages the run used.
    """

    checks: ChecksSummary
    closed_loop: tuple[CaseSummary, ...]
    config_sha256: str
    identify: IdentifySummary
    seed: int
    table2: tuple[Table2Row, ...]
    versions: tuple[PackageVersion, ...] = field(metadata={JSON_FORM: KEYED})


def default_config_hash() -> str:
    """SHA-256 of the default configuration's TOML (what a default run writes as its config.toml)."""
    return hashlib.sha256(to_toml(Config()).encode()).hexdigest()


def extract(run_dir: Path) -> DefaultRunExtract:
    """The README's numbers from a finished default run (its manifest's status and its stored summaries).

    Parameters
    ----------
    run_dir : a complete run of the default configuration.
    """
    m = read_manifest(run_dir)
    if m is None or m.get("status") != "complete":
        raise ValueError(f"{run_dir}: not a complete run (manifest status {None if m is None else m.get('status')})")
    if hashlib.sha256((run_dir / "config.toml").read_bytes()).hexdigest() != default_config_hash():
        raise ValueError(f"{run_dir}: its config.toml is not the default configuration")
    s = load_summary(run_dir)
    return DefaultRunExtract(config_sha256=default_config_hash(), seed=m["seed"],
                             versions=tuple(PackageVersion(package=k, version=v) for k, v in m["versions"].items()),
                             identify=s.identify, table2=s.control.table2, closed_loop=s.closed_loop, checks=s.checks)


def load_extract(path: Path) -> DefaultRunExtract:
    """The extract stored at ``path`` (``docs/default_run.json``).

    Parameters
    ----------
    path : the JSON file ``main`` wrote.
    """
    return from_json(DefaultRunExtract, json.loads(path.read_text()))


def _identification(x: DefaultRunExtract) -> str:
    i = x.identify
    missed = ", ".join(str(m) for m in i.missed_truth_modes) or "none"
    return (f"ERA order {i.order}: {i.n_modes_identified} modes identified (truth modes not found: {missed}), "
            f"{i.n_rejected_poles} poles rejected, {len(i.spurious_kept)} spurious kept; frequency error "
            f"≤ {i.max_abs_freq_err_percent:.3f} % (median {i.median_abs_freq_err_percent:.4f} %), damping-ratio "
            f"error ≤ {i.max_abs_zeta_err:.2g} (median {i.median_abs_zeta_err:.2g}); K̄ within "
            f"{i.Kbar_rel_err_percent:.3f} % of the truth's Guyan K̄, converged from order "
            f"{i.kbar_converged_order} on; static completeness error of the full identified model (Eq. 29) "
            f"**{i.static_completeness_percent_norm_difference:.4f} %** (difference of norms, the paper's measure; "
            f"paper {PAPER_TABLE2[('Full order', 70)]} %), {i.static_completeness_percent_error_norm:.4f} % "
            "(norm of the difference).")


def _table2(x: DefaultRunExtract) -> str:
    rows = {(r.model, r.n_c): r for r in x.table2}
    sizes = sorted({r.n_c for r in x.table2 if r.model != "Full order"}, reverse=True)

    def cell(r: Table2Row | None) -> str:
        if not r:
            return ""
        paper = PAPER_TABLE2.get((r.model, r.n_c))
        return (f"{r.percent_norm_difference:.4f} / {r.percent_error_norm:.4f}"
                + (f" [{paper}]" if paper is not None else ""))

    lines = ["| model | " + " | ".join(f"N_C = {n}" for n in sizes) + " |", "|---|" + "---|" * len(sizes)]
    for name, label in TABLE2_ROWS:
        if name == "Full order":  # one row at its own order, shown in the first column
            full = next(r for r in x.table2 if r.model == name)
            cells = [cell(full)] + [""] * (len(sizes) - 1)
            label = f"{label} ({full.n_c})"
        else:
            cells = [cell(rows.get((name, n))) for n in sizes]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _closed_loop(x: DefaultRunExtract) -> str:
    lines = ["| case | σ_y (b) sampled | (c) MuJoCo | long twin ± SE | MuJoCo − twin ± SE | estimate ± SE | "
             "σ_u (b) | (c) | long twin ± SE | estimate ± SE | verdict | detects (σ_y: plain / paired / long twin) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in x.closed_loop:
        s = c.simulated
        if s is None:
            lines.append(f"| {c.method}, N_C = {c.n_c}, {c.feedback} | {c.status} |" + " |" * 10)
            continue
        y, u, d, lt = s.sigma_y, s.sigma_u, s.detectable_of("sigma_y"), s.long_twin
        lines.append(
            f"| {c.method}, N_C = {c.n_c}, {c.feedback} | {y.analytic_sampled:.5g} | {y.simulated:.4g} | "
            f"{y.long_twin:.5g} ± {100 * lt.rel_se_sigma_y:.2f} % | {y.difference:+.2g} ± "
            f"{y.difference_se:.2g} | {y.estimate:.5g} ± {y.estimate_se:.2g} | {u.analytic_sampled:.5g} | "
            f"{u.simulated:.4g} | {u.long_twin:.5g} ± {100 * lt.rel_se_sigma_u:.2f} % | {u.estimate:.6g} ± "
            f"{u.estimate_se:.2g} | {s.verdict} | {100 * d.plain:.2g} / {100 * d.paired:.2g} / "
            f"{100 * d.long_twin:.2g} % |")
    lines.append("")
    lines.append(f"Run verdict: **{x.checks.verdict}** ({len(x.checks.failed)} failed checks; "
                 f"family-wise false-alarm rate {100 * x.checks.family_alpha:g} %). Cause of a MuJoCo − twin "
                 "difference: " + "; ".join(f"{c.method} {c.n_c}: {c.simulated.cause}" for c in x.closed_loop
                                            if c.simulated is not None) + ".")
    return "\n".join(lines)


def render_blocks(x: DefaultRunExtract) -> dict[str, str]:
    """Markdown of each README block from an extract.

    Parameters
    ----------
    x : the extract (``extract``, or ``load_extract`` of ``docs/default_run.json``).
    """
    return {"identification": _identification(x), "table2": _table2(x), "closed-loop": _closed_loop(x)}


def block_pattern(name: str) -> re.Pattern:
    """The regular expression of README block ``name`` (its body is group 1).

    Parameters
    ----------
    name : one of ``BLOCKS``.
    """
    return re.compile(rf"<!-- default-run:{re.escape(name)} -->\n(.*?)<!-- /default-run:{re.escape(name)} -->",
                      re.DOTALL)


def readme_blocks(text: str) -> dict[str, str]:
    """The bodies of the README's generated blocks.

    Parameters
    ----------
    text : README.md's text.
    """
    out = {}
    for name in BLOCKS:
        m = block_pattern(name).search(text)
        if m is None:
            raise ValueError(f"README has no block <!-- default-run:{name} -->")
        out[name] = m.group(1).rstrip("\n")
    return out


def rewrite_readme(text: str, blocks: dict[str, str]) -> str:
    """README text with every generated block replaced by ``blocks``.

    Parameters
    ----------
    text : README.md's text.
    blocks : Markdown per block name.
    """
    for name in BLOCKS:
        pat = block_pattern(name)
        if pat.search(text) is None:
            raise ValueError(f"README has no block <!-- default-run:{name} -->")
        text = pat.sub(lambda _m: f"<!-- default-run:{name} -->\n{blocks[name]}\n<!-- /default-run:{name} -->", text)
    return text


def main(argv: list[str]) -> int:
    """``python -m harness.report.readme RUN_DIR [REPO]``: write the extract and rewrite the README blocks.

    Parameters
    ----------
    argv : [run directory, repository root (default .)].
    """
    run_dir, root = Path(argv[0]), Path(argv[1] if len(argv) > 1 else ".")
    x = extract(run_dir)
    write_text(root / EXTRACT, json.dumps(to_json(x), indent=1, sort_keys=True) + "\n")
    readme = root / README
    write_text(readme, rewrite_readme(readme.read_text(), render_blocks(x)))
    print(f"wrote {root / EXTRACT} and the {len(BLOCKS)} blocks of {readme}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
