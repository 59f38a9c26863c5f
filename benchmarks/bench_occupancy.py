"""Occupancy-map insertion speed and memory, side by side with octomap-python on the same scans.

Depth-camera-like scans: 20k rays through random pixels of the 640x360 AR.Drone camera,
hitting the walls and boxes of a room, depths kept in [0.5, 10] m (beyond 10 m: free space
only, as OctoMap's maxrange), from many random poses. Resolution 0.1 m.

Run: python benchmarks/bench_occupancy.py [--scans 40] [--points 20000] [--quick]
"""

import argparse
import os
import platform
import time

import numpy as np
from _machine import cpu_model


def make_scans(n_scans, n_points, seed=0):
    from geoexplore.mapping.synthetic import depth_scan, free_poses, random_room

    rng = np.random.default_rng(seed)
    room = random_room(rng, size=(20.0, 15.0, 4.0), n_boxes=25)
    poses = free_poses(room, n_scans, rng, height=(0.8, 2.5))
    scans = []
    for T in poses:
        p = depth_scan(room, T, n_points, rng, noise=0.005)
        d = np.linalg.norm(p - T[:3, 3], axis=1)
        scans.append(np.ascontiguousarray(p[d >= 0.5]))  # depth cameras see nothing nearer than 0.5 m
    return room, poses, scans




def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scans", type=int, default=40)
    ap.add_argument("--points", type=int, default=20000)
    ap.add_argument("--res", type=float, default=0.1)
    ap.add_argument("--max-range", type=float, default=10.0)
    ap.add_argument("--quick", action="store_true", help="8 scans, for a smoke run")
    args = ap.parse_args()
    if args.quick:
        args.scans = 8
    from geoexplore.mapping import FrontierConfig, FrontierTracker, OccupancyMap

    room, poses, scans = make_scans(args.scans, args.points)
    n_pts = sum(len(s) for s in scans)
    bounds = ((-0.5, -0.5, -0.5), (20.5, 15.5, 4.5))

    # warm-up: load/compile the numba kernels outside the timing
    w = OccupancyMap(args.res, bounds)
    w.insert_scan(scans[0][:100], poses[0][:3, 3], args.max_range)
    FrontierTracker(FrontierConfig(compute_viewpoints=False)).update(w)

    m = OccupancyMap(args.res, bounds)
    t_ours, w_ours = [], []
    for T, p in zip(poses, scans):
        t0, w0 = time.process_time(), time.perf_counter()
        m.insert_scan(p, T[:3, 3], max_range=args.max_range)
        t_ours.append(time.process_time() - t0)
        w_ours.append(time.perf_counter() - w0)

    # the same map in a city-block Ω: memory must not grow with Ω
    big = OccupancyMap(args.res, ((-500, -500, -20), (500, 500, 80)))
    t_big = []
    for T, p in zip(poses, scans):
        t0 = time.process_time()
        big.insert_scan(p, T[:3, 3], max_range=args.max_range)
        t_big.append(time.process_time() - t0)

    # incremental frontier updates on the room map
    ft = FrontierTracker(FrontierConfig(compute_viewpoints=False))
    m2 = OccupancyMap(args.res, bounds)
    t_front = []
    for T, p in zip(poses, scans):
        m2.insert_scan(p, T[:3, 3], max_range=args.max_range)
        t0 = time.process_time()
        ft.update(m2)
        t_front.append(time.process_time() - t0)
    ft_vp = FrontierTracker(FrontierConfig())
    ft_vp.update(m2)
    t0 = time.process_time()
    n_front = len(ft_vp.frontiers)
    t_vp = time.process_time() - t0

    octo = None
    try:
        import octomap

        from geoexplore.mapping.octomap_bt import octree_leaf_counts
    except ImportError:
        octomap = None
    if octomap is not None:
        tree = octomap.OcTree(args.res)
        t_oct, w_oct = [], []
        for T, p in zip(poses, scans):
            o = np.ascontiguousarray(T[:3, 3])
            t0, w0 = time.process_time(), time.perf_counter()
            tree.insertPointCloud(p, o, maxrange=args.max_range)
            t_oct.append(time.process_time() - t0)
            w_oct.append(time.perf_counter() - w0)
        occ, free = octree_leaf_counts(tree, args.res)
        octo = dict(pps=n_pts / sum(t_oct), wpps=n_pts / sum(w_oct), occ=occ, free=free, mem=tree.memoryUsage())

    ours_pps = n_pts / sum(t_ours)
    print(f"## Occupancy map: {len(scans)} scans, {n_pts} points ({n_pts // len(scans)} per scan), "
          f"res {args.res} m, max_range {args.max_range} m\n")
    print(f"Machine: {cpu_model()}, {os.cpu_count()} cores, {platform.python_implementation()} "
          f"{platform.python_version()}; shared with other jobs while measured, so times are process CPU "
          "time (time.process_time, both sides single-threaded) unless marked wall clock.\n")
    print("| | geoexplore | octomap-python | ratio |")
    print("|---|---:|---:|---:|")
    if octo:
        print(f"| insertion, points/s (CPU time) | {ours_pps:,.0f} | {octo['pps']:,.0f} | "
              f"{ours_pps / octo['pps']:.1f}x |")
        wpps = n_pts / sum(w_ours)
        print(f"| insertion, points/s (wall clock) | {wpps:,.0f} | {octo['wpps']:,.0f} | {wpps / octo['wpps']:.1f}x |")
        print(f"| occupied voxels | {m.count_occupied():,} | {octo['occ']:,} | "
              f"{m.count_occupied() / octo['occ']:.4f} |")
        print(f"| free voxels | {m.count_free():,} | {octo['free']:,} | {m.count_free() / octo['free']:.4f} |")
        print(f"| memory, bytes (nbytes vs memoryUsage()) | {m.nbytes:,} | {octo['mem']:,} | "
              f"{m.nbytes / octo['mem']:.2f}x |")
    else:
        print(f"| insertion, points/s (CPU time) | {ours_pps:,.0f} | (octomap not installed) | |")
    print(f"| same scans, Ω = 1 km x 1 km x 100 m: points/s | {n_pts / sum(t_big):,.0f} | | |")
    print(f"| same scans, Ω = 1 km x 1 km x 100 m: bytes | {big.nbytes:,} | | |")
    if octo:
        print(f"| median insert per scan, ms CPU | {1000 * np.median(t_ours):.1f} | {1000 * np.median(t_oct):.1f} | |")
    print(f"| frontier update per scan (incremental), median ms | {1000 * np.median(t_front):.1f} | | |")
    print(f"| frontier update per scan, max ms | {1000 * np.max(t_front):.1f} | | |")
    print(f"| viewpoints for all {n_front} clusters, ms | {1000 * t_vp:.1f} | | |")
    flight_sequence(20 if args.quick else 60, args.points, args.res, args.max_range)


def flight_sequence(n_scans: int, n_points: int, res: float, max_range: float, seed: int = 3):
    """Per-keyframe cost along a smooth flight (what the exploration loop sees): insert, frontiers, viewpoints."""
    from geoexplore.geometry.transforms import T_BODY_CAM
    from geoexplore.mapping import FrontierTracker, OccupancyMap
    from geoexplore.mapping.synthetic import depth_scan, random_room

    rng = np.random.default_rng(seed)
    room = random_room(rng, size=(20.0, 15.0, 4.0), n_boxes=10)
    m = OccupancyMap(res, ((-0.5, -0.5, -0.5), (20.5, 15.5, 4.5)))
    ft = FrontierTracker()
    ti, tu, tv, nc = [], [], [], []
    for k in range(n_scans):
        s = k / n_scans
        p = np.array([2 + 16 * s, 7.5 + 4 * np.sin(4 * s), 1.5])
        yaw = 4 * s
        Twb = np.eye(4)
        Twb[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
        Twb[:3, 3] = p
        pts = depth_scan(room, Twb @ T_BODY_CAM, n_points, rng)
        t0 = time.process_time()
        m.insert_scan(pts, p, max_range)
        t1 = time.process_time()
        upd = ft.update(m)
        t2 = time.process_time()
        fr = ft.frontiers
        t3 = time.process_time()
        ti.append(t1 - t0)
        tu.append(t2 - t1)
        tv.append(t3 - t2)
        nc.append(len(upd.added))
    skip = min(5, n_scans // 4)  # the first scans see an empty map
    print(f"\n## Along a flight: {n_scans} keyframes of {n_points} points, 16 m path with turns "
          f"({len(fr)} clusters at the end)\n")
    print("| per keyframe, CPU ms | median | max |")
    print("|---|---:|---:|")
    for name, v in (("insert_scan", ti), ("FrontierTracker.update", tu), ("viewpoints of new clusters", tv)):
        print(f"| {name} | {1000 * np.median(v[skip:]):.1f} | {1000 * np.max(v[skip:]):.1f} |")
    tot = np.array(ti) + np.array(tu) + np.array(tv)
    print(f"| total | {1000 * np.median(tot[skip:]):.1f} | {1000 * np.max(tot[skip:]):.1f} |")
    print(f"| new clusters per keyframe | {np.median(nc[skip:]):.0f} | {np.max(nc[skip:])} |")


if __name__ == "__main__":
    main()
