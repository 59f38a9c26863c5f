"""Frontier updates, gain targets and the `gain` planner's paths do not depend on the kernel threads."""

import numpy as np

from geoexplore.geometry.cuboid import Cuboid
from geoexplore.mapping import FrontierTracker, OccupancyMap, parallel
from geoexplore.mapping.synthetic import depth_scan, free_poses, random_room
from geoexplore.planning.gain_targets import gain_targets
from geoexplore.planning.policies import PolicyConfig, make_planner
from geoexplore.planning.snapshot import PlannerSnapshot


def _explore(n_scans=5, seed=4):
    """Per scan: the frontier clusters (id, keys, viewpoints), the gain targets and the chosen path."""
    rng = np.random.default_rng(seed)
    room = random_room(rng, size=(7.0, 6.0, 3.0), n_boxes=5)
    omega = Cuboid((0.0, 0.0, 0.0), (7.0, 6.0, 3.0))
    m = OccupancyMap(0.1, omega)
    ft = FrontierTracker()
    planner = make_planner("gain", PolicyConfig(seed=seed))
    out = []
    for k, T in enumerate(free_poses(room, n_scans, rng, margin=0.4)):
        m.insert_scan(depth_scan(room, T, 2500, rng), T[:3, 3], max_range=5.0)
        ft.update(m)
        fr = ft.frontiers
        snap = PlannerSnapshot(float(k), T, m.snapshot(), omega, frontiers=fr, map_version=m.scan_count)
        t = gain_targets(snap, 3000)
        planner.current = None
        r = planner.plan(snap)
        out.append(([(f.id, f.keys.tobytes(), [(tuple(v.position), v.yaw, v.gain) for v in f.viewpoints]) for f in fr],
                    None if t is None else (t.points.tobytes(), t.scale),
                    None if not r else (np.asarray(r.waypoints).tobytes(), np.asarray(r.yaws).tobytes())))
    return out


def test_an_exploration_is_the_same_with_one_or_many_kernel_threads(monkeypatch):
    monkeypatch.setenv(parallel.ENV_THREADS, "1")
    ref = _explore()
    assert sum(len(c) for c, _, _ in ref) >= 10 and sum(p is not None for _, _, p in ref) >= 3
    monkeypatch.setattr(parallel, "MIN_PART_US", 0.0)  # split every kernel call, however small
    for n in ("2", "3"):
        monkeypatch.setenv(parallel.ENV_THREADS, n)
        assert _explore() == ref
