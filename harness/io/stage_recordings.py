"""What a run's stages record: the MCAP (and the Rerun view) of the impulse tests and of each closed-loop case.

MCAP is the record, Rerun a view of the same blocks: ``case_sink`` hands every block of
the closed loop to both, and ``harness replay`` rebuilds the view from the MCAP alone.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from harness.io import view
from harness.io.mcap_schema import TOPIC_U, TOPIC_V, TOPIC_W, TOPIC_XHAT, TOPIC_Y, TOPIC_Z
from harness.io.mcap_writer import McapRecorder
from harness.io.viewer import open_viewer
from harness.io.rundir import CONFIG, RunDir, versions
from harness.sim.closed_loop import LoopBlock
from harness.sim.truss import Truss, TrussGeometry
from harness.stages.closed_loop import CasePlan
from harness.stages.impulse import ImpulseResult

IMPULSE_MCAP = "impulse.mcap"
#: Signal topics of a closed-loop record, in logging order.
SIGNAL_TOPICS = (TOPIC_Y, TOPIC_U, TOPIC_W, TOPIC_V, TOPIC_Z, TOPIC_XHAT)


def record_impulse(run: RunDir, impulse: ImpulseResult, truss: Truss) -> None:
    """impulse.mcap: per input one signal channel of the noisy and one of the clean outputs.

    Parameters
    ----------
    run : the run directory (its config.toml is attached).
    impulse : the impulse stage's result.
    truss : geometry and names.
    """
    t, Y, Yn = impulse.t_s, impulse.Y_clean, impulse.Y_noisy
    meta = {"seed": str(impulse.seed), "dt_s": repr(float(t[1] - t[0])),
            "noise_rms_fraction": repr(impulse.noise_rms_fraction),
            "convention": "unit-sample ZOH force pulse, 1 N over [0, dt) on one input; outputs sampled at k dt"}
    with McapRecorder(run.path(IMPULSE_MCAP), metadata={"run": meta, "versions": versions()},
                             geometry=TrussGeometry.from_truss(truss)) as rec:
        rec.add_attachment("config.toml", (run.root / CONFIG).read_bytes(), "application/toml")
        for j, a in enumerate(truss.actuator_names):
            for kind, data in (("y_noisy", Yn), ("y_clean", Y)):
                rec.add_signal_block(f"/impulse/{a}/{kind}", t, data[:, :, j], names=list(truss.sensor_names),
                                     units="m/s", timeline="impulse_time")


def signal_names(truss: Truss, feedback_rows: tuple[int, ...], n_c: int) -> dict[str, tuple[list[str], str]]:
    """Recorded signal topics -> (column names, unit).

    Parameters
    ----------
    truss : sensor and actuator names.
    feedback_rows : sensor rows fed back (the z and v columns).
    n_c : controller states (the xhat columns).
    """
    z_names = [truss.sensor_names[i] for i in feedback_rows]
    return {TOPIC_Y: (list(truss.sensor_names), "m/s"), TOPIC_U: (list(truss.actuator_names), "N"),
            TOPIC_W: ([f"w_{a[2:]}" for a in truss.actuator_names], "N"),
            TOPIC_V: ([f"noise_{s}" for s in z_names], "m/s"), TOPIC_Z: (z_names, "m/s"),
            TOPIC_XHAT: ([f"xi{i}" for i in range(n_c)], "1")}


def record_block(rec: McapRecorder, rv: view.RunView, b: LoopBlock,
                 names: dict[str, tuple[list[str], str]]) -> None:
    """One block of the loop into the MCAP record and the Rerun view (the same data to both).

    Writes each of ``SIGNAL_TOPICS`` (y, u, w, v, z, xhat) as one signal block to
    ``rec`` and to ``rv``, then the truss displacements as frames
    (``McapRecorder.add_truss_frames``, ``RunView.log_truss`` with u as force arrows).

    Parameters
    ----------
    rec : harness.io.mcap_writer.McapRecorder
        The open MCAP recorder of the case.
    rv : harness.io.view.RunView
        The Rerun view of the case.
    b : harness.sim.closed_loop.LoopBlock
        Samples at the controller ticks, time first: ``t_s`` (n,) s, ``y`` (n, n_y) m/s,
        ``u`` and ``w`` (n, n_u) N, ``v`` and ``z`` (n, n_z) m/s, ``xhat`` (n, n_c),
        ``q`` (n, n_dof) m.
    names : dict of str to (list of str, str)
        Per signal topic its column names and unit, as made by ``signal_names``.
    """
    for topic, data in ((TOPIC_Y, b.y), (TOPIC_U, b.u), (TOPIC_W, b.w),
                        (TOPIC_V, b.v), (TOPIC_Z, b.z), (TOPIC_XHAT, b.xhat)):
        if data.shape[1] == 0:  # xhat of an external controller (harness.sil): its state is its own
            continue
        n, unit = names[topic]
        rec.add_signal_block(topic, b.t_s, data, names=n, units=unit)
        rv.log_signal(topic, b.t_s, data, names=n, units=unit)
    rec.add_truss_frames(b.t_s, b.q)
    rv.log_truss(b.t_s, b.q, u=b.u)


def case_paths(plan: CasePlan) -> tuple[str, str]:
    """(MCAP, .rrd) paths of a case, relative to the run directory.

    Parameters
    ----------
    plan : harness.stages.closed_loop.CasePlan
        The planned case; its ``case.name`` names the files.

    Returns
    -------
    mcap, rrd : str
        ``"closed_loop/<case name>.mcap"`` and ``"closed_loop/<case name>.rrd"``.
    """
    return f"closed_loop/{plan.case.name}.mcap", f"closed_loop/{plan.case.name}.rrd"


def case_metadata(plan: CasePlan, *, seed: int) -> dict[str, dict[str, str]]:
    """MCAP metadata of a case: its definition, timing convention, analytic values, versions.

    Parameters
    ----------
    plan : harness.stages.closed_loop.CasePlan
        The planned case: method, N_C, feedback set, rho, controller period T_c (s),
        burn-in and measured ticks, and the analytic continuous and sampled
        covariances sigma_y ((m/s)^2) and sigma_u (N^2).
    seed : int
        The run's seed, recorded as metadata.

    Returns
    -------
    dict of str to dict of str to str
        Metadata records ``{"case": ..., "analytic": ..., "versions": ...}``; every
        value is a string (floats as ``repr``, times in s).
    """
    period, cont, samp = plan.period_s, plan.continuous, plan.sampled
    return {"case": {"method": plan.case.method, "n_c": str(plan.n_c), "feedback": plan.case.feedback,
                     "rho": repr(plan.rho), "controller_period_s": repr(period),
                     "burn_in_s": repr(plan.burn_ticks * period), "duration_s": repr(plan.n_ticks * period),
                     "seed": str(seed), "start": plan.start, "delay_ticks": str(plan.delay_ticks),
                     "timing": "z_k read at t_k after mj_forward; u_k = C xi_k + D z_k applied with w_k over [t_k, t_k+T_c)"
                               + ("" if not plan.delay_ticks else
                                  "; with delay_ticks = 1 the u_k recorded is the one applied: computed at t_{k-1}")},
            "analytic": {"sigma_y_continuous": repr(cont.sigma_y), "sigma_u_continuous": repr(cont.sigma_u),
                         "sigma_y_sampled": repr(samp.sigma_y), "sigma_u_sampled": repr(samp.sigma_u)},
            "versions": versions()}


def controller_npz(plan: CasePlan) -> bytes:
    """The controller and its ROM as an .npz attachment (A, B, C, D, dt_s, feedback_rows, A_R, B_R, C_R).

    Parameters
    ----------
    plan : harness.stages.closed_loop.CasePlan
        The planned case: its discrete controller (``plan.design.controller``), controller
        period ``plan.period_s`` (s), fed-back sensor rows and continuous ROM
        (``plan.rom``).

    Returns
    -------
    bytes
        The ``np.savez`` file content: ``A`` (n_c, n_c), ``B`` (n_c, n_z), ``C`` (n_u, n_c),
        ``D`` (n_u, n_z) of the discrete controller, ``dt_s``, ``feedback_rows`` (n_z,),
        and the ROM's ``A_R``, ``B_R``, ``C_R``.
    """
    c, r = plan.design.controller, plan.rom
    buf = io.BytesIO()
    np.savez(buf, A=c.a, B=c.b, C=c.c, D=c.d, dt_s=plan.period_s, feedback_rows=np.array(plan.feedback_rows),
             A_R=r.a, B_R=r.b, C_R=r.c)
    return buf.getvalue()


@dataclass(frozen=True, eq=False)
class CaseSinks:
    """Sink factory for ``harness.stages.closed_loop.closed_loop``: MCAP + Rerun per case.

    Picklable, so that a worker process (``closed_loop(..., workers=N)``) opens the sinks of
    the cases it runs: every case writes its own MCAP (and, with ``rerun = "save"``, its own
    .rrd). A live viewer (``"spawn"``, ``"serve"``) is one stream for the run: the runner then
    simulates the cases in its own process, one after the other (``harness.run``).

    Attributes
    ----------
    run : the run directory (config.toml is attached to every record).
    truss : geometry and names.
    seed : the run's seed (metadata).
    rerun : viewer mode, one of ``harness.io.viewer.VIEWER_MODES`` (``"save"`` writes the .rrd).
    metadata : further MCAP metadata records (e.g. ``harness.sil``'s ``sil`` record).
    block_hook : called after each block is recorded, with the open recorder, the Rerun view and
        the block (``harness.sil`` adds its wire messages and timing); must be picklable for workers.
    extra_signal_topics : further signal topics the hook logs, added to the viewer's blueprint.
    """

    run: RunDir
    truss: Truss
    seed: int
    rerun: str
    metadata: dict[str, dict[str, str]] | None = None
    block_hook: Callable[[McapRecorder, view.RunView, LoopBlock], None] | None = None
    extra_signal_topics: tuple[str, ...] = ()

    @contextlib.contextmanager
    def __call__(self, plan: CasePlan) -> Iterator[Callable[[LoopBlock], None]]:
        """The recording of one case: yields its per-block callback; finishes both files on exit.

        Parameters
        ----------
        plan : harness.stages.closed_loop.CasePlan
            The planned case (names the files; metadata and attachments).
        """
        run, truss, rerun = self.run, self.truss, self.rerun
        geometry = TrussGeometry.from_truss(truss)
        mcap_rel, rrd_rel = case_paths(plan)
        analytic_rms = {TOPIC_Y: float(np.sqrt(plan.sampled.sigma_y)),
                        TOPIC_U: float(np.sqrt(plan.sampled.sigma_u))}
        viewer = open_viewer(rerun, rrd_path=run.path(rrd_rel) if rerun == "save" else None,
                                  recording_id=plan.case.name,
                                  blueprint=view.default_blueprint(geometry,
                                                                   [*SIGNAL_TOPICS, *self.extra_signal_topics]))
        names = signal_names(truss, plan.feedback_rows, plan.controller.a.shape[0])
        meta = {**case_metadata(plan, seed=self.seed), **(self.metadata or {})}
        hook = self.block_hook

        def on_block(b: LoopBlock) -> None:
            record_block(rec, rv, b, names)
            if hook is not None:
                hook(rec, rv, b)

        with McapRecorder(run.path(mcap_rel), geometry=geometry, metadata=meta) as rec, \
                view.RunView(viewer.rec, geometry, analytic_rms=analytic_rms) as rv:
            rec.add_attachment("controller.npz", controller_npz(plan), "application/x-npz")
            rec.add_attachment("config.toml", (run.root / CONFIG).read_bytes(), "application/toml")
            try:
                yield on_block
            finally:
                rv.flush()
                rec.add_metadata(view.VIEW_METADATA, rv.view_metadata())
                viewer.close()


def case_sinks(run: RunDir, truss: Truss, *, seed: int, rerun: str) -> CaseSinks:
    """Sink factory for ``harness.stages.closed_loop.closed_loop``: MCAP + Rerun per case.

    Parameters
    ----------
    run : the run directory (config.toml is attached to every record).
    truss : geometry and names.
    seed : the run's seed (metadata).
    rerun : viewer mode, one of ``harness.io.viewer.VIEWER_MODES`` (``"save"`` writes the .rrd).

    Returns
    -------
    CaseSinks : picklable (worker processes open their cases' recordings with it).
    """
    return CaseSinks(run=run, truss=truss, seed=seed, rerun=rerun)
