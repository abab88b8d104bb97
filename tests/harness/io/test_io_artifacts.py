"""Round trips: every stage result written to a run directory loads back equal to what was written.

The stages run in process on a small configuration (about 15 s); each result is written
with ``harness.io.artifacts`` and loaded back. Equality is exact (``codec.equal``: same
keys, shapes, dtypes and values, NaN equal to NaN): files hold the float64 bits.
The user-facing files (truth.npz, markov.npz, modal.npz, CSV tables) are checked
against the result fields they are written from.
"""

from __future__ import annotations

import csv
import dataclasses
import json

import numpy as np
import pytest

from harness.config import config_from_dict, rng_for, to_toml
from harness.io import artifacts, codec
from harness.io.rundir import CONFIG, RunDir
from harness.jsonable import from_json, to_json
from harness.run import checks_summary, failed_checks
from harness.stages.closed_loop import CHECKS, closed_loop
from harness.stages.closed_loop_summary import CaseSummary, ChecksSummary
from harness.stages.control import ControlSummary, control
from harness.stages.identify import IdentifySummary, identify
from harness.stages.impulse import ImpulseSummary, impulse
from harness.stages.plant import PlantSummary, plant
from moms.lqg import FEEDBACK_NAMES

pytestmark = pytest.mark.mujoco

SMALL = {
    "seed": 5,
    "impulse": {"duration_s": 1.5},
    "identification": {"hankel_block_rows": 100, "hankel_block_cols": 600, "order_sweep_min": 68,
                       "order_sweep_max": 70},
    "control": {"n_rho": 3, "methods": ["MOMS", "MT-MSM"], "feedback_sets": ["collocated", "hybrid"]},
    "closed_loop": {"cases": ["MOMS:12:collocated", "MT-MSM:2:noncollocated"], "duration_s": 0.2,
                    "burn_in_s": 0.1, "n_batches": 4, "rho": 1e-3, "rerun": "none"},
}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    cfg = config_from_dict(SMALL)
    run = RunDir(tmp_path_factory.mktemp("roundtrip"))
    (run.root / CONFIG).write_text(to_toml(cfg))
    p = plant(cfg)
    imp = impulse(p, cfg.impulse, rng=rng_for(cfg, "impulse-noise"), seed=cfg.seed)
    ident = identify(imp, p, cfg.identification)
    ctl = control(ident.model, p, cfg.control)
    cl = closed_loop(ident.model, p, cfg.closed_loop, cfg.control, rngs=lambda s: rng_for(cfg, s))
    artifacts.write_plant(run, p)
    artifacts.write_impulse(run, imp)
    artifacts.write_identify(run, ident, p, imp)
    artifacts.write_control(run, ctl)
    artifacts.write_closed_loop(run, cl)
    return {"cfg": cfg, "run": run, "plant": p, "impulse": imp, "identify": ident, "control": ctl, "closed_loop": cl}


def test_plant_round_trip(written):
    p, q = written["plant"], artifacts.load_plant(written["run"].root)
    assert codec.equal(p.truth, q.truth)
    assert q.mjcf == p.mjcf
    assert q.feedback == p.feedback
    np.testing.assert_array_equal(q.truss.K, p.truss.K)
    assert q.mujoco_plant.model.nv == p.mujoco_plant.model.nv
    np.testing.assert_array_equal(q.mujoco_plant.damping_n_s_m, p.mujoco_plant.damping_n_s_m)


@pytest.mark.parametrize("stage", ["impulse", "identify", "control", "closed_loop"])
def test_result_round_trip(written, stage):
    loaded = artifacts.load_result(written["run"].root, stage)
    assert type(loaded) is type(written[stage])
    assert codec.equal(loaded, written[stage])


def test_closed_loop_round_trip_holds_both_outcomes(written):
    """The small config has one simulated and one unstable case: both kinds survive the round trip."""
    cases = artifacts.load_result(written["run"].root, "closed_loop").cases
    assert [c.status for c in cases] == ["simulated", "unstable"]
    assert cases[0].rows[0].quantity == "sigma_y" and cases[1].rows == ()
    assert all(r.predicted_std_error > 0 for r in cases[0].rows)  # the traces' and every channel's (S = e_i e_i^T)


def test_user_files_hold_the_result_fields(written):
    root, imp, ident = written["run"].root, written["impulse"], written["identify"]
    with np.load(root / "markov.npz") as f:  # plain numpy, no pickle
        for k in ("Y_clean", "Y_noisy", "Y_exact_zoh", "noise_rms"):
            np.testing.assert_array_equal(f[k], getattr(imp, k))
        assert float(f["dt_s"]) == imp.dt_s and int(f["seed"]) == 5
    with np.load(root / "truth.npz") as f:
        np.testing.assert_array_equal(f["K"], written["plant"].truth.K)
    with np.load(root / "modal.npz") as f:
        np.testing.assert_array_equal(f["omega_rad_s"], ident.modes.omega_rad_s)
        np.testing.assert_array_equal(f["truth_mode"], ident.score.match.truth_index + 1)
    with open(root / "lqg.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(written["control"].sweep)
    assert [float(r["sigma_y"]) for r in rows] == [r.sigma_y for r in written["control"].sweep]


def test_modes_csv_lists_every_era_mode_and_pole_with_its_decision(written):
    root, ident = written["run"].root, written["identify"]
    sel, em, real = ident.selection, ident.score.era_match, ident.realization
    with open(root / "modes.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == artifacts.MODES_COLUMNS
    assert len(rows) == sel.n_modes + len(real.rejected)
    modes, poles = rows[:sel.n_modes], rows[sel.n_modes:]
    assert [int(r["kept"]) for r in modes] == sel.kept.astype(int).tolist()
    assert [r["reason"] for r in modes] == list(sel.reasons)
    assert all(r["reason"] for r in modes if r["kept"] == "0") and all(r["reason"] for r in poles)
    assert [int(r["mode"]) for r in modes if r["kept"] == "1"] == list(range(1, ident.modes.n_modes + 1))
    assert [int(r["truth_mode"]) for r in modes] == (em.truth_index + 1).tolist()
    assert [int(r["spurious"]) for r in modes] == em.is_spurious.astype(int).tolist()
    np.testing.assert_allclose([float(r["f_id_hz"]) for r in modes if r["kept"] == "1"],
                               ident.modes.omega_rad_s / (2 * np.pi), rtol=1e-6)
    with np.load(root / "era.npz") as f:
        np.testing.assert_array_equal(f["kept"], sel.kept)
        assert f["drop_reason"].tolist() == list(sel.reasons)


def test_loading_the_wrong_type_is_refused(written):
    from harness.stages.impulse import ImpulseResult

    with pytest.raises(codec.CodecError, match="not a harness.stages.impulse.ImpulseResult"):
        codec.load(written["run"].root / "results" / "identify.npz", ImpulseResult)


def _run_summary(written) -> artifacts.RunSummary:
    cl = written["closed_loop"]
    return artifacts.RunSummary(plant=written["plant"].summary(), impulse=written["impulse"].summary(),
                                identify=written["identify"].summary(), control=written["control"].summary(),
                                closed_loop=cl.summary(), checks=checks_summary(cl))


def test_summaries_load_back_as_the_dataclasses_with_equal_fields(written, tmp_path):
    """results/summary.npz holds every stage's typed summary: it loads back as the same classes, every
    field equal (codec.equal: same keys, dtypes, values), and its JSON form (the manifest's) is unchanged."""
    s = _run_summary(written)
    run = RunDir(tmp_path)
    artifacts.save_summary(run, s)
    t = artifacts.load_summary(tmp_path)
    assert (type(t.plant), type(t.impulse), type(t.identify), type(t.control), type(t.checks)) == (
        PlantSummary, ImpulseSummary, IdentifySummary, ControlSummary, ChecksSummary)
    assert [type(c) for c in t.closed_loop] == [CaseSummary, CaseSummary]
    assert codec.equal(s, t)
    for name in ("plant", "impulse", "identify", "control", "checks"):
        a, b = getattr(s, name), getattr(t, name)
        for f in dataclasses.fields(a):  # field by field (NaN shown as NaN by json)
            assert json.dumps(to_json(getattr(a, f.name))) == json.dumps(to_json(getattr(b, f.name))), f.name
    assert t.identify.order == written["identify"].realization.order
    assert t.identify.missed_truth_modes == s.identify.missed_truth_modes
    assert t.control.table2[0].model == written["control"].table2[0].model
    simulated, unstable = t.closed_loop
    assert simulated.simulated.sigma_y.simulated == written["closed_loop"].cases[0].rows[0].simulated
    assert unstable.simulated is None and unstable.spectral_radius > 1
    assert json.dumps(to_json(t)) == json.dumps(to_json(s))
    assert codec.equal(from_json(artifacts.RunSummary, json.loads(json.dumps(to_json(s)))), s)


def test_summary_json_keeps_the_manifest_layout(written):
    """The JSON form of a case: label first; an unstable case has no figures of a simulated one; the
    detectable errors are keyed by quantity and check (harness.stages.verdicts.CHECKS)."""
    simulated, unstable = (to_json(c) for c in written["closed_loop"].summary())
    assert list(unstable) == ["method", "n_c", "feedback", "rho", "status", "spectral_radius"]
    assert list(simulated)[:6] == ["method", "n_c", "feedback", "rho", "status", "start"]
    assert "failure" not in simulated and "spectral_radius" not in simulated and "simulated" not in simulated
    assert list(simulated["detectable"]) == ["sigma_y", "sigma_u"]
    assert tuple(simulated["detectable"]["sigma_y"]) == CHECKS
    assert list(to_json(written["plant"].summary())["feedback_rows"]) == list(FEEDBACK_NAMES)
    assert isinstance(simulated["cause_ci"], list) and len(simulated["cause_ci"]) == 2


def test_a_run_without_stored_summaries_is_refused_clearly(written, tmp_path):
    """A run directory of an older harness (a manifest, no results/summary.npz) names what is missing; a
    file of another type is refused by its stored type name."""
    (tmp_path / "manifest.json").write_text(json.dumps({"status": "complete", "summary": {}}))
    with pytest.raises(codec.CodecError, match="no stored summaries .*older harness"):
        artifacts.load_summary(tmp_path)
    with pytest.raises(codec.CodecError, match="no stored summaries"):
        failed_checks(tmp_path)
    with pytest.raises(codec.CodecError, match="not a harness.io.artifacts.RunSummary"):
        codec.load(written["run"].root / "results" / "identify.npz", artifacts.RunSummary)


@dataclasses.dataclass(frozen=True, eq=False)
class _Leaf:
    a: np.ndarray
    z: complex
    name: str
    opt: float | None


@dataclasses.dataclass(frozen=True)
class _Row:
    k: int
    x: float | None
    s: str


@dataclasses.dataclass(frozen=True, eq=False)
class _Tree:
    leaf: _Leaf
    leaves: tuple[_Leaf, ...]
    rows: tuple[_Row, ...]
    names: tuple[str, ...]
    empty: tuple[int, ...]
    maybe: _Leaf | None


def test_codec_round_trips_every_supported_shape(tmp_path):
    t = _Tree(leaf=_Leaf(np.arange(6.0).reshape(2, 3), 1 - 2j, "a", None),
              leaves=(_Leaf(np.array([np.nan, np.inf]), 0j, "", 2.5), _Leaf(np.zeros((0, 3)), 1j, "ü", None)),
              rows=(_Row(1, None, "x"), _Row(2, 3.5, "")), names=("p", "qq"), empty=(), maybe=None)
    codec.save(tmp_path / "t.npz", t)
    u = codec.load(tmp_path / "t.npz", _Tree)
    assert codec.equal(t, u)
    assert u.rows == t.rows and u.names == ("p", "qq") and u.empty == () and u.maybe is None
    assert u.leaf.opt is None and u.leaves[0].opt == 2.5 and u.leaves[1].name == "ü"
    with np.load(tmp_path / "t.npz", allow_pickle=False) as f:
        assert all(f[k].dtype != object for k in f.files)


def test_codec_refuses_what_it_cannot_store_without_pickle(tmp_path):
    with pytest.raises(TypeError, match="without pickling"):
        codec.save(tmp_path / "x.npz", _Leaf(np.array([object()]), 0j, "", None))
    with pytest.raises(TypeError, match="without pickling"):
        codec.save(tmp_path / "y.npz", _Leaf(np.array(2**70), 0j, "", None))


def test_control_in_two_processes_equals_one(written):
    """The sweeps on two worker processes give the same result, bit for bit (harness.parallel)."""
    two = control(written["identify"].model, written["plant"], written["cfg"].control, workers=2)
    assert codec.equal(two, written["control"])
