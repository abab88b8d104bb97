"""Matplotlib charts (PNG) drawn from arrays: one function per kind of chart; ``stage_figures`` feeds them results."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from harness.sim.truss import Truss  # noqa: E402

if TYPE_CHECKING:  # annotations only
    from harness.stages.closed_loop import CovarianceRow
    from moms.lqg import SweepRow

#: Figure resolution, dots per inch.
DPI = 130
#: Arrow length for actuators/sensors in the truss drawing, as a fraction of the bay length.
ARROW_FRACTION = 0.45


def _save(fig: plt.Figure, path: Path) -> None:
    """Write a PNG atomically (temporary name, then rename), then close the figure."""
    tmp = path.with_name(path.name + ".partial")
    try:
        fig.savefig(tmp, dpi=DPI, format="png")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)  # safe: the temporary this call wrote (renamed already on success)
        plt.close(fig)


def _direction(d: str) -> np.ndarray:
    return np.array([1.0, 0.0]) if d == "x" else np.array([0.0, 1.0])


def draw_truss(truss: Truss, path: Path) -> None:
    """Truss layout like the paper's Fig. 2: bars, pinned nodes, forces with collocated
    velocity sensors (bold arrows), noncollocated velocity sensors (open arrows)."""
    spec = truss.spec
    xy = truss.node_xy
    L = spec.bay_length_m * ARROW_FRACTION
    fig, ax = plt.subplots(figsize=(11, 3.4))
    for i, j in truss.bars:
        ax.plot(*xy[[i, j]].T, color="0.35", lw=1.4, zorder=1)
    free = [k for k, n in enumerate(truss.node_names) if n not in spec.fixed_nodes]
    ax.scatter(*xy[free].T, s=18, color="k", zorder=3)
    for n in spec.fixed_nodes:
        x, z = xy[truss.node_names.index(n)]
        ax.plot([x], [z], marker=">", ms=13, color="tab:gray", zorder=2)
        ax.plot([x - 0.08, x - 0.08], [z - 0.15, z + 0.15], color="k", lw=3)
    for k, (n, d) in enumerate(spec.actuators):
        p = xy[truss.node_names.index(n)]
        v = _direction(d) * L
        ax.annotate("", xy=p, xytext=p - v, arrowprops=dict(arrowstyle="-|>,head_width=0.4,head_length=0.8",
                                                           lw=3.2, color="tab:red"), zorder=4)
        ax.text(*(p - v * 1.15), f"u{k}/y{k}\n{n}_{d}", ha="center", va="top" if d == "z" else "center",
                fontsize=8, color="tab:red")
    n_u = len(spec.actuators)
    for k, (n, d) in enumerate(spec.extra_sensors):
        p = xy[truss.node_names.index(n)]
        v = _direction(d) * L
        # bottom-chord vertical sensors are drawn below the truss, clear of the bars
        below = d == "z" and p[1] <= xy[:, 1].min()
        tail, head = (p - v, p) if below else (p, p + v)
        ax.annotate("", xy=head, xytext=tail, arrowprops=dict(arrowstyle="-|>", lw=1.3, color="tab:blue",
                                                              ls="--"), zorder=4)
        ax.text(*(p - v * 1.15 if below else p + v * 1.2), f"y{n_u + k}\n{n}_{d}", ha="center",
                va="top" if below else ("bottom" if d == "z" else "center"), fontsize=8, color="tab:blue")
    for k, n in enumerate(truss.node_names):
        ax.text(xy[k, 0] + 0.05, xy[k, 1] + (0.06 if xy[k, 1] > 0 else -0.12), n, fontsize=6.5, color="0.4")
    ax.set_aspect("equal")
    ax.set_xlim(xy[:, 0].min() - 0.6, xy[:, 0].max() + 0.9)
    ax.set_ylim(xy[:, 1].min() - 0.9, xy[:, 1].max() + 0.9)
    ax.set_xlabel("x, m")
    ax.set_ylabel("z, m")
    ax.set_title(f"{truss.n_dof}-DOF planar truss: bold red = force input with collocated velocity sensor, "
                 "dashed blue = noncollocated velocity sensor", fontsize=9)
    fig.tight_layout()
    _save(fig, path)


def plot_impulse_responses(t_s: np.ndarray, Y_clean: np.ndarray, Y_noisy: np.ndarray, sensor_names: tuple[str, ...],
                 actuator_names: tuple[str, ...], path: Path, *, window_s: float = 0.5) -> None:
    """Impulse responses (noisy over clean) of every channel over the first ``window_s`` s."""
    n_t, n_y, n_u = Y_clean.shape
    k = t_s <= window_s
    fig, axes = plt.subplots(n_y, n_u, figsize=(3.4 * n_u, 1.35 * n_y), squeeze=False, sharex=True)
    for i in range(n_y):
        for j in range(n_u):
            ax = axes[i, j]
            ax.plot(t_s[k], Y_noisy[k, i, j] * 1e3, color="0.65", lw=0.6)
            ax.plot(t_s[k], Y_clean[k, i, j] * 1e3, color="tab:blue", lw=0.8)
            if i == 0:
                ax.set_title(actuator_names[j], fontsize=8)
            if j == 0:
                ax.set_ylabel(f"{sensor_names[i]}\nmm/s", fontsize=7)
            ax.tick_params(labelsize=6)
    for ax in axes[-1]:
        ax.set_xlabel("t, s", fontsize=7)
    fig.suptitle("Impulse responses (unit-sample 1 N pulse): noise-free (blue) and with noise (grey)", fontsize=9)
    fig.tight_layout()
    _save(fig, path)


def plot_order_convergence(orders: np.ndarray, kbar_norm: np.ndarray, kbar_true_norm: float, chosen: int,
                           path: Path) -> None:
    """Paper Fig. 3: norm of the identified reduced stiffness K-bar against realization order."""
    fig, ax = plt.subplots(figsize=(6, 3.6))
    ax.plot(orders, kbar_norm, "o-", ms=3, label="identified $\\|\\bar K\\|_2$")
    ax.axhline(kbar_true_norm, color="k", ls="--", lw=1, label="truth (Guyan) $\\|\\bar K\\|_2$")
    ax.axvline(chosen, color="tab:red", lw=1, label=f"chosen order {chosen}")
    ax.set_xlabel("realization order (first-order states)")
    ax.set_ylabel("$\\|\\bar K\\|_2$, N/m")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    ax.set_title("Convergence of the reduced stiffness (cf. paper Fig. 3)", fontsize=9)
    fig.tight_layout()
    _save(fig, path)


def plot_stabilization(orders: list[int], freqs_hz: list[np.ndarray], stable: list[np.ndarray],
                       truth_hz: np.ndarray, path: Path) -> None:
    """Stabilization diagram: identified frequencies per order, stable poles filled."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for f in truth_hz:
        ax.axvline(f, color="0.85", lw=0.8, zorder=0)
    for n, f, s in zip(orders, freqs_hz, stable):
        s = np.asarray(s, dtype=bool)
        ax.scatter(f[~s], np.full((~s).sum(), n), s=8, facecolors="none", edgecolors="tab:gray", lw=0.6)
        ax.scatter(f[s], np.full(s.sum(), n), s=8, color="tab:blue")
    ax.set_xlabel("frequency, Hz (grey lines: truth)")
    ax.set_ylabel("realization order")
    ax.set_title("Stabilization diagram (filled: stable in f, zeta and shape vs the previous order)", fontsize=9)
    fig.tight_layout()
    _save(fig, path)


def plot_matrix(mat: np.ndarray, title: str, path: Path, *, n_physical: int) -> None:
    """Paper Figs. 4-5: |entries| of an identified MOMS matrix (log colour), physical block marked."""
    fig, ax = plt.subplots(figsize=(5.2, 4.6))
    mag = np.abs(mat)
    floor = mag.max() * 1e-8
    im = ax.imshow(np.log10(np.maximum(mag, floor)), cmap="viridis")
    ax.axhline(n_physical - 0.5, color="w", lw=0.8)
    ax.axvline(n_physical - 0.5, color="w", lw=0.8)
    fig.colorbar(im, ax=ax, label="log10 |entry|")
    ax.set_title(title, fontsize=9)
    ax.set_xlabel(f"coordinate (first {n_physical}: q_m; then residual modes by frequency)", fontsize=7)
    fig.tight_layout()
    _save(fig, path)


def plot_frf_overlay(omega: np.ndarray, curves: dict[str, np.ndarray], truth: np.ndarray,
                     sensor_names: tuple[str, ...], actuator_names: tuple[str, ...], path: Path,
                     *, channels: list[tuple[int, int]] | None = None, title: str = "") -> None:
    """|G(i w)| of models against the truth; ``curves`` name -> (n_w, n_y, n_u) complex."""
    n_w, n_y, n_u = truth.shape
    channels = channels or [(i, j) for i in range(n_y) for j in range(n_u)]
    n_col = n_u if len(channels) == n_y * n_u else len(channels)
    n_row = int(np.ceil(len(channels) / n_col))
    fig, axes = plt.subplots(n_row, n_col, figsize=(3.6 * n_col, 2.0 * n_row + 0.6), squeeze=False, sharex=True)
    f = omega / (2 * np.pi)
    for ax, (i, j) in zip(axes.flat, channels):
        ax.loglog(f, np.abs(truth[:, i, j]), color="k", lw=1.2, label="truth")
        for name, g in curves.items():
            ax.loglog(f, np.abs(g[:, i, j]), lw=0.8, label=name)
        ax.set_title(f"{sensor_names[i]} / {actuator_names[j]}", fontsize=7)
        ax.tick_params(labelsize=6)
    for ax in axes[-1]:
        ax.set_xlabel("f, Hz", fontsize=7)
    axes.flat[0].legend(fontsize=6)
    fig.suptitle(title or "Frequency-response magnitude, m/s per N", fontsize=9)
    fig.tight_layout()
    _save(fig, path)


def plot_lqg_tradeoff(rows: Sequence[SweepRow], *, feedback: str, n_c: int, path: Path,
                      references: Sequence[SweepRow] | None = None, paper_fig: str = "") -> None:
    """Paper Figs. 6-11: sigma_y against sigma_u (log-log), one curve per method, unstable points marked."""
    fig, ax = plt.subplots(figsize=(6.2, 4.6))
    methods = sorted({r.method for r in rows if r.n_c == n_c and r.feedback == feedback})
    groups = [(m, [r for r in rows if r.method == m and r.n_c == n_c and r.feedback == feedback])
              for m in methods]
    if references:
        groups += [(m, [r for r in references if r.method == m and r.feedback == feedback])
                   for m in sorted({r.method for r in references})]
    for m, rs in groups:
        rs = sorted(rs, key=lambda r: r.rho)
        st = [r for r in rs if r.stable]
        ax.loglog([r.sigma_u for r in st], [r.sigma_y for r in st], marker="o", ms=2.5, lw=1, label=m,
                  ls="--" if m.startswith("full") else "-")
    # an unstable closed loop has no finite covariance: it is counted (with its rho range) in the title
    txt = "; ".join(f"{m}: {len(u)} (rho {min(u):.2g}..{max(u):.2g})" for m, rs in groups
                    if (u := [r.rho for r in rs if not r.stable]))
    ax.set_xlabel("$\\sigma_u$ = tr U, N$^2$")
    ax.set_ylabel("$\\sigma_y$ = tr Y, (m/s)$^2$")
    ax.set_title(f"{feedback} feedback, N_C = {n_c}" + (f" (cf. paper {paper_fig})" if paper_fig else "")
                 + (f"\nunstable designs (not plotted): {txt}" if txt else ""), fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(True, which="both", lw=0.3)
    fig.tight_layout()
    _save(fig, path)


def plot_running_covariance(t_s: np.ndarray, sy: np.ndarray, su: np.ndarray, row_y: CovarianceRow, row_u: CovarianceRow,
                            path: Path, *, title: str, twin_sy: np.ndarray, twin_su: np.ndarray,
                            estimate_sy: np.ndarray, estimate_su: np.ndarray) -> None:
    """Running estimates of sigma_y and sigma_u: MuJoCo, its linear twin and the combined estimate.

    Parameters
    ----------
    t_s : (n_blocks,) end time of each measured block, s.
    sy, su : (n_blocks,) running MuJoCo sigma_y ((m/s)^2) and sigma_u (N^2).
    row_y, row_u : the case's final sigma_y and sigma_u rows (analytic values, SEs).
    path : PNG file written.
    title : the case's name.
    twin_sy, twin_su : (n_blocks,) running estimates of the linear twin (same noise).
    estimate_sy, estimate_su : (n_blocks,) running combined estimates, (b) + MuJoCo - twin.
    """
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, tr, tw, est, row, unit in ((axes[0], sy, twin_sy, estimate_sy, row_y, "(m/s)$^2$"),
                                       (axes[1], su, twin_su, estimate_su, row_u, "N$^2$")):
        ax.plot(t_s, tr, color="tab:blue", lw=1, label="MuJoCo (c), running mean")
        ax.plot(t_s, tw, color="tab:orange", lw=1, ls=":", label="linear twin (d), same noise")
        ax.plot(t_s, est, color="tab:green", lw=2, zorder=5, label="estimate (b) + (c) - (d)")  # on top of (b)
        ax.axhline(row.analytic_sampled, color="k", lw=1, label="analytic, sampled loop (b)")
        ax.axhline(row.analytic_continuous, color="tab:red", ls="--", lw=1, label="analytic, continuous Eq. 38 (a)")
        se = row.std_error
        ax.axhspan(row.simulated - 3 * se, row.simulated + 3 * se, color="tab:blue", alpha=0.12,
                   label="final (c) ± 3 SE")
        ax.axhspan(row.estimate - 3 * row.estimate_se, row.estimate + 3 * row.estimate_se, color="tab:green",
                   alpha=0.35, label="final estimate ± 3 SE")
        ax.set_xlabel("t, s")
        ax.set_ylabel(f"{row.quantity}, {unit}")
        ax.legend(fontsize=6)
    fig.suptitle(f"Running covariance estimates: {title}", fontsize=9)
    fig.tight_layout()
    _save(fig, path)


def plot_latency_histogram(round_trip_us: np.ndarray, compute_us: np.ndarray, *, deadline_us: float | None,
                           misses: int, title: str, path: Path) -> None:
    """Histogram of a SIL session's round-trip latencies and the controller's own compute times.

    Parameters
    ----------
    round_trip_us : (n,) Sensor send to Actuator receipt of the answered ticks, µs.
    compute_us : (n,) the controller's reported compute times, µs.
    deadline_us : the real-time deadline, µs (a vertical line), or None in lockstep.
    misses : deadline misses (in the legend).
    title : figure title.
    path : PNG to write.
    """
    fig, ax = plt.subplots(figsize=(7, 3.6))
    data = [(round_trip_us, "round trip (plant send to receipt)"), (compute_us, "controller compute_ns")]
    positive = np.concatenate([d[d > 0] for d, _ in data]) if any((d > 0).any() for d, _ in data) else np.ones(1)
    bins = np.logspace(np.log10(max(positive.min(), 1e-2)), np.log10(positive.max() * 1.01), 80)
    for d, label in data:
        if d.size:
            ax.hist(np.clip(d, bins[0], None), bins=bins, histtype="step", label=f"{label}: p50 "
                    f"{np.percentile(d, 50):.3g} µs, p99 {np.percentile(d, 99):.3g} µs, max {d.max():.3g} µs")
    if deadline_us is not None:
        ax.axvline(deadline_us, color="k", ls="--", label=f"deadline {deadline_us:.3g} µs; {misses} misses")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("µs")
    ax.set_ylabel("ticks")
    ax.set_title(title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    _save(fig, path)


def plot_delay_study(labels: Sequence[str], sigma_y: np.ndarray, estimate: np.ndarray, estimate_se: np.ndarray,
                     variants: Sequence[str], path: Path) -> None:
    """sigma_y against the computational delay per ROM case: analytic (lines) and MuJoCo estimates (points).

    Parameters
    ----------
    labels : (n_cases,) case names.
    sigma_y : (n_cases, n_variants) analytic sampled sigma_y, (m/s)^2.
    estimate : (n_cases, n_variants) MuJoCo's combined estimate, (m/s)^2 (NaN: not simulated).
    estimate_se : (n_cases, n_variants) its standard error.
    variants : (n_variants,) e.g. ``("0 ticks", "1 tick", "1 tick, delay-aware design")``.
    path : PNG to write.
    """
    fig, ax = plt.subplots(figsize=(10, 3.8))
    x = np.arange(len(variants))
    for i, label in enumerate(labels):
        line, = ax.plot(x, sigma_y[i], marker="o", mfc="none", label=f"{label} analytic")
        ok = np.isfinite(estimate[i])
        ax.errorbar(x[ok] + 0.04, estimate[i][ok], yerr=3 * estimate_se[i][ok], fmt="x", color=line.get_color(),
                    label=f"{label} MuJoCo estimate ± 3 SE")
    ax.set_xticks(x, variants)
    ax.set_ylabel(r"$\sigma_y$ [(m/s)$^2$]")
    ax.set_title("closed-loop sigma_y against the computational delay")
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    _save(fig, path)


#: Fraction of the curves (seeds) that must cover a sigma_u point for a ratio band to be drawn there.
RATIO_BAND_COVERAGE = 0.5
#: Points of the common sigma_u grid of the ratio bands.
RATIO_BAND_POINTS = 80


def plot_truth_ratio(panels: Sequence[tuple[str, dict[str, list[tuple[np.ndarray, np.ndarray]]]]], path: Path, *,
                     n_cols: int, title: str) -> None:
    """sigma_y(ROM) / sigma_y(full truth) at matched sigma_u against sigma_u, one panel per (feedback, N_C).

    Each method has one curve per seed: one curve is drawn as a line; several as the median and the
    5-95 % band across seeds on a common log sigma_u grid (where at least ``RATIO_BAND_COVERAGE`` of
    them reach). A ratio of 1 is the full-order design on the truth; above 1 the ROM's design lets
    more output through at the same control effort.

    Parameters
    ----------
    panels : (panel title, {method label: [(sigma_u in N^2, log10 ratio), ...]}), row-major.
    path : the PNG. n_cols : panels per row. title : the figure's title.
    """
    n_rows = max(1, -(-len(panels) // n_cols))
    fig, axs = plt.subplots(n_rows, n_cols, figsize=(4.6 * n_cols, 3.4 * n_rows), squeeze=False)
    for ax, (name, by_method) in zip(axs.ravel(), panels, strict=False):
        for m, curves in by_method.items():
            curves = [c for c in curves if c is not None and len(c[0]) >= 2]
            if not curves:
                continue
            if len(curves) == 1:
                ax.semilogx(curves[0][0], 10 ** curves[0][1], lw=1.2, label=m)
                continue
            g = np.logspace(np.log10(min(u[0] for u, _ in curves)), np.log10(max(u[-1] for u, _ in curves)),
                            RATIO_BAND_POINTS)
            ys = np.full((len(curves), len(g)), np.nan)
            for i, (u, lr) in enumerate(curves):
                inside = (g >= u[0]) & (g <= u[-1])
                ys[i, inside] = np.interp(np.log10(g[inside]), np.log10(u), lr)
            ok = np.isfinite(ys).mean(axis=0) >= RATIO_BAND_COVERAGE
            if not ok.any():
                continue
            q = 10 ** np.nanpercentile(ys[:, ok], [5, 50, 95], axis=0)
            line, = ax.semilogx(g[ok], q[1], lw=1.2, label=f"{m} (median, {len(curves)} seeds)")
            ax.fill_between(g[ok], q[0], q[2], color=line.get_color(), alpha=0.2)
        ax.set_yscale("log")
        for axis_fmt in (ax.yaxis.set_major_formatter, ax.yaxis.set_minor_formatter):
            axis_fmt(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:.3g}"))
        ax.axhline(1.0, color="k", lw=0.6, ls="--")
        ax.set_title(name, fontsize=8)
        ax.set_xlabel("$\\sigma_u$, N$^2$", fontsize=8)
        ax.set_ylabel("$\\sigma_y$(ROM) / $\\sigma_y$(full truth)", fontsize=8)
        ax.grid(True, which="both", lw=0.3)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=6)
    for ax in axs.ravel()[len(panels):]:
        ax.set_visible(False)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    _save(fig, path)
