"""Actuator/sensor layouts other than the default: the feedback rows come from the truss.

* For several layouts the collocated / noncollocated / hybrid rows equal an independent
  derivation from the names (the sensor ``v_<dof>`` of each actuator ``u_<dof>``).
* A 2-actuator / 6-sensor and a 4-actuator / 6-sensor truss run through ``control``;
  every design of the sweep used exactly the derived rows, and one sigma_y, sigma_u
  point of the 4-actuator layout is recomputed independently (python-control's ``lqr``
  and ``lqe`` in the ROM's own coordinates, ``scipy.linalg.solve_continuous_lyapunov``
  on the closed loop of Eqs. 36-38 assembled here by hand).
"""

from __future__ import annotations

import control as ct
import numpy as np
import pytest
import scipy.linalg

from harness.config import config_from_dict, rng_for
from harness.sim.truss import build_truss
from harness.stages.control import control, rom
from harness.stages.identify import identify
from harness.stages.impulse import impulse
from harness.stages.plant import plant
from moms.lqg import FEEDBACK_NAMES, feedback_sets

pytestmark = pytest.mark.numerics

#: name -> (actuators, extra sensors)
LAYOUTS = {
    "default": (("t9_z", "b6_z", "t3_z"), ("b9_x", "t7_z", "b4_z")),
    "2 act / 6 sensors": (("t9_z", "b6_z"), ("b9_x", "t7_z", "b4_z", "t5_z")),
    "4 act / 6 sensors": (("t9_z", "b6_z", "t3_z", "b8_z"), ("b9_x", "t7_z")),
    "1 act / 1 sensor": (("t9_x",), ()),
    "1 act / 8 sensors": (("b5_z",), ("t1_x", "t2_z", "b3_x", "t4_z", "b7_z", "t8_x", "b9_z")),
}
#: Short pipeline for the control-stage layouts (about 10 s each).
PIPELINE = {"impulse": {"duration_s": 2.5, "noise_rms_fraction": 0.05},
            "identification": {"hankel_block_rows": 150, "hankel_block_cols": 1000, "order_sweep_min": 68,
                               "order_sweep_max": 70},
            "control": {"n_rho": 3}}


def _truss_of(layout):
    act, extra = LAYOUTS[layout]
    cfg = config_from_dict({"truss": {"actuators": list(act), "extra_sensors": list(extra)}},
                           stages=("plant", "impulse"))
    return cfg, build_truss(cfg.truss.spec())


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_feedback_rows_come_from_the_truss(layout):
    cfg, t = _truss_of(layout)
    sensors = list(t.sensor_names)
    by_name = tuple(sensors.index("v_" + a.removeprefix("u_")) for a in t.actuator_names)  # independent: names
    assert t.collocated_rows == by_name
    fb = feedback_sets(t.collocated_rows, len(sensors))
    others = tuple(i for i in range(len(sensors)) if i not in by_name)
    assert fb["collocated"].rows == by_name
    assert fb["noncollocated"].rows == others
    assert fb["hybrid"].rows == by_name + others
    assert set(fb) == set(FEEDBACK_NAMES)


@pytest.fixture(scope="module", params=["2 act / 6 sensors", "4 act / 6 sensors"])
def controlled(request):
    act, extra = LAYOUTS[request.param]
    cfg = config_from_dict({**PIPELINE, "truss": {"actuators": list(act), "extra_sensors": list(extra)}},
                           stages=("plant", "impulse", "identify", "control"))
    p = plant(cfg)
    imp = impulse(p, cfg.impulse, rng=rng_for(cfg, "impulse-noise"), seed=cfg.seed)
    ident = identify(imp, p, cfg.identification)
    return {"layout": request.param, "cfg": cfg, "plant": p, "identify": ident,
            "control": control(ident.model, p, cfg.control)}


@pytest.mark.mujoco
@pytest.mark.slow
def test_control_runs_with_the_derived_rows(controlled):
    p, ctl, cfg = controlled["plant"], controlled["control"], controlled["cfg"]
    n_u = len(LAYOUTS[controlled["layout"]][0])
    assert p.feedback_set("collocated").rows == tuple(range(n_u))
    assert p.feedback_set("noncollocated").rows == tuple(range(n_u, 6))
    labels = {r.method for r in ctl.sweep}
    per_label = len(cfg.control.rom_sizes) * len(cfg.control.feedback_sets) * cfg.control.n_rho
    assert len(ctl.sweep) == sum(per_label if not m.startswith("full") else 3 * cfg.control.n_rho for m in labels)
    assert {r.feedback for r in ctl.sweep} == set(FEEDBACK_NAMES)
    assert sum(r.stable for r in ctl.sweep if r.feedback == "collocated") > 0


@pytest.mark.mujoco
@pytest.mark.slow
def test_one_sweep_point_recomputed_independently(controlled):
    """MOMS N_C = 12, collocated, rho = 1 (the grid's middle point): sigma_y, sigma_u of the sweep row
    against an independent continuous LQG + Lyapunov solution.

    Tolerance 1e-6 relative: both solve the same well-posed equations for a 12-state ROM;
    the sweep solves them in energy-scaled modal coordinates, this test in the ROM's own,
    where the truth's Lyapunov equation loses ~1e-7 (``moms.lqg`` docstring, measured)."""
    if controlled["layout"] != "4 act / 6 sensors":
        pytest.skip("one layout is enough for the independent recomputation")
    p, ctl, cfg = controlled["plant"], controlled["control"], controlled["cfg"]
    rho = float(cfg.control.rhos[1])
    row = next(r for r in ctl.sweep if r.method == "MOMS" and r.n_c == 12 and r.feedback == "collocated"
               and r.rho == rho)
    w = cfg.control.weights
    r_sys = rom(controlled["identify"].model, "MOMS", 12, msm_equation=cfg.control.msm_equation).system
    a, b, c = r_sys.a, r_sys.b, r_sys.c
    rows = list(range(4))  # collocated sensors of the 4 actuators, by construction of the truss's sensor list
    m_r = c[rows]
    k_lqr, _, _ = ct.lqr(a, b, w.q_weight * c.T @ c, rho**2 * w.r_weight * np.eye(4))
    g = -np.asarray(k_lqr)
    k_est, _, _ = ct.lqe(a, b, m_r, w.w_intensity * np.eye(4), w.v_intensity * np.eye(4))
    k_est = np.asarray(k_est)
    truth = p.truth.second_order.state_space()
    at, bt, ct_ = truth.a, truth.b, truth.c
    mt = ct_[rows]
    n = at.shape[0]
    a_c = np.block([[at, bt @ g], [k_est @ mt, a + b @ g - k_est @ m_r]])  # Eq. 36
    b_c = scipy.linalg.block_diag(bt, k_est)
    q = b_c @ scipy.linalg.block_diag(w.w_intensity * np.eye(4), w.v_intensity * np.eye(4)) @ b_c.T
    x = scipy.linalg.solve_continuous_lyapunov(a_c, -q)  # Eq. 38
    sigma_y = np.trace(ct_ @ x[:n, :n] @ ct_.T)  # Eq. 39
    sigma_u = np.trace(g @ x[n:, n:] @ g.T)  # Eq. 40
    assert row.stable
    assert row.sigma_y == pytest.approx(sigma_y, rel=1e-6)
    assert row.sigma_u == pytest.approx(sigma_u, rel=1e-6)


#: One actuator: the whole `harness run` (figures, report, closed loop) at a reduced length.
SINGLE_INPUT_RUN = """\
seed = 3
[truss]
actuators = ["t9_z"]
extra_sensors = {extra}
[impulse]
duration_s = 1.0
[identification]
hankel_block_rows = 100
hankel_block_cols = 400
[control]
n_rho = 3
rom_sizes = [12]
feedback_sets = {feedback}
[closed_loop]
cases = ["MOMS:12:collocated"]
duration_s = 0.3
rerun = "none"
"""


@pytest.mark.slow
@pytest.mark.mujoco
@pytest.mark.parametrize("extra, feedback", [
    (["b9_x", "t7_z", "b4_z", "b2_x", "t5_z", "b7_z", "t3_x"], ["collocated", "noncollocated"]),  # 1 in, 8 out
    ([], ["collocated"]),  # one input, one output (SISO)
], ids=["1 act + 7 extra sensors", "1 act, 1 sensor"])
def test_single_input_truss_runs_every_stage(tmp_path, extra, feedback):
    """A one-actuator truss through `harness run`, closed loop included (~15 s each on 2 cores): every
    single-input and single-output path (the impulse figure's 1-D axes array stopped the run before),
    and no Rerun warning from the disabled viewer (rerun = "none") at exit."""
    import json
    import subprocess
    import sys

    cfg = tmp_path / "one.toml"
    cfg.write_text(SINGLE_INPUT_RUN.format(extra=json.dumps(extra), feedback=json.dumps(feedback)))
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "harness", "run", "--config", str(cfg), "--out", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr and "Recording disabled" not in proc.stderr, proc.stderr[-2000:]
    assert json.loads((out / "manifest.json").read_text())["status"] == "complete"
    assert (out / "figures").is_dir() and any((out / "figures").glob("impulse*.png"))
    rows = (out / "closed_loop" / "covariance.csv").read_text().splitlines()
    assert len(rows) >= 2 and "MOMS" in rows[1]
