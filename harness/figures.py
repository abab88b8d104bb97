"""Matplotlib figures (PNG) for the run directory and the README."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from harness.truss import Truss  # noqa: E402

#: Figure resolution, dots per inch.
DPI = 130
#: Arrow length for actuators/sensors in the truss drawing, as a fraction of the bay length.
ARROW_FRACTION = 0.45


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
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def plot_impulse(t_s: np.ndarray, Y_clean: np.ndarray, Y_noisy: np.ndarray, sensor_names: tuple[str, ...],
                 actuator_names: tuple[str, ...], path: Path, *, window_s: float = 0.5) -> None:
    """Impulse responses (noisy over clean) of every channel over the first ``window_s`` s."""
    n_t, n_y, n_u = Y_clean.shape
    k = t_s <= window_s
    fig, axes = plt.subplots(n_y, n_u, figsize=(3.4 * n_u, 1.35 * n_y), sharex=True)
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
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
