"""Cloud accuracy over all points: 1M ground-truth vs 300k estimated points, whole ``geoexplore evaluate`` process.

The estimated cloud lives in a SLAM frame (random Sim(3)) and is moved with the
trajectory's alignment; every estimated point gets its nearest ground-truth
distance. The result is checked against a plain ``scipy.spatial.cKDTree``
reference computed here, and the target is <= 15 s for the whole process.

    python benchmarks/bench_cloud.py [--gt 1000000] [--est 300000] [--repeats 3]
"""

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_ape import cpu_model, executable, make_pair  # noqa: E402


def room_surface(n: int, rng) -> np.ndarray:
    """Points on the floor, ceiling and four walls of a 20 x 16 x 5 m room (a stand-in for a world mesh)."""
    lo, hi = np.array([-10.0, -8.0, 0.0]), np.array([10.0, 8.0, 5.0])
    p = rng.uniform(lo, hi, (n, 3))
    axis = rng.integers(0, 3, n)
    side = rng.integers(0, 2, n)
    p[np.arange(n), axis] = np.where(side == 1, hi[axis], lo[axis])
    return p


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gt", type=int, default=1_000_000)
    ap.add_argument("--est", type=int, default=300_000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    from scipy.spatial import cKDTree

    from geoexplore.geometry import Sim3
    from geoexplore.io import write_ply

    rng = np.random.default_rng(1)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        gt_traj, est_traj = make_pair(tmp, 2000)
        # the same world -> SLAM transform as make_pair's estimate
        from scipy.spatial.transform import Rotation

        S = Sim3(0.4, Rotation.random(random_state=0).as_matrix(), [1.0, 2.0, 3.0])
        gt = room_surface(args.gt, rng)
        est_world = gt[rng.choice(args.gt, args.est, replace=False)] + rng.normal(0, 0.02, (args.est, 3))
        est = S.apply(est_world)
        gt_ply, est_ply = write_ply(tmp / "gt.ply", gt), write_ply(tmp / "est.ply", est)
        cmd = [executable("geoexplore"), "evaluate", str(gt_traj), str(est_traj), "--gt-cloud", str(gt_ply),
               "--est-cloud", str(est_ply), "--json"]
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
            times.append(time.perf_counter() - t0)
            if proc.returncode != 0:
                raise SystemExit(proc.stderr)
        res = json.loads(proc.stdout)["results"][0]
        cloud, al = res["cloud"], res["alignment"]
        plane_times = []
        for _ in range(args.repeats):  # the local-plane model: 6 neighbours and a plane fit per point
            t0 = time.perf_counter()
            pproc = subprocess.run(cmd + ["--cloud-model", "plane"], capture_output=True, text=True, check=False)
            plane_times.append(time.perf_counter() - t0)
            if pproc.returncode != 0:
                raise SystemExit(pproc.stderr)
        plane = json.loads(pproc.stdout)["results"][0]["cloud"]

        # plain reference: default cKDTree, one query, same alignment
        t0 = time.perf_counter()
        R, t = np.array(al["rotation"]), np.array(al["translation"])
        aligned = al["scale"] * (est @ R.T) + t
        d, _ = cKDTree(gt).query(aligned, workers=-1)
        ref_time = time.perf_counter() - t0
        ref = {"n_points": int(d.size), "median": float(np.median(d)), "mean": float(np.mean(d)),
               "rmse": float(np.sqrt(np.mean(d**2))), "std": float(np.std(d)), "min": float(d.min()),
               "max": float(d.max())}
        equal = all(cloud[k] == ref[k] for k in ("n_points", "median", "min", "max")) and all(
            abs(cloud[k] - ref[k]) <= 1e-12 * abs(ref[k]) for k in ("mean", "rmse", "std"))

    med = statistics.median(times)
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores, {platform.python_implementation()} "
          f"{platform.python_version()}, shared with other jobs (figures are pessimistic)\n")
    print(f"cloud accuracy, {args.gt:,} ground-truth vs {args.est:,} estimated points (all evaluated), "
          f"median of {args.repeats} runs\n")
    print("| what | time [s] | target |")
    print("|---|---:|---:|")
    print(f"| whole process `geoexplore evaluate ... --gt-cloud --est-cloud --json` | {med:.2f} | <= 15 |")
    print(f"| fastest run | {min(times):.2f} | |")
    print(f"| the same with `--cloud-model plane` | {statistics.median(plane_times):.2f} | <= 15 |")
    print(f"| plain reference in-process: `cKDTree(gt).query(aligned, workers=-1)` (files in memory) | "
          f"{ref_time:.2f} | |")
    print(f"\nmedian distance {cloud['median'] * 1000:.2f} mm (noise 20 mm per axis), "
          f"equal to the plain cKDTree reference: {equal}; local planes {plane['median'] * 1000:.2f} mm "
          f"(ground-truth spacing {cloud['gt_spacing'] * 1000:.2f} mm)")
    return 0 if equal and med <= 15 and statistics.median(plane_times) <= 15 else 1


if __name__ == "__main__":
    sys.exit(main())
