"""Rerun view of a harness run, live or replayed from its MCAP record.

MCAP is the record, Rerun is a view: ``replay`` rebuilds from the MCAP file
alone (via ``harness.io.mcap_reader.read_recording``) the same entities, with the same
row counts, as live logging of the same data through ``RunView``; both go
through the one ``RunView`` class, which is the only place entity paths are
decided. Every logging concern is one small ``log_xxx()`` function that sends a
whole block with ``send_columns``; fixed data is ``static``.

What is drawn (entity paths in ``ENTITY_*``):

* ``/truss``: the truss in 2-D, undeformed (grey, static) and deformed at the
  decimated frame rate, the deformation magnified (``TrussStyle.magnification``,
  by default so that the largest nodal displacement is ``AUTO_DISPLAY_FRACTION``
  of a bay); bars coloured by axial strain (blue compression, grey zero, red
  tension; static colour legend under the truss); actuator forces as arrows at
  the actuated nodes; fixed supports and sensor nodes labelled (static).
  Rerun's 2-D views have y pointing down, so world (x, z) is drawn at (x, -z).
* ``/signals/<name>``: every recorded signal as time series (names and distinct
  colours static).
* ``/covariance/<name>``: for y and u, the running RMS of the vector,
  sqrt(mean_k |x_k|^2) = sqrt(trace of the running covariance estimate), against
  the analytic (Lyapunov) value as a constant grey line, one view per quantity.

Every colour reads on the viewer's light and dark themes (the web viewer follows
the browser's, which is light in a headless Chromium). ``default_blueprint`` lays
the truss across the top, fitted by its visual bounds, above y and u beside their
running RMS; ``tests/harness/io/test_browser.py`` checks it, served, in a real browser.

The deformation scale cannot be known before the run, so a live ``RunView``
fixes each style parameter at the first flushed block where it is needed (a
block of zeros draws the same whatever the scale). Record
``RunView.view_metadata()`` in the MCAP (metadata record ``VIEW_METADATA``) so a
replay uses the same scales; without it ``replay`` chooses them from all
recorded frames (same entities and rows, other scales).

Where the stream goes (a .rrd file, a native viewer, a served web viewer) is
``harness.io.viewer.open_viewer``'s choice. Live use::

    viewer = open_viewer("save", rrd_path=rrd, blueprint=default_blueprint(geometry, topics))
    with McapRecorder(mcap, geometry=geometry) as rec, \
            RunView(viewer.rec, geometry, analytic_rms={TOPIC_Y: s_y, TOPIC_U: s_u}) as view:
        try:
            for t, y, u, q in blocks:
                rec.add_signal_block(TOPIC_Y, t, y, names=..., units="m/s")
                view.log_signal(TOPIC_Y, t, y, names=..., units="m/s")  # same for u
                rec.add_truss_frames(t, q)
                view.log_truss(t, q, u=u)
        finally:  # also on Ctrl-C: the replay then draws with the same scales
            view.flush()
            rec.add_metadata(VIEW_METADATA, view.view_metadata())
    viewer.close()
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from harness.io.mcap_reader import Recording, read_recording
from harness.io.mcap_schema import DEFAULT_FRAME_RATE_HZ, DEFAULT_TIMELINE, TOPIC_U, TOPIC_Y, FrameDecimator, RecordingError
from harness.io.viewer import DEFAULT_GRPC_PORT, DEFAULT_WEB_PORT, Viewer, open_viewer
from harness.sim.truss import TrussGeometry

#: Name of the MCAP metadata record holding the view's scales and analytic values.
VIEW_METADATA = "view"

ENTITY_TRUSS = "/truss"
ENTITY_UNDEFORMED = "/truss/undeformed"
ENTITY_SUPPORTS = "/truss/supports"
ENTITY_SENSORS = "/truss/sensors"
ENTITY_BARS = "/truss/bars"
ENTITY_NODES = "/truss/nodes"
ENTITY_FORCES = "/truss/forces"
ENTITY_LEGEND_COLORS = "/truss/legend/colors"
ENTITY_LEGEND_LABELS = "/truss/legend/labels"
ENTITY_COVARIANCE = "/covariance"

#: Auto magnification: the largest nodal displacement is drawn as this fraction of a bay.
AUTO_DISPLAY_FRACTION = 0.10
#: Auto force scale: the largest actuator force is drawn as this fraction of a bay.
AUTO_ARROW_FRACTION = 0.5
#: Running-RMS lines are logged at this rate, Hz of simulation time (every
#: sample enters the estimate; 100 Hz is smooth at any zoom of a minutes-long run).
DEFAULT_COVARIANCE_RATE_HZ = 100.0
#: RunView buffers this much simulation time per topic before sending, s.
DEFAULT_FLUSH_EVERY_S = 1.0
#: Drawing sizes, as fractions of the bay length.
BAR_RADIUS_FRACTION = 0.012
UNDEFORMED_RADIUS_FRACTION = 0.004
NODE_RADIUS_FRACTION = 0.025
MOVING_NODE_RADIUS_FRACTION = 0.015
SUPPORT_RADIUS_FRACTION = 0.06
ARROW_RADIUS_FRACTION = 0.015
#: Colour legend: number of colour segments, offset below the truss in bays,
#: length as a fraction of the span, bar radius as a fraction of the bay.
LEGEND_SEGMENTS = 33
LEGEND_OFFSET_BAYS = 0.6
LEGEND_LENGTH_FRACTION = 1.0 / 3.0
LEGEND_RADIUS_FRACTION = 0.05
#: Legend title centre, as a fraction of the span from the left end: right of the colour bar,
#: so that it never overlaps the end labels (Rerun centres a label under its point).
LEGEND_TITLE_FRACTION = 0.68
#: Room kept under the legend for its labels, bays.
LEGEND_LABEL_ROOM_BAYS = 0.2
#: Empty space around the truss in the 2-D view, bays.
VIEW_MARGIN_BAYS = 0.25
#: Share of the viewport height given to the truss view (the plots share the rest): in a
#: 16:9 window this panel is a little wider than the truss with its legend (~4:1), so the
#: truss fills its height and most of its width instead of a thin strip.
TRUSS_ROW_SHARE = 0.42
#: Diverging strain colormap (blue, grey, red), RGB at -1, 0, +1 of the strain limit: the end
#: points of Moreland's cool-warm map around a mid grey (his light grey centre vanishes on the
#: web viewer's light theme; every colour here reads on light and dark backgrounds).
STRAIN_COLORMAP_RGB = np.array([[59, 76, 192], [150, 150, 150], [180, 4, 38]], dtype=float)
UNDEFORMED_RGB = (190, 190, 190)
SUPPORT_RGB = (60, 60, 60)
NODE_RGB = (90, 90, 90)
SENSOR_RGB = (0, 150, 0)
FORCE_RGB = (255, 140, 0)
#: Series colours of signal plots, cycled over the columns (Okabe & Ito's colour-blind-safe
#: palette without black and yellow, which vanish on the dark and the light theme).
SIGNAL_PALETTE_RGB = ((230, 159, 0), (86, 180, 233), (0, 158, 115), (0, 114, 178), (213, 94, 0),
                      (204, 121, 167))
#: Running RMS drawn bold in colour, the analytic value thin in grey (Rerun has no dashed lines).
RUNNING_RMS_RGB, RUNNING_RMS_COLOUR_NAME = (86, 180, 233), "blue"
ANALYTIC_RMS_RGB, ANALYTIC_RMS_COLOUR_NAME = (128, 128, 128), "grey"
RUNNING_RMS_WIDTH_PX = 2.5
ANALYTIC_RMS_WIDTH_PX = 1.5



# --------------------------------------------------------------------------- style


@dataclass(frozen=True, eq=False)
class TrussStyle:
    """Scales of the truss drawing.

    Attributes
    ----------
    magnification : drawn displacement per true displacement (dimensionless).
    strain_limit : |axial strain| drawn at the ends of the colormap (dimensionless).
    force_scale_m_n : drawn arrow length per actuator force, m/N.
    """

    magnification: float
    strain_limit: float
    force_scale_m_n: float

    def __post_init__(self) -> None:
        for key in ("magnification", "strain_limit", "force_scale_m_n"):
            v = getattr(self, key)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"TrussStyle.{key} = {v!r}: must be a finite number > 0")

    @classmethod
    def auto(cls, geometry: TrussGeometry, q: np.ndarray, u: np.ndarray | None = None) -> TrussStyle:
        """Scales from data: the largest displacement, strain and force of the samples.

        Parameters
        ----------
        geometry : the truss.
        q : (n, n_dof) DOF displacements, m.
        u : (n, n_u) actuator forces, N, or ``None``.

        A scale whose data is all zero is set to 1 (nothing is drawn differently).
        """
        return cls(magnification=_auto_magnification(geometry, q) or 1.0,
                   strain_limit=_auto_strain_limit(geometry, q) or 1.0,
                   force_scale_m_n=_auto_force_scale(geometry, u) or 1.0)


def _auto_magnification(geometry: TrussGeometry, q: np.ndarray) -> float | None:
    d = geometry.nodal_displacement(np.asarray(q, dtype=float))
    d_max = float(np.max(np.hypot(d[..., 0], d[..., 1]), initial=0.0))
    return AUTO_DISPLAY_FRACTION * geometry.bay_length_m / d_max if d_max > 0 else None


def _auto_strain_limit(geometry: TrussGeometry, q: np.ndarray) -> float | None:
    s_max = float(np.max(np.abs(geometry.bar_strain(np.asarray(q, dtype=float))), initial=0.0))
    return s_max if s_max > 0 else None


def _auto_force_scale(geometry: TrussGeometry, u: np.ndarray | None) -> float | None:
    if u is None:
        return None
    u_max = float(np.max(np.abs(u), initial=0.0))
    return AUTO_ARROW_FRACTION * geometry.bay_length_m / u_max if u_max > 0 else None


def strain_colors(strain: np.ndarray, strain_limit: float) -> np.ndarray:
    """RGB colours of strains on the diverging map ``STRAIN_COLORMAP_RGB``.

    Parameters
    ----------
    strain : (...,) axial strains (dimensionless); clipped to +-strain_limit.
    strain_limit : strain drawn at the ends of the map, > 0.

    Returns
    -------
    (..., 3) uint8 array.
    """
    s = np.clip(np.asarray(strain, dtype=float) / strain_limit, -1.0, 1.0)
    knots = np.array([-1.0, 0.0, 1.0])
    rgb = np.stack([np.interp(s, knots, STRAIN_COLORMAP_RGB[:, c]) for c in range(3)], axis=-1)
    return np.round(rgb).astype(np.uint8)


def _time_column(timeline: str, t_s: np.ndarray) -> rr.TimeColumn:
    """Duration column in ns, rounded like the MCAP log times (Rerun truncates float seconds)."""
    t_ns = np.round(np.asarray(t_s, dtype=float) * 1e9).astype(np.int64)
    return rr.TimeColumn(timeline, duration=t_ns.astype("timedelta64[ns]"))


def _screen(xz: np.ndarray) -> np.ndarray:
    """World (x, z) -> Rerun 2-D (x, -z): Rerun's 2-D y axis points down."""
    out = np.array(xz, dtype=float)
    out[..., 1] *= -1.0
    return out


class RunningMeanSquare:
    """Running mean of |x|^2 over all samples seen, as an RMS.

    sigma(k) = sqrt( sum_{j<=k} |x_j|^2 / (k + 1) ): the square root of the trace
    of the running covariance estimate (zero-mean signals), to compare with the
    analytic sqrt(trace(C P C^T)). The sums are carried sequentially, so the
    result does not depend on how the samples are split into blocks (bit for bit).
    """

    def __init__(self) -> None:
        self.n_samples = 0
        self.sum_sq = 0.0

    def update(self, values: np.ndarray) -> np.ndarray:
        """Add (n, width) samples; return the (n,) running RMS after each of them."""
        v = np.asarray(values, dtype=float)
        row = (v * v).sum(axis=1)
        cum = np.cumsum(np.concatenate([[self.sum_sq], row]))[1:]
        count = self.n_samples + np.arange(1, row.size + 1)
        if row.size:
            self.sum_sq, self.n_samples = float(cum[-1]), int(count[-1])
        return np.sqrt(cum / count)


# --------------------------------------------------------------------------- log_xxx


def log_geometry(rec: rr.RecordingStream, geometry: TrussGeometry) -> None:
    """Static parts of the truss: undeformed bars, fixed supports, labelled sensor nodes, and the
    colour and size of the moving nodes (their positions come per frame)."""
    bay = geometry.bay_length_m
    xy = _screen(geometry.node_xy)
    rec.log(ENTITY_NODES, rr.Points2D.from_fields(colors=NODE_RGB, radii=MOVING_NODE_RADIUS_FRACTION * bay),
            static=True)
    rec.log(ENTITY_UNDEFORMED, rr.LineStrips2D(xy[geometry.bars], radii=UNDEFORMED_RADIUS_FRACTION * bay,
                                               colors=UNDEFORMED_RGB, draw_order=1.0), static=True)
    fixed = np.setdiff1d(np.arange(geometry.n_nodes), geometry.dof_node)
    if fixed.size:
        rec.log(ENTITY_SUPPORTS, rr.Points2D(xy[fixed], radii=SUPPORT_RADIUS_FRACTION * bay, colors=SUPPORT_RGB,
                                             labels=[geometry.node_names[i] for i in fixed], draw_order=2.0),
                static=True)
    if geometry.sensor_names:
        nodes = geometry.dof_node[geometry.sensor_dof]
        rec.log(ENTITY_SENSORS, rr.Points2D(xy[nodes], radii=NODE_RADIUS_FRACTION * bay, colors=SENSOR_RGB,
                                            labels=list(geometry.sensor_names), draw_order=2.0), static=True)


def log_force_style(rec: rr.RecordingStream, geometry: TrussGeometry) -> None:
    """Static colour and width of the actuator force arrows (their vectors come per frame)."""
    rec.log(ENTITY_FORCES, rr.Arrows2D.from_fields(colors=FORCE_RGB, radii=ARROW_RADIUS_FRACTION * geometry.bay_length_m),
            static=True)


def log_strain_legend(rec: rr.RecordingStream, geometry: TrussGeometry, style: TrussStyle) -> None:
    """Static colour bar under the truss: its end strains under its ends, the title (with the
    magnification) to its right, so no two labels overlap."""
    bay = geometry.bay_length_m
    x0, x1 = float(geometry.node_xy[:, 0].min()), float(geometry.node_xy[:, 0].max())
    y = -float(geometry.node_xy[:, 1].min()) + LEGEND_OFFSET_BAYS * bay
    width = (x1 - x0) * LEGEND_LENGTH_FRACTION
    edges = np.linspace(x0, x0 + width, LEGEND_SEGMENTS + 1)
    strips = np.stack([np.column_stack([edges[:-1], np.full(LEGEND_SEGMENTS, y)]),
                       np.column_stack([edges[1:], np.full(LEGEND_SEGMENTS, y)])], axis=1)
    colors = strain_colors(np.linspace(-1.0, 1.0, LEGEND_SEGMENTS) * style.strain_limit, style.strain_limit)
    rec.log(ENTITY_LEGEND_COLORS, rr.LineStrips2D(strips, colors=colors, radii=LEGEND_RADIUS_FRACTION * bay), static=True)
    lim = style.strain_limit
    rec.log(ENTITY_LEGEND_LABELS, rr.Points2D(
        [[x0, y], [x0 + width, y], [x0 + LEGEND_TITLE_FRACTION * (x1 - x0), y]], radii=0.0, labels=[
            f"\u2212{lim:.2e} compression", f"+{lim:.2e} tension",
            f"colour: axial strain \u2014 deformation drawn \u00d7{style.magnification:.3g}"]),
        static=True)


def log_signal_style(rec: rr.RecordingStream, entity: str, names: Sequence[str], units: Sequence[str]) -> None:
    """Static series names (with units) and distinct colours (``SIGNAL_PALETTE_RGB``) of a time-series entity."""
    colors = [SIGNAL_PALETTE_RGB[i % len(SIGNAL_PALETTE_RGB)] for i in range(len(names))]
    rec.log(entity, rr.SeriesLines(names=[f"{n} [{u}]" for n, u in zip(names, units)], colors=colors),
            static=True)


def log_covariance_style(rec: rr.RecordingStream, entity: str, quantity: str, *, has_analytic: bool) -> None:
    """Static series of a running-RMS entity: the running RMS in colour, the analytic value in grey.

    Parameters
    ----------
    entity : e.g. ``"/covariance/y"``.
    quantity : the signal's short name, e.g. ``"y"``.
    has_analytic : whether ``log_covariance_block`` also sends the analytic value (second series).
    """
    names, colors, widths = [f"running RMS |{quantity}|"], [RUNNING_RMS_RGB], [RUNNING_RMS_WIDTH_PX]
    if has_analytic:
        names.append(f"analytic RMS |{quantity}|")
        colors.append(ANALYTIC_RMS_RGB)
        widths.append(ANALYTIC_RMS_WIDTH_PX)
    rec.log(entity, rr.SeriesLines(names=names, colors=colors, widths=widths), static=True)


def log_signal_block(rec: rr.RecordingStream, entity: str, t_s: np.ndarray, values: np.ndarray, *,
                     timeline: str = DEFAULT_TIMELINE) -> None:
    """One block of a signal as one ``send_columns`` call.

    Parameters
    ----------
    entity : e.g. ``"/signals/y"``.
    t_s : (n,) times, s, on ``timeline``.
    values : (n, width) samples.
    """
    if len(t_s) == 0:
        return
    rec.send_columns(entity, indexes=[_time_column(timeline, t_s)],
                     columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=float)))


def log_covariance_block(rec: rr.RecordingStream, entity: str, t_s: np.ndarray, running_rms: np.ndarray, *,
                         analytic: float | None = None, timeline: str = DEFAULT_TIMELINE) -> None:
    """Running RMS (and the constant analytic value, if known) at the given samples.

    Parameters
    ----------
    entity : e.g. ``"/covariance/y"``.
    t_s : (n,) times, s.
    running_rms : (n,) running RMS values (``RunningMeanSquare.update``), in the signal's unit.
    analytic : analytic RMS sqrt(trace(C P C^T)) in the same unit, or ``None``.
    """
    if len(t_s) == 0:
        return
    cols = [np.asarray(running_rms, dtype=float)]
    if analytic is not None:
        cols.append(np.full(len(t_s), float(analytic)))
    rec.send_columns(entity, indexes=[_time_column(timeline, t_s)],
                     columns=rr.Scalars.columns(scalars=np.column_stack(cols)))


def log_truss_block(rec: rr.RecordingStream, geometry: TrussGeometry, t_s: np.ndarray, q: np.ndarray, *,
                    style: TrussStyle, u: np.ndarray | None = None, timeline: str = DEFAULT_TIMELINE) -> None:
    """Truss frames (all given rows; decimate first): bars by strain, nodes, force arrows.

    Parameters
    ----------
    geometry : the truss.
    t_s : (n_frames,) frame times, s.
    q : (n_frames, n_dof) DOF displacements, m.
    style : scales of the drawing.
    u : (n_frames, n_u) actuator forces, N, drawn as arrows at the actuated nodes;
        ``None`` draws no arrows.
    """
    n = len(t_s)
    if n == 0:
        return
    bay = geometry.bay_length_m
    q = np.asarray(q, dtype=float)
    index = [_time_column(timeline, t_s)]
    pos = _screen(geometry.node_positions(q, magnification=style.magnification))  # (n, n_nodes, 2)
    colors = strain_colors(geometry.bar_strain(q), style.strain_limit)
    rec.send_columns(ENTITY_BARS, indexes=index, columns=rr.LineStrips2D.columns(
        strips=pos[:, geometry.bars].reshape(-1, 2, 2), colors=colors.reshape(-1, 3),
        radii=np.full(n * geometry.n_bars, BAR_RADIUS_FRACTION * bay)).partition(lengths=[geometry.n_bars] * n))
    rec.send_columns(ENTITY_NODES, indexes=index, columns=rr.Points2D.columns(
        positions=pos.reshape(-1, 2)).partition(lengths=[geometry.n_nodes] * n))
    if u is None:
        return
    u = np.asarray(u, dtype=float)
    n_u = len(geometry.actuator_dof)
    if u.shape != (n, n_u):
        raise ValueError(f"u has shape {u.shape}: must be ({n}, {n_u}), one force per actuator")
    direction = _screen(np.eye(2)[geometry.dof_dir[geometry.actuator_dof]])  # (n_u, 2)
    vectors = style.force_scale_m_n * u[:, :, None] * direction[None, :, :]
    origins = pos[:, geometry.dof_node[geometry.actuator_dof]]
    rec.send_columns(ENTITY_FORCES, indexes=index, columns=rr.Arrows2D.columns(
        origins=origins.reshape(-1, 2), vectors=vectors.reshape(-1, 2)).partition(lengths=[n_u] * n))


def covariance_entity(topic: str) -> str:
    """Entity of the running RMS of a signal topic: ``/signals/y`` -> ``/covariance/y``."""
    return f"{ENTITY_COVARIANCE}/{topic.rsplit('/', 1)[-1]}"


# --------------------------------------------------------------------------- blueprint


def truss_bounds(geometry: TrussGeometry) -> rrb.VisualBounds2D:
    """Visual bounds of the truss view: the truss, its legend and labels, and a small margin (m)."""
    bay = geometry.bay_length_m
    xy = _screen(geometry.node_xy)
    margin = (SUPPORT_RADIUS_FRACTION + VIEW_MARGIN_BAYS) * bay
    bottom = xy[:, 1].max() + (LEGEND_OFFSET_BAYS + LEGEND_LABEL_ROOM_BAYS) * bay
    return rrb.VisualBounds2D(x_range=[float(xy[:, 0].min() - margin), float(xy[:, 0].max() + margin)],
                              y_range=[float(xy[:, 1].min() - margin), float(bottom + margin)])


def default_blueprint(geometry: TrussGeometry, signal_topics: Sequence[str], *,
                      covariance_topics: Sequence[str] = (TOPIC_Y, TOPIC_U),
                      timeline: str = DEFAULT_TIMELINE) -> rrb.Blueprint:
    """Layout: the truss (2-D) across the top; under it y and u, each beside its running RMS
    (one axis per quantity: their scales differ by 10x); other signals in a second tab.

    The side panels start collapsed and the time panel shows only its controls, so the
    views get the window.
    """
    truss = rrb.Spatial2DView(origin=ENTITY_TRUSS, name="truss (world x-z; deformation magnified)",
                              visual_bounds=truss_bounds(geometry))
    names = {TOPIC_Y: ("y: sensor velocities", "m/s"), TOPIC_U: ("u: actuator forces", "N")}
    shown = [t for t in (TOPIC_Y, TOPIC_U) if t in signal_topics]
    signals = [rrb.TimeSeriesView(origin=t, name=f"{names[t][0]} [{names[t][1]}]") for t in shown]
    # two lines told apart by the title: a legend box would cover the estimate's start
    rms = [rrb.TimeSeriesView(origin=covariance_entity(t), plot_legend=rrb.PlotLegend(visible=False),
                              name=f"running RMS |{t.rsplit('/', 1)[-1]}| ({RUNNING_RMS_COLOUR_NAME}) "
                                   f"vs analytic ({ANALYTIC_RMS_COLOUR_NAME}) [{names[t][1]}]")
           for t in shown if t in covariance_topics]
    columns = [rrb.Vertical(*views) for views in (signals, rms) if views]
    main = (rrb.Vertical(truss, rrb.Horizontal(*columns), row_shares=[TRUSS_ROW_SHARE, 1.0 - TRUSS_ROW_SHARE],
                         name="closed loop") if columns else truss)
    others = [rrb.TimeSeriesView(origin=t, name=t) for t in signal_topics if t not in (TOPIC_Y, TOPIC_U)]
    root = rrb.Tabs(main, rrb.Grid(*others, name="other signals")) if others else main
    return rrb.Blueprint(root, rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(timeline=timeline, state="collapsed"))


# --------------------------------------------------------------------------- run view


class RunView:
    """The Rerun view of one run: decides every entity path; live logging and replay both use it.

    Blocks are buffered and sent once a topic holds ``flush_every_s`` of
    simulation time (one ``send_columns`` costs ~0.3 ms whatever its size, so
    0.1 s blocks made live logging 6x slower than 1 s blocks). Call ``flush()``
    (or use the view as a context manager) before closing the viewer.

    Parameters
    ----------
    rec : the Rerun stream (``open_viewer(...).rec``); ``None`` (viewer mode ``"none"``) sends nothing and
        only computes the view metadata.
    geometry : the truss; its static parts are logged at once.
    style : scales of the truss drawing; ``None`` picks each scale from the first
        flushed block that needs it (see the module docstring).
    frame_rate_hz : truss frame rate, Hz of simulation time (decimated by
        ``FrameDecimator``, as in ``McapRecorder``).
    covariance_topics : signals whose running RMS is drawn.
    analytic_rms : analytic RMS per topic (same unit as the signal), drawn as
        constant lines.
    covariance_rate_hz : rate of the running-RMS lines, Hz of simulation time.
    signal_topics : the signals drawn (``log_signal`` ignores others); ``None`` draws
        all. Every drawn signal goes to Rerun at full rate.
    flush_every_s : buffer span per topic before sending, s of simulation time; 0
        sends every block at once.
    """

    def __init__(self, rec: rr.RecordingStream | None, geometry: TrussGeometry, *, style: TrussStyle | None = None,
                 frame_rate_hz: float = DEFAULT_FRAME_RATE_HZ,
                 covariance_topics: Sequence[str] = (TOPIC_Y, TOPIC_U),
                 analytic_rms: Mapping[str, float] | None = None,
                 covariance_rate_hz: float = DEFAULT_COVARIANCE_RATE_HZ,
                 signal_topics: Sequence[str] | None = None,
                 flush_every_s: float = DEFAULT_FLUSH_EVERY_S):
        geometry.validate()
        if not np.isfinite(flush_every_s) or flush_every_s < 0:
            raise ValueError(f"flush_every_s = {flush_every_s!r}: must be a finite number >= 0")
        FrameDecimator(covariance_rate_hz)  # validates the rate
        self.rec = rec
        self.geometry = geometry
        self.frame_rate_hz = float(frame_rate_hz)
        self.covariance_rate_hz = float(covariance_rate_hz)
        self.analytic_rms = {k: float(v) for k, v in (analytic_rms or {}).items()}
        self.flush_every_s = float(flush_every_s)
        self._signal_topics = None if signal_topics is None else tuple(signal_topics)
        self._covariance_topics = tuple(covariance_topics)
        self._magnification = style.magnification if style else None
        self._strain_limit = style.strain_limit if style else None
        self._force_scale = style.force_scale_m_n if style else None
        self._frames = FrameDecimator(frame_rate_hz)
        self._last_t: dict[str, float] = {}
        self._signals: dict[str, _SignalBuffer] = {}
        self._truss: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]] = []
        self._truss_has_u: bool | None = None
        self._covariance: dict[str, tuple[RunningMeanSquare, FrameDecimator]] = {}
        self._legend_logged = False
        self._force_style_logged = False
        # a disabled stream (viewer mode "none") only computes the view metadata: Rerun warns on every
        # call to one, and sending costs ~8 % of the loop for nothing
        self._sending = rec is not None and rec.is_enabled()
        if self._sending:
            log_geometry(rec, geometry)

    def __enter__(self) -> RunView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.flush()

    @property
    def style(self) -> TrussStyle:
        """The scales in use (1 for any not fixed yet)."""
        return TrussStyle(magnification=self._magnification or 1.0, strain_limit=self._strain_limit or 1.0,
                          force_scale_m_n=self._force_scale or 1.0)

    def view_metadata(self) -> dict[str, str]:
        """What ``replay`` needs to draw the same: record it as MCAP metadata ``VIEW_METADATA``.

        Call it after ``flush()``: the automatic scales are fixed when blocks are sent.
        """
        style = self.style
        out = {"magnification": repr(style.magnification), "strain_limit": repr(style.strain_limit),
               "force_scale_m_n": repr(style.force_scale_m_n),
               "covariance_rate_hz": repr(self.covariance_rate_hz),
               "covariance_topics": ",".join(self._covariance_topics)}
        if self._signal_topics is not None:
            out["signal_topics"] = ",".join(self._signal_topics)
        out.update({f"analytic_rms:{k}": repr(v) for k, v in self.analytic_rms.items()})
        return out

    def _check_times(self, key: str, t_s: np.ndarray) -> None:
        if t_s.ndim != 1 or (t_s.size > 1 and np.any(np.diff(t_s) <= 0)):
            raise ValueError(f"{key}: t_s must be a strictly increasing (n,) array")
        if t_s.size and t_s[0] <= self._last_t.get(key, -np.inf):
            raise ValueError(f"{key}: block starts at t = {t_s[0]!r} s, not after the previous block's end")
        if t_s.size:
            self._last_t[key] = float(t_s[-1])

    def log_signal(self, topic: str, t_s: np.ndarray, values: np.ndarray, *, names: Sequence[str],
                   units: str | Sequence[str], timeline: str = DEFAULT_TIMELINE) -> None:
        """One block of a signal (the same arguments as ``McapRecorder.add_signal_block``)."""
        if self._signal_topics is not None and topic not in self._signal_topics:
            return
        t_s = np.asarray(t_s, dtype=float)
        values = np.asarray(values, dtype=float)
        buf = self._signals.get(topic)
        width = buf.width if buf else (values.shape[1] if values.ndim == 2 else -1)
        if values.shape != (t_s.shape[0], width) or width < 1:
            raise ValueError(f"{topic}: values has shape {values.shape}: must be ({t_s.shape[0]}, width"
                             f"{'' if buf is None else f' = {width}'})")
        self._check_times(topic, t_s)
        if buf is None:
            units = (units,) * width if isinstance(units, str) else tuple(units)
            if self._sending:
                log_signal_style(self.rec, topic, names, units)
            if topic in self._covariance_topics:
                if self._sending:
                    log_covariance_style(self.rec, covariance_entity(topic), topic.rsplit("/", 1)[-1],
                                         has_analytic=topic in self.analytic_rms)
                self._covariance[topic] = (RunningMeanSquare(), FrameDecimator(self.covariance_rate_hz))
            buf = self._signals[topic] = _SignalBuffer(width=width, timeline=timeline)
        if t_s.size:
            buf.t.append(t_s)
            buf.v.append(values)
        if buf.t and buf.t[-1][-1] - buf.t[0][0] >= self.flush_every_s:
            self._flush_signal(topic)

    def log_truss(self, t_s: np.ndarray, q: np.ndarray, *, u: np.ndarray | None = None) -> int:
        """One block of truss states (the same as ``McapRecorder.add_truss_frames``), decimated.

        Parameters
        ----------
        t_s : (n,) times, s of simulation time.
        q : (n, n_dof) DOF displacements, m.
        u : (n, n_u) actuator forces, N, at the same times, or ``None`` (no arrows);
            the same choice in every block.

        Returns
        -------
        Number of frames selected (sent with the next flush).
        """
        t_s = np.asarray(t_s, dtype=float)
        q = np.asarray(q, dtype=float)
        n_u = len(self.geometry.actuator_dof)
        if q.shape != (t_s.shape[0], self.geometry.n_dof):
            raise ValueError(f"q has shape {q.shape}: must be ({t_s.shape[0]}, {self.geometry.n_dof})")
        if u is not None and np.shape(u) != (t_s.shape[0], n_u):
            raise ValueError(f"u has shape {np.shape(u)}: must be ({t_s.shape[0]}, {n_u}), one force per actuator")
        if self._truss_has_u is not None and self._truss_has_u != (u is not None):
            raise ValueError("u must be given in every truss block or in none")
        self._truss_has_u = u is not None
        self._check_times(ENTITY_TRUSS, t_s)
        idx = self._frames.select(t_s)
        if idx.size:
            self._truss.append((t_s[idx], q[idx], None if u is None else np.asarray(u, dtype=float)[idx]))
        if self._truss and self._truss[-1][0][-1] - self._truss[0][0][0] >= self.flush_every_s:
            self._flush_truss()
        return int(idx.size)

    def flush(self) -> None:
        """Send everything buffered."""
        for topic in list(self._signals):
            self._flush_signal(topic)
        self._flush_truss()

    def _flush_signal(self, topic: str) -> None:
        buf = self._signals[topic]
        if not buf.t:
            return
        t_s, values = np.concatenate(buf.t), np.concatenate(buf.v)
        buf.t.clear()
        buf.v.clear()
        if self._sending:
            log_signal_block(self.rec, topic, t_s, values, timeline=buf.timeline)
        if topic in self._covariance:
            acc, decimator = self._covariance[topic]
            rms = acc.update(values)
            idx = decimator.select(t_s)
            if self._sending:
                log_covariance_block(self.rec, covariance_entity(topic), t_s[idx], rms[idx],
                                     analytic=self.analytic_rms.get(topic), timeline=buf.timeline)

    def _flush_truss(self) -> None:
        if not self._truss:
            return
        tf = np.concatenate([b[0] for b in self._truss])
        qf = np.concatenate([b[1] for b in self._truss])
        uf = None if self._truss[0][2] is None else np.concatenate([b[2] for b in self._truss])
        self._truss.clear()
        if self._magnification is None:
            self._magnification = _auto_magnification(self.geometry, qf)
        if self._strain_limit is None:
            self._strain_limit = _auto_strain_limit(self.geometry, qf)
        if self._force_scale is None:
            self._force_scale = _auto_force_scale(self.geometry, uf)
        if not self._sending:
            return
        if not self._legend_logged and self._magnification and self._strain_limit:
            log_strain_legend(self.rec, self.geometry, self.style)
            self._legend_logged = True
        if uf is not None and not self._force_style_logged:
            log_force_style(self.rec, self.geometry)
            self._force_style_logged = True
        log_truss_block(self.rec, self.geometry, tf, qf, style=self.style, u=uf)


@dataclass(eq=False)
class _SignalBuffer:
    """Blocks of one topic waiting to be sent (mutable on purpose)."""

    width: int
    timeline: str
    t: list[np.ndarray] = field(default_factory=list)
    v: list[np.ndarray] = field(default_factory=list)


# --------------------------------------------------------------------------- replay


def _float_or(meta: Mapping[str, str], key: str, default: float) -> float:
    try:
        return float(meta[key]) if key in meta else default
    except ValueError:
        raise ValueError(f"{key} = {meta[key]!r} is not a number") from None


def _topic_list(text: str) -> tuple[str, ...]:
    return tuple(t for t in text.split(",") if t)


@dataclass(frozen=True, eq=False)
class ReplayPlan:
    """How a recording is drawn: ``RunView`` settings from its ``VIEW_METADATA`` record.

    Attributes
    ----------
    style : truss scales (recorded, else automatic over all frames; ``None`` if no frames).
    signal_topics : the signals drawn (``None``: all).
    covariance_topics, analytic_rms, covariance_rate_hz, frame_rate_hz : as ``RunView``.
    u_frames : (n_frames, n_u) actuator forces at the frame times, N (zero-order hold
        of ``TOPIC_U``), or ``None`` if no forces or no frames were recorded.
    """

    style: TrussStyle | None
    signal_topics: tuple[str, ...] | None
    covariance_topics: tuple[str, ...]
    analytic_rms: dict[str, float]
    covariance_rate_hz: float
    frame_rate_hz: float
    u_frames: np.ndarray | None


def replay_plan(recording: Recording) -> ReplayPlan:
    """Read the view settings of a recording; ``RecordingError`` if its view metadata is invalid."""
    meta = recording.metadata.get(VIEW_METADATA, {})
    g, frames = recording.geometry, recording.frames
    u_signal = recording.signals.get(TOPIC_U)
    u_frames = None
    if frames is not None and u_signal is not None:
        # zero-order hold: the force in effect at each frame time (exact when sampled there)
        k = np.searchsorted(u_signal.t_s, frames.t_s, side="right") - 1
        u_frames = np.where((k >= 0)[:, None], u_signal.values[np.maximum(k, 0)], 0.0)
    try:
        if {"magnification", "strain_limit", "force_scale_m_n"} <= meta.keys():
            style = TrussStyle(magnification=_float_or(meta, "magnification", 1.0),
                               strain_limit=_float_or(meta, "strain_limit", 1.0),
                               force_scale_m_n=_float_or(meta, "force_scale_m_n", 1.0))
        else:
            style = None if frames is None else TrussStyle.auto(g, frames.q, u_frames)
        shown = meta.get("signal_topics")
        plan = ReplayPlan(
            style=style, signal_topics=None if shown is None else _topic_list(shown),
            covariance_topics=_topic_list(meta.get("covariance_topics", f"{TOPIC_Y},{TOPIC_U}")),
            analytic_rms={k.split(":", 1)[1]: _float_or(meta, k, 0.0) for k in meta if k.startswith("analytic_rms:")},
            covariance_rate_hz=_float_or(meta, "covariance_rate_hz", DEFAULT_COVARIANCE_RATE_HZ),
            frame_rate_hz=frames.frame_rate_hz if frames is not None else DEFAULT_FRAME_RATE_HZ,
            u_frames=u_frames)
        FrameDecimator(plan.covariance_rate_hz)  # validates the rate
    except ValueError as e:
        raise RecordingError(f"{recording.path}: metadata record {VIEW_METADATA!r}: {e}") from e
    return plan


def view_for_recording(rec: rr.RecordingStream | None, recording: Recording, plan: ReplayPlan | None = None) -> RunView:
    """Log a whole ``Recording`` through a ``RunView`` (what ``replay`` does after opening a viewer)."""
    plan = plan or replay_plan(recording)
    view = RunView(rec, recording.geometry, style=plan.style, signal_topics=plan.signal_topics,
                   frame_rate_hz=plan.frame_rate_hz, covariance_topics=plan.covariance_topics,
                   analytic_rms=plan.analytic_rms, covariance_rate_hz=plan.covariance_rate_hz)
    for topic, sig in recording.signals.items():
        view.log_signal(topic, sig.t_s, sig.values, names=sig.names, units=sig.units, timeline=sig.timeline)
    if recording.frames is not None:
        view.log_truss(recording.frames.t_s, recording.frames.q, u=plan.u_frames)
    view.flush()
    return view


def replay(mcap_path: str | Path, *, mode: str, rrd_path: str | Path | None = None,
           recording_id: str | None = None, grpc_port: int = DEFAULT_GRPC_PORT,
           web_port: int = DEFAULT_WEB_PORT) -> Viewer:
    """Rebuild the run's Rerun view from its MCAP file alone.

    Parameters
    ----------
    mcap_path : a recording written by ``harness.io.mcap_writer.McapRecorder``.
    mode, rrd_path, grpc_port, web_port : as ``open_viewer``.
    recording_id : Rerun recording id; default the file's stem.

    Returns
    -------
    The viewer, already closed (.rrd finalized) except in ``"serve"`` mode, where the
    server must stay alive: call ``close()`` when done.

    Raises
    ------
    RecordingError : the file is missing, corrupt or not a moms-harness recording.
    ViewerError : as ``open_viewer``.
    """
    recording = read_recording(mcap_path)
    plan = replay_plan(recording)  # before opening the viewer: a bad record leaves no .rrd behind
    topics = [t for t in recording.signals if plan.signal_topics is None or t in plan.signal_topics]
    blueprint = default_blueprint(recording.geometry, topics,
                                  timeline=next((s.timeline for s in recording.signals.values()), DEFAULT_TIMELINE))
    viewer = open_viewer(mode, rrd_path=rrd_path, recording_id=recording_id or Path(mcap_path).stem,
                         blueprint=blueprint, grpc_port=grpc_port, web_port=web_port)
    try:
        view_for_recording(viewer.rec, recording, plan)
    except BaseException:  # Ctrl-C included: a half replay is not published
        viewer.close(publish=False)
        raise
    if mode != "serve":
        viewer.close()
    return viewer
