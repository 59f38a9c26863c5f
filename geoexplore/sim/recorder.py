"""Record a flight through a world as a EuRoC ASL sequence.

Layout written (atomically: the folder appears whole or not at all)::

    DIR/mav0/cam0/data.csv                      #timestamp [ns],filename
    DIR/mav0/cam0/data/<ns>.png                 8-bit grey
    DIR/mav0/cam0/sensor.yaml                   intrinsics, distortion, resolution, T_BS = T_body_cam, rate
    DIR/mav0/state_groundtruth_estimate0/data.csv   T_world_body at 200 Hz, the 17 ASL columns
    DIR/mav0/depth0/{data.csv, data/<ns>.png}   optional: z-depth, 16-bit PNG in millimetres (0 = none)
    DIR/gt_cloud.ply                            surface samples of the world (ground-truth cloud)
    DIR/world.json                              world, Ω, seed, camera, trajectory source, fit, noise

Frames are rendered in order on the calling thread (the GL context lives
there); PNG encoding and writing run in a thread pool (cv2 releases the GIL),
so the file contents do not depend on scheduling. Image noise is seeded per
frame from ``(seed, frame index)``.
"""

import json
import logging
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geoexplore.errors import SimError
from geoexplore.geometry import Cuboid, PinholeCamera, Trajectory
from geoexplore.geometry.transforms import T_BODY_CAM
from geoexplore.sim.collision import (
    DEFAULT_BODY,
    BodyShape,
    Bumper,
    CollisionWorld,
    collision_world_for,
    first_collision,
)
from geoexplore.sim.patterns import resample

log = logging.getLogger(__name__)

GT_RATE_HZ = 200.0


@dataclass(frozen=True)
class RecordConfig:
    """How a sequence is recorded.

    Attributes
    ----------
    camera : str or PinholeCamera
        ``"ardrone"`` (640 x 360) or ``"euroc"`` (752 x 480), or explicit intrinsics.
    rate_hz : float
        Camera rate, Hz.
    duration_s : float or None
        Record only the first ``duration_s`` seconds of the trajectory.
    noise : str or dict
        ``"none"``, a preset of :mod:`geoexplore.sim.effects` (``"medium"``, ``"difficult"``)
        or a mapping of effect parameters.
    depth : bool
        Also write ``mav0/depth0``.
    seed : int
        Seeds the image noise and the ground-truth cloud.
    gt_rate_hz : float
        Ground-truth pose rate, Hz (EuRoC: 200).
    gt_cloud_points : int
        Points in ``gt_cloud.ply`` (0: no cloud).
    overwrite : bool
        Replace an existing output directory.
    backend : str
        Renderer backend: ``"auto"``, ``"gl"`` or ``"ray"``.
    png_threads : int
        Threads encoding PNGs (0: ``min(4, cpu_count)``).
    exposure_s : float
        Shutter time for true motion blur, s: each frame is the mean of ``blur_samples``
        renders along the motion during the exposure (0: a sharp instant).
    blur_samples : int
        Renders averaged per frame when ``exposure_s > 0``.
    body : BodyShape
        Drone body for the collision check of the trajectory.
    check : bool
        Refuse a trajectory that collides or leaves Ω (say when and where).
    """

    camera: object = "ardrone"
    rate_hz: float = 20.0
    duration_s: float | None = None
    noise: object = "none"
    depth: bool = False
    seed: int = 0
    gt_rate_hz: float = GT_RATE_HZ
    gt_cloud_points: int = 200_000
    overwrite: bool = False
    backend: str = "auto"
    png_threads: int = 0
    exposure_s: float = 0.0
    blur_samples: int = 5
    body: BodyShape = field(default_factory=BodyShape)
    check: bool = True

    def __post_init__(self):
        for name in ("rate_hz", "gt_rate_hz"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise SimError(f"{name} must be > 0, got {v}")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise SimError(f"duration must be > 0 s, got {self.duration_s}")
        if not (math.isfinite(self.exposure_s) and 0 <= self.exposure_s < 1.0 / self.rate_hz + 1e-12):
            raise SimError(f"exposure must be within one frame, [0, {1.0 / self.rate_hz:g}] s, "
                           f"got {self.exposure_s:g} s")
        if isinstance(self.blur_samples, bool) or int(self.blur_samples) != self.blur_samples \
                or self.blur_samples < 1:
            raise SimError(f"blur_samples must be a positive integer, got {self.blur_samples}")
        if self.gt_cloud_points < 0:
            raise SimError(f"gt_cloud_points must be >= 0, got {self.gt_cloud_points}")


@dataclass(frozen=True)
class RecordResult:
    """What :func:`record_sequence` wrote.

    Attributes
    ----------
    out_dir : Path
    n_frames : int
        Camera images written.
    n_groundtruth : int
        Ground-truth poses written.
    duration_s : float
        Span of the camera stamps, s.
    wall_s : float
        Wall time of the whole recording, s.
    loop_s : float
        Wall time of the render-and-encode loop alone, s.
    render_s : float
        Time spent inside the renderer, s.
    """

    out_dir: Path
    n_frames: int
    n_groundtruth: int
    duration_s: float
    wall_s: float
    loop_s: float = 0.0
    render_s: float = 0.0

    @property
    def frames_per_second(self) -> float:
        """Frames written per second of wall time."""
        return self.n_frames / self.wall_s if self.wall_s > 0 else math.inf


def _fmt(p) -> str:
    return "(" + ", ".join(f"{v:.2f}" for v in p) + ")"


def check_trajectory(traj: Trajectory, world, body: BodyShape = DEFAULT_BODY, collision: CollisionWorld | None = None,
                     name: str = "trajectory") -> None:
    """Raise SimError naming when and where ``traj`` leaves Ω or collides with the world.

    Parameters
    ----------
    traj : Trajectory
        Body poses ``T_world_body``, sorted stamps.
    world
        ``.name``, ``.omega``, ``.mesh``.
    """
    omega: Cuboid = world.omega
    P = traj.positions_xyz
    t0 = float(traj.timestamps[0])

    def when(t):  # absolute stamps of real data are ~1e9 s: also say how far in
        return f"t={t:.2f} s" if t0 == 0.0 else f"t={t:.2f} s ({t - t0:.2f} s in)"

    out = np.flatnonzero(~omega.contains(P))
    if out.size:
        i = int(out[0])
        raise SimError(f"{name} leaves Ω {omega.as_dict()} of world {world.name!r} at {when(traj.timestamps[i])}, "
                       f"position {_fmt(P[i])} (use --fit-to-world)")
    cw = collision if collision is not None else collision_world_for(world)
    hit = first_collision(Bumper(cw, body), traj.poses_se3, traj.timestamps)
    if hit is not None:
        _, t, p = hit
        raise SimError(f"{name} collides with world {world.name!r} at {when(t)}, position {_fmt(p)} "
                       f"(body radius {body.radius} m; use --fit-to-world)")


def frame_stamps(traj: Trajectory, rate_hz: float, duration_s: float | None = None) -> np.ndarray:
    """Camera stamps ``t0 + k / rate`` inside the trajectory (and its first ``duration_s`` seconds)."""
    t0, t1 = float(traj.timestamps[0]), float(traj.timestamps[-1])
    if duration_s is not None:
        t1 = min(t1, t0 + duration_s)
    n = int(math.floor((t1 - t0) * rate_hz + 1e-6)) + 1
    return t0 + np.arange(n) / rate_hz


def _check_input(traj: Trajectory, rate_hz: float, name: str) -> None:
    t = traj.timestamps
    if len(traj) < 2:
        raise SimError(f"{name} is too short: {len(traj)} pose(s), need at least 2")
    if np.any(np.diff(t) <= 0):
        i = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
        raise SimError(f"{name}: stamps not strictly increasing at pose {i} ({t[i]:.6f} after {t[i - 1]:.6f})")
    if t[-1] - t[0] < 1.0 / rate_hz:
        raise SimError(f"{name} is too short: {t[-1] - t[0]:.3f} s spans fewer than 2 frames at {rate_hz:g} Hz")
    if t[0] < 0:
        raise SimError(f"{name}: stamps must be >= 0 s (EuRoC stamps are unsigned ns), first is {t[0]:.3f}")


def _camera(cfg: RecordConfig) -> tuple[str, PinholeCamera]:
    if isinstance(cfg.camera, PinholeCamera):
        return "custom", cfg.camera
    from geoexplore.sim.renderer import camera_profile

    return str(cfg.camera), camera_profile(str(cfg.camera))


def _effects(noise, seed: int):
    """``(apply, config)``: ``apply(grey, index) -> grey`` for the noise setting (None when it is off)."""
    from geoexplore.sim import effects

    params = effects.resolve_noise(noise)
    if params.is_identity:
        return None, params

    def apply(grey, index):
        # one generator per frame: the result does not depend on the order frames are processed in
        return effects.apply_effects(grey, params, np.random.default_rng([int(seed), int(index)]))

    return apply, params


def _write_frame(write_png, path, grey, effect, index):
    if effect is not None:
        grey = effect(grey, index)
    return write_png(path, np.ascontiguousarray(grey))


def _write_depth(write_png, path, depth):
    """z-depth in metres as a 16-bit PNG in millimetres (0: no surface; clipped at 65.535 m)."""
    return write_png(path, np.clip(np.rint(depth * 1000.0), 0, 65535).astype(np.uint16))


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    if hasattr(x, "__dataclass_fields__"):
        return _jsonable({k: getattr(x, k) for k in x.__dataclass_fields__})
    return x if isinstance(x, str | int | float | bool) or x is None else str(x)


def record_sequence(world, trajectory: Trajectory, out_dir, config: RecordConfig = RecordConfig(),
                    progress=None, collision: CollisionWorld | None = None, meta: dict | None = None,
                    name: str = "trajectory") -> RecordResult:
    """Render ``trajectory`` through ``world`` and write a EuRoC ASL sequence to ``out_dir``.

    Parameters
    ----------
    world : World
    trajectory : Trajectory
        Body poses ``T_world_body`` (x forward, z up), stamps >= 0 s, strictly increasing.
    out_dir : path
        Created atomically; an existing one is refused unless ``config.overwrite``.
    config : RecordConfig
    progress : callable, optional
        ``progress(done, total)`` after each frame.
    collision : CollisionWorld, optional
        Reused for the trajectory check if given.
    meta : dict, optional
        Extra entries for ``world.json`` (e.g. the pattern or the fit).
    name : str
        What to call the trajectory in error messages (e.g. its file name).

    Raises
    ------
    SimError
        Trajectory too short, unsorted, leaving Ω or colliding; unknown camera or noise.
    InputFormatError
        ``out_dir`` exists and ``overwrite`` is False.
    """
    from geoexplore.io import (
        atomic_directory,
        write_euroc_camera_csv,
        write_euroc_groundtruth,
        write_euroc_sensor_yaml,
        write_ply,
        write_png,
    )
    from geoexplore.sim.renderer import make_renderer

    wall0 = time.perf_counter()
    cfg = config
    _check_input(trajectory, cfg.rate_hz, name)
    cam_name, camera = _camera(cfg)
    effect, noise_params = _effects(cfg.noise, cfg.seed)
    out = Path(out_dir)
    if out.exists() and not cfg.overwrite:
        raise SimError(f"{out}: output directory exists (pass --overwrite to replace it)")
    stamps = frame_stamps(trajectory, cfg.rate_hz, cfg.duration_s)
    t_end = float(stamps[-1]) if cfg.duration_s is None else min(float(trajectory.timestamps[-1]),
                                                                  float(trajectory.timestamps[0]) + cfg.duration_s)
    span = trajectory.subset(trajectory.timestamps <= t_end + 1e-9)
    if len(span) < 2 or span.timestamps[-1] < t_end:
        span = resample(trajectory, np.concatenate([span.timestamps, [t_end]]))
    if cfg.check:
        check_trajectory(span, world, cfg.body, collision, name)
    n_gt = int(math.floor((t_end - stamps[0]) * cfg.gt_rate_hz + 1e-6)) + 1
    gt = resample(trajectory, stamps[0] + np.arange(n_gt) / cfg.gt_rate_hz)
    vel = np.gradient(gt.positions_xyz, gt.timestamps, axis=0) if len(gt) > 1 else np.zeros((len(gt), 3))
    cam_traj = resample(trajectory, stamps)
    if cfg.exposure_s > 0:  # shutter open and close poses (clipped to the trajectory's ends)
        shutter = (resample(trajectory, stamps - 0.5 * cfg.exposure_s).poses_se3,
                   resample(trajectory, stamps + 0.5 * cfg.exposure_s).poses_se3)
    T_body_cam = np.asarray(getattr(world, "T_body_cam", T_BODY_CAM), dtype=np.float64)
    from geoexplore.io.euroc_writer import image_filenames

    names = image_filenames(stamps)
    threads = cfg.png_threads or min(4, os.cpu_count() or 1)
    n = len(stamps)
    log.info("recording %d frames (%.1f s at %g Hz) of %s with the %s camera", n, stamps[-1] - stamps[0],
             cfg.rate_hz, world.name, cam_name)
    with atomic_directory(out, overwrite=cfg.overwrite) as tmp:
        mav0 = Path(tmp) / "mav0"
        img_dir = mav0 / "cam0" / "data"
        img_dir.mkdir(parents=True)
        depth_dir = mav0 / "depth0" / "data"
        if cfg.depth:
            depth_dir.mkdir(parents=True)
        renderer = make_renderer(world, camera, backend=cfg.backend)
        render_s = 0.0
        loop0 = time.perf_counter()
        try:
            with ThreadPoolExecutor(max_workers=threads) as pool:
                cloud = None
                if cfg.gt_cloud_points:  # sample the cloud while the frames render
                    cloud = pool.submit(world.ground_truth_cloud, cfg.gt_cloud_points, cfg.seed)
                pending = []
                for i in range(n):
                    r0 = time.perf_counter()
                    if cfg.exposure_s > 0:
                        from geoexplore.sim.effects import render_motion_blurred

                        frame = render_motion_blurred(renderer, shutter[0][i] @ T_body_cam,
                                                      shutter[1][i] @ T_body_cam, int(cfg.blur_samples))
                    else:
                        frame = renderer.render(cam_traj.poses_se3[i] @ T_body_cam)
                    render_s += time.perf_counter() - r0
                    # effects run in the pool too: each frame has its own generator, so order does not matter
                    pending.append(pool.submit(_write_frame, write_png, img_dir / names[i], frame.grey, effect, i))
                    if cfg.depth:
                        pending.append(pool.submit(_write_depth, write_png, depth_dir / names[i], frame.depth))
                    # bound the frames in flight (memory) and surface a writer's error early
                    while len(pending) > 4 * threads:
                        pending.pop(0).result()
                    if progress is not None:
                        progress(i + 1, n)
                for f in pending:
                    f.result()
                loop_s = time.perf_counter() - loop0
                if cloud is not None:
                    write_ply(Path(tmp) / "gt_cloud.ply", cloud.result())
        finally:
            renderer.close()
        write_euroc_camera_csv(mav0 / "cam0" / "data.csv", stamps, names)
        write_euroc_sensor_yaml(mav0 / "cam0" / "sensor.yaml", camera, T_body_cam, cfg.rate_hz,
                                comment=f"geoexplore simulator, world {world.name}, camera {cam_name}")
        if cfg.depth:
            write_euroc_camera_csv(mav0 / "depth0" / "data.csv", stamps, names)
        write_euroc_groundtruth(mav0 / "state_groundtruth_estimate0" / "data.csv", gt, vel)
        info = {
            "world": world.name,
            "source": getattr(world, "source", ""),
            "omega": world.omega.as_dict(),
            "seed": cfg.seed,
            "camera": {"name": cam_name, "width": camera.width, "height": camera.height, "fx": camera.fx,
                       "fy": camera.fy, "cx": camera.cx, "cy": camera.cy, "dist": list(camera.dist)},
            "T_body_cam": T_body_cam.tolist(),
            "rate_hz": cfg.rate_hz,
            "groundtruth_rate_hz": cfg.gt_rate_hz,
            "n_frames": n,
            "duration_s": float(stamps[-1] - stamps[0]),
            "noise": _jsonable(noise_params),
            "exposure_s": cfg.exposure_s,
            "blur_samples": cfg.blur_samples if cfg.exposure_s > 0 else 0,
            "depth": cfg.depth,
            "body_radius_m": cfg.body.radius,
            "gt_cloud_points": cfg.gt_cloud_points,
            "path": {"length_m": gt.path_length, "lo": gt.positions_xyz.min(axis=0).tolist(),
                     "hi": gt.positions_xyz.max(axis=0).tolist()},
        }
        if hasattr(world, "info_dict"):
            info["world_info"] = _jsonable(world.info_dict())
        info.update(_jsonable(meta or {}))
        (Path(tmp) / "world.json").write_text(json.dumps(info, indent=2) + "\n")
    wall = time.perf_counter() - wall0
    log.info("wrote %s: %d frames in %.1f s (%.1f frames/s)", out, n, wall, n / wall if wall else math.inf)
    return RecordResult(out, n, len(gt), float(stamps[-1] - stamps[0]), wall, loop_s, render_s)
