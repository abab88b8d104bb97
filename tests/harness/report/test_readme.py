"""The README's numbers of the default run cannot drift from the program's (issue 18, item 6).

Oracles:
* ``docs/default_run.json`` was extracted from a run of the *current* default configuration: its
  recorded hash equals the hash of ``to_toml(Config())`` (a changed default fails until the run is
  redone with ``python -m harness.report.readme RUN_DIR``).
* The README's generated blocks (identification, Table 2, closed loop) are exactly what
  ``harness.report.readme.render_blocks`` makes of that file: a hand-edited number fails.
* The extract's default run passed every closed-loop check (the acceptance: exit 0), its long-twin
  rows have SE <= 0.5 % of sigma, and its cause diagnosis is reported ("not significant" here).
* The rewrite is idempotent and touches nothing outside the blocks.

Not covered: re-running the default configuration in CI (minutes); ``tests/test_reference.py`` holds a
short configuration's numbers bit for bit against the program.
"""

from __future__ import annotations

import json
from pathlib import Path

from harness.jsonable import to_json
from harness.report import readme

ROOT = Path(__file__).resolve().parents[3]


def load():
    return readme.load_extract(ROOT / readme.EXTRACT), (ROOT / readme.README).read_text()


def test_extract_is_of_the_current_default_configuration():
    x, _ = load()
    assert x.config_sha256 == readme.default_config_hash(), (
        "the default configuration changed since docs/default_run.json was made: run `harness run` and "
        "`python -m harness.report.readme <run>`")


def test_readme_blocks_are_the_rendered_extract():
    x, text = load()
    assert readme.readme_blocks(text) == readme.render_blocks(x)


def test_default_run_passed_with_the_stated_precision():
    x, _ = load()
    assert x.checks.verdict == "passed" and not x.checks.failed
    for case in x.closed_loop:
        lt = case.simulated.long_twin
        assert lt.rel_se_sigma_y <= 0.005 and lt.rel_se_sigma_u <= 0.005
        assert case.simulated.cause == "not significant"  # the pooled -1e-4 of sigma_y is below one case's power


def test_rewrite_touches_only_the_blocks():
    x, text = load()
    blocks = readme.render_blocks(x)
    again = readme.rewrite_readme(text, blocks)
    assert again == text
    changed = readme.rewrite_readme(text, {k: "X" for k in readme.BLOCKS})
    assert readme.readme_blocks(changed) == {k: "X" for k in readme.BLOCKS}
    strip = text
    for k in readme.BLOCKS:
        strip = readme.block_pattern(k).sub("", strip)
    for k in readme.BLOCKS:
        changed = readme.block_pattern(k).sub("", changed)
    assert changed == strip  # everything outside the blocks is unchanged


def test_extract_file_is_the_json_form_of_its_typed_extract():
    """docs/default_run.json reads back as a DefaultRunExtract whose JSON form is the file, key for key."""
    x, _ = load()
    stored = json.loads((ROOT / readme.EXTRACT).read_text())
    assert json.dumps(to_json(x), sort_keys=True) == json.dumps(stored, sort_keys=True)
    assert x.identify.order == stored["identify"]["order"] and isinstance(x.identify.rejected, tuple)
