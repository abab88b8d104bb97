"""A free-free truss identified from MuJoCo impulse data, end to end (issue 10 item 4).

One ``harness run`` of the example ``models/free_free.toml`` (four inputs: three vertical,
one horizontal) at reduced sizes: 4 s of data at 5 % noise, ERA orders 78..82, one ROM
order and three rho values (~40 s on the shared 2-core machine). Checked against the truth
(scoring only): the rigid-body poles (acceptance: below 0.01 Hz), the identified rigid-body
residue at the driving points, MOMS's Mbar and Kbar (Eq. 15) against the Guyan reduction
of the truth's M, K, and finite LQG scores with small Riccati / Lyapunov residuals.

Tolerances: the identified Kbar and Mbar average thousands of noisy samples, so their
errors are below the 5 % per-sample noise (the same bound as the cantilever pipeline test
in ``tests/harness/test_run.py``; measured on the full 10 s example: Kbar 0.52 %, Mbar 0.36 %).
The rigid-body residue at the collocated pairs: same bound. Riccati residuals: the
free-free designs measured <= 3e-8 (``tests/moms/test_rigid.py``), 1e-6 here.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from harness import cli
from harness.config import ConfigError, config_from_dict, to_toml
from harness.io.artifacts import load_result, load_summary
from moms.mass_stiffness import RIGID_OMEGA_RAD_S
from moms.rigid import RIGID_MAX_HZ

pytestmark = pytest.mark.numerics

EXAMPLE = Path(__file__).resolve().parents[3] / "models" / "free_free.toml"
#: Cheaper than the example: shorter record, fewer ERA orders and ROMs, three rho values.
SHORT = {"seed": 5,
         "impulse": {"duration_s": 4.0},
         "identification": {"hankel_block_rows": 200, "hankel_block_cols": 2000, "order_sweep_min": 78,
                            "order_sweep_max": 82},
         "control": {"rom_sizes": [12], "table1_n_c": 12, "n_rho": 3, "rho_min": 0.01, "rho_max": 1.0,
                     "feedback_sets": ["collocated"]}}
NOISE_BOUND = 0.05
RICCATI_TOL = 1e-6
LYAPUNOV_TOL = 1e-12


def example(**override) -> dict:
    data = tomllib.loads(EXAMPLE.read_text())
    for key, value in override.items():
        data[key] = {**data.get(key, {}), **value} if isinstance(value, dict) else value
    return data


def test_three_vertical_inputs_cannot_reach_x_translation():
    data = example(truss={"actuators": ["t9_z", "b6_z", "t3_z"]})
    with pytest.raises(ConfigError, match=r"truss.actuators = .*no input reaches the rigid-body x translation") as e:
        config_from_dict(data)
    assert "\n" not in str(e.value)


def test_closed_loop_is_refused_before_work():
    data = example(stages=["plant", "impulse", "identify", "control", "closed_loop"])
    with pytest.raises(ConfigError, match=r"closed_loop.cases = .*drifts and turns"):
        config_from_dict(data)
    config_from_dict(example(stages=["plant", "impulse", "identify", "control", "closed_loop"],
                             closed_loop={"cases": []}))  # no case: nothing to refuse


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("free_free")
    cfg_file = tmp / "ff.toml"
    cfg_file.write_text(to_toml(config_from_dict(example(**SHORT))))
    out = tmp / "run"
    so, se = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(so), contextlib.redirect_stderr(se):
        rc = cli.main(["run", "--config", str(cfg_file), "--out", str(out)])
    assert rc == 0, se.getvalue()
    return out


def npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


@pytest.mark.mujoco
def test_run_completes_through_control(run):
    m = json.loads((run / "manifest.json").read_text())
    assert m["status"] == "complete"
    assert m["stages_done"] == ["plant", "impulse", "identify", "control"]
    f = load_summary(run).identify.rigid_body_pole_freq_hz
    assert len(f) >= 3 and max(f) < 0.01  # acceptance: rigid-body modes identified below 0.01 Hz
    # modes.csv: the ERA poles of the rigid-body cluster pair with rigid-body truth modes, never "spurious"
    with (run / "modes.csv").open() as fh:
        rows = [r for r in csv.DictReader(fh) if r["f_id_hz"] and float(r["f_id_hz"]) < RIGID_MAX_HZ]
    assert rows and all(r["spurious"] == "0" and "rigid-body" in r["reason"] for r in rows), rows
    # the report says what static completeness means with rigid-body modes
    report = (run / "report.md").read_text()
    assert "rigid-body cluster" in report and "elastic receptance" in report


@pytest.mark.mujoco
def test_rigid_modes_and_moms_against_guyan_of_the_truth(run):
    ident = load_result(run, "identify")
    t = npz(run / "truth.npz")
    K, M = t["K"], t["M"]
    dof = list(t["dof_names"])
    act = [dof.index(a.removeprefix("u_")) for a in t["actuator_names"]]
    oth = [i for i in range(K.shape[0]) if i not in act]
    T = np.zeros((K.shape[0], len(act)))
    T[act] = np.eye(len(act))
    T[oth] = -np.linalg.solve(K[np.ix_(oth, oth)], K[np.ix_(oth, act)])
    kbar, mbar = T.T @ K @ T, T.T @ M @ T  # Guyan (Eq. 7), rigid-body modes included
    mm = ident.moms
    assert mm.n_rigid == 3
    assert np.linalg.norm(mm.Kbar - kbar, 2) / np.linalg.norm(kbar, 2) < NOISE_BOUND
    assert np.linalg.norm(mm.Mbar - mbar, 2) / np.linalg.norm(mbar, 2) < NOISE_BOUND
    # rigid-body residue at the driving points against the truth's (basis-free product)
    w, phi = t["omega_rad_s"], t["Phi"]
    pu = t["B_force"].T @ phi[:, w < RIGID_OMEGA_RAD_S]
    r = ident.rigid.modes.phi_inputs
    assert np.linalg.norm(r @ r.T - pu @ pu.T, 2) / np.linalg.norm(pu @ pu.T, 2) < NOISE_BOUND


@pytest.mark.mujoco
def test_lqg_scores_finite_with_small_residuals(run):
    with (run / "lqg.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert rows
    for r in rows:
        assert r["stable"] in ("1", "True", "true"), r
        assert np.isfinite(float(r["sigma_y"])) and float(r["sigma_u"]) > 0
        assert float(r["riccati_residual"]) < RICCATI_TOL and float(r["lyapunov_residual"]) < LYAPUNOV_TOL


def test_kbar_is_zero_by_construction_with_one_input_per_rigid_motion():
    """Three inputs that reach the three rigid-body motions: K̄ is identically zero (Eq. 15, m = n_r) and so is
    the truth's Guyan K̄ (to round-off); the reports say so instead of the ratio of round-offs (100 %)."""
    from harness.config import TrussConfig
    from harness.sim.truss import build_truss, normal_modes
    from harness.stages.identify import KBAR_ZERO_TEXT, kbar_error_text, kbar_relative_error  # lazy: MuJoCo
    from moms.mass_stiffness import build_moms, guyan_stiffness
    from moms.types import NormalModes

    t = build_truss(TrussConfig(fixed_nodes=(), actuators=("t9_z", "b6_z", "t3_x")).spec())
    omega, phi = normal_modes(t.M, t.K)
    n = omega.size
    zeta = np.full(n, 1e-3)
    modes = NormalModes(omega_rad_s=omega, zeta=zeta, phi_sensors=t.C_vel @ phi, phi_inputs=t.B_force.T @ phi,
                        Xi=np.diag(2 * zeta * omega), collocated=np.array(t.collocated_rows), complexity=np.zeros(n))
    mm = build_moms(modes)
    assert mm.n_rigid == mm.n_retained == 3
    assert not mm.Kbar.any()  # identically zero, not small
    kbar_true = guyan_stiffness(t.K, t.actuator_dof)
    assert np.linalg.norm(kbar_true, 2) < 1e-6 * np.linalg.norm(t.K, 2)  # zero up to round-off
    assert np.linalg.norm(mm.Kbar - kbar_true, 2) / np.linalg.norm(kbar_true, 2) == pytest.approx(1.0)  # the defect
    err = kbar_relative_error(mm, kbar_true)
    assert np.isnan(err)
    assert kbar_error_text(100 * err) == KBAR_ZERO_TEXT and "by construction" in KBAR_ZERO_TEXT
    assert kbar_error_text(0.1234) == "0.123 %"
