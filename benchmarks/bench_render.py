"""Render speed: grey + metric depth, read back to numpy, per world and backend.

Run: ``python benchmarks/bench_render.py [--frames 300] [--ray-frames 10] [--worlds testworld room maze]``

Backends side by side:

* ``gl``: moderngl on headless EGL (Mesa llvmpipe here), the default renderer;
* ``ray``: the embree fallback, textured exactly like GL (numpy shading);
* ``embree hits only``: just the per-pixel ``intersects_first`` call of the fallback,
  the figure ARCHITECTURE.md quotes for "embree ray casting".

Each frame is a new pose along a yaw sweep around the world's start, so nothing is cached between frames.
Prints a Markdown table with wall-clock frames/s, CPU time per frame (all threads; it does not grow
when other processes share the cores), the ratio to the 150 frames/s target and the machine.
``LP_NUM_THREADS=1`` pins Mesa llvmpipe to one thread.
"""

import argparse
import math
import os
import platform
import time

import numpy as np
from _machine import cpu_model


def poses(world, n):
    from geoexplore.geometry import make_T
    from geoexplore.geometry.transforms import T_BODY_CAM, yaw_matrix

    p = world.start_pose[:3, 3]
    yaw0 = math.atan2(world.start_pose[1, 0], world.start_pose[0, 0])
    return [make_T(yaw_matrix(yaw0 + 2 * math.pi * i / n), p + [0, 0, 0.2 * math.sin(i / 7)]) @ T_BODY_CAM
            for i in range(n)]


def bench(renderer, Ts):
    renderer.render(Ts[0])  # warm up (shader compile, first upload)
    t0, c0 = time.perf_counter(), time.process_time()
    for T in Ts:
        f = renderer.render(T)
        assert f.grey.dtype == np.uint8 and f.depth.dtype == np.float32
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return len(Ts) / wall, 1e3 * cpu / len(Ts)


def bench_hits(renderer, Ts):
    d_cam = renderer._d_cam
    t0 = time.perf_counter()
    for T in Ts:
        d = d_cam @ T[:3, :3].T
        renderer._rays.intersects_first(np.broadcast_to(T[:3, 3], d.shape), d)
    return len(Ts) / (time.perf_counter() - t0)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--ray-frames", type=int, default=10)
    ap.add_argument("--worlds", nargs="+", default=["testworld", "room", "maze"])
    ap.add_argument("--camera", choices=["ardrone", "euroc"], default="ardrone")
    args = ap.parse_args()

    from geoexplore.sim import load_world, make_renderer
    from geoexplore.sim.renderer import camera_profile

    cam = camera_profile(args.camera)
    rows = []
    for name in args.worlds:
        world = load_world(name)
        world.texture_stack()
        with make_renderer(world, cam, backend="gl") as gl:
            fps_gl, cpu_gl = bench(gl, poses(world, args.frames))
        with make_renderer(world, cam, backend="ray") as ray:
            fps_ray, cpu_ray = bench(ray, poses(world, args.ray_frames))
            fps_hits = bench_hits(ray, poses(world, args.ray_frames))
        rows.append((name, len(world.mesh.faces), fps_gl, cpu_gl, fps_ray, cpu_ray, fps_hits))

    print(f"Machine: {cpu_model()}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, "
          f"Python {platform.python_version()}")
    print(f"Camera: {args.camera} {cam.width}x{cam.height}; grey uint8 + depth float32 read back to numpy per frame; "
          f"{args.frames} GL / {args.ray_frames} ray frames per world\n")
    print(f"Load average at the end: {os.getloadavg()[0]:.1f} (the wall-clock rates drop when other work shares "
          f"the cores; CPU ms/frame does not)\n")
    print("| world | triangles | GL frames/s (wall) | GL CPU ms/frame | GL frames per CPU-second | GL wall / 150 fps "
          "| ray (textured) frames/s | ray CPU ms/frame | embree hits only frames/s | GL / ray (wall) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, nf, fg, cg, fr, cr, fh in rows:
        print(f"| {name} | {nf} | {fg:.0f} | {cg:.1f} | {1e3 / cg:.0f} | {fg / 150:.2f} | {fr:.1f} | {cr:.0f} | "
              f"{fh:.1f} | {fg / fr:.0f}x |")


if __name__ == "__main__":
    main()
