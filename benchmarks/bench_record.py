"""`sim record` throughput: frames written per second of wall time, PNG encoding included.

Run: python benchmarks/bench_record.py [--seconds 30] [--world room]
Target (issue 3): >= 40 frames/s (twice the 20 Hz camera rate). Also times the SLAM-test use
case, a 10 s orbit in `room` at 20 Hz through the CLI, end to end.

The side-by-side run encodes PNGs on one thread (serial) against the default thread pool.
"""

import argparse
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

from _machine import cpu_model

from geoexplore.cli.main import main as cli_main
from geoexplore.sim.collision import collision_world_for
from geoexplore.sim.patterns import PatternConfig, pattern_trajectory
from geoexplore.sim.recorder import RecordConfig, record_sequence
from geoexplore.sim.world import load_world


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=30.0, help="length of the recorded flight, s")
    ap.add_argument("--world", default="room")
    args = ap.parse_args()
    world = load_world(args.world)
    cw = collision_world_for(world)
    traj = pattern_trajectory("orbit", world, PatternConfig(duration_s=args.seconds), collision=cw)
    rows = []
    tmp = Path(tempfile.mkdtemp(prefix="bench_record_"))
    try:
        for label, threads, depth in [("serial PNG (1 thread)", 1, False), ("thread pool (default)", 0, False),
                                      ("thread pool + depth0", 0, True)]:
            cfg = RecordConfig(rate_hz=20, png_threads=threads, depth=depth, gt_cloud_points=200_000)
            c0 = time.process_time()
            res = record_sequence(world, traj, tmp / label.replace(" ", "_"), cfg, collision=cw)
            rows.append((label, res, time.process_time() - c0))
        t0 = time.perf_counter()
        rc = cli_main(["sim", "record", "--world", "room", "--trajectory", "orbit", "--duration", "10",
                       "--rate", "20", "--no-progress", "--out", str(tmp / "cli_orbit")])
        cli_s = time.perf_counter() - t0
        assert rc == 0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"\nMachine: {cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()} "
          f"(shared with other jobs while measured: figures are pessimistic)\n")
    print(f"World `{args.world}`, orbit of {args.seconds:g} s at 20 Hz, ardrone camera 640 x 360, "
          f"200k-point ground-truth cloud.\n")
    print("| run | frames | wall s | frames/s (wall, all) | frames/s (loop) | render ms/frame | CPU ms/frame "
          "(all threads) | target | ratio |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for label, r, cpu in rows:
        loop_fps = r.n_frames / r.loop_s
        print(f"| {label} | {r.n_frames} | {r.wall_s:.2f} | {r.frames_per_second:.1f} | {loop_fps:.1f} | "
              f"{1000 * r.render_s / r.n_frames:.1f} | {1000 * cpu / r.n_frames:.1f} | 40 | "
              f"{r.frames_per_second / 40:.2f} |")
    print(f"\nLoad average while measured: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores.")
    print(f"\n`geoexplore sim record --world room --trajectory orbit --duration 10` (201 frames), end to end "
          f"in-process incl. world load and renderer start: {cli_s:.1f} s")


if __name__ == "__main__":
    main()
