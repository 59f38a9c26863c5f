"""Replanning time: frontier update + goal selection + RRT* + simplification, per scan.

An exploration is replayed on synthetic box worlds with depth-camera scans (the oracle mode's
sensor): after every scan the frontier tracker is updated and the planner chooses a new goal
from scratch (its current path is dropped, so every call is a full replan, the pessimistic
case), then the drone is moved up to 1.5 m along the new path. Three rows of worlds:

* room: 8 x 8 x 4 m at 0.1 m (320 k voxels of Ω), boxes inside;
* testworld-sized: Ω = 60 x 60 x 15 m at 0.1 m (54 M voxels of Ω), houses on the ground, the
  mapping layer's default frontier and viewpoint settings;
* the same at 0.2 m (6.75 M voxels) with the exploration loop's large-world settings (what
  ``geoexplore explore`` uses in testworld: 15 m scan range, 5 m frontier cells, viewpoints at
  1.5-5 m with a 10 m gain range).

FUEL reports 24 ms per replan (Zhou et al. 2021, C++); the target here is a median <= 50 ms.
Run: ``python benchmarks/bench_replan.py [--steps N] [--quick] [--worlds room,tw01,tw02] [--resolution R]
[--repeat N]``.
"""

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _machine import cpu_model

from geoexplore.geometry.cuboid import Cuboid  # noqa: E402
from geoexplore.geometry.transforms import T_BODY_CAM  # noqa: E402
from geoexplore.mapping.frontiers import FrontierConfig, FrontierTracker, warmup  # noqa: E402
from geoexplore.mapping.occupancy import OccupancyMap  # noqa: E402
from geoexplore.mapping.parallel import threads  # noqa: E402
from geoexplore.mapping.synthetic import BoxRoom, depth_scan, random_room  # noqa: E402
from geoexplore.mapping.viewpoints import ViewpointConfig  # noqa: E402
from geoexplore.planning.policies import PolicyConfig, make_planner  # noqa: E402
from geoexplore.planning.snapshot import PlannerSnapshot  # noqa: E402


def pose(p, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = p
    return T


def testworld_like(rng) -> BoxRoom:
    """Ω = [-30, 30]² x [0, 15] with 14 'houses' (4-8 m boxes) and 20 'trees' (thin tall boxes)."""
    boxes = []
    for _ in range(14):
        c = rng.uniform(-25, 25, 2)
        e = rng.uniform(4, 8, 2)
        boxes.append(((c[0] - e[0] / 2, c[1] - e[1] / 2, 0.0), (c[0] + e[0] / 2, c[1] + e[1] / 2, rng.uniform(4, 8))))
    for _ in range(20):
        c = rng.uniform(-28, 28, 2)
        boxes.append(((c[0] - 0.3, c[1] - 0.3, 0.0), (c[0] + 0.3, c[1] + 0.3, rng.uniform(3, 7))))
    return BoxRoom(np.array([-30.0, -30.0, 0.0]), np.array([30.0, 30.0, 15.0]), np.array(boxes))


def free_start(world: BoxRoom, p):
    p = np.asarray(p, float)
    for b in world.boxes:
        if np.all(p > b[0] - 1.0) and np.all(p < b[1] + 1.0):
            return None
    return p


def run(world: BoxRoom, omega: Cuboid, start, policy: str, steps: int, n_points: int, seed: int,
        resolution: float = 0.1, scan_range: float = 10.0, frontier_config=None, viewpoint_config=None):
    rng = np.random.default_rng(seed)
    m = OccupancyMap(resolution, omega)
    ft = FrontierTracker(frontier_config, viewpoint_config)
    planner = make_planner(policy, PolicyConfig(seed=seed))
    p, yaw = np.asarray(start, float), 0.0
    rows = []
    for k in range(steps):
        T_wb = pose(p, yaw)
        T_wc = T_wb @ T_BODY_CAM
        pts = depth_scan(world, T_wc, n_points, rng)
        m.insert_scan(pts, T_wc[:3, 3], max_range=scan_range)
        t0, c0 = time.perf_counter(), time.process_time()
        ft.update(m)
        frontiers = ft.frontiers  # viewpoints of new clusters are computed on this access
        t1 = time.perf_counter()
        snap = PlannerSnapshot(float(k), T_wb, m.snapshot(), omega, frontiers=frontiers, map_version=m.scan_count)
        planner.current = None  # force a full replan: goal selection + RRT* every time
        result = planner.plan(snap)
        t2, c2 = time.perf_counter(), time.process_time()
        rows.append((t1 - t0, t2 - t1, t2 - t0, c2 - c0, bool(result), (result.info.get("method") if result else None)))
        if not result:
            yaw += 0.6  # look elsewhere (a stuck planner in a real loop would end the run)
            continue
        W = result.densified(0.1)
        i = min(len(W) - 1, 15)  # fly up to 1.5 m along the path
        p = W[i]
        seg = W[min(i, len(W) - 1)] - W[max(i - 1, 0)]
        if i == len(W) - 1:
            yaw = float(result.yaws[-1])
        elif np.hypot(seg[0], seg[1]) > 1e-6:
            yaw = float(np.arctan2(seg[1], seg[0]))
    return np.array([r[:4] for r in rows]), [r[4] for r in rows], [r[5] for r in rows], m


def summarise(name, res, policy, runs, ok, methods):
    """One table row; ``runs`` holds the (steps, 4) times of each replay (the same replans every time).

    With several replays each median column is the median of the replays' medians (this VM's speed
    drifts from minute to minute), and the replan cell adds their range."""
    ms = [1000 * t for t in runs]
    per_run = np.array([np.median(m, axis=0) for m in ms])  # (replays, 4) medians
    med = np.median(per_run, axis=0)
    p90 = np.median([np.percentile(m[:, 2], 90) for m in ms])
    spread = f" ({per_run[:, 2].min():.1f}–{per_run[:, 2].max():.1f} over {len(ms)} replays)" if len(ms) > 1 else ""
    n_rrt = sum(1 for x in methods if x == "rrt*")
    return (f"| {name} | {res:g} m | {policy} | {len(ms[0])} | {np.mean(ok):.0%} | {n_rrt} | {med[0]:.1f} | "
            f"{med[1]:.1f} | **{med[2]:.1f}**{spread} | {p90:.1f} | "
            f"{max(m[:, 2].max() for m in ms):.1f} | {med[3]:.1f} | {med[2] / 24.0:.2f} |")


def bench_queries(world: BoxRoom, omega: Cuboid, start, n=2000):
    """Collision query costs on the room after a short exploration (µs per call)."""
    from geoexplore.planning.collision import CollisionChecker, CollisionConfig

    _, _, _, m = run(world, omega, start, "nearest", 12, 3000, seed=2)
    snap = m.snapshot()
    # occupied voxels only, so every query below reaches the near-obstacle grid and fcl where needed
    c = CollisionChecker(omega, CollisionConfig(unknown_is_obstacle=False)).update(snap, start)
    rng = np.random.default_rng(0)
    P = rng.uniform(omega.lo_array + 0.3, omega.hi_array - 0.3, (n, 3))
    D = rng.normal(size=(n, 3))
    Q = np.clip(P + D / np.linalg.norm(D, axis=1, keepdims=True) * rng.uniform(0.5, 2.5, (n, 1)),
                omega.lo_array + 0.3, omega.hi_array - 0.3)
    dist = snap.distance_to_obstacle(P, max_distance=1.0)
    near = np.flatnonzero((dist > 0.15) & (dist < 0.45))[:300]

    def per_call(fn, args):
        t = time.perf_counter()
        for a in args:
            fn(*a)
        return 1e6 * (time.perf_counter() - t) / max(len(args), 1)

    rows = [
        ("is_state_valid, uniform in Ω", per_call(c.is_state_valid, [(p,) for p in P])),
        ("is_state_valid, 0.15-0.45 m from an obstacle", per_call(c.is_state_valid, [(P[i],) for i in near])),
        ("fcl sphere vs OcTree chunks alone, same points", per_call(c._hits_occupied, [(P[i],) for i in near])),
        ("is_motion_valid, 0.5-2.5 m motions", per_call(c.is_motion_valid, list(zip(P, Q)))),
        ("mapping distance_to_obstacle, 1 point (numba, for comparison)",
         per_call(lambda p: snap.distance_to_obstacle(p[None], max_distance=0.3), [(p,) for p in P[:500]])),
    ]
    t = time.perf_counter()
    CollisionChecker(omega).update(snap, start)
    rows.append((f"CollisionChecker build from scratch ({m.count_occupied()} occupied voxels)",
                 1e6 * (time.perf_counter() - t)))
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--points", type=int, default=3000, help="depth points per scan")
    ap.add_argument("--quick", action="store_true", help="10 steps per run")
    ap.add_argument("--worlds", default="room,tw01,tw02",
                    help="comma-separated rows: room (0.1 m), tw01 (testworld at 0.1 m), tw02 (testworld at 0.2 m, "
                         "the exploration loop's large-world settings)")
    ap.add_argument("--policies", default="gain,nearest")
    ap.add_argument("--resolution", type=float, default=None,
                    help="override every row's voxel size, metres")
    ap.add_argument("--no-queries", action="store_true", help="skip the collision query table")
    ap.add_argument("--repeat", type=int, default=1,
                    help="replay each row this many times; medians of the replays' medians (default 1)")
    args = ap.parse_args()
    if args.repeat < 1:
        ap.error(f"--repeat must be >= 1, got {args.repeat}")
    steps = 10 if args.quick else args.steps
    rng = np.random.default_rng(7)
    room = random_room(rng, size=(8.0, 8.0, 4.0), n_boxes=6)
    room_omega = Cuboid((0.0, 0.0, 0.0), (8.0, 8.0, 4.0))
    room_start = next(s for s in (free_start(room, rng.uniform((1.5, 1.5, 1.0), (6.5, 6.5, 2.0)))
                                  for _ in range(1000)) if s is not None)
    tw = testworld_like(np.random.default_rng(3))
    tw_omega = Cuboid(tuple(tw.lo), tuple(tw.hi))
    tw_start = next(s for s in (free_start(tw, (x, 0.0, 2.0)) for x in np.linspace(-20, 20, 41)) if s is not None)

    # warm-up: numba caches and OMPL import, not part of any figure
    warmup()
    run(room, room_omega, room_start, "gain", 3, 500, 1)

    # the exploration loop's settings for a large Ω (ExploreConfig.large_world, explore/loop.py)
    large = dict(scan_range=15.0, frontier_config=FrontierConfig(max_cluster_extent=5.0),
                 viewpoint_config=ViewpointConfig(radii=(1.5, 3.0, 5.0), heights=(0.0, -1.0, 1.0), max_range=10.0))
    rows = {"room": ("room 8x8x4 m", room, room_omega, room_start, 0.1, {}),
            "tw01": ("testworld 60x60x15 m", tw, tw_omega, tw_start, 0.1, {}),
            "tw02": ("testworld 60x60x15 m, loop settings", tw, tw_omega, tw_start, 0.2, large)}
    lines = []
    load0 = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    for key in args.worlds.split(","):
        name, world, omega, start, res, kw = rows[key]
        res = args.resolution or res
        for policy in args.policies.split(","):
            runs = []
            for _ in range(args.repeat):
                t, ok, methods, m = run(world, omega, start, policy, steps, args.points, seed=1, resolution=res, **kw)
                runs.append(t)
            lines.append(summarise(name, res, policy, runs, ok, methods))
            print(f"  {name} {policy}: map {m.count_occupied()} occupied / {m.count_free()} free voxels",
                  file=sys.stderr)

    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    print(f"Machine: {cpu_model()}, {os.cpu_count()} logical CPUs, Python {platform.python_version()}; "
          f"load average {load0} at the start, {load} at the end (shared with other jobs while measured: "
          f"figures are pessimistic)\n")
    print(f"Per scan: frontier update, then a full replan (goal selection + RRT* + simplification); "
          f"{args.points} depth points per scan; kernel threads: {threads()} (GEOEXPLORE_THREADS). "
          f"FUEL (C++): 24 ms per replan.\n")
    print("| world | voxel | policy | replans | found a path | RRT* runs* | frontier update ms (median) | "
          "goal + RRT* ms (median) | **replan ms (median)** | p90 ms | max ms | replan CPU ms (median) | "
          "median / FUEL's 24 ms |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for line in lines:
        print(line)
    print("\n*RRT* runs: replans whose chosen path needed RRT* (the others were straight segments). Wall times are "
          "perf_counter; the CPU column is this process's time.process_time over the same span (frontier update + "
          "replan), less sensitive to other jobs on the machine; it adds up every thread's time, so with kernel "
          "threads it exceeds the wall time.")
    if args.no_queries:
        return
    print("\nCollision queries on the room map (µs per call):\n")
    print("| query | µs |\n|---|---|")
    for name, us in bench_queries(room, room_omega, room_start):
        print(f"| {name} | {us:.1f} |")


if __name__ == "__main__":
    main()
