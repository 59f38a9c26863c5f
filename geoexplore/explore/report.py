"""The run directory: report.json, coverage.csv, plots, map and trajectories (written atomically).

Files (all inside one directory that appears whole or not at all, see
:func:`geoexplore.io.atomic.atomic_directory`):

``report.json``
    The summary (:data:`REQUIRED_FIELDS` and more, see docs/exploration.md).
``coverage.csv``
    ``t_s, coverage, known_voxels, path_length_m, collisions`` per coverage period.
``coverage.png``, ``topdown.png``
    Coverage over time; a top-down view of the map with the flown path.
``map.ply``, ``map.bt``
    Occupied voxel centres (PLY) and the OctoMap binary tree.
``trajectory_gt.txt``, ``trajectory_est.txt``
    TUM ``t tx ty tz qx qy qz qw`` of the true body pose and of the loop's estimate.
"""

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geoexplore.eval.plots import figure_png, new_figure

#: Fields every report.json carries.
REQUIRED_FIELDS = ("coverage", "surface_coverage", "collisions", "sim_time_s", "wall_time_s", "realtime_factor",
                   "path_length_m", "ate_rmse_m", "tracking_lost_events", "reward", "terminated")
#: Fields that depend on the wall clock (everything else is a pure function of the configuration).
WALL_FIELDS = ("wall_time_s", "realtime_factor", "replan_ms_median", "replan_ms_p95", "slam_wall")
#: Coverage levels whose first time is reported in ``time_to_coverage_s``.
COVERAGE_LEVELS = (0.5, 0.8, 0.9, 0.95)
FILES = ("report.json", "coverage.csv", "coverage.png", "topdown.png", "map.ply", "map.bt", "trajectory_gt.txt",
         "trajectory_est.txt")


@dataclass(frozen=True)
class ExploreReport:
    """The outcome of a run: the report.json content and where it was written.

    Attributes
    ----------
    data : dict
        Everything in report.json.
    out_dir : Path or None
        The run directory (None when nothing was written).
    coverage_rows : tuple
        ``(t, coverage, known_voxels, path_length_m, collisions)`` per coverage period.
    """

    data: dict
    out_dir: Path | None = None
    coverage_rows: tuple = field(default=(), repr=False)

    def __getattr__(self, name):
        try:
            return self.__dict__["data"][name]
        except KeyError:
            raise AttributeError(name) from None

    def deterministic(self) -> dict:
        """report.json without the wall-clock fields (what a re-run with the same seed reproduces)."""
        return {k: v for k, v in self.data.items() if k not in WALL_FIELDS}


def time_to_coverage(rows, level: float) -> float | None:
    """First simulated time at which coverage reached ``level`` (None if never)."""
    for t, c, *_ in rows:
        if c >= level:
            return float(t)
    return None


def _clean(v):
    """JSON-safe: NaN/inf become None, numpy scalars become Python numbers."""
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def summarize(explorer) -> dict:
    """The report.json dictionary of a finished (or interrupted) :class:`~geoexplore.explore.loop.Explorer`."""
    ex, cfg = explorer, explorer.config
    cov = ex.measure_coverage()
    rows = list(ex.coverage_rows)
    if not rows or rows[-1][0] < ex.stamp:
        rows.append((ex.stamp, cov, ex.map.count_known(), ex.path_length, ex.collisions))
        ex.coverage_rows.append(rows[-1])
    sim_t = float(ex.stamp)
    wall = float(ex.wall_time_s)
    rw = ex.replan_wall_s
    data = {
        "world": ex.world.name,
        "mode": cfg.mode,
        "real_life": cfg.real_life,
        "policy": getattr(ex.planner, "name", cfg.policy),
        "seed": cfg.seed,
        "coverage": cov,
        "surface_coverage": ex.coverage_eval.surface_coverage(ex.map),
        "collisions": ex.collisions,
        "sim_time_s": sim_t,
        "wall_time_s": wall,
        "realtime_factor": sim_t / wall if wall > 0 else None,
        "path_length_m": ex.path_length,
        "ate_rmse_m": ex.ate_rmse(),
        "tracking_lost_events": ex.tracking_lost_events,
        "tracking_recovered_events": ex.tracking_recovered_events,
        "all_losses_recovered": ex.tracking_recovered_events >= ex.tracking_lost_events,
        "reward": ex.reward.total,
        "reward_detail": ex.reward.as_dict(),
        "terminated": ex.terminated,
        "reason": ex.reason,
        "interrupted": ex.interrupted,
        "time_to_coverage_s": {f"{lv:g}": time_to_coverage(rows, lv) for lv in COVERAGE_LEVELS},
        "map": {"resolution": ex.map.resolution, "occupied_voxels": ex.map.count_occupied(),
                "free_voxels": ex.map.count_free(), "nbytes": ex.map.nbytes, "scans": ex.scans,
                "points_inserted": ex.points_inserted, "points_dropped_nan": ex.points_dropped_nan,
                "points_dropped_outside": ex.points_dropped_outside},
        "ground_truth": {"free_voxels_total": ex.coverage_eval.n_gt_free_total,
                         "free_voxels_counted": int(ex.coverage_eval.free_keys.shape[0]),
                         "sampled": ex.coverage_eval.sampled,
                         "surface_points": int(ex.coverage_eval.surface_points.shape[0])},
        "planning": {"replans": ex.n_replans, "paths": ex.n_paths, "failures": ex.n_plan_failures,
                     "frontiers_left": ex.frontiers.n_clusters,
                     # goal regions set aside after max_visits, forgotten instead of ending stuck
                     "visits_forgotten": ex.n_visits_forgotten,
                     # slam mode: steps of the unplanned square flown reversed / held by the move guard
                     "square_reversed_steps": getattr(ex.move_guard, "reversed_steps", 0),
                     "square_held_steps": getattr(ex.move_guard, "held_steps", 0)},
        "replan_ms_median": float(np.median(rw) * 1e3) if rw else None,
        "replan_ms_p95": float(np.percentile(rw, 95) * 1e3) if rw else None,
        "steps": ex.step_index,
        "config": cfg.as_dict(),
        "wall_fields": list(WALL_FIELDS),
    }
    if ex.slam is not None:
        st = ex.slam.slam.stats()
        data["slam"] = {k: v for k, v in st.items() if k not in ("init_time_s", "fps_excl_init")}
        data["slam"]["keyframe_scans"] = ex.slam.n_keyframes
        data["slam"]["alignment_scale"] = ex.slam.sim3.s if ex.slam.sim3 is not None else None
        data["slam"]["alignment_realigned"] = ex.slam.n_realigned
        sc = ex.slam.scale_init
        data["slam"]["scale_init"] = (None if sc is None else
                                      {"scale": sc.scale, "n_pairs": sc.n_pairs,
                                       "reference_spread_m": sc.reference_spread})
        data["slam"]["takeoff_done_s"] = ex.takeoff_done_s
        data["slam_wall"] = {"init_time_s": st.get("init_time_s"), "fps_excl_init": st.get("fps_excl_init")}
    return _clean(data)


def _coverage_csv(rows) -> str:
    lines = ["t_s,coverage,known_voxels,path_length_m,collisions"]
    lines += [f"{t:.3f},{c:.6f},{int(k)},{L:.4f},{int(n)}" for t, c, k, L, n in rows]
    return "\n".join(lines) + "\n"


def plot_coverage(rows, title: str = "") -> bytes:
    """PNG bytes: coverage (%) over simulated time."""
    fig = new_figure(6.0, 3.6, dpi=100)
    ax = fig.add_subplot(1, 1, 1)
    if rows:
        t = np.array([r[0] for r in rows])
        c = np.array([r[1] for r in rows]) * 100
        ax.plot(t, c, color="tab:blue")
    for lv in (90, 95):
        ax.axhline(lv, color="0.7", lw=0.8, ls="--")
    ax.set_xlabel("simulated time [s]")
    ax.set_ylabel("coverage of free space [%]")
    ax.set_ylim(0, 100)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    return figure_png(fig)


def plot_topdown(occ_map, omega, gt_xyz, est_xyz, title: str = "") -> bytes:
    """PNG bytes: occupied voxels seen from above (shaded by count), known free area, flown paths.

    Occupied voxels within 0.3 m of Ω's floor and ceiling are left out, so the floor and the
    ceiling do not hide the obstacles at flight height.
    """
    fig = new_figure(6.4, 6.0, dpi=100)
    ax = fig.add_subplot(1, 1, 1)
    res = occ_map.resolution
    lo, hi = omega.lo_array, omega.hi_array
    nx = max(1, int(round((hi[0] - lo[0]) / res)))
    ny = max(1, int(round((hi[1] - lo[1]) / res)))
    free = occ_map.free_centers()
    occ = occ_map.occupied_centers()
    occ = occ[(occ[:, 2] > lo[2] + 0.3) & (occ[:, 2] < hi[2] - 0.3)]
    ext = (lo[0], hi[0], lo[1], hi[1])
    if len(free):
        H, _, _ = np.histogram2d(free[:, 0], free[:, 1], bins=(nx, ny), range=((lo[0], hi[0]), (lo[1], hi[1])))
        ax.imshow((H.T > 0).astype(float), origin="lower", extent=ext, cmap="Greys", vmin=0, vmax=6, alpha=0.9)
    if len(occ):
        H, _, _ = np.histogram2d(occ[:, 0], occ[:, 1], bins=(nx, ny), range=((lo[0], hi[0]), (lo[1], hi[1])))
        H = np.ma.masked_where(H.T == 0, H.T)
        ax.imshow(H, origin="lower", extent=ext, cmap="inferno_r", alpha=0.9)
    if len(gt_xyz):
        ax.plot(gt_xyz[:, 0], gt_xyz[:, 1], color="tab:green", lw=1.2, label="flown (true)")
        ax.plot(gt_xyz[0, 0], gt_xyz[0, 1], "o", color="tab:green", ms=6, label="start")
    if len(est_xyz):
        ax.plot(est_xyz[:, 0], est_xyz[:, 1], color="tab:blue", lw=0.8, ls="--", label="estimated")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    return figure_png(fig)


def write_run_directory(explorer, data: dict, out_dir, overwrite: bool = False) -> Path:
    """Write every run file into ``out_dir`` atomically; returns the directory."""
    from geoexplore.io import atomic_directory, write_tum

    ex = explorer
    gt, est = ex.trajectories()
    title = f"{data['world']} / {data['mode']} / {data['policy']} / seed {data['seed']}"
    with atomic_directory(out_dir, overwrite=overwrite) as tmp:
        tmp = Path(tmp)
        (tmp / "report.json").write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
        (tmp / "coverage.csv").write_text(_coverage_csv(ex.coverage_rows))
        (tmp / "coverage.png").write_bytes(plot_coverage(ex.coverage_rows, title))
        (tmp / "topdown.png").write_bytes(plot_topdown(ex.map, ex.omega, gt.positions_xyz, est.positions_xyz, title))
        ex.map.write_ply(tmp / "map.ply")
        ex.map.write_bt(tmp / "map.bt")
        write_tum(tmp / "trajectory_gt.txt", gt, header="# true T_world_body: t tx ty tz qx qy qz qw")
        write_tum(tmp / "trajectory_est.txt", est, header="# loop estimate T_world_body: t tx ty tz qx qy qz qw")
    return Path(out_dir)
