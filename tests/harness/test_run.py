"""harness.experiment through ``harness run``: the run directory and the equations its artifacts satisfy.

Every run goes through ``harness.cli.main`` in-process into a ``tmp_path`` directory. Two
fixtures do the expensive work once per module: a plant+impulse run (2 s of impulse data, the
noise and record checks) and a whole pipeline through ``control`` at reduced sizes (4 s of
data, ERA order sweep 60..70, 5 rho values; ~20 s), whose artifacts are checked against
equations and independent computations. The tolerances are stated where they are used.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

from harness import cli
from harness.config import STAGES, ROM_METHODS, load_config
from harness.io.rundir import save_npz, write_text
from moms import lqg

pytestmark = pytest.mark.numerics

SEED = 7
#: A short impulse test: 2 s at 1 kHz, 2001 samples per channel.
SHORT_TOML = """\
seed = {seed}
[impulse]
duration_s = 2.0
noise_rms_fraction = 0.05
"""
#: The whole pipeline at reduced sizes (the defaults would take ~2 min).
PIPELINE_TOML = """\
seed = 11
[impulse]
duration_s = 4.0
[identification]
# the era module's default size; the config default (400 x 4000) needs a 4.4 s record
hankel_block_rows = 200
hankel_block_cols = 2000
order_sweep_min = 60
order_sweep_max = 70
[control]
n_rho = 5
"""
SHORT_STAGES = "plant,impulse"
PIPELINE_STAGES = "plant,impulse,identify,control"
#: Column prefix of lqg.csv required by the issue.
LQG_HEAD = ("method", "n_c", "feedback", "rho", "sigma_y", "sigma_u", "stable", "max_real_pole")


@dataclasses.dataclass(frozen=True)
class Run:
    out: Path
    config_file: Path
    rc: int
    stdout: str
    stderr: str


def run_cli(tmp: Path, name: str, toml: str, stages: str) -> Run:
    """``harness run --config <tmp>/<name>.toml --out <tmp>/<name> --stages ...`` in-process."""
    cfg = tmp / f"{name}.toml"
    cfg.write_text(toml)
    out = tmp / name
    so, se = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(so), contextlib.redirect_stderr(se):
        rc = cli.main(["run", "--config", str(cfg), "--out", str(out), "--stages", stages])
    return Run(out=out, config_file=cfg, rc=rc, stdout=so.getvalue(), stderr=se.getvalue())


def npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


def manifest(run_dir: Path) -> dict:
    return json.loads((run_dir / "manifest.json").read_text())


# --------------------------------------------------------------------------- plant + impulse


@pytest.fixture(scope="module")
def short_runs(tmp_path_factory):
    """Three plant+impulse runs: seed 7, seed 7 again (another directory), seed 8."""
    tmp = tmp_path_factory.mktemp("short")
    return {"a": run_cli(tmp, "a", SHORT_TOML.format(seed=SEED), SHORT_STAGES),
            "a2": run_cli(tmp, "a2", SHORT_TOML.format(seed=SEED), SHORT_STAGES),
            "b": run_cli(tmp, "b", SHORT_TOML.format(seed=SEED + 1), SHORT_STAGES)}


@pytest.fixture(scope="module")
def short(short_runs):
    return short_runs["a"]


@pytest.mark.mujoco
def test_run_completes_and_prints_where_it_is(short):
    assert short.rc == 0, short.stderr
    assert short.stderr == ""
    assert short.stdout.strip().splitlines()[-1] == f"run complete: {short.out}"
    m = manifest(short.out)
    assert m["status"] == "complete"
    assert m["stages_done"] == ["plant", "impulse"]
    assert m["stages_missing"] == []
    assert m["seed"] == SEED
    assert "error" not in m


@pytest.mark.mujoco
def test_manifest_versions_timings_and_artifacts(short):
    import mujoco
    import scipy

    m = manifest(short.out)
    # the versions are those of the running interpreter's packages (independently imported here)
    assert m["versions"]["numpy"] == np.__version__
    assert m["versions"]["scipy"] == scipy.__version__
    assert m["versions"]["mujoco"] == mujoco.__version__
    # the BLAS kernel the numbers were computed with (they differ across kernels within test_reference's
    # tolerances): threadpoolctl, read independently here
    import threadpoolctl
    kernels = {i["architecture"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"}
    assert kernels and all(k in m["versions"]["blas"] for k in kernels)
    t = m["timings_s"]
    assert set(t) == {"plant", "impulse", "total"}
    assert all(v >= 0 for v in t.values())
    # total is the sum of the stages; each is rounded to 1 ms, so the sum is within 1.5 ms
    assert abs(t["total"] - (t["plant"] + t["impulse"])) <= 1.5e-3
    on_disk = sorted(str(p.relative_to(short.out)) for p in short.out.rglob("*")
                     if p.is_file() and p.name not in ("manifest.json", ".lock", ".owned"))
    assert m["artifacts"] == on_disk
    for need in ("config.toml", "truth.npz", "markov.npz", "impulse.mcap", "model.xml", "frequencies.csv"):
        assert need in on_disk
    assert not [p for p in short.out.rglob("*") if ".partial" in p.name]


@pytest.mark.mujoco
def test_config_toml_round_trips(short):
    written = load_config(short.out / "config.toml")
    asked = load_config(short.config_file, stages=tuple(SHORT_STAGES.split(",")))
    assert written == asked
    assert written.seed == SEED and written.impulse.duration_s == 2.0


@pytest.mark.mujoco
def test_truth_npz_is_a_consistent_linear_model(short):
    t = npz(short.out / "truth.npz")
    for key in ("M", "K", "D", "B_force", "C_vel", "node_xy", "bars", "dof_names", "actuator_names",
                "sensor_names", "omega_rad_s", "Phi"):
        assert key in t, key
    n = len(t["dof_names"])
    assert t["M"].shape == t["K"].shape == t["D"].shape == t["Phi"].shape == (n, n)
    assert t["B_force"].shape == (n, 3)
    assert t["C_vel"].shape == (6, n)
    assert t["omega_rad_s"].shape == (n,)
    assert t["node_xy"].shape[1] == 2 and t["bars"].shape[1] == 2
    # 2 translations per free node: n_dof = 2 (n_nodes - n_fixed), fixed nodes b0 and t0 by default
    assert n == 2 * (t["node_xy"].shape[0] - 2)
    phi, M, K = t["Phi"], t["M"], t["K"]
    # mass normalization and the eigenvalue problem K Phi = M Phi Omega^2
    np.testing.assert_allclose(phi.T @ M @ phi, np.eye(n), rtol=0, atol=1e-10)
    w2 = t["omega_rad_s"] ** 2
    np.testing.assert_allclose(phi.T @ K @ phi, np.diag(w2), rtol=0, atol=1e-10 * w2.max())
    # independent generalized eigensolution of (K, M)
    np.testing.assert_allclose(np.sqrt(scipy.linalg.eigh(K, M, eigvals_only=True)), t["omega_rad_s"], rtol=1e-10)
    # names and influence matrices agree: input j is a unit force at DOF actuator_names[j] minus 'u_'
    dof = list(t["dof_names"])
    for j, a in enumerate(t["actuator_names"]):
        e = np.zeros(n)
        e[dof.index(a.removeprefix("u_"))] = 1.0
        np.testing.assert_array_equal(t["B_force"][:, j], e)
    for i, s in enumerate(t["sensor_names"]):
        e = np.zeros(n)
        e[dof.index(s.removeprefix("v_"))] = 1.0
        np.testing.assert_array_equal(t["C_vel"][i], e)
    # the first three sensors are collocated with the three actuators
    assert [s[2:] for s in t["sensor_names"][:3]] == [a[2:] for a in t["actuator_names"]]


@pytest.mark.mujoco
def test_markov_npz_shapes_and_exact_zoh(short):
    mk = npz(short.out / "markov.npz")
    t = npz(short.out / "truth.npz")
    for key in ("dt_s", "Y_clean", "Y_noisy", "seed", "noise_rms_fraction"):
        assert key in mk, key
    dt = float(mk["dt_s"])
    assert dt == 1e-3
    n_t = round(2.0 / dt) + 1
    assert mk["Y_clean"].shape == mk["Y_noisy"].shape == (n_t, 6, 3)
    assert int(mk["seed"]) == SEED and float(mk["noise_rms_fraction"]) == 0.05
    # Y_0 = D = 0 for velocity outputs under a force pulse
    np.testing.assert_array_equal(mk["Y_clean"][0], 0.0)
    # independent exact ZOH Markov parameters of the truth: Y_k = C A_d^(k-1) B_d
    n = t["M"].shape[0]
    minv = np.linalg.inv(t["M"])
    a = np.block([[np.zeros((n, n)), np.eye(n)], [-minv @ t["K"], -minv @ t["D"]]])
    b = np.vstack([np.zeros((n, 3)), minv @ t["B_force"]])
    c = np.hstack([np.zeros((6, n)), t["C_vel"]])
    big = scipy.linalg.expm(np.block([[a, b], [np.zeros((3, 2 * n + 3))]]) * dt)
    a_d, b_d = big[:2 * n, :2 * n], big[:2 * n, 2 * n:]
    exact = np.zeros((n_t, 6, 3))
    x = b_d
    for k in range(1, n_t):
        exact[k] = c @ x
        x = a_d @ x
    rms = np.sqrt(np.mean(exact**2, axis=0))
    np.testing.assert_allclose(mk["Y_exact_zoh"], exact, rtol=0, atol=1e-8 * rms.max())
    # the manifest's MuJoCo-vs-exact summary is this comparison (its bound is tested in test_impulse.py)
    err = np.sqrt(np.mean((mk["Y_clean"] - exact) ** 2, axis=0)) / rms
    summary = manifest(short.out)["summary"]["impulse"]
    assert summary["mujoco_vs_exact_zoh_max_rel_rms_err"] == pytest.approx(err.max(), rel=1e-6)
    assert summary["n_t"] == n_t and summary["dt_s"] == dt


@pytest.mark.mujoco
def test_noise_is_five_percent_of_each_channel_rms(short):
    mk = npz(short.out / "markov.npz")
    y, noise = mk["Y_clean"], mk["Y_noisy"] - mk["Y_clean"]
    n_t = y.shape[0]
    frac = float(mk["noise_rms_fraction"])
    rms = np.sqrt(np.mean(y**2, axis=0))
    np.testing.assert_allclose(mk["noise_rms"], frac * rms, rtol=1e-12)
    # The sample rms s of n iid N(0, sigma^2) draws has relative standard deviation 1/sqrt(2 n)
    # (delta method on s^2, whose relative sd is sqrt(2/n)): 1.58 % for n = 2001. Allow 5 sd per
    # channel (18 channels: a false failure has probability ~1e-5).
    s = np.sqrt(np.mean(noise**2, axis=0))
    rel_sd = 1.0 / math.sqrt(2 * n_t)
    np.testing.assert_allclose(s / (frac * rms), 1.0, rtol=0, atol=5 * rel_sd)
    # pooled over all 18 channels the normalized noise has rms 1 within 5 / sqrt(2 * 18 n)
    z = noise / (frac * rms)
    assert abs(math.sqrt(np.mean(z**2)) - 1.0) < 5 / math.sqrt(2 * z.size)
    # zero mean: |mean| < 5 sd of the mean (1 / sqrt(n)) per channel
    assert np.abs(z.mean(axis=0)).max() < 5 / math.sqrt(n_t)


@pytest.mark.mujoco
def test_impulse_mcap_reads_back_the_markov_data(short):
    from harness.io.mcap_reader import read_recording

    mk = npz(short.out / "markov.npz")
    rec = read_recording(short.out / "impulse.mcap")
    names = list(mk["actuator_names"])
    expected = {f"/impulse/{a}/{kind}" for a in names for kind in ("y_noisy", "y_clean")}
    assert set(rec.signals) == expected and len(expected) == 6
    n_t = mk["Y_clean"].shape[0]
    for j, a in enumerate(names):
        for kind, key in (("y_noisy", "Y_noisy"), ("y_clean", "Y_clean")):
            sig = rec.signals[f"/impulse/{a}/{kind}"]
            assert sig.names == tuple(mk["sensor_names"])
            assert sig.units == ("m/s",) * 6
            np.testing.assert_allclose(sig.t_s, np.arange(n_t) * float(mk["dt_s"]), rtol=0, atol=1e-12)
            np.testing.assert_array_equal(sig.values, mk[key][:, :, j])  # doubles stored exactly
    assert rec.attachments["config.toml"] == (short.out / "config.toml").read_bytes()
    assert rec.metadata["run"]["seed"] == str(SEED)


@pytest.mark.mujoco
def test_same_seed_gives_identical_data(short_runs):
    a, a2 = npz(short_runs["a"].out / "markov.npz"), npz(short_runs["a2"].out / "markov.npz")
    for key in ("Y_clean", "Y_noisy", "noise_rms"):
        np.testing.assert_array_equal(a[key], a2[key])
        assert a[key].tobytes() == a2[key].tobytes()  # bitwise, not just equal within tolerance
    assert (short_runs["a"].out / "truth.npz").read_bytes() == (short_runs["a2"].out / "truth.npz").read_bytes()


@pytest.mark.mujoco
def test_other_seed_changes_only_the_noise(short_runs):
    a, b = npz(short_runs["a"].out / "markov.npz"), npz(short_runs["b"].out / "markov.npz")
    assert int(b["seed"]) == SEED + 1
    # the simulation does not depend on the seed
    assert a["Y_clean"].tobytes() == b["Y_clean"].tobytes()
    na = (a["Y_noisy"] - a["Y_clean"]) / a["noise_rms"]
    nb = (b["Y_noisy"] - b["Y_clean"]) / b["noise_rms"]
    assert np.count_nonzero(na == nb) == 0
    # independent draws: sample correlation of N pairs has sd 1/sqrt(N); allow 5 sd
    r = np.corrcoef(na.ravel(), nb.ravel())[0, 1]
    assert abs(r) < 5 / math.sqrt(na.size)


# --------------------------------------------------------------------------- atomic writes (no MuJoCo)


class _InterruptWhilePickled:
    """An object whose pickling raises KeyboardInterrupt, i.e. Ctrl-C in the middle of ``np.savez``."""

    def __reduce__(self):
        raise KeyboardInterrupt("simulated Ctrl-C during the write")


def test_interrupted_save_npz_leaves_old_file_and_no_partial(tmp_path):
    p = tmp_path / "a.npz"
    save_npz(p, x=np.arange(3.0))
    before = p.read_bytes()
    obj = np.empty(2, dtype=object)
    obj[:] = [1, _InterruptWhilePickled()]
    with pytest.raises(KeyboardInterrupt):
        save_npz(p, big=np.zeros(10_000), obj=obj)
    assert p.read_bytes() == before
    assert sorted(q.name for q in tmp_path.iterdir()) == ["a.npz"]


def test_write_text_replaces_and_leaves_no_partial(tmp_path):
    p = tmp_path / "r.md"
    write_text(p, "one\n")
    write_text(p, "two\n")
    assert p.read_text() == "two\n"
    assert sorted(q.name for q in tmp_path.iterdir()) == ["r.md"]


# --------------------------------------------------------------------------- whole pipeline


@pytest.fixture(scope="module")
def pipe(tmp_path_factory):
    run = run_cli(tmp_path_factory.mktemp("pipeline"), "run", PIPELINE_TOML, PIPELINE_STAGES)
    assert run.rc == 0, run.stderr
    cfg = load_config(run.out / "config.toml")
    return {"run": run, "cfg": cfg, "truth": npz(run.out / "truth.npz"), "markov": npz(run.out / "markov.npz"),
            "era": npz(run.out / "era.npz"), "modal": npz(run.out / "modal.npz"), "moms": npz(run.out / "moms.npz")}


@pytest.mark.mujoco
@pytest.mark.slow
def test_pipeline_manifest_and_artifacts(pipe):
    out = pipe["run"].out
    m = manifest(out)
    assert m["status"] == "complete"
    assert m["stages_done"] == list(STAGES[:4]) and m["stages_missing"] == []
    for name in ("era.npz", "modal.npz", "moms.npz", "table1.csv", "table1.md", "table2.csv", "table2.md",
                 "lqg.csv", "report.md", "modes.csv"):
        assert (out / name).is_file(), name
    assert not [p for p in out.rglob("*") if ".partial" in p.name]
    assert m["summary"]["identify"]["n_modes_identified"] == len(pipe["modal"]["omega_rad_s"])
    # every figure the report links to exists
    links = re.findall(r"\((figures/[^)]+\.png)\)", (out / "report.md").read_text())
    assert links and all((out / p).is_file() for p in links)


@pytest.mark.mujoco
@pytest.mark.slow
def test_era_realization(pipe):
    e, mk, cfg = pipe["era"], pipe["markov"], pipe["cfg"]
    for key in ("A_c", "B_c", "C_c", "D_c", "A_d", "B_d", "C_d", "D_d", "hankel_sv", "order"):
        assert key in e, key
    n = int(e["order"])
    assert n == cfg.identification.order
    assert e["A_d"].shape == (n, n) and e["B_d"].shape == (n, 3) and e["C_d"].shape == (6, n)
    sv = e["hankel_sv"]
    assert sv.size >= n and np.all(sv > 0) and np.all(np.diff(sv) <= 0)
    np.testing.assert_array_equal(e["D_d"], mk["Y_noisy"][0])  # D = Y_0 (Juang eq. 5.35)
    # The continuous model is the kept modes of the discrete one: every eigenvalue of A_c is
    # ln(z)/dt of an eigenvalue z of A_d, and the ZOH discretization of (A_c, B_c, C_c) has the
    # Markov parameters of the discrete model's kept modal subsystem (exact up to round-off).
    dt = float(e["dt_s"])
    z, psi = np.linalg.eig(e["A_d"])
    lam_c = np.linalg.eigvals(e["A_c"])
    idx = np.array([np.argmin(np.abs(z - np.exp(lc * dt))) for lc in lam_c])
    np.testing.assert_allclose(z[idx], np.exp(lam_c * dt), rtol=0, atol=1e-10)
    assert len(set(idx.tolist())) == len(idx)
    n_k = 300
    psi_inv = np.linalg.inv(psi)
    c_m, b_m = e["C_d"] @ psi[:, idx], psi_inv[idx] @ e["B_d"]
    y_disc = np.real(np.einsum("yi,ki,iu->kyu", c_m, z[idx][None, :] ** np.arange(n_k)[:, None], b_m))
    nc = e["A_c"].shape[0]
    big = scipy.linalg.expm(np.block([[e["A_c"], e["B_c"]], [np.zeros((3, nc + 3))]]) * dt)
    a_d, x = big[:nc, :nc], big[:nc, nc:]
    y_cont = np.empty_like(y_disc)
    for k in range(n_k):
        y_cont[k] = e["C_c"] @ x
        x = a_d @ x
    np.testing.assert_allclose(y_cont, y_disc, rtol=0, atol=1e-8 * np.abs(y_disc).max())
    # Identified from 5 %-noise data, the realization is closer to the noise-free responses than the
    # data are: its per-channel rms error vs Y_clean is below the noise level (0.05 of channel rms).
    y_clean = mk["Y_clean"]
    y_era = np.empty_like(y_clean)
    y_era[0] = e["D_d"]
    x = e["B_d"]
    for k in range(1, y_clean.shape[0]):
        y_era[k] = e["C_d"] @ x
        x = e["A_d"] @ x
    rms = np.sqrt(np.mean(y_clean**2, axis=0))
    err = np.sqrt(np.mean((y_era - y_clean) ** 2, axis=0)) / rms
    assert err.max() < float(mk["noise_rms_fraction"]), err.max()


@pytest.mark.mujoco
@pytest.mark.slow
def test_modal_parameters(pipe):
    md, e, t = pipe["modal"], pipe["era"], pipe["truth"]
    for key in ("omega_rad_s", "zeta", "phi_sensors", "phi_inputs", "Xi", "msv", "emac", "mpc"):
        assert key in md, key
    omega = md["omega_rad_s"]
    n = omega.size
    assert md["phi_sensors"].shape == (6, n) and md["phi_inputs"].shape == (3, n)
    assert md["Xi"].shape == (n, n)
    # era.npz's continuous model holds every stable oscillatory ERA mode; the criterion's kept ones are modal.npz's
    kept = e["kept"]
    assert e["A_c"].shape == (2 * kept.size, 2 * kept.size) and kept.sum() == n
    assert np.all((e["drop_reason"] == "") == kept)  # every dropped mode says why, no kept one has a reason
    # omega and zeta are the moduli and damping ratios of the kept continuous poles (Im > 0), ascending
    lam = np.linalg.eigvals(e["A_c"])
    lam = lam[lam.imag > 0]
    lam = lam[np.argsort(np.abs(lam))][kept]
    np.testing.assert_allclose(omega, np.abs(lam), rtol=1e-10)
    np.testing.assert_allclose(md["zeta"], -lam.real / np.abs(lam), rtol=0, atol=1e-10)
    # modal damping matrix Xi = diag(2 zeta omega)
    np.testing.assert_allclose(md["Xi"], np.diag(2 * md["zeta"] * omega), rtol=1e-10, atol=0)
    for key in ("emac", "mpc"):
        assert np.all((md[key] >= 0) & (md[key] <= 1)), key
    assert md["msv"].max() == 1.0 and md["msv"].min() > 0  # normalized to the largest
    # identified frequencies vs the truth, each matched to the nearest truth mode (independent match)
    w_true = t["omega_rad_s"]
    match = np.argmin(np.abs(np.log(omega[:, None] / w_true[None, :])), axis=1)
    np.testing.assert_array_equal(md["truth_mode"], match + 1)
    rel = np.abs(omega - w_true[match]) / w_true[match]
    assert rel.max() < 5e-3, rel.max()
    assert len(set(match.tolist())) == n  # no truth mode identified twice


@pytest.mark.mujoco
@pytest.mark.slow
def test_moms_matrices(pipe):
    mm, md, t = pipe["moms"], pipe["modal"], pipe["truth"]
    for key in ("Kbar", "Mbar", "Khat", "Mhat", "Dhat", "Mc", "Omega_xi", "Sigma", "C_sensors_moms", "T"):
        assert key in mm, key
    omega = md["omega_rad_s"]
    n, m = omega.size, mm["Kbar"].shape[0]
    T, Mh, Kh = mm["T"], mm["Mhat"], mm["Khat"]
    # T maps modal to MOMS coordinates: T^T Mhat T = I, T^T Khat T = Omega^2, T^T Dhat T = Xi
    np.testing.assert_allclose(T.T @ Mh @ T, np.eye(n), rtol=0, atol=1e-8)
    np.testing.assert_allclose(T.T @ Kh @ T, np.diag(omega**2), rtol=0, atol=1e-8 * omega.max() ** 2)
    np.testing.assert_allclose(T.T @ mm["Dhat"] @ T, md["Xi"], rtol=0, atol=1e-8 * np.abs(md["Xi"]).max())
    # block form of Eq. (20)
    np.testing.assert_allclose(Kh[:m, :m], mm["Kbar"], rtol=1e-12)
    np.testing.assert_array_equal(Kh[:m, m:], 0.0)
    np.testing.assert_allclose(Kh[m:, m:], mm["Omega_xi"], rtol=1e-12, atol=0)
    np.testing.assert_allclose(mm["Omega_xi"], np.diag(mm["omega_xi_rad_s"] ** 2), rtol=1e-12, atol=0)
    np.testing.assert_allclose(Mh, np.block([[mm["Mbar"], mm["Mc"]], [mm["Mc"].T, np.eye(n - m)]]),
                               rtol=1e-12, atol=1e-12)
    # the physical rows of T are the mass-normalized input shapes (q_m = phi_u eta), and the
    # MOMS sensor matrix reproduces the identified sensor shapes: C_s T = phi_s
    np.testing.assert_allclose(T[:m], md["phi_inputs"], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(mm["C_sensors_moms"] @ T, md["phi_sensors"], rtol=0,
                               atol=1e-10 * np.abs(md["phi_sensors"]).max())
    # effective interface mass, Eq. (23): column energy of Mc over its total; sums to 1
    col = np.sum(mm["Mc"] ** 2, axis=0)
    np.testing.assert_allclose(mm["Sigma"], col / col.sum(), rtol=1e-12)
    assert mm["Sigma"].sum() == pytest.approx(1.0, abs=1e-12)
    # Kbar_truth is the Guyan reduction of the truth K to the actuator DOF (independent, Eq. 7)
    K = t["K"]
    dof = list(t["dof_names"])
    act = [dof.index(a.removeprefix("u_")) for a in t["actuator_names"]]
    oth = [i for i in range(K.shape[0]) if i not in act]
    guyan = K[np.ix_(act, act)] - K[np.ix_(act, oth)] @ np.linalg.solve(K[np.ix_(oth, oth)], K[np.ix_(oth, act)])
    np.testing.assert_allclose(mm["Kbar_truth"], guyan, rtol=1e-10, atol=1e-10 * np.abs(guyan).max())
    # identified Kbar averages thousands of noisy samples: its error is below the 5 % per-sample noise
    assert np.linalg.norm(mm["Kbar"] - guyan, 2) / np.linalg.norm(guyan, 2) < 0.05


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.mujoco
@pytest.mark.slow
def test_tables(pipe):
    out, md, mm, t, cfg = pipe["run"].out, pipe["modal"], pipe["moms"], pipe["truth"], pipe["cfg"]
    omega = md["omega_rad_s"]
    t2 = read_csv(out / "table2.csv")
    full = [r for r in t2 if r["model"] == "Full order"]
    assert len(full) == 1 and int(full[0]["n_c"]) == 2 * omega.size
    # Table 2 full-order row, independently: static receptance (Eq. 29) of the identified modes,
    # sum_i phi_s,i phi_u,i^T / omega_i^2, vs the truth's C K^-1 B, in spectral norm
    h_id = (md["phi_sensors"] / omega**2) @ md["phi_inputs"].T
    h_t = t["C_vel"] @ np.linalg.solve(t["K"], t["B_force"])
    nt = np.linalg.norm(h_t, 2)
    assert float(full[0]["percent_norm_difference"]) == pytest.approx(
        100 * abs(np.linalg.norm(h_id, 2) - nt) / nt, rel=1e-6)
    assert float(full[0]["percent_error_norm"]) == pytest.approx(100 * np.linalg.norm(h_id - h_t, 2) / nt, rel=1e-6)
    # MOMS preserves the static receptance of the full identified model exactly (Sec. IV)
    moms_rows = [r for r in t2 if r["model"] == "MOMS"]
    assert sorted(int(r["n_c"]) for r in moms_rows) == sorted(cfg.control.rom_sizes)
    for r in moms_rows:
        for col in ("percent_norm_difference", "percent_error_norm"):
            assert float(r[col]) == pytest.approx(float(full[0][col]), rel=1e-8), (r["n_c"], col)
    # Table 1 MOMS column: residual coordinates by descending Sigma (Eq. 23), normalized to max 1
    t1 = read_csv(out / "table1.csv")
    m = mm["Kbar"].shape[0]
    order = np.argsort(-mm["Sigma"], kind="stable")
    rows = [r for r in t1 if r["moms_residual_mode"] != ""]
    assert int(rows[0]["rom_dof"]) == m + 1
    assert all(r["moms_residual_mode"] == "" for r in t1[:m])
    for k, r in enumerate(rows):
        assert int(r["moms_residual_mode"]) == order[k] + 1
        assert float(r["moms_measure"]) == pytest.approx(mm["Sigma"][order[k]] / mm["Sigma"].max(), rel=1e-12)
    for name in ("table1.md", "table2.md"):
        assert (out / name).read_text().startswith("|")


@pytest.mark.mujoco
@pytest.mark.slow
def test_lqg_csv(pipe):
    out, cfg, md, t = pipe["run"].out, pipe["cfg"], pipe["modal"], pipe["truth"]
    with open(out / "lqg.csv", newline="") as f:
        header = next(csv.reader(f))
    assert tuple(header[: len(LQG_HEAD)]) == LQG_HEAD
    rows = read_csv(out / "lqg.csv")
    ctl = cfg.control
    # one curve per ROM label; MT-MSM also reports the other Eq. (27/28) variant
    n_labels = len(ctl.methods) + ("MT-MSM" in ctl.methods)
    assert set(ctl.methods) == set(ROM_METHODS)
    n_fb, n_rho = len(ctl.feedback_sets), ctl.n_rho
    refs = [r for r in rows if r["method"] in ("full identified", "full truth")]
    assert len(rows) == n_labels * len(ctl.rom_sizes) * n_fb * n_rho + len(refs)
    assert len(refs) == 2 * n_fb * n_rho
    assert {int(r["n_c"]) for r in refs if r["method"] == "full truth"} == {2 * len(t["dof_names"])}
    assert {int(r["n_c"]) for r in refs if r["method"] == "full identified"} == {2 * md["omega_rad_s"].size}
    rhos = np.logspace(np.log10(ctl.rho_min), np.log10(ctl.rho_max), n_rho)
    curves: dict[tuple[str, str, str], list[float]] = {}
    for r in rows:
        curves.setdefault((r["method"], r["n_c"], r["feedback"]), []).append(float(r["rho"]))
    assert len(curves) == (n_labels * len(ctl.rom_sizes) + 2) * n_fb
    for key, rho in curves.items():
        np.testing.assert_allclose(rho, rhos, rtol=1e-12, err_msg=str(key))
    # every row is either stable with finite positive sigmas or unstable with sigma = inf; no NaN
    for r in rows:
        sy, su = float(r["sigma_y"]), float(r["sigma_u"])
        assert not (math.isnan(sy) or math.isnan(su)), r
        assert r["stable"] in ("True", "False")
        if r["stable"] == "True":
            assert math.isfinite(sy) and math.isfinite(su) and sy > 0 and su > 0, r
            assert float(r["max_real_pole"]) < 0, r
        else:
            assert sy == math.inf and su == math.inf, r
    # Separation theorem: the full-order LQG on the truth minimizes
    # J = q sigma_y + rho^2 r sigma_u (Eqs. 32-33) over all controllers using the same measurements,
    # so no stable ROM design can beat it at the same (feedback, rho). The tolerance is the
    # evaluation accuracy of sigma on the 0.1 %-damped truss: a ROM controller that barely acts
    # (rho = 1e4) has J within 3e-6 of open loop, and an independent Lyapunov solve in energy-scaled
    # modal coordinates differs from lqg.csv by up to ~2e-6 relative there (measured).
    opt = {(r["feedback"], float(r["rho"])): r for r in rows if r["method"] == "full truth"}
    assert len(opt) == n_fb * n_rho and all(r["stable"] == "True" for r in opt.values())

    def cost(r):
        return ctl.q_weight * float(r["sigma_y"]) + float(r["rho"]) ** 2 * ctl.r_weight * float(r["sigma_u"])

    for r in rows:
        if r["stable"] == "True":
            j_opt = cost(opt[(r["feedback"], float(r["rho"]))])
            assert cost(r) >= j_opt * (1 - 1e-5), (r["method"], r["n_c"], r["feedback"], r["rho"])
