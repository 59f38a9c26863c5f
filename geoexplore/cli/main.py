"""The ``geoexplore`` command: one parser, one module per subcommand.

This module is cheap to import: each subcommand module imports the library
lazily inside its ``run``. Known errors print one line and exit 1.
"""

import argparse
import importlib
import logging
import sys

# subcommand name -> module under geoexplore.cli with add_parser(subparsers) and run(args) -> int
COMMANDS = {
    "evaluate": "geoexplore.cli.evaluate_cmd",
    "sim": "geoexplore.cli.sim_cmd",
    "slam": "geoexplore.cli.slam_cmd",
    "explore": "geoexplore.cli.explore_cmd",
}


def build_parser() -> argparse.ArgumentParser:
    from geoexplore import __version__

    parser = argparse.ArgumentParser(
        prog="geoexplore",
        description="Evaluate monocular SLAM, simulate a drone, and explore unknown 3D spaces.",
    )
    parser.add_argument("--version", action="version", version=f"geoexplore {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in COMMANDS.values():
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise
            continue  # a subcommand not built yet
        mod.add_parser(sub)
    return parser


def main(argv=None) -> int:
    """Entry point; returns the process exit code."""
    from geoexplore.errors import GeoexploreError

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.run(args) or 0)
    except GeoexploreError as exc:
        print(f"geoexplore {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except FileNotFoundError as exc:
        print(f"geoexplore {args.command}: error: {exc.filename or exc}: no such file or directory", file=sys.stderr)
        return 1
    except IsADirectoryError as exc:
        print(f"geoexplore {args.command}: error: {exc.filename}: is a directory", file=sys.stderr)
        return 1
    except PermissionError as exc:
        print(f"geoexplore {args.command}: error: {exc.filename}: permission denied", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"geoexplore {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
