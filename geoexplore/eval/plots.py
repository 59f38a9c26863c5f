"""PNG plots named after the thesis figures they reproduce.

matplotlib is imported lazily, and figures are drawn on an Agg canvas without
pyplot, so no global backend state is touched. Each function returns the PNG
bytes; the caller decides where (and how atomically) to write them.

======================  ==================================================
file                    thesis figure
======================  ==================================================
fig09_trajectories      Fig. 9, trajectories after alignment (xy, xz, yz)
fig10_error_over_time   Fig. 10, positional error over time
fig11_ape_boxplot       Fig. 11, box plots of the positional errors
fig12_cloud_topdown     Fig. 12, aligned estimated cloud over the GT cloud
fig13_cloud_error_box   Fig. 13, box plots of the cloud errors
======================  ==================================================
"""

import io
from collections.abc import Sequence

import numpy as np

FIGURE_FILES = {
    "trajectories": "fig09_trajectories.png",
    "error_over_time": "fig10_error_over_time.png",
    "ape_boxplot": "fig11_ape_boxplot.png",
    "cloud_topdown": "fig12_cloud_topdown.png",
    "cloud_error_boxplot": "fig13_cloud_error_boxplot.png",
}
GT_COLOR = "0.35"
MAX_SCATTER = 60_000  # points drawn per cloud; more only slows the PNG down


def new_figure(w: float, h: float, dpi: int = 110):
    """A headless matplotlib Figure (Agg canvas, no pyplot state), ``w`` x ``h`` inches."""
    from geoexplore.errors import require

    require("matplotlib", "matplotlib")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def figure_png(fig) -> bytes:
    """The figure as PNG bytes (for atomic writes)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def _colors(n: int):
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return [cmap(i % 10) for i in range(n)]


def plot_trajectories(gt_xyz, estimates: Sequence[tuple[str, np.ndarray]], title: str = "") -> bytes:
    """Fig. 9: ground truth and each aligned estimate in the xy, xz and yz views.

    Parameters
    ----------
    gt_xyz : (n, 3) float64
        Ground-truth positions, metres.
    estimates : sequence of (name, (m, 3) float64)
        Aligned estimated positions.
    """
    fig = new_figure(13, 4.4)
    axes = fig.subplots(1, 3)
    views = (("x", "y", 0, 1), ("x", "z", 0, 2), ("y", "z", 1, 2))
    colors = _colors(len(estimates))
    gt = np.asarray(gt_xyz)
    for ax, (a, b, i, j) in zip(axes, views):
        for (name, xyz), c in zip(estimates, colors):
            xyz = np.asarray(xyz)
            ax.plot(xyz[:, i], xyz[:, j], color=c, lw=0.9, alpha=0.85, label=name)
        # ground truth on top, so it stays visible under many estimates
        ax.plot(gt[:, i], gt[:, j], "--", color="k", lw=1.1, label="ground truth", zorder=5)
        ax.set_xlabel(f"{a} [m]")
        ax.set_ylabel(f"{b} [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, lw=0.3)
        ax.set_title(f"{a}{b} view")
    axes[0].legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    return figure_png(fig)


def plot_error_over_time(curves: Sequence[tuple[str, np.ndarray, np.ndarray]], boundaries=(),
                         boundary_names: Sequence[str] = (), title: str = "") -> bytes:
    """Fig. 10: positional error over time, one curve per method, sequence boundaries as vertical lines.

    Parameters
    ----------
    curves : sequence of (name, time (m,) s, errors (m,) m)
    boundaries : (k,) float64
        Times where a new sequence starts (see :func:`~geoexplore.eval.keyframe_error.concatenate_over_time`).
    boundary_names : sequence of str
        Names of all k + 1 sequences, written at the top of each segment.
    """
    fig = new_figure(11, 4.2)
    ax = fig.subplots()
    for (name, t, e), c in zip(curves, _colors(len(curves))):
        ax.plot(np.asarray(t), np.asarray(e), color=c, lw=0.9, label=name)
    for b in boundaries:
        ax.axvline(float(b), color="k", ls=":", lw=1.0)
    if boundary_names:
        starts = [min(float(np.min(t)) for _, t, _ in curves)] + [float(b) for b in boundaries]
        for s, n in zip(starts, boundary_names):
            ax.annotate(n, (s, 1.0), xycoords=("data", "axes fraction"), xytext=(3, -12),
                        textcoords="offset points", fontsize=8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("positional error [m]")
    ax.set_ylim(bottom=0)
    ax.grid(True, lw=0.3)
    ax.legend(loc="upper right", fontsize=8)
    if title:
        ax.set_title(title)
    return figure_png(fig)


def _boxplot(groups: Sequence[tuple[str, np.ndarray]], ylabel: str, title: str) -> bytes:
    fig = new_figure(max(4.0, 1.3 * len(groups) + 2), 4.2)
    ax = fig.subplots()
    data = [np.asarray(v, dtype=np.float64) for _, v in groups]
    bp = ax.boxplot(data, showfliers=True, patch_artist=True, flierprops={"markersize": 2, "alpha": 0.4})
    # labels set afterwards: boxplot's keyword was renamed (labels -> tick_labels) in matplotlib 3.9
    ax.set_xticks(np.arange(1, len(groups) + 1), [n for n, _ in groups])
    for patch, c in zip(bp["boxes"], _colors(len(groups))):
        patch.set_facecolor((*c[:3], 0.45))
    ax.set_ylabel(ylabel)
    ax.set_ylim(bottom=0)
    ax.grid(True, axis="y", lw=0.3)
    if title:
        ax.set_title(title)
    return figure_png(fig)


def plot_ape_boxplot(groups: Sequence[tuple[str, np.ndarray]], title: str = "") -> bytes:
    """Fig. 11: box plots of the positional errors (metres), one box per method."""
    return _boxplot(groups, "positional error [m]", title)


def plot_cloud_error_boxplot(groups: Sequence[tuple[str, np.ndarray]], title: str = "") -> bytes:
    """Fig. 13: box plots of the distances to the ground-truth cloud (metres), one box per method."""
    return _boxplot(groups, "distance to ground-truth cloud [m]", title)


def _thin(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    if points.shape[0] <= n:
        return points
    return points[np.sort(rng.choice(points.shape[0], n, replace=False))]


def plot_cloud_topdown(gt_points, estimates: Sequence[tuple[str, np.ndarray]], seed: int = 0,
                       title: str = "") -> bytes:
    """Fig. 12: the aligned estimated clouds over the ground-truth cloud, seen from above (x-y).

    Large clouds are thinned to :data:`MAX_SCATTER` points (seeded) for drawing only.
    """
    rng = np.random.default_rng(seed)
    n = max(len(estimates), 1)
    ncols = min(n, 3)
    nrows = -(-n // ncols)
    fig = new_figure(5.0 * ncols, 4.8 * nrows)
    axes = np.atleast_1d(fig.subplots(nrows, ncols)).ravel()
    for ax in axes[len(estimates):]:
        ax.set_visible(False)
    gt = _thin(np.asarray(gt_points), MAX_SCATTER, rng)
    for ax, (name, pts), c in zip(axes, estimates, _colors(len(estimates))):
        ax.scatter(gt[:, 0], gt[:, 1], s=0.5, color=GT_COLOR, alpha=0.5, linewidths=0, label="ground truth")
        p = _thin(np.asarray(pts), MAX_SCATTER, rng)
        ax.scatter(p[:, 0], p[:, 1], s=1.2, color=c, alpha=0.8, linewidths=0, label=name)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(name)
        ax.legend(loc="upper right", fontsize=8, markerscale=8)
    if title:
        fig.suptitle(title)
    return figure_png(fig)
