"""Peer side of bench_slam_points.py: run ORB-SLAM3 (pyorbslam3) and keep its map points frame by frame.

Run with the python of a venv that has pyorbslam3 (../shared/tools/orbslam3_peer):

    PEER_PYTHON _peer_points.py --peer-dir DIR --seq SEQ --settings YAML --vocab TXT --out OUT.npz

pyorbslam3 exposes the map points seen in the last frame (``tracked_map_points``) but not the
whole map, so after every tracked frame this keeps those points, as ORB-SLAM3 holds them at that
moment, together with the frame's online pose. OUT.npz holds ``stamps`` (f,), ``T_world_cam``
(f, 4, 4), ``points`` (n, 3) float32 and ``frame`` (n,) int: the tracked frame each point row
came from. It is written once, at the end (a temporary file, then a rename).
"""

import argparse
import os
import sys

import numpy as np


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--peer-dir", required=True)
    ap.add_argument("--seq", required=True)
    ap.add_argument("--settings", required=True)
    ap.add_argument("--vocab", required=True)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    sys.path.insert(0, a.peer_dir)
    os.environ["PYORBSLAM3_VOCAB"] = os.path.abspath(a.vocab)
    import pyorbslam3 as pos
    from run_orbslam import load_sequence  # the peer runner's reader: same frames, same order

    times, frames, _ = load_sequence(a.seq, os.path.dirname(os.path.abspath(a.out)))
    slam = pos.Slam(vocab_file=pos.vocabulary_path(download=False), settings_file=a.settings,
                    sensor=pos.Sensor.MONOCULAR, use_viewer=False)
    stamps, poses, pts, owner = [], [], [], []
    for img, t in zip(frames, times):
        r = slam.track_monocular(img, t)
        if not (r.pose_valid and r.pose_wc is not None):
            continue
        P = np.asarray(slam.tracked_map_points(), np.float32).reshape(-1, 3)
        P = P[np.isfinite(P).all(axis=1)]
        owner.append(np.full(len(P), len(stamps), np.int64))
        pts.append(P)
        stamps.append(t)
        poses.append(np.asarray(r.pose_wc, np.float64))
    slam.shutdown()
    tmp = a.out + ".tmp.npz"
    np.savez(tmp, stamps=np.asarray(stamps), T_world_cam=np.asarray(poses).reshape(-1, 4, 4),
             points=np.concatenate(pts) if pts else np.zeros((0, 3), np.float32),
             frame=np.concatenate(owner) if owner else np.zeros(0, np.int64))
    os.replace(tmp, a.out)


if __name__ == "__main__":
    main()
