"""Build the ORB-SLAM3 peer's vocabulary on a fresh machine (the peer's own ORBvoc.txt cannot be downloaded).

    python benchmarks/peer_vocabulary.py --peer-python VENV/bin/python [--out DIR]

Renders three flights (orbit 12 s, figure 8 and lawnmower 20 s each: 1 044 frames at 640 x 360) through
a courtyard world that is none of the test worlds, then runs the peer's ``train_vocab.py`` (k 10, L 5) on
them. Writes ``DIR/courtyard.json`` (the world), the frames, and ``DIR/courtyard_k10L5.txt``, the file
``bench_slam.py --peer-vocab`` and ``slam_study.py`` take. The trainer runs with its default seed (0).
A vocabulary trained on the orbit alone left the peer tracking 71 % of the quick maze (session 22,
docs/benchmarks/slam.md); this one tracks all of it.
"""

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

PEER_DIR = Path(__file__).resolve().parents[2] / "shared" / "tools" / "orbslam3_peer"

# two sheds (one roofed), a small box and a tree on grass: docs/world_spec.md's example without the statue
COURTYARD = {
    "name": "courtyard",
    "description": "the peer vocabulary's world: two sheds, a box and a tree on grass",
    "seed": 0,
    "omega": {"lo": [-10, -10, 0], "hi": [10, 10, 5]},
    "start": {"position": [-6, 0, 1.0], "yaw": 0.0},
    "sky": {"texture": "sky"},
    "objects": [
        {"type": "plane", "z": 0, "lo": [-30, -30], "hi": [30, 30], "texture": "grass"},
        {"type": "box", "center": [4, 3, 1.5], "size": [3, 4, 3], "yaw": 0.3, "texture": "brick"},
        {"type": "roof", "center": [4, 3, 3.0], "size": [4.6, 3.6, 1.4], "yaw": 1.871, "texture": "tiles"},
        {"type": "box", "center": [4, -4, 1.0], "size": [2, 2, 2], "texture": "wood"},
        {"type": "box", "center": [-3, -4, 0.4], "size": [0.8, 0.8, 0.8], "yaw": 0.5, "texture": "wood"},
        {"type": "cylinder", "base": [-2, 5, 0], "height": 2.5, "radius": 0.2, "texture": "bark"},
        {"type": "cylinder", "base": [-2, 5, 2.0], "height": 3.5, "radius": 1.5, "radius_top": 0.1,
         "texture": "foliage"},
    ],
}
# (pattern, seconds, m/s)
FLIGHTS = [("orbit", 12.05, 0.6), ("figure8", 20.0, 0.8), ("lawnmower", 20.0, 0.8)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--peer-python", required=True, help="python of a venv with pyorbslam3 (see orbslam3_peer)")
    ap.add_argument("--peer-dir", default=str(PEER_DIR))
    ap.add_argument("--out", default="peer_vocab", help="output folder (default ./peer_vocab)")
    args = ap.parse_args(argv)
    trainer = Path(args.peer_dir) / "train_vocab.py"
    if not trainer.is_file():
        print(f"peer_vocabulary: {trainer} not found (--peer-dir)", file=sys.stderr)
        return 1
    out = Path(args.out)
    frames = out / "frames"
    shutil.rmtree(frames, ignore_errors=True)
    frames.mkdir(parents=True)
    world = out / "courtyard.json"
    world.write_text(json.dumps(COURTYARD, indent=1))
    for pattern, seconds, speed in FLIGHTS:
        seq = out / f"courtyard_{pattern}"
        subprocess.run([sys.executable, "-m", "geoexplore", "sim", "record", "--world", str(world),
                        "--trajectory", pattern, "--duration", str(seconds), "--speed", str(speed),
                        "--out", str(seq), "--no-progress", "--overwrite"], check=True)
        for png in sorted((seq / "mav0" / "cam0" / "data").glob("*.png")):
            shutil.copyfile(png, frames / f"{pattern}_{png.name}")
    subprocess.run([args.peer_python, str(trainer), "--images", str(frames), "--k", "10", "--levels", "5",
                    "--out", str(out / "courtyard")], check=True)
    print(f"peer vocabulary: {out / 'courtyard_k10L5.txt'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
