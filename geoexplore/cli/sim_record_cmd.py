"""``geoexplore sim record``: fly a trajectory through a world and write a EuRoC ASL sequence.

::

    geoexplore sim record --world room --trajectory orbit --duration 10 --out seq/
    geoexplore sim record --world room --trajectory V1_01_easy.txt --fit-to-world --heading velocity --out seq/

Cheap to import: the library is imported inside ``run``.
"""

PATTERN_NAMES = ("orbit", "lawnmower", "figure8")


def add_parser(ss):
    """Add ``record`` to the ``sim`` parser's subparsers ``ss``."""
    from geoexplore.cli.sim_cmd import _add_world_args

    p = ss.add_parser("record", help="record a flight through a world as a EuRoC ASL sequence",
                      description="Render a trajectory (a TUM file of body poses, or a built-in pattern) through "
                                  "a world and write a EuRoC ASL sequence: cam0 images, sensor.yaml, 200 Hz "
                                  "ground truth, optional depth, the ground-truth cloud and world.json.")
    _add_world_args(p)
    p.add_argument("--trajectory", required=True, metavar="FILE|PATTERN",
                   help="TUM file of T_world_body poses (x forward, z up), or a pattern: " + ", ".join(PATTERN_NAMES))
    p.add_argument("--format", default="auto", help="trajectory file format (auto, tum, euroc, kitti; default auto)")
    p.add_argument("--fit-to-world", action="store_true",
                   help="move, turn and scale the trajectory into the world's free space with --clearance")
    p.add_argument("--clearance", type=float, default=0.4,
                   help="free space kept around the body by --fit-to-world and patterns, m (default 0.4)")
    p.add_argument("--heading", choices=["file", "velocity"], default="file",
                   help="keep the file's orientations, or yaw along the direction of travel, level (default file)")
    p.add_argument("--camera", choices=["ardrone", "euroc"], default="ardrone")
    p.add_argument("--rate", type=float, default=20.0, help="camera rate, Hz (default 20)")
    p.add_argument("--duration", type=float, default=None, help="record only the first S seconds")
    p.add_argument("--speed", type=float, default=0.6, help="pattern speed, m/s (default 0.6)")
    p.add_argument("--height", type=float, default=None, help="pattern flight height, m (default: world start)")
    p.add_argument("--noise", default="none",
                   help="image effects: none, medium, difficult, or key=value[,key=value...] (default none)")
    p.add_argument("--exposure", type=float, default=0.0, metavar="MS",
                   help="shutter time for true motion blur, ms: each frame averages renders along the motion "
                        "(default 0: sharp)")
    p.add_argument("--blur-samples", type=int, default=5, help="renders averaged per frame with --exposure")
    p.add_argument("--depth", action="store_true", help="also write mav0/depth0 (16-bit PNG, mm)")
    p.add_argument("--seed", type=int, default=0, help="seeds image noise and the ground-truth cloud")
    p.add_argument("--gt-points", type=int, default=200_000,
                   help="points in gt_cloud.ply (default 200000, whatever the world's size: measure a sparse "
                        "cloud with evaluate --cloud-model plane)")
    p.add_argument("--backend", choices=["auto", "gl", "ray"], default="auto")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output directory")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--out", required=True, metavar="DIR", help="output sequence directory")
    p.set_defaults(run=run)


def parse_noise(text: str):
    """``none``/``medium``/``difficult`` as is; ``k=v,k=v`` as a dict of floats (or strings)."""
    from geoexplore.errors import SimError

    text = text.strip()
    if "=" not in text:
        return text
    out = {}
    for item in text.replace(";", ",").split(","):
        if not item.strip():
            continue
        if "=" not in item:
            raise SimError(f"--noise: expected key=value, got {item.strip()!r}")
        k, v = (s.strip() for s in item.split("=", 1))
        try:
            out[k] = float(v)
        except ValueError:
            out[k] = v
    return out


def run(args) -> int:
    import time
    from concurrent.futures import ThreadPoolExecutor
    from pathlib import Path

    from geoexplore.cli.sim_cmd import _omega
    from geoexplore.errors import InputFormatError, SimError
    from geoexplore.sim.effects import resolve_noise
    from geoexplore.sim.recorder import RecordConfig
    from geoexplore.sim.world import load_world

    args._t_start = time.perf_counter()
    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise InputFormatError(f"{out}: output directory exists (pass --overwrite to replace it)")
    for name in ("rate", "speed"):
        v = getattr(args, name)
        if not v > 0:
            raise SimError(f"--{name} must be > 0, got {v}")
    if args.duration is not None and not args.duration > 0:
        raise SimError(f"--duration must be > 0, got {args.duration}")
    if not args.clearance >= 0:
        raise SimError(f"--clearance must be >= 0, got {args.clearance}")
    noise = parse_noise(args.noise)
    resolve_noise(noise)
    # settings are checked here, so a bad --noise, --exposure, ... fails before any work
    config = RecordConfig(camera=args.camera, rate_hz=args.rate, duration_s=args.duration, noise=noise,
                          depth=args.depth, seed=args.seed, gt_cloud_points=args.gt_points,
                          overwrite=args.overwrite, backend=args.backend, exposure_s=args.exposure / 1000.0,
                          blur_samples=args.blur_samples)
    world = load_world(args.world, omega=_omega(args))
    # the renderer's textures take seconds to generate: make them while the trajectory is prepared
    prefetch = ThreadPoolExecutor(max_workers=1)
    textures = prefetch.submit(world.texture_stack)
    prefetch.shutdown(wait=False)
    try:
        return _run(args, world, config, textures)
    finally:
        textures.cancel()


def _run(args, world, config, textures) -> int:
    from pathlib import Path

    from geoexplore.sim.collision import collision_world_for
    from geoexplore.sim.recorder import record_sequence

    out = Path(args.out)
    cw = collision_world_for(world)
    meta = {"heading": args.heading}
    src = args.trajectory
    if src in PATTERN_NAMES and not Path(src).exists():
        from geoexplore.sim.patterns import PatternConfig, pattern_trajectory

        pc = PatternConfig(speed=args.speed, duration_s=args.duration, clearance=args.clearance, height=args.height,
                           body=config.body)
        traj = pattern_trajectory(src, world, pc, collision=cw)
        meta["pattern"] = {"name": src, "speed_m_s": args.speed, "clearance_m": args.clearance,
                           "height_m": float(traj.positions_xyz[0, 2])}
        label = f"pattern {src}"
    else:
        traj, label = _load_trajectory(src, args.format, args.rate)
        meta["trajectory"] = {"file": str(Path(src).resolve()), "poses": len(traj)}
        if args.fit_to_world:
            from geoexplore.sim.fit import fit_trajectory

            fit = fit_trajectory(traj, world, clearance=args.clearance, heading=args.heading, body=config.body,
                                 collision=cw)
            traj = fit.trajectory
            meta["fit"] = fit.as_dict()
        else:
            from geoexplore.sim.fit import apply_heading

            traj = apply_heading(traj, args.heading)  # record_sequence checks Ω and collisions over the recorded span
        # EuRoC stamps are unsigned ns: a file starting before 0 s is shifted to start at 0
        if traj.timestamps[0] < 0:
            from geoexplore.geometry import Trajectory

            traj = Trajectory(traj.timestamps - traj.timestamps[0], traj.poses_se3)
            meta["time_shift_s"] = True
    textures.result()
    bars = []
    progress = None
    if not args.no_progress:
        from tqdm import tqdm

        def progress(done, total):
            # made on the first frame, so input errors print as one line with no bar before them
            if not bars:
                bars.append(tqdm(total=total, unit="frame", desc="sim record", leave=False))
            bars[0].update(done - bars[0].n)

    try:
        res = record_sequence(world, traj, out, config, progress=progress, collision=cw, meta=meta, name=label)
    finally:
        for b in bars:
            b.close()
    import time

    total = time.perf_counter() - args._t_start
    print(f"wrote {res.n_frames} frames ({res.duration_s:.1f} s at {args.rate:g} Hz) and {res.n_groundtruth} "
          f"ground-truth poses of {world.name} to {out} in {total:.1f} s "
          f"(recording {res.frames_per_second:.0f} frames/s)")
    if "fit" in meta:
        f = meta["fit"]
        print(f"fitted: scale {f['scale']:.3f}, yaw {f['yaw_deg']:.0f} deg, clearance {f['min_clearance_m']:.2f} m")
    return 0


def _load_trajectory(src: str, fmt: str, rate: float):
    from pathlib import Path

    from geoexplore.errors import InputFormatError, SimError
    from geoexplore.io import read_trajectory

    p = Path(src)
    if not p.exists():
        raise InputFormatError(f"{src}: no such trajectory file (or pattern: orbit, lawnmower, figure8)")
    traj = read_trajectory(p, fmt)
    if len(traj) < 2:
        raise SimError(f"{p.name} is too short: {len(traj)} pose(s), need at least 2")
    span = float(traj.timestamps[-1] - traj.timestamps[0])
    if span < 1.0 / rate:
        raise SimError(f"{p.name} is too short: {span:.3f} s spans fewer than 2 frames at {rate:g} Hz")
    return traj, p.name
