"""Build the worked example of docs/evaluation.md and regenerate its figures.

Ground truth: the real EuRoC V1_01_easy trajectory (../shared/data). Two
"methods" x three runs are simulated the way monocular SLAM output looks: the
poses of a keyframe-rate subset, in an arbitrary SLAM frame (random Sim(3)),
with a random-walk drift and a slow scale drift; each run also has a map cloud
(noisy, partly wrong points of the ground-truth cloud, in the same SLAM frame)
and a timing.csv, laid out like ``geoexplore slam --out`` output:

    EXAMPLE/gt.txt, EXAMPLE/gt_cloud.ply
    EXAMPLE/<method>/run<k>/{trajectory.txt, map.ply, timing.csv}

Then it runs ``geoexplore evaluate`` with --plots, copies the PNGs here, and
draws the three-sequence error-over-time figure (thesis Fig. 10) with the
library API.

    python docs/img/evaluation/make_example.py [EXAMPLE_DIR]
"""

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from geoexplore.eval.keyframe_error import concatenate_over_time, keyframe_errors
from geoexplore.eval.plots import plot_error_over_time
from geoexplore.geometry import Sim3, Trajectory
from geoexplore.io import read_tum, write_ply, write_tum

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[2]
DATA = REPO.parent / "shared" / "data" / "euroc_trajectories"
METHODS = {"orb": dict(noise=0.01, drift=0.004, scale_drift=0.03, ms=28.0, n_points=12000),
           "dso": dict(noise=0.03, drift=0.010, scale_drift=0.08, ms=45.0, n_points=30000)}


def room_cloud(gt: Trajectory, n: int, rng) -> np.ndarray:
    """Points on the floor and walls of a box around the flight (a stand-in for the world mesh)."""
    lo = gt.positions_xyz.min(axis=0) - [1.5, 1.5, 0.0]
    hi = gt.positions_xyz.max(axis=0) + [1.5, 1.5, 1.0]
    lo[2] = 0.0
    p = rng.uniform(lo, hi, (n, 3))
    axis = rng.choice(3, n, p=[0.35, 0.35, 0.3])
    side = rng.integers(0, 2, n)
    side[axis == 2] = 0  # floor only, no ceiling, so the top view shows the map
    p[np.arange(n), axis] = np.where(side == 1, hi[axis], lo[axis])
    return p


def simulate_run(gt: Trajectory, cloud: np.ndarray, p: dict, seed: int):
    rng = np.random.default_rng(seed)
    idx = np.arange(0, len(gt), 2)  # keyframe-rate subset (10 Hz of 20 Hz)
    n = idx.size
    frac = np.linspace(0, 1, n)
    walk = np.cumsum(rng.normal(0, p["drift"], (n, 3)), axis=0)
    xyz = gt.positions_xyz[idx] * (1 + p["scale_drift"] * frac)[:, None] + walk + rng.normal(0, p["noise"], (n, 3))
    S = Sim3(float(rng.uniform(0.3, 3.0)), Rotation.random(random_state=seed).as_matrix(), rng.normal(0, 2, 3))
    P = gt.poses_se3[idx].copy()
    P[:, :3, 3] = xyz
    traj = Trajectory(gt.timestamps[idx] + rng.uniform(-0.002, 0.002, n), S.apply_pose(P))
    m = p["n_points"]
    pts = cloud[rng.choice(len(cloud), m, replace=False)] + rng.normal(0, 1.5 * p["noise"], (m, 3))
    wrong = rng.random(m) < 0.05  # badly triangulated points
    pts[wrong] += rng.normal(0, 0.4, (int(wrong.sum()), 3))
    init = int(rng.integers(8, 30))
    rows = ["frame,timestamp,ms,state,keyframe"]
    for f in range(len(gt)):
        state = "not_initialized" if f < init else ("lost" if rng.random() < 0.01 else "ok")
        ms = rng.gamma(4.0, p["ms"] / 4.0) * (3 if f < init else 1)
        rows.append(f"{f},{gt.timestamps[f]:.6f},{ms:.3f},{state},{int(f % 2 == 0 and f >= init)}")
    return traj, S.apply(pts), "\n".join(rows) + "\n"


def main(argv) -> int:
    ex = Path(argv[1]) if len(argv) > 1 else Path(tempfile.mkdtemp(prefix="geoexplore_example_"))
    ex.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(2020)
    gt = read_tum(DATA / "V1_01_easy.txt")
    write_tum(ex / "V1_01_easy.txt", gt)
    cloud = room_cloud(gt, 400_000, rng)
    write_ply(ex / "gt_cloud.ply", cloud)
    ests, plys = [], []
    for k, (method, p) in enumerate(METHODS.items()):
        for run in (1, 2, 3):
            d = ex / method / f"run{run}"
            d.mkdir(parents=True, exist_ok=True)
            traj, pts, timing = simulate_run(gt, cloud, p, seed=100 * k + run)
            write_tum(d / "trajectory.txt", traj)
            write_ply(d / "map.ply", pts)
            (d / "timing.csv").write_text(timing)
            ests.append(d / "trajectory.txt")
            plys.append(d / "map.ply")
    out = ex / "results"
    cmd = [sys.executable, "-m", "geoexplore", "evaluate", str(ex / "V1_01_easy.txt"), *map(str, ests),
           "--gt-cloud", str(ex / "gt_cloud.ply"), "--est-cloud", *map(str, plys), "--plots", "--out", str(out)]
    sys.stdout.write("$ " + " ".join(["geoexplore", *cmd[3:]]).replace(str(ex) + "/", "") + "\n")
    sys.stdout.flush()
    subprocess.run(cmd, check=True, cwd=ex)
    for png in out.glob("fig*.png"):
        shutil.copy(png, HERE / png.name)

    # thesis Fig. 10: three sequences flown one after another, keyframe errors on one time axis
    parts = []
    for seq in ("V1_01_easy", "V2_01_easy", "MH_01_easy"):
        g = read_tum(DATA / f"{seq}.txt")
        if len(g) > 20000:  # MH_01 is 200 Hz; 20 Hz is plenty for the plot
            g = g.subset(np.arange(0, len(g), 10))
        kf, _, _ = simulate_run(g, room_cloud(g, 50_000, rng), METHODS["orb"], seed=7)
        kf = kf.subset(np.arange(0, len(kf), 5))  # keyframes at 2 Hz
        e = keyframe_errors(kf, g, max_diff=0.02)
        parts.append((seq, e.timestamps, e.errors))
    eot = concatenate_over_time(parts)
    curves = [("orb keyframes", eot.time, eot.errors)]
    (HERE / "fig10_error_over_time_sequences.png").write_bytes(
        plot_error_over_time(curves, eot.boundaries, eot.names,
                             title="per-keyframe positional error, three EuRoC sequences in a row"))
    sys.stdout.write(f"example in {ex}; figures in {HERE}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
