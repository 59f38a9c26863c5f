"""Benchmark geoexplore's monocular SLAM (and, if available, ORB-SLAM3 side by side).

    python benchmarks/bench_slam.py [--seq SEQ_DIR ...] [--runs 3] [--downscale 1.0 0.75 0.5]
                                    [--extractors orbslam opencv] [--ba worker inline sync]
                                    [--peer-python VENV/bin/python]

Without ``--seq`` it records the room orbit with ``geoexplore sim record`` into a
temporary folder. Frames are preloaded into memory for both systems (as the
ORB-SLAM3 runner in ../shared/tools/orbslam3_peer does), so FPS is tracking +
mapping + loop closing, excluding initialisation and image loading. With the peer,
the runs alternate (ours with seed i, then the peer's run i), so the host's drift in speed
hits both alike; the ratio row also gives the median of the paired runs' ratios. Prints
Markdown tables (thesis Table 3 style) with the machine.
"""

import argparse
import itertools
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _machine import machine_line


def machine() -> str:
    return machine_line()


def record_room(out: Path, duration=None) -> Path:
    cmd = [sys.executable, "-m", "geoexplore", "sim", "record", "--world", "room", "--trajectory", "orbit",
           "--out", str(out)]
    if duration:
        cmd += ["--duration", str(duration)]
    subprocess.run(cmd, check=True, stderr=subprocess.DEVNULL)
    return out


BA_MODES = {  # --ba: where local BA runs and when it lands (docs/slam.md, Concurrency)
    "worker": {"ba_worker": True},  # the default: in a worker process, applied 3 frames later
    "inline": {"ba_worker": False},  # the same run, solved in the tracking process
    "sync": {"ba_worker": False, "ba_lag_frames": 0},  # applied at once: the tracker waits (session 3)
    "worker-every2": {"ba_worker": True, "ba_every": 2},  # BA on every second keyframe (default until session 6)
    # applied 4 frames later, with urgent keyframes while it runs (session 7's A/B, docs/slam.md)
    "worker-lag4": {"ba_worker": True, "ba_lag_frames": 4, "busy_kf_ratio": 0.7},
}
MAPPING_KEYS = ("ba_lag_frames", "ba_every")  # the BA_MODES entries that belong to MappingConfig
TRACKING_KEYS = ("busy_kf_ratio",)  # and those of TrackingConfig


def run_geoexplore(seq, images, downscale, extractor, seed, ba="worker"):
    import cv2

    from geoexplore.eval.ape import ape
    from geoexplore.slam.config import MappingConfig, OrbConfig, SlamConfig, TrackingConfig
    from geoexplore.slam.system import Slam

    cam = seq.camera if downscale == 1.0 else seq.camera.scaled(downscale)
    if downscale != 1.0:
        images = [cv2.resize(im, (cam.width, cam.height), interpolation=cv2.INTER_AREA) for im in images]
    mode = dict(BA_MODES[ba])
    mapping = MappingConfig(**{k: mode.pop(k) for k in MAPPING_KEYS if k in mode})
    tracking = TrackingConfig(**{k: mode.pop(k) for k in TRACKING_KEYS if k in mode})
    slam = Slam(cam, SlamConfig(orb=OrbConfig(method=extractor), mapping=mapping, tracking=tracking, seed=seed,
                                **mode))
    t_init = None
    n_after = 0
    states = []
    for t, im in zip(seq.timestamps.tolist(), images):
        t0 = time.perf_counter()
        r = slam.track(im, t)
        dt = time.perf_counter() - t0
        states.append(r.state)
        if t_init is not None:
            n_after += 1
            t_init += dt
        elif r.state == "ok":
            t_init = 0.0
    t0 = time.perf_counter()
    slam.sync()  # the last local BA lands (its wait counts)
    if t_init is not None:
        t_init += time.perf_counter() - t0
    fps = n_after / t_init if t_init else float("nan")
    first = states.index("ok") if "ok" in states else len(states)
    after = states[first + 1:]
    tracked = float(np.mean([s in ("ok", "relocalized") for s in after])) if after else 0.0
    traj = slam.trajectory()
    try:
        res = ape(seq.groundtruth_cam, traj, align="sim3", max_diff=0.02)
        ate, path = res.stats.rmse, seq.groundtruth_cam.subset(res.matches.ref_index).path_length
    except Exception as exc:  # noqa: BLE001 - a failed run is a row, not a crash
        print(f"  evaluation failed: {exc}", file=sys.stderr)
        ate, path = float("nan"), float("nan")
    tm = slam.timings()[first + 1:]
    stages = {}
    for x in tm:
        for k, v in x.stages.items():
            stages[k] = stages.get(k, 0.0) + v
    split = {k: v / max(len(tm), 1) for k, v in stages.items()}
    split["total"] = float(np.mean([x.total for x in tm])) if tm else float("nan")
    return {"fps": fps, "tracked": tracked, "ate": ate, "path": path, "split": split,
            "keyframes": slam.stats()["keyframes"], "loops": slam.loops, "init_frame": first}


def run_peer(peer_python, peer_dir, seq_dir, vocab, settings, out):
    cmd = [peer_python, str(Path(peer_dir) / "run_orbslam.py"), "--seq", str(seq_dir), "--settings", str(settings),
           "--vocab", str(vocab), "--out", str(out)]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    import json

    s = json.loads((Path(out) / "summary.json").read_text())
    return {"fps": s.get("fps_tracked_part"), "tracked": s.get("frac_ok_after_init"),
            "ate": (s.get("ape_final") or {}).get("rmse")}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seq", nargs="*", default=[])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--downscale", type=float, nargs="*", default=[1.0])
    ap.add_argument("--extractors", nargs="*", default=["orbslam"])
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--ba", nargs="*", default=["worker"], choices=sorted(BA_MODES),
                    help="local BA modes to compare: worker (default), inline (same run, tracking process), "
                         "sync (applied at once)")
    ap.add_argument("--peer-python", default=None, help="python of a venv with pyorbslam3 (see orbslam3_peer)")
    ap.add_argument("--peer-dir", default=str(Path(__file__).resolve().parents[2] / "shared/tools/orbslam3_peer"))
    ap.add_argument("--peer-vocab", default=None)
    ap.add_argument("--peer-settings", default=None)
    args = ap.parse_args(argv)

    from geoexplore.io.sequences import open_sequence

    seqs = [Path(s) for s in args.seq]
    tmp = None
    if not seqs:
        tmp = tempfile.TemporaryDirectory()
        seqs = [record_room(Path(tmp.name) / "room_orbit")]
    print(f"Machine: {machine()} (shared with other jobs while measured: figures are pessimistic)\n")
    print("| sequence | system | extractor | local BA | downscale | FPS (excl. init) | tracked after init "
          "| ATE RMSE (Sim3) | ATE % of path | keyframes | loops |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    splits = []
    for sd in seqs:
        seq = open_sequence(sd)
        n = len(seq) if args.max_frames is None else min(len(seq), args.max_frames)
        images = [seq.image(i) for i in range(n)]
        if n < len(seq):
            from geoexplore.io.sequences import Sequence

            seq = Sequence(seq.name, seq.camera, seq.T_body_cam, seq.timestamps[:n], seq.image_paths[:n],
                           seq.groundtruth, seq.groundtruth_frame, seq.rate_hz, root=seq.root)
        combos = list(itertools.product(args.extractors, args.ba, args.downscale))
        peer = bool(args.peer_python and args.peer_vocab and args.peer_settings)
        # Runs alternate between the systems (ours with seed i, then the peer's run i): this host's speed
        # drifts by 25-40 % within a quarter hour, and alternation puts both systems in the same minutes.
        ours_rows = {c: [] for c in combos}
        peer_rows = []
        for i in range(args.runs):
            for ex, ba, ds in combos:
                ours_rows[(ex, ba, ds)].append(run_geoexplore(seq, images, ds, ex, i, ba))
            if peer:
                peer_rows.append(run_peer(args.peer_python, args.peer_dir, sd, args.peer_vocab, args.peer_settings,
                                          Path(tempfile.mkdtemp()) / "peer"))
        for ex, ba, ds in combos:
            rows = ours_rows[(ex, ba, ds)]
            med = {k: float(np.median([r[k] for r in rows])) for k in ("fps", "tracked", "ate", "path",
                                                                      "keyframes", "loops")}
            print(f"| {seq.name} | geoexplore | {ex} | {ba} | {ds} | {med['fps']:.1f} | "
                  f"{100 * med['tracked']:.1f} % | {100 * med['ate']:.2f} cm | {100 * med['ate'] / med['path']:.2f} % "
                  f"| {med['keyframes']:.0f} | {med['loops']:.0f} |", flush=True)
            splits.append((seq.name, f"{ex}, {ba}", ds, rows[0]["split"]))
        if peer:
            med = {k: float(np.median([r[k] for r in peer_rows])) for k in ("fps", "tracked", "ate")}
            print(f"| {seq.name} | ORB-SLAM3 | - | threads | 1.0 | {med['fps']:.1f} | {100 * med['tracked']:.1f} % "
                  f"| {100 * med['ate']:.2f} cm | | | |")
            first = ours_rows[combos[0]]
            ratio_fps = float(np.median([r["fps"] for r in first])) / med["fps"]
            ratio_ate = float(np.median([r["ate"] for r in first])) / med["ate"]
            # the median of the paired runs' ratios: each pair ran in the same minute
            pairs = [a["fps"] / b["fps"] for a, b in zip(first, peer_rows) if b["fps"]]
            paired = f" (paired runs: median {np.median(pairs):.2f} x)" if pairs else ""
            print(f"| {seq.name} | ratio geoexplore / ORB-SLAM3 (first row) | | | | "
                  f"{ratio_fps:.2f} x{paired} | | {ratio_ate:.2f} x | | | |")
        else:
            print(f"| {seq.name} | ORB-SLAM3 | - | threads | 1.0 | not run (no --peer-python); the peer's README "
                  "reports 87 FPS at 640x360, 99.6 % tracked, 1.4 cm on a 30 m loop | | | | | |")
    print("\nPer-stage time per frame after initialisation, ms (first run):\n")
    keys = ["extraction", "matching", "pose_optimization", "local_ba", "mapping", "loop_closing", "total"]
    print("| sequence | extractor, local BA | downscale | " + " | ".join(keys) + " |")
    print("|---|---|---|" + "---|" * len(keys))
    for name, ex, ds, sp in splits:
        print(f"| {name} | {ex} | {ds} | " + " | ".join(f"{sp.get(k, 0.0):.1f}" for k in keys) + " |")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
