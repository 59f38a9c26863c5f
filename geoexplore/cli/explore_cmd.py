"""``geoexplore explore``: the closed exploration loop (placeholder until the explore issue lands)."""

import sys


def add_parser(sub):
    p = sub.add_parser("explore", help="run autonomous exploration on a world (not built yet)")
    p.add_argument("--world", default="room")
    p.add_argument("--mode", choices=["slam", "oracle"], default="slam")
    p.add_argument("--real-life", action="store_true")
    p.add_argument("--policy", choices=["gain", "nearest", "random"], default="gain")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-time", type=float, default=300.0)
    p.add_argument("--out", default=None)
    p.set_defaults(run=run)


def run(args) -> int:
    print("geoexplore explore: exploration is not built yet", file=sys.stderr)
    return 2
