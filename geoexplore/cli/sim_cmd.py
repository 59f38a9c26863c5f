"""``geoexplore sim``: list worlds, write a world's ground-truth cloud, render one view, record sequences.

Subcommands::

    geoexplore sim worlds
    geoexplore sim cloud --world W [--n N] [--seed S] --out gt.ply
    geoexplore sim render --world W --pose x y z yaw [--camera ardrone|euroc] --out img.png [--depth depth.png]
    geoexplore sim record ...            (geoexplore.cli.sim_record_cmd)

``--world`` takes a built-in name, a JSON/YAML spec or a mesh file (with ``--omega``).
"""

import importlib
import math


def _add_world_args(p):
    p.add_argument("--world", required=True,
                   help="built-in name (see 'sim worlds'), a .json/.yaml spec, or a mesh file")
    p.add_argument("--omega", nargs=6, type=float, metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"), default=None,
                   help="override Ω = [X0, X1] x [Y0, Y1] x [Z0, Z1] (metres); use it with a mesh file")


def add_parser(sub):
    p = sub.add_parser("sim", help="simulator: worlds, ground truth, rendering, sequence recording")
    ss = p.add_subparsers(dest="sim_command", metavar="SUBCOMMAND")
    p.set_defaults(run=_run_help, _sim_parser=p)

    w = ss.add_parser("worlds", help="list the built-in worlds with their Ω")
    w.set_defaults(run=run_worlds)

    c = ss.add_parser("cloud", help="sample a world's ground-truth surface cloud to a PLY file")
    _add_world_args(c)
    c.add_argument("--n", type=int, default=200_000, help="number of points (default 200000)")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--out", required=True, help="output .ply")
    c.set_defaults(run=run_cloud)

    r = ss.add_parser("render", help="render one view of a world to a PNG")
    _add_world_args(r)
    r.add_argument("--pose", nargs=4, type=float, required=True, metavar=("X", "Y", "Z", "YAW"),
                   help="drone body position (metres) and yaw (degrees) in the world frame")
    r.add_argument("--camera", choices=["ardrone", "euroc"], default="ardrone")
    r.add_argument("--backend", choices=["auto", "gl", "ray"], default="auto")
    r.add_argument("--out", required=True, help="output grey PNG")
    r.add_argument("--depth", default=None, help="also write z-depth as a 16-bit PNG in millimetres")
    r.set_defaults(run=run_render)

    try:
        rec = importlib.import_module("geoexplore.cli.sim_record_cmd")
    except ModuleNotFoundError as exc:
        if exc.name != "geoexplore.cli.sim_record_cmd":
            raise
    else:
        rec.add_parser(ss)


def _run_help(args) -> int:
    args._sim_parser.print_help()
    return 2


def _omega(args):
    if args.omega is None:
        return None
    from geoexplore.errors import SimError
    from geoexplore.geometry import Cuboid

    lo, hi = args.omega[:3], args.omega[3:]
    if not all(h > l for l, h in zip(lo, hi)):
        raise SimError(f"--omega: X0 Y0 Z0 must be below X1 Y1 Z1, got {args.omega}")
    return Cuboid(lo, hi)


def run_worlds(args) -> int:
    from geoexplore.sim.world import list_worlds

    rows = [("name", "Ω size x × y × z (m)", "description")]
    for info in list_worlds():
        sx, sy, sz = info.omega.size
        rows.append((info.name, f"{sx:g} × {sy:g} × {sz:g}", info.description))
    wn, ws = max(len(r[0]) for r in rows), max(len(r[1]) for r in rows)
    for name, size, desc in rows:
        print(f"{name:<{wn}}  {size:<{ws}}  {desc}")
    return 0


def run_cloud(args) -> int:
    from geoexplore.errors import SimError
    from geoexplore.io.ply import write_ply
    from geoexplore.sim.world import load_world

    if args.n < 1:
        raise SimError(f"--n must be >= 1, got {args.n}")
    world = load_world(args.world, omega=_omega(args))
    pts = world.ground_truth_cloud(args.n, seed=args.seed)
    write_ply(args.out, pts)
    print(f"wrote {len(pts)} points of {world.name} to {args.out}")
    return 0


def run_render(args) -> int:
    import numpy as np

    from geoexplore.errors import SimError
    from geoexplore.geometry import make_T
    from geoexplore.geometry.transforms import T_BODY_CAM, yaw_matrix
    from geoexplore.io.images import write_png
    from geoexplore.sim.renderer import camera_profile, make_renderer
    from geoexplore.sim.world import load_world

    x, y, z, yaw_deg = args.pose
    if not all(math.isfinite(v) for v in args.pose):
        raise SimError(f"--pose: expected finite numbers, got {args.pose}")
    world = load_world(args.world, omega=_omega(args))
    T_world_body = make_T(yaw_matrix(math.radians(yaw_deg)), [x, y, z])
    if world.inside_solid(np.array([[x, y, z]]))[0]:
        raise SimError(f"--pose: ({x:g}, {y:g}, {z:g}) is inside a solid of {world.name}")
    renderer = make_renderer(world, camera_profile(args.camera), backend=args.backend)
    try:
        frame = renderer.render(T_world_body @ T_BODY_CAM)
    finally:
        renderer.close()
    write_png(args.out, frame.grey)
    if args.depth:
        mm = np.clip(np.rint(frame.depth * 1000.0), 0, 65535).astype(np.uint16)
        write_png(args.depth, mm)
    print(f"rendered {world.name} at ({x:g}, {y:g}, {z:g}) yaw {yaw_deg:g} deg to {args.out}"
          + (f" and {args.depth}" if args.depth else ""))
    return 0
