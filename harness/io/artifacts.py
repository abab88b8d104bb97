"""Stage results -> run-directory artifacts, and back.

Each ``write_<stage>`` writes the files a user loads with numpy or a spreadsheet
(``truth.npz``, ``markov.npz``, ``era.npz``, ``modal.npz``, ``moms.npz``, CSV tables)
and the complete typed result; ``load_plant`` and ``load_result`` rebuild the results from the run
directory, equal to what was written (``harness.io.codec``). ``truth.npz`` and
``markov.npz`` are themselves the stored results (their keys are the result's fields);
the identify, control and closed-loop results are in ``results/<stage>.npz``, every stage's
summary in ``results/summary.npz`` (``RunSummary``, ``load_summary``).
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from harness.config import Config, load_config
from harness.io import codec
from harness.io.rundir import CONFIG, RunDir, save_npz, write_text
from harness.sim.plant import TruthModel
from harness.stages.closed_loop import COVARIANCE_COLUMNS, ClosedLoopResult, CovarianceRow
from harness.stages.closed_loop_summary import CaseSummary, ChecksSummary
from harness.stages.control import ControlResult, ControlSummary
from harness.stages.identify import IdentifyResult, IdentifySummary, rejected_reason
from harness.stages.impulse import ImpulseResult, ImpulseSummary
from harness.stages.plant import PlantResult, PlantSummary, model_for, plant_from_mjcf, plant_result
from moms.reduction import Table1Row, Table2Row
from moms.rigid import RIGID_MAX_HZ

TRUTH = "truth.npz"
MODEL_XML = "model.xml"
MARKOV = "markov.npz"
RESULTS = "results"
LQG_COLUMNS = ("method", "n_c", "feedback", "rho", "sigma_y", "sigma_u", "stable", "max_real_pole", "status",
               "riccati_residual", "lyapunov_residual")
COVARIANCE_CSV = "closed_loop/covariance.csv"


def result_path(run: RunDir, stage: str) -> Path:
    """``results/<stage>.npz`` of a run (the complete typed result of that stage).

    Parameters
    ----------
    run : harness.io.rundir.RunDir
        The run directory written into (parent folders are created).
    stage : str
        Stage name, e.g. ``"identify"``, ``"control"``, ``"closed_loop"``.

    Returns
    -------
    pathlib.Path
        ``<run>/results/<stage>.npz``; its ``results`` folder exists afterwards.
    """
    return run.path(f"{RESULTS}/{stage}.npz")


def _csv(columns: tuple[str, ...], rows: list[object]) -> str:
    def cell(v: object) -> str:
        return "" if v is None else str(v)

    lines = [",".join(columns)] + [",".join(cell(getattr(r, c)) for c in columns) for r in rows]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- plant


def write_plant(run: RunDir, res: PlantResult) -> None:
    """truth.npz (the TruthModel, plus geometry and names), frequencies.csv, model.xml.

    ``truth.npz`` holds the ``TruthModel`` fields (M, K, D, B_force, C_vel,
    omega_rad_s, Phi, zeta) plus ``node_xy`` (m), ``bars``, ``dof_names``,
    ``actuator_names``, ``sensor_names`` and the MJCF text ``mjcf``;
    ``frequencies.csv`` has one row per mode (``mode, f_hz, omega_rad_s, zeta``);
    ``model.xml`` is the MJCF MuJoCo compiled.

    Parameters
    ----------
    run : harness.io.rundir.RunDir
        The run directory written into (parent folders are created).
    res : harness.stages.plant.PlantResult
        The plant stage's result (truss, MJCF text and truth are written).
    """
    t = res.truss
    codec.save(run.path(TRUTH), res.truth, extra=dict(
        node_xy=t.node_xy, bars=t.bars, dof_names=np.array(t.dof_names), actuator_names=np.array(t.actuator_names),
        sensor_names=np.array(t.sensor_names), mjcf=np.array(res.mjcf)))
    tr = res.truth
    lines = ["mode,f_hz,omega_rad_s,zeta"] + [f"{i + 1},{w / (2 * np.pi):.6f},{w:.6f},{z:.6g}"
                                             for i, (w, z) in enumerate(zip(tr.omega_rad_s, tr.zeta))]
    write_text(run.path("frequencies.csv"), "\n".join(lines) + "\n")
    write_text(run.path(MODEL_XML), res.mjcf)


def load_plant(root: Path, cfg: Config | None = None) -> PlantResult:
    """The plant of a run: truss from its config, MuJoCo model from its model.xml, truth from truth.npz.

    Parameters
    ----------
    root : pathlib.Path
        The run directory, as written by a run (``RunDir.root``).
        ``model.xml``, ``truth.npz`` and, when ``cfg`` is ``None``, ``config.toml``
        are read from it.
    cfg : harness.config.Config, optional
        The run's configuration (truss and physics sections); read from
        ``<root>/config.toml`` if ``None``.

    Returns
    -------
    harness.stages.plant.PlantResult
        The plant with the MuJoCo model recompiled from ``model.xml`` and the stored
        truth (not re-linearized).
    """
    cfg = load_config(root / CONFIG) if cfg is None else cfg
    truss, _ = model_for(cfg)
    try:
        mjcf = (root / MODEL_XML).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise codec.CodecError(f"{root / MODEL_XML}: cannot be read ({exc})") from None
    truth = codec.load(root / TRUTH, TruthModel)
    return plant_result(cfg, truss, mjcf, plant_from_mjcf(cfg, truss, mjcf), truth)


# --------------------------------------------------------------------------- impulse


def write_impulse(run: RunDir, res: ImpulseResult) -> None:
    """markov.npz: the ImpulseResult (keys dt_s, Y_clean, Y_noisy, Y_exact_zoh, seed, noise_rms, ...).

    Parameters
    ----------
    run : harness.io.rundir.RunDir
        The run directory written into (parent folders are created).
    res : harness.stages.impulse.ImpulseResult
        The impulse stage's result; its Markov parameters are (n_t, n_y, n_u)
        arrays, m/s per N of the unit-sample pulse, with sample period ``dt_s`` in s.
    """
    codec.save(run.path(MARKOV), res)


# --------------------------------------------------------------------------- identify


def write_identify(run: RunDir, res: IdentifyResult, plant: PlantResult, impulse: ImpulseResult) -> None:
    """era.npz, modal.npz, moms.npz, modes.csv and results/identify.npz.

    ``era.npz``: discrete and continuous realization (``A_d``..``D_d``, ``A_c``..``D_c``; the
    continuous one holds every stable oscillatory ERA mode, kept or not),
    ``dt_s`` (s), Hankel singular values, order study, rejected poles, and per ERA mode the
    criterion's decision (``kept``, ``drop_reason``, ``persistence``);
    ``modal.npz``: the kept modes' ``omega_rad_s``, ``freq_hz``, ``zeta``, mode shapes, ERA
    indicators and the match to the truth; ``moms.npz``: the minimum-order model
    (``Kbar``, ``Mbar``, ``Dbar``, ...) and the interface-mass ranking;
    ``modes.csv``: see ``modes_csv``.

    Parameters
    ----------
    run : harness.io.rundir.RunDir
        The run directory written into (parent folders are created).
    res : harness.stages.identify.IdentifyResult
        The identify stage's result (stored whole in ``results/identify.npz``).
    plant : harness.stages.plant.PlantResult
        The plant: sensor and actuator names and the truth frequencies (for ``modes.csv``).
    impulse : harness.stages.impulse.ImpulseResult
        The impulse result the model was identified from (its ``dt_s``, s, goes into
        ``era.npz``).
    """
    real, modes, mm, sc, sel = res.realization, res.modes, res.moms, res.score, res.selection
    truss, m = plant.truss, sc.match
    kept = sel.kept_index
    f_id = modes.omega_rad_s / (2 * np.pi)
    codec.save(result_path(run, "identify"), res)
    save_npz(run.path("era.npz"), A_d=real.discrete.a, B_d=real.discrete.b, C_d=real.discrete.c, D_d=real.discrete.d,
             A_c=real.continuous.a, B_c=real.continuous.b, C_c=real.continuous.c, D_c=real.continuous.d,
             dt_s=impulse.dt_s, hankel_sv=real.hankel_sv, order=real.order, n_block_rows=real.n_block_rows,
             n_block_cols=real.n_block_cols, orders=res.study.orders, kbar_norm=res.study.kbar_norm,
             kbar_sensors_norm=res.study.kbar_sensors_norm, kbar_true_norm=sc.kbar_true_norm,
             kbar_sensors_true_norm=sc.kbar_sensors_true_norm,
             rejected_lambda_c=np.array([p.lambda_c for p in real.rejected], dtype=complex),
             rejected_reason=np.array([p.reason for p in real.rejected], dtype=str),
             kept=sel.kept, drop_reason=np.array(sel.reasons, dtype=str), persistence=sel.persistence)
    save_npz(run.path("modal.npz"), omega_rad_s=modes.omega_rad_s, freq_hz=f_id, zeta=modes.zeta,
             phi_sensors=modes.phi_sensors, phi_inputs=modes.phi_inputs, Xi=modes.Xi, collocated=modes.collocated,
             complexity=modes.complexity, msv=res.msv, emac=real.modes.emac[kept], mpc=real.modes.mpc[kept],
             truth_mode=m.truth_index + 1, freq_err=m.freq_err, zeta_err=m.zeta_err, shape_err=m.shape_err,
             sensor_names=np.array(truss.sensor_names), actuator_names=np.array(truss.actuator_names))
    save_npz(run.path("moms.npz"), Kbar=mm.Kbar, Mbar=mm.Mbar, Dbar=mm.Dbar, Khat=mm.Khat, Mhat=mm.Mhat,
             Dhat=mm.Dhat, Mc=mm.Mc, Omega_xi=mm.Omega_xi, omega_xi_rad_s=mm.omega_xi_rad_s,
             Sigma=res.interface_mass.measure, Sigma_order=res.interface_mass.order, C_sensors_moms=mm.C_s,
             T=mm.Phi_moms, B_hat=mm.B_hat, Kbar_truth=sc.kbar_true)
    write_text(run.path("modes.csv"), modes_csv(res, plant))


#: Columns of ``modes.csv``.
MODES_COLUMNS = ("era_mode", "kept", "mode", "truth_mode", "f_true_hz", "f_id_hz", "freq_err_percent", "spurious",
                 "zeta_id", "zeta_err", "shape_err", "msv", "emac", "mpc", "complexity", "persistence", "reason")


def modes_csv(res: IdentifyResult, plant: PlantResult) -> str:
    """Every ERA mode and rejected pole of the chosen order: the criterion's decision, the truth match.

    Parameters
    ----------
    res : harness.stages.identify.IdentifyResult
        The identified modes, the criterion's decision (``res.selection``) and their score
        against the truth (``res.score``).
    plant : harness.stages.plant.PlantResult
        The plant whose truth frequencies (``truth.omega_rad_s``, rad/s) the modes
        were matched to.

    Returns
    -------
    str
        CSV text with the header ``MODES_COLUMNS`` and one row per ERA mode (ascending
        frequency), then one per rejected pole (unstable or real: ``era_mode`` empty).
        ``era_mode`` is the 1-based row of the ERA mode table, ``kept`` 1 if the
        harness's criterion kept it (then ``mode`` is its 1-based number among the
        identified modes), ``reason`` why it was dropped; ``truth_mode``, ``f_true_hz``,
        ``freq_err_percent`` and ``spurious`` (1: no truth mode within 0.5 %, scoring only)
        compare with the nearest truth mode; ``zeta_err`` and ``shape_err`` are given for
        kept modes (mass-normalized shapes exist only for them). Frequencies in Hz.
    """
    sel, real, em, m = res.selection, res.realization, res.score.era_match, res.score.match
    f_true = plant.truth.omega_rad_s / (2 * np.pi)
    number = {int(i): k for k, i in enumerate(sel.kept_index)}
    rows = []
    for i in range(sel.n_modes):
        j = em.truth_index[i]
        k = number.get(i)
        kept_cols = (f"{k + 1}", f"{m.zeta_err[k]:.3g}", f"{m.shape_err[k]:.4g}") if k is not None else ("", "", "")
        rows.append([f"{i + 1}", f"{int(sel.kept[i])}", kept_cols[0], f"{j + 1}", f"{f_true[j]:.6f}",
                     f"{sel.freq_hz[i]:.6f}", f"{100 * em.freq_err[i]:.5f}", f"{int(em.is_spurious[i])}",
                     f"{sel.zeta[i]:.6g}", kept_cols[1], kept_cols[2], f"{sel.msv[i]:.4f}", f"{sel.emac[i]:.4f}",
                     f"{sel.mpc[i]:.4f}", f"{sel.complexity[i]:.3g}", f"{sel.persistence[i]:.3f}",
                     _csv_text(sel.reasons[i])])
    for pole in real.rejected:
        f = abs(pole.lambda_c) / (2 * np.pi)
        j = int(np.argmin(np.abs(f - f_true)))
        zeta = -pole.lambda_c.real / abs(pole.lambda_c) if abs(pole.lambda_c) > 0 else float("nan")
        # a pole of a free-free truss's rigid-body cluster (moms.rigid) pairs with a rigid-body truth mode:
        # not spurious, and a relative frequency error against ~0 Hz means nothing
        rigid = not plant.truss.spec.fixed_nodes and f < RIGID_MAX_HZ
        err, spurious = ("", "0") if rigid else (f"{100 * (f - f_true[j]) / f_true[j]:.5f}", "1")
        rows.append(["", "0", "", f"{j + 1}", f"{f_true[j]:.6f}", f"{f:.6f}", err, spurious, f"{zeta:.6g}",
                     "", "", "", "", "", "", "",
                     _csv_text(rejected_reason(pole, rigid_body_expected=not plant.truss.spec.fixed_nodes))])
    return "\n".join([",".join(MODES_COLUMNS), *(",".join(r) for r in rows)]) + "\n"


def _csv_text(text: str) -> str:
    """A CSV cell: quoted (the reasons contain commas and semicolons)."""
    return '"' + text.replace('"', "'") + '"' if text else ""


# --------------------------------------------------------------------------- control


def table_to_csv(rows: Sequence[Table1Row] | Sequence[Table2Row]) -> str:
    """CSV text of table rows: header = field names, floats at full precision (``repr``), ``None`` empty.

    Parameters
    ----------
    rows : sequence of Table1Row or Table2Row
        Non-empty, all of one type.

    Returns
    -------
    str
        CSV with ``"\\n"`` line endings; ``float(cell)`` gives back every float exactly.
    """
    if not rows:
        raise ValueError("rows is empty: nothing to format")
    names = [f.name for f in fields(rows[0])]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(names)
    for row in rows:
        w.writerow(["" if (v := getattr(row, n)) is None else (repr(v) if isinstance(v, float) else v)
                    for n in names])
    return buf.getvalue()


def write_control(run: RunDir, res: ControlResult) -> None:
    """table1.csv, table2.csv, lqg.csv and results/control.npz (the Markdown tables are the report's).

    Parameters
    ----------
    run : harness.io.rundir.RunDir
        The run directory written into (parent folders are created).
    res : harness.stages.control.ControlResult
        The control stage's result: Table 1 and Table 2 rows (CSV, ``table_to_csv``), the
        LQG sweep rows (``lqg.csv``, columns ``LQG_COLUMNS``; sigma_y in (m/s)^2,
        sigma_u in N^2) and the whole result in ``results/control.npz``.
    """
    for name, rows in (("table1", res.table1), ("table2", res.table2)):
        write_text(run.path(f"{name}.csv"), table_to_csv(rows))
    write_text(run.path("lqg.csv"), _csv(LQG_COLUMNS, list(res.sweep)))
    codec.save(result_path(run, "control"), res)


# --------------------------------------------------------------------------- closed loop


def write_covariance_csv(run: RunDir, rows: tuple[CovarianceRow, ...]) -> None:
    """closed_loop/covariance.csv (rewritten after every case, so an interrupted run keeps what is done).

    Parameters
    ----------
    run : harness.io.rundir.RunDir
        The run directory written into (parent folders are created).
    rows : tuple of harness.stages.closed_loop.CovarianceRow
        All rows so far, one line each in ``COVARIANCE_COLUMNS`` order; variances in
        (m/s)^2 for sensors and N^2 for actuators, ``None`` written as an empty cell.
    """
    write_text(run.path(COVARIANCE_CSV), _csv(COVARIANCE_COLUMNS, list(rows)))


def write_closed_loop(run: RunDir, res: ClosedLoopResult) -> None:
    """closed_loop/covariance.csv and results/closed_loop.npz.

    Parameters
    ----------
    run : harness.io.rundir.RunDir
        The run directory written into (parent folders are created).
    res : harness.stages.closed_loop.ClosedLoopResult
        The closed-loop stage's result: its ``rows`` go to the CSV (see
        ``write_covariance_csv``), the whole result to ``results/closed_loop.npz``.
    """
    write_covariance_csv(run, res.rows)
    codec.save(result_path(run, "closed_loop"), res)


#: Where each stage's complete result is stored, and its type (the plant is ``load_plant``).
STORED_RESULTS = {
    "impulse": (MARKOV, ImpulseResult),
    "identify": (f"{RESULTS}/identify.npz", IdentifyResult),
    "control": (f"{RESULTS}/control.npz", ControlResult),
    "closed_loop": (f"{RESULTS}/closed_loop.npz", ClosedLoopResult),
}


def load_result(root: Path, stage: str) -> ImpulseResult | IdentifyResult | ControlResult | ClosedLoopResult:
    """The stored result of ``stage`` of a run, equal to what was written.

    Parameters
    ----------
    root : pathlib.Path
        The run directory.
    stage : str
        One of ``STORED_RESULTS`` (``"impulse"``, ``"identify"``, ``"control"``, ``"closed_loop"``).

    Returns
    -------
    The stage's result dataclass.

    Raises
    ------
    harness.io.codec.CodecError
        The file is missing, unreadable or holds another type.
    """
    if stage not in STORED_RESULTS:
        raise ValueError(f"stage {stage!r}: stored results exist for {', '.join(STORED_RESULTS)}")
    name, cls = STORED_RESULTS[stage]
    return codec.load(root / name, cls)


# --------------------------------------------------------------------------- summaries

#: Where a run's typed summaries are stored (``save_summary``; the manifest shows them as JSON).
SUMMARY = f"{RESULTS}/summary.npz"


@dataclass(frozen=True, eq=False)
class RunSummary:
    """Every stage's key figures of a run (``None``: the stage did not run), in stage order.

    The manifest's ``summary`` is ``harness.jsonable.to_json`` of it; ``results/summary.npz``
    stores it (``save_summary``, ``load_summary``).

    Attributes
    ----------
    plant, impulse, identify, control : the stages' ``summary()``.
    closed_loop : one ``CaseSummary`` per closed-loop case, in the configured order.
    checks : the closed-loop validation verdict.
    """

    plant: PlantSummary | None = None
    impulse: ImpulseSummary | None = None
    identify: IdentifySummary | None = None
    control: ControlSummary | None = None
    closed_loop: tuple[CaseSummary, ...] | None = None
    checks: ChecksSummary | None = None


def save_summary(run: RunDir, summary: RunSummary) -> None:
    """Write ``results/summary.npz`` (atomically; ``harness.io.codec``).

    Parameters
    ----------
    run : harness.io.rundir.RunDir
        The run directory written into.
    summary : RunSummary
        The summaries of the stages done so far.
    """
    codec.save(run.path(SUMMARY), summary)


def load_summary(root: Path) -> RunSummary:
    """The typed summaries of a run (or simulations) directory, equal to what was written.

    Parameters
    ----------
    root : pathlib.Path
        The run directory.

    Returns
    -------
    RunSummary

    Raises
    ------
    harness.io.codec.CodecError
        ``results/summary.npz`` is missing (a run written before summaries were stored: its
        manifest still shows them, as JSON), unreadable or holds another type.
    """
    path = root / SUMMARY
    if not path.is_file():
        raise codec.CodecError(f"{path}: no stored summaries (a run of an older harness, or not a run directory; "
                               "its manifest.json shows them as JSON): rerun it to read them")
    return codec.load(path, RunSummary)
