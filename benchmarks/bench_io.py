"""File IO speed: geoexplore.io against the readers users would otherwise use.

* TUM read/write, 100k poses: ``geoexplore.io.read_tum`` / ``write_tum`` vs evo's
  ``file_interface.read_tum_trajectory_file`` / ``write_tum_trajectory_file``.
* EuRoC ASL ground truth read, 100k rows: vs evo's ``read_euroc_csv_trajectory``.
* PLY read, 1M vertices binary and 100k ASCII: vs ``trimesh.load``.

Each entry is the best of ``--repeats`` runs, measured in-process and interleaved, so
machine load hits both sides alike.

    python benchmarks/bench_io.py [--poses 100000] [--points 1000000] [--repeats 5]
"""

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
from _machine import cpu_model


def best(fns, repeats):
    """Best wall time of each callable, running them interleaved."""
    times = [[] for _ in fns]
    for _ in range(repeats):
        for i, f in enumerate(fns):
            t0 = time.perf_counter()
            f()
            times[i].append(time.perf_counter() - t0)
    return [min(t) for t in times]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=100_000)
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    import trimesh
    from evo.tools import file_interface as fi
    from scipy.spatial.transform import Rotation

    from geoexplore.geometry import Trajectory
    from geoexplore.io import read_euroc_groundtruth, read_ply, read_tum, write_euroc_groundtruth, write_ply, write_tum

    rng = np.random.default_rng(0)
    n = args.poses
    traj = Trajectory.from_tum_arrays(1.4e9 + 0.005 * np.arange(n), rng.normal(size=(n, 3)),
                                      Rotation.random(n, random_state=0).as_quat())
    pts = rng.normal(size=(args.points, 3))
    rows = []
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        tum = write_tum(d / "t.txt", traj)
        asl = write_euroc_groundtruth(d / "data.csv", traj)
        evo_traj = fi.read_tum_trajectory_file(str(tum))
        ply_b = write_ply(d / "b.ply", pts)
        ply_a = write_ply(d / "a.ply", pts[:100_000], binary=False)
        cases = [
            (f"TUM read, {n} poses", lambda: read_tum(tum), lambda: fi.read_tum_trajectory_file(str(tum)), "evo"),
            (f"TUM write, {n} poses", lambda: write_tum(d / "w.txt", traj),
             lambda: fi.write_tum_trajectory_file(str(d / "we.txt"), evo_traj), "evo"),
            (f"EuRoC csv read, {n} rows", lambda: read_euroc_groundtruth(asl),
             lambda: fi.read_euroc_csv_trajectory(str(asl)), "evo"),
            (f"PLY read, {args.points} binary", lambda: read_ply(ply_b), lambda: trimesh.load(ply_b), "trimesh"),
            ("PLY read, 100000 ASCII", lambda: read_ply(ply_a), lambda: trimesh.load(ply_a), "trimesh"),
        ]
        for name, ours, peer, peer_name in cases:
            a, b = best([ours, peer], args.repeats)
            rows.append((name, a, peer_name, b))

    print(f"Machine: {cpu_model()} ({platform.processor() or platform.machine()}), {os.cpu_count()} cores; "
          f"best of {args.repeats}, in-process")
    print()
    print("| case | geoexplore (s) | peer | peer (s) | speed-up |")
    print("|---|---:|---|---:|---:|")
    for name, a, peer_name, b in rows:
        print(f"| {name} | {a:.3f} | {peer_name} | {b:.3f} | {b / a:.1f}x |")


if __name__ == "__main__":
    main()
