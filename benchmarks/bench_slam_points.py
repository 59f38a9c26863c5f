"""Map-point accuracy against the ground-truth cloud: geoexplore beside the real ORB-SLAM3.

    python benchmarks/bench_slam_points.py SEQ [SEQ ...] --peer-python VENV/bin/python --peer-vocab VOCAB.txt
                                          [--peer-settings YAML] [--work DIR]

Each SEQ is a recorded simulator sequence (``geoexplore sim record``) with its ``gt_cloud.ply``.
The issue's figure is the median distance from the final map's points to the ground-truth cloud
after the trajectory's Sim(3) (Umeyama on all tracked frames). pyorbslam3 does not hand out
ORB-SLAM3's whole map, only the points seen in the last frame, so both systems are also measured
the one way the peer allows: after every tracked frame, the points that frame tracked, as the
system holds them at that moment, pooled over the run and aligned with the online (per-frame)
trajectory's Sim(3). That row is the like-for-like comparison; the final-map row is geoexplore's
figure for the issue's target (<= 5 cm).
"""

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from _machine import machine_line  # noqa: E402

from geoexplore.eval.cloud import CLOUD_MODELS  # noqa: E402

PEER_DIR = HERE.parents[1] / "shared" / "tools" / "orbslam3_peer"


def _online_alignment(gt, stamps, T_world_cam):
    """Sim(3) SLAM -> world of the per-frame poses (the frame the per-frame points are in)."""
    from geoexplore.eval.ape import ape
    from geoexplore.geometry.trajectory import Trajectory

    order = np.argsort(stamps, kind="stable")
    est = Trajectory(np.asarray(stamps)[order], np.asarray(T_world_cam)[order])
    res = ape(gt, est)
    return res.alignment, res.stats.rmse


def _median_cm(points, alignment, tree, model):
    from geoexplore.eval.cloud import cloud_accuracy

    return 100.0 * cloud_accuracy(points, alignment=alignment, tree=tree, model=model).stats.median


def run_geoexplore(seq_dir: Path, tree, gt, model):
    """Final-map and per-frame-pooled medians (cm), ATE of both trajectories (cm), point counts."""
    from geoexplore.eval.ape import ape
    from geoexplore.io.sequences import open_sequence
    from geoexplore.slam.config import SlamConfig
    from geoexplore.slam.system import Slam

    seq = open_sequence(seq_dir)
    slam = Slam(seq.camera, SlamConfig())
    stamps, poses, pooled = [], [], []
    for i in range(len(seq)):
        r = slam.track(seq.image(i), float(seq.timestamps[i]))
        if not r.tracked:
            continue
        pooled.append(slam.tracked_map_points())  # as the peer's tracked_map_points: this frame's, now
        stamps.append(r.timestamp)
        poses.append(r.T_world_cam)
    slam.sync()
    final = ape(gt, slam.trajectory())
    online_S, online_ate = _online_alignment(gt, stamps, poses)
    P = np.concatenate(pooled)
    M = slam.map_points()
    return {"final_cm": _median_cm(M, final.alignment, tree, model), "final_n": len(M),
            "pooled_cm": _median_cm(P, online_S, tree, model), "pooled_n": len(P),
            "ate_cm": 100 * final.stats.rmse, "online_ate_cm": 100 * online_ate}


def run_peer(seq_dir: Path, tree, gt, args, work: Path, model):
    out = work / f"{seq_dir.name}_peer.npz"
    cmd = [args.peer_python, str(HERE / "_peer_points.py"), "--peer-dir", str(args.peer_dir), "--seq", str(seq_dir),
           "--settings", str(args.peer_settings), "--vocab", str(args.peer_vocab), "--out", str(out)]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    d = np.load(out)
    if len(d["stamps"]) < 3 or len(d["points"]) == 0:
        return None
    S, ate = _online_alignment(gt, d["stamps"], d["T_world_cam"])
    return {"pooled_cm": _median_cm(d["points"].astype(np.float64), S, tree, model), "pooled_n": len(d["points"]),
            "online_ate_cm": 100 * ate}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seq", nargs="+")
    ap.add_argument("--peer-python", default=None)
    ap.add_argument("--peer-vocab", default=None)
    ap.add_argument("--peer-dir", default=str(PEER_DIR))
    ap.add_argument("--peer-settings", default=str(PEER_DIR / "settings" / "synth640.yaml"))
    ap.add_argument("--cloud-model", choices=CLOUD_MODELS, default="plane",
                    help="distance to the nearest ground-truth point, or to its local plane (default: the "
                         "simulator's sampled cloud is sparse; docs/evaluation.md)")
    ap.add_argument("--work", default=None, help="where the peer's per-frame points go (default: a temporary dir)")
    args = ap.parse_args(argv)
    from geoexplore.eval.cloud import build_gt_index
    from geoexplore.io.ply import read_ply
    from geoexplore.io.sequences import open_sequence

    work = Path(args.work or tempfile.mkdtemp(prefix="gx_points_"))
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    for s in args.seq:
        seq_dir = Path(s)
        cloud = seq_dir / "gt_cloud.ply"
        if not cloud.is_file():
            print(f"{seq_dir}: no gt_cloud.ply, skipped", file=sys.stderr)
            continue
        g = read_ply(cloud)
        tree = build_gt_index(np.asarray(getattr(g, "points", g[0] if isinstance(g, tuple) else g)))
        gt = open_sequence(seq_dir).groundtruth_cam
        print(f"[points] {seq_dir.name}: geoexplore", file=sys.stderr, flush=True)
        ours = run_geoexplore(seq_dir, tree, gt, args.cloud_model)
        peer = None
        if args.peer_python and args.peer_vocab:
            print(f"[points] {seq_dir.name}: ORB-SLAM3", file=sys.stderr, flush=True)
            peer = run_peer(seq_dir, tree, gt, args, work, args.cloud_model)
        rows.append((seq_dir.name, ours, peer))

    print(machine_line())
    print(f"cloud distances: {args.cloud_model} model (geoexplore.eval.cloud)\n")
    print("| sequence | geoexplore final map, median cm (points) | geoexplore per-frame pooled, median cm | "
          "ORB-SLAM3 per-frame pooled, median cm | pooled ratio geoexplore / ORB-SLAM3 | ATE final / online cm "
          "(geoexplore) | online ATE cm (ORB-SLAM3) |")
    print("|---|---|---|---|---|---|---|")
    for name, o, p in rows:
        pc = "—" if p is None else f"{p['pooled_cm']:.2f} ({p['pooled_n']})"
        ratio = "—" if p is None else f"{o['pooled_cm'] / p['pooled_cm']:.2f}"
        pa = "—" if p is None else f"{p['online_ate_cm']:.2f}"
        print(f"| {name} | {o['final_cm']:.2f} ({o['final_n']}) | {o['pooled_cm']:.2f} ({o['pooled_n']}) | {pc} | "
              f"{ratio} | {o['ate_cm']:.2f} / {o['online_ate_cm']:.2f} | {pa} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
