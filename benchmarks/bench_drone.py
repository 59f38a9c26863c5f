"""Drone step rate with the fcl bumper: free flight, wall contact, and the built-in worlds.

Run: python benchmarks/bench_drone.py [--steps N]
Target (issue 3): >= 10,000 steps/s with a collision check every step.
"""

import argparse
import os
import platform
import time

import numpy as np
import trimesh
from _machine import cpu_model

from geoexplore.messages import VelocityCommand
from geoexplore.sim.collision import CollisionWorld, level_pose
from geoexplore.sim.drone import Drone, DroneConfig


def box_room(n_boxes=40, seed=0):
    """A closed 20 x 20 x 5 m room with random boxes (about 500 triangles)."""
    rng = np.random.default_rng(seed)
    room = trimesh.creation.box(extents=(20, 20, 5))
    room.apply_translation((0, 0, 2.5))
    room.invert()
    parts = [room]
    for _ in range(n_boxes):
        b = trimesh.creation.box(extents=rng.uniform(0.3, 1.5, 3))
        b.apply_translation(rng.uniform((-9, -9, 0.5), (9, 9, 4)))
        parts.append(b)
    return trimesh.util.concatenate(parts)


def free_start(world, rng):
    """A random level pose with at least 0.5 m clearance (the bumper radius is 0.25 m)."""
    lo, hi = world.bounds
    while True:
        p = rng.uniform(lo + 1.0, hi - 1.0)
        if world.clearance(p[None])[0] > 0.5:
            return level_pose(p, 0.0)


def time_steps(drone, steps, dt, rng):
    cmds = [VelocityCommand(*rng.uniform(-1.5, 1.5, 3), rng.uniform(-1, 1)) for _ in range(steps // 50 + 1)]
    hits = 0
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(steps):
        hits += drone.step(cmds[k // 50], dt)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return (steps / wall, steps / cpu), hits


def scenarios(steps):
    rng = np.random.default_rng(1)
    rows = []
    world = CollisionWorld(box_room())
    d = Drone(DroneConfig(), world, free_start(world, rng))
    rate, hits = time_steps(d, steps, 0.01, rng)
    rows.append(("box room (random flight, 100 Hz)", len(world.mesh.faces), rate, hits))
    d = Drone(DroneConfig(), None, level_pose((0, 0, 2.5), 0.0))
    rate, hits = time_steps(d, steps, 0.01, rng)
    rows.append(("no world (kinematics only)", 0, rate, hits))
    try:
        from geoexplore.sim.world import load_world
    except ImportError:
        return rows
    for name in ("room", "testworld", "maze"):
        try:
            w = load_world(name)
        except Exception as exc:  # a world not built yet
            print(f"skipping {name}: {exc}")
            continue
        d = Drone.in_world(w)
        rate, hits = time_steps(d, steps, 0.01, rng)
        rows.append((f"{name} (random flight, 100 Hz)", len(d.world.mesh.faces), rate, hits))
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=30000)
    args = ap.parse_args()
    rows = scenarios(args.steps)
    print(f"Machine: {cpu_model()}, {os.cpu_count()} cores, {platform.python_implementation()} "
          f"{platform.python_version()} (shared with other jobs: figures are pessimistic)\n")
    print("| scenario | triangles | steps/s (wall) | steps/s (CPU) | target | ratio (wall) | steps in contact |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, tris, (rate, cpu_rate), hits in rows:
        print(f"| {name} | {tris} | {rate:,.0f} | {cpu_rate:,.0f} | 10,000 | {rate / 1e4:.2f} | {hits} |")


if __name__ == "__main__":
    main()
