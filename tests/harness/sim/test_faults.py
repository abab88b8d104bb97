"""The closed-loop checks tested by the faults they must catch (issue 18, item 5).

Each fault is injected into the real closed-loop stage (``harness.stages.closed_loop.run_case``
with ``faults=harness.sim.faults.LoopFaults(...)``: the MuJoCo loop, its twin and the long twin
run with the fault where it lives; the analysis does not know of it), on MOMS:24:collocated with
the exact modes (what a perfect identification gives), 5 s simulated from a stationary start.

Oracles, per check and per sigma_y / sigma_u row:
* the fault's effect on sigma from the faulted *linear* loop (``harness.sim.faults.linear_effect``:
  the faulted truth and controller, discrete Lyapunov): what MuJoCo and the twins run differently
  for the paired check, what the twins run against the analysis for the long-twin check, the
  total for the plain check;
* the trajectory check's expected NRMS from the faulted and the nominal linear loop stacked on the
  same noise (exact stationary covariance of their output difference, ``expected_nrms``);
* where the effect exceeds the check's own stated detectable size (its 95 %-power size, item 2),
  the verdict must be "failed"; below it, the row must say so: "passed (detects >= x %)" with
  x above the effect (the report's "below this check's power"), never a silent pass.
Every fault listed in the issue fails at least one check (case verdict "failed"); the shared
one-tick-late controller update, 0.85 % of sigma_y, is below every check's power at 5 s and
0.5 % long-twin SE and is asserted to be reported so. The unmodified loop passes every check.
A sign flip of a fed-back sensor makes the loop unstable (no stationary sigma; over 5 s its
sigma grows by a finite amount that the plain check may or may not see): there the trajectory
check must fail.

Measured at this length (seed 1818; effect on sigma_y / sigma_u from the faulted linear loop, the failing
checks of the sigma_y / sigma_u rows, and the detectable sizes the run stated for them):

=====================================  =================  ====================================================
fault                                  effect y / u       fails (detectable size at 5 s)
=====================================  =================  ====================================================
sensor noise x2 (shared)               +56 % / +268 %     long_twin y, u (2.6 %, 1.4 %); plain y, u (71 %, 37 %)
feedback sensor sign flipped           unstable           trajectory y, u (NRMS 1.2, 0.45 vs 0.2); paired y
monitored sensor sign flipped          0 / 0              trajectory y (NRMS 0.56); every other check: no effect
stiffness x1.05 (MuJoCo)               +2.4 % / -0.18 %   trajectory y, u (1.2, 0.41); paired y (unpaired)
controller fed the wrong row (shared)  +39 % / -4.0 %     long_twin y, u (2.6 %, 1.4 %); plain below power (71 %)
update one tick late (MuJoCo)          +0.85 % / +0.45 %  trajectory u (0.49); paired below power (12 %, 3.1 %)
actuator gain x0.5 (MuJoCo)            -66 % / -5.8 %     paired y (82 %), trajectory y (0.47)
modal damping x3 (MuJoCo)              -42 % / -3.1 %     paired y (45 %), trajectory y (0.40)
update one tick late (shared)          +0.85 % / +0.45 %  none: below long_twin's 2.6 % / 1.4 %, reported so
=====================================  =================  ====================================================

(The paired check's detectable size grows with the fault: a different plant decorrelates MuJoCo from its
twin; the trajectory check is the one that sees such faults whatever their effect on sigma.)

Cause diagnosis (item 4): an artificial amplitude-scaled nonlinearity (actuator force
f -> f + c f^3, relative force error c f^2 ~ 1 % at the paper's W) is attributed to amplitude
(its 99 % interval of the exponent in W above 1/2, near the perturbation prediction 1 for a
variance: measured 1.04 [1.02, 1.06]), a constant 5 % stiffness error to "not amplitude"
(measured -0.002 [-0.011, 0.006]).

Run time (measured on the shared 2-core machine): 38 s for the 13 tests at load average ~2.5 (2.2-4.6 s
each), 56 s at load ~4, 245 s at load ~10; hence ``slow`` as a module. The fixture plans the case once.
"""

from __future__ import annotations

import csv

import numpy as np
import pytest
import scipy.linalg

from harness.campaign import aggregate, spec, state
from harness.io.artifacts import load_result
from harness.report.campaign import verdict_counts
from harness import cli
from harness.config import config_from_dict, parse_case, rng_for
from harness.io.rundir import RunDir
from harness.progress import Reporter
from harness.run import failed_checks, simulate_cases
from harness.sim import faults as sim_faults
from harness.sim.faults import LoopFaults
from harness.stages import closed_loop as stage
from harness.stages import verdicts as checks
from harness.stages.identify import IdentifiedModel
from harness.stages.plant import plant as plant_stage
from moms import lqg, mass_stiffness
from conftest import exact_modes

pytestmark = [pytest.mark.mujoco, pytest.mark.slow]

CASE = "MOMS:24:collocated"
DURATION_S = 5.0
SEED = 1818
#: The issue's faults; the expected scope of each (which checks can see it) follows from where it lives.
FAULTS = {
    "sensor noise x2 (shared)": LoopFaults(sensor_noise_scale=2.0),
    "feedback sensor sign flipped (MuJoCo)": LoopFaults(sensor_sign_flip=0),
    "monitored sensor sign flipped (MuJoCo)": LoopFaults(sensor_sign_flip=3),
    "stiffness x1.05 (MuJoCo)": LoopFaults(stiffness_scale=1.05),
    "controller fed the wrong row (shared)": LoopFaults(wrong_feedback=(0, 3)),
    "controller update one tick late (MuJoCo)": LoopFaults(late_state_update=True, controller_scope="mujoco"),
    "actuator gain x0.5 (MuJoCo)": LoopFaults(actuator_gain=0.5),
    "modal damping x3 (MuJoCo)": LoopFaults(damping_scale=3.0),
}
#: Below every check's power (asserted reported so, not passed silently).
BELOW_POWER = {"controller update one tick late (shared)": LoopFaults(late_state_update=True)}
#: The artificial nonlinearity of the cause test, 1/N^2: f ~ 32 N rms at the paper's W (w_k: W / T_c =
#: 1000 N^2), so c f^2 ~ 1 %.
CUBIC_PER_N2 = 1e-5
CHECK_SCOPE = {"plain": (True, True), "paired": (True, False), "long_twin": (False, True)}


@pytest.fixture(scope="module")
def setting():
    cfg = config_from_dict({"seed": SEED, "closed_loop": {"cases": [CASE], "duration_s": DURATION_S}})
    p = plant_stage(cfg)
    modes = exact_modes(p.truth)
    model = IdentifiedModel(modes=modes, msv=None, moms=mass_stiffness.build_moms(modes))
    truth_modal = lqg.to_modal_coordinates(p.truth.second_order.state_space())
    plan = stage.plan_case(parse_case(CASE), model, p, cfg.closed_loop, cfg.control, truth_modal=truth_modal)
    assert isinstance(plan, stage.CasePlan)
    return cfg, p, model, plan


def run(setting, faults: LoopFaults, *, diagnose: bool = False) -> stage.CaseResult:
    cfg, p, _, plan = setting
    stream = f"closed-loop/{plan.case.name}"
    return stage.run_case(plan, p, cfg.closed_loop, rng=rng_for(cfg, stream),
                          initial_rng=rng_for(cfg, f"{stream}/{stage.INITIAL_STATE_STREAM}"),
                          long_rng=rng_for(cfg, f"{stream}/{stage.LONG_TWIN_STREAM}"), faults=faults,
                          alpha=checks.FAMILY_ALPHA, diagnose=diagnose)


def expected_nrms(p, plan, faults: LoopFaults) -> np.ndarray:
    """sqrt(E|out_M - out_T|^2 / E|out_T|^2) for (all sensors, all actuators) of the linear loops MuJoCo
    and the twin run, stacked on the same noise (inf if MuJoCo's loop is unstable)."""
    w = plan.design.continuous.weights
    truth = p.truth.second_order
    n_u, n_z, n_y = truth.B.shape[1], len(plan.feedback_rows), truth.C_vel.shape[0]
    e = np.diag(np.r_[np.full(n_u, w.w_intensity),
                      np.full(n_z, faults.sensor_noise_scale ** 2 * w.v_intensity)]) / plan.period_s
    tm = lqg.to_modal_coordinates(sim_faults.faulty_truth(truth, faults).state_space())
    mj = lqg.assemble_sampled_loop(tm, sim_faults.faulty_design(plan.design, faults))
    twin_design = sim_faults.faulty_design(plan.design, faults) if faults.twin_controller else plan.design
    tw = lqg.assemble_sampled_loop(lqg.to_modal_coordinates(truth.state_space()), twin_design)
    if not np.max(np.abs(np.linalg.eigvals(mj.a))) < 1:
        return np.array([np.inf, np.inf])
    a = scipy.linalg.block_diag(mj.a, tw.a)
    b = np.vstack([mj.b, tw.b])
    x = scipy.linalg.solve_discrete_lyapunov(a, b @ e @ b.T)
    c_d, d_d = np.hstack([mj.c, -tw.c]), mj.d - tw.d
    c_t, d_t = np.hstack([np.zeros_like(mj.c), tw.c]), tw.d
    var_d = np.diag(c_d @ x @ c_d.T + d_d @ e @ d_d.T)
    var_t = np.diag(c_t @ x @ c_t.T + d_t @ e @ d_t.T)
    ratio = np.array([var_d[:n_y].sum() / var_t[:n_y].sum(), var_d[n_y:].sum() / var_t[n_y:].sum()])
    return np.sqrt(np.maximum(ratio, 0.0))  # a difference the fault does not reach is 0 to rounding (~-1e-17)


def assert_checks_see_what_they_can(setting, name: str, faults: LoopFaults, res: stage.CaseResult) -> list[str]:
    """The rule of the module docstring; returns the "below power" statements (for the message)."""
    _, p, _, plan = setting
    truth = p.truth.second_order
    effect = {k: sim_faults.linear_effect(truth, plan.design, faults, mujoco_faults=m, shared_faults=s)
              for k, (m, s) in CHECK_SCOPE.items()}
    nrms = expected_nrms(p, plan, faults)
    below = []
    for i, row in enumerate(res.rows[:2]):
        q = "y" if row.quantity == "sigma_y" else "u"
        for k in checks.STATISTICAL_CHECKS:
            e = abs(getattr(effect[k], f"rel_{q}"))
            size = getattr(row, f"detectable_{k}")
            verdict = getattr(row, f"verdict_{k}")
            if np.isinf(e):  # an unstable faulted loop has no stationary sigma: its trajectory must fail
                assert row.verdict_trajectory == "failed", f"{name}: unstable, yet {row.quantity} trajectory passed"
            elif e > size:
                assert verdict == "failed", f"{name}: {row.quantity} {k}: effect {e:.3g} > detectable {size:.3g}"
            elif verdict == "passed":
                text = stage.check_text(row, k)
                assert f"detects >= {100 * size:.2g} %" in text and size >= e
                below.append(f"{row.quantity} {k}: effect {100 * e:.2g} % below its power ({text})")
        if nrms[i] > checks.TRAJECTORY_NRMS_LIMIT:
            assert row.verdict_trajectory == "failed", f"{name}: {row.quantity} NRMS expected {nrms[i]:.3g}"
    return below


@pytest.mark.parametrize("name", list(FAULTS))
def test_every_fault_fails_a_check(setting, name):
    faults = FAULTS[name]
    res = run(setting, faults)
    assert_checks_see_what_they_can(setting, name, faults, res)
    assert res.verdict == "failed", f"{name}: no check failed: {[stage.check_text(r, k) for r in res.rows[:2] for k in checks.CHECKS]}"


@pytest.mark.parametrize("name", list(BELOW_POWER))
def test_a_fault_below_every_checks_power_is_reported_so(setting, name):
    faults = BELOW_POWER[name]
    res = run(setting, faults)
    below = assert_checks_see_what_they_can(setting, name, faults, res)
    assert res.verdict == "passed"
    assert len(below) == 2 * len(checks.STATISTICAL_CHECKS)  # every statistical check of both rows


def test_the_unmodified_loop_passes_every_check(setting):
    res = run(setting, sim_faults.NO_FAULTS)
    assert res.verdict == "passed", res.failed_checks()
    assert res.cause == checks.NOT_SIGNIFICANT
    sy = res.rows[0]
    assert sy.long_twin_se <= 0.005 * sy.analytic_sampled  # item 3
    assert not np.isnan(sy.estimate) and sy.estimate_note == ""


def test_a_constant_stiffness_error_is_attributed_to_not_amplitude(setting):
    res = run(setting, FAULTS["stiffness x1.05 (MuJoCo)"], diagnose=True)
    assert res.cause == checks.CAUSE_NOT_AMPLITUDE, res.cause_text
    assert res.cause_ci_low <= checks.PREDICTED_EXPONENT_LINEAR <= res.cause_ci_high


def test_an_amplitude_scaled_nonlinearity_is_attributed_to_amplitude(setting):
    res = run(setting, LoopFaults(actuator_cubic_per_n2=CUBIC_PER_N2), diagnose=True)
    assert any(r.verdict_paired == "failed" for r in res.rows)
    assert res.cause == checks.CAUSE_AMPLITUDE, res.cause_text
    assert res.cause_exponent == pytest.approx(checks.PREDICTED_EXPONENT_NONLINEAR, abs=0.1)


def test_a_failed_check_reaches_csv_manifest_and_exit_status(setting, tmp_path):
    """Through the stage runner (``harness simulate``'s): covariance.csv has the verdicts, the manifest
    the failed checks, and the CLI's status is EXIT_CHECK_FAILED (3), 0 with fail_on_check off;
    the estimate is withheld where the twin failed its long run; a campaign cell keeps the verdict."""
    cfg, p, model, _ = setting
    simulate_cases(RunDir(tmp_path), cfg, p, model, progress=Reporter(lambda s: None), cancel=None,
                   faults=LoopFaults(sensor_noise_scale=2.0))
    failed = failed_checks(tmp_path)
    assert failed and all(x.startswith("MOMS_nc24_collocated:") for x in failed)
    assert "MOMS_nc24_collocated:sigma_u:long_twin" in failed
    assert cli._check_status(tmp_path, fail=True) == cli.EXIT_CHECK_FAILED == 3
    assert cli._check_status(tmp_path, fail=False) == 0
    with open(tmp_path / "closed_loop" / "covariance.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert {"verdict", "detectable_plain", "verdict_long_twin", "long_twin_se"} <= set(rows[0])
    su = next(r for r in rows if r["quantity"] == "sigma_u")
    assert su["verdict_long_twin"] == "failed" and su["estimate"] == "nan" and su["estimate_note"].startswith("withheld")
    # a campaign cell with this manifest keeps the verdict in cells.csv, and the summary counts it
    camp = spec.parse_campaign({"campaign": {"seeds": 1}}, source="test")
    data = aggregate.CellData(cell=camp.cells[0], status=state.COMPLETE, closed_loop=load_result(tmp_path, "closed_loop"))
    row = aggregate.cell_row(data, {"wall_s": 1.0}, camp)
    assert row["verdict"] == "failed" and row["cl_MOMS_24_collocated_verdict"] == "failed"
    assert "MOMS_nc24_collocated:sigma_u:long_twin" in row["failed_checks"].split("+")
    assert "0 cells passed every check, 1 failed (s000" in verdict_counts([row])
