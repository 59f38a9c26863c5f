"""``geoexplore explore``: run the closed exploration loop on a world and write a run directory."""

import sys

#: Default --max-time per mode, simulated seconds: slam runs the Python ORB SLAM on every frame (about real
#: time on 2 cores since local BA runs in a worker process), so its default keeps the plain
#: ``geoexplore explore`` to a few minutes. 160 s: seed 1 of the room had 79.7 % at 130 s and crosses 80 %
#: at 131 s (91.5 % at 180 s), seeds 0, 2, 3 had 89-91 % at 130 s (docs/benchmarks/explore.md).
DEFAULT_MAX_TIME = {"slam": 160.0, "oracle": 240.0}


def add_parser(sub):
    p = sub.add_parser(
        "explore",
        help="run autonomous exploration (SLAM or oracle) on a simulated world",
        description="Fly the simulated drone through a world until the map is complete, the planner is stuck, "
                    "SLAM never initialises, or --max-time simulated seconds pass. Writes report.json, "
                    "coverage.csv, plots, the map (PLY, OctoMap .bt) and TUM trajectories to --out.",
    )
    p.add_argument("--world", default="room", help="room, testworld, maze, or a world spec / mesh file (default room)")
    p.add_argument("--mode", choices=["slam", "oracle"], default="slam",
                   help="slam: camera -> monocular SLAM -> alignment -> map (default); "
                        "oracle: sparse depth points at the true pose replace SLAM")
    p.add_argument("--real-life", action="store_true",
                   help="slam mode without ground truth in the loop: align to dead-reckoned navdata")
    p.add_argument("--policy", choices=["gain", "nearest", "random"], default="gain",
                   help="goal selection: gain (FUEL-style, default), nearest (Yamauchi), random (walk)")
    p.add_argument("--seed", type=int, default=0, help="seed of every random choice (default 0)")
    defaults = ", ".join(f"{v:g} in {k} mode" for k, v in DEFAULT_MAX_TIME.items())
    p.add_argument("--max-time", type=float, default=None, metavar="SIM_SECONDS",
                   help=f"simulated seconds before a timeout (default: {defaults})")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="run directory (default runs/explore-<world>[-oracle][-rl]-<seed>)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run directory")
    p.add_argument("--renderer", choices=["auto", "gl", "ray"], default="auto", help="camera renderer backend")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def run(args) -> int:
    from pathlib import Path

    from geoexplore.errors import ExploreError
    from geoexplore.explore import ExploreConfig, default_out_dir, run_exploration

    if args.seed < 0:
        raise ExploreError(f"--seed must be >= 0, got {args.seed}")
    max_time = DEFAULT_MAX_TIME[args.mode] if args.max_time is None else args.max_time
    if not (max_time > 0 and max_time < float("inf")):
        raise ExploreError(f"--max-time must be a finite number of seconds > 0, got {max_time}")
    cfg = ExploreConfig(world=args.world, mode=args.mode, real_life=args.real_life, policy=args.policy,
                        seed=args.seed, max_time_s=max_time, renderer=args.renderer)
    out = Path(args.out) if args.out else default_out_dir(cfg)
    if out.exists() and not args.overwrite:
        raise ExploreError(f"{out}: output directory exists (pass --overwrite to replace it, or --out DIR)")

    bar = None
    on_step = None
    if not args.no_progress and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=round(cfg.max_time_s, 2), unit="sim s", file=sys.stderr, dynamic_ncols=True,
                   bar_format="{l_bar}{bar}| {n:.1f}/{total:.0f} sim s [{elapsed}<{remaining}{postfix}]")
        last = [0.0]

        def on_step(info):
            if info.stamp - last[0] >= 0.5 or info.terminated:
                bar.update(info.stamp - last[0])
                last[0] = info.stamp
                cov = "-" if info.coverage is None else f"{100 * info.coverage:.1f}%"
                bar.set_postfix_str(f"coverage {cov}, {info.state}, {info.n_frontiers} frontiers", refresh=False)

    try:
        report = run_exploration(cfg, out_dir=out, overwrite=args.overwrite, on_step=on_step)
    finally:
        if bar is not None:
            bar.close()
    d = report.data
    ate = "-" if d["ate_rmse_m"] is None else f"{d['ate_rmse_m']:.3f} m"
    rtf = "-" if d["realtime_factor"] is None else f"{d['realtime_factor']:.2f}"
    print(f"{d['terminated']}: {d['reason']}")
    print(f"coverage {100 * d['coverage']:.1f} %, surface {100 * d['surface_coverage']:.1f} %, "
          f"collisions {d['collisions']}, path {d['path_length_m']:.1f} m, sim {d['sim_time_s']:.1f} s, "
          f"realtime x{rtf}, ATE {ate}, tracking lost {d['tracking_lost_events']}")
    print(f"report: {report.out_dir / 'report.json'}")
    return 130 if d.get("interrupted") else 0
