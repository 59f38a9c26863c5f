"""Train (deterministically) the bag-of-words vocabulary shipped in geoexplore/slam/data, and measure it.

Training images: views rendered from random free poses in the built-in worlds
(room, testworld, maze) plus the real images in ../shared/data
(tum_fr3_office_subset, every 10th frame of euroc_v101_static). The EuRoC loop
pairs are NOT used: they are the real-data test of place recognition.

Evaluation (held-out rendered views, another seed): in each world, ``--eval-places``
reference places and one revisit of each (position moved up to 0.3 m in room and
maze, 1 m in testworld, heading turned up to 10 degrees). All references form the
database; each revisit queries it. At a score threshold tau a query is *detected*
when its best score >= tau; it is a *true positive* when the best is its own
place. precision = TP / detected, recall = TP / queries. Printed as a Markdown table.

    python benchmarks/train_vocabulary.py                 # writes geoexplore/slam/data/vocab_k10L4.npz
    python benchmarks/train_vocabulary.py --eval-only     # evaluate the shipped file
"""

from __future__ import annotations

import argparse
import glob
import hashlib
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from _machine import cpu_model  # noqa: E402

from geoexplore.geometry import make_T  # noqa: E402
from geoexplore.geometry.transforms import T_BODY_CAM  # noqa: E402
from geoexplore.slam.bow import DEFAULT_VOCABULARY, Vocabulary  # noqa: E402

SHARED = Path(os.environ.get("GEOEXPLORE_SHARED_DATA", REPO.parent / "shared" / "data"))
WORLDS = ("room", "testworld", "maze")


def rot_zyx(yaw, pitch, roll):
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()


def sample_free_poses(world, n, rng, min_clearance=0.6, pitch_deg=15.0, roll_deg=5.0):
    """n body poses T_world_body at random free positions in Ω with random heading."""
    from geoexplore.sim.world import clearance

    lo, hi = world.omega.lo_array, world.omega.hi_array
    lo = lo + min_clearance
    hi = hi - min_clearance
    hi[2] = min(hi[2], lo[2] + 3.0)  # camera heights of a drone flight, up to ~3.6 m
    out = []
    while len(out) < n:
        P = rng.uniform(lo, hi, (4 * n, 3))
        ok = clearance(world, P) >= min_clearance
        for p in P[ok]:
            yaw = rng.uniform(-np.pi, np.pi)
            pitch = np.radians(rng.uniform(-pitch_deg, pitch_deg))
            roll = np.radians(rng.uniform(-roll_deg, roll_deg))
            out.append(make_T(rot_zyx(yaw, pitch, roll), p))
            if len(out) == n:
                break
    return out


def revisit(T_world_body, rng, dpos, dyaw_deg=10.0):
    d = rng.normal(size=3)
    d[2] *= 0.3
    d *= dpos * rng.uniform(0.3, 1.0) / max(np.linalg.norm(d), 1e-9)
    R = rot_zyx(np.radians(rng.uniform(-dyaw_deg, dyaw_deg)), 0.0, 0.0) @ T_world_body[:3, :3]
    return make_T(R, T_world_body[:3, 3] + d)


def render_views(name, poses):
    from geoexplore.sim import load_world, make_renderer

    world = load_world(name)
    renderer = make_renderer(world)
    try:
        return [renderer.render(T @ T_BODY_CAM).grey for T in poses]
    finally:
        renderer.close()


def real_images():
    import cv2

    files = sorted(glob.glob(str(SHARED / "tum_fr3_office_subset" / "rgb" / "*.png")))
    files += sorted(glob.glob(str(SHARED / "euroc_v101_static" / "mav0" / "cam0" / "data" / "*.png")))[::10]
    return [cv2.imread(f, cv2.IMREAD_GRAYSCALE) for f in files]


def extract(images):
    from geoexplore.slam.orb import OrbExtractor

    ex = OrbExtractor()
    return [ex(im).descriptors for im in images if im is not None]


def training_descriptors(n_per_world, seed):
    from geoexplore.sim import load_world

    rng = np.random.default_rng(seed)
    desc = []
    for name in WORLDS:
        poses = sample_free_poses(load_world(name), n_per_world, rng)
        desc += extract(render_views(name, poses))
    real = real_images()
    desc += extract(real)
    return desc, len(real)


def evaluate(voc: Vocabulary, n_places: int, seed: int, taus=(0.10, 0.12, 0.14, 0.16, 0.18, 0.20, 0.25)):
    from geoexplore.sim import load_world

    rng = np.random.default_rng(seed)
    refs, qs, place = [], [], []
    for name in WORLDS:
        world = load_world(name)
        poses = sample_free_poses(world, n_places, rng)
        dpos = 1.0 if name == "testworld" else 0.3
        again = [revisit(T, rng, dpos) for T in poses]
        refs += [voc.transform(d)[0] for d in extract(render_views(name, poses))]
        qs += [voc.transform(d)[0] for d in extract(render_views(name, again))]
        place += [f"{name}:{i}" for i in range(n_places)]
    S = np.array([[q.score(r) for r in refs] for q in qs])
    best = S.argmax(axis=1)
    best_s = S.max(axis=1)
    correct = best == np.arange(len(qs))
    rows = []
    for tau in taus:
        det = best_s >= tau
        tp = int((det & correct).sum())
        prec = tp / det.sum() if det.any() else float("nan")
        rows.append((tau, prec, tp / len(qs)))
    pos = S[np.arange(len(qs)), np.arange(len(qs))]
    neg = S[~np.eye(len(qs), dtype=bool)]
    return {"top1": float(correct.mean()), "rows": rows, "pos_median": float(np.median(pos)),
            "neg_median": float(np.median(neg)), "neg_p99": float(np.quantile(neg, 0.99)), "n": len(qs)}




def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=DEFAULT_VOCABULARY)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--levels", type=int, default=4)
    ap.add_argument("--per-world", type=int, default=80, help="rendered training views per world")
    ap.add_argument("--eval-places", type=int, default=40, help="held-out places per world")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--eval-only", action="store_true")
    args = ap.parse_args(argv)

    if args.eval_only:
        voc = Vocabulary.load(args.out)
    else:
        t0 = time.perf_counter()
        desc, n_real = training_descriptors(args.per_world, args.seed)
        t1 = time.perf_counter()
        voc = Vocabulary.train(desc, args.k, args.levels, rng=args.seed)
        t2 = time.perf_counter()
        voc.save(args.out)
        digest = hashlib.sha256(args.out.read_bytes()).hexdigest()[:16]
        print(f"trained k={args.k} L={args.levels}: {voc.n_words} words from {sum(len(d) for d in desc)} "
              f"descriptors of {len(desc)} images ({n_real} real); rendering+ORB {t1 - t0:.1f} s, "
              f"training {t2 - t1:.1f} s; {args.out} ({args.out.stat().st_size / 1e6:.2f} MB, sha256 {digest})")
    ev = evaluate(voc, args.eval_places, args.seed + 1000)
    print(f"\nPlace recognition on {ev['n']} held-out revisits (rendered; {', '.join(WORLDS)}); "
          f"top-1 retrieval {ev['top1']:.3f}; score median same place {ev['pos_median']:.3f}, "
          f"other places {ev['neg_median']:.3f} (99th pct {ev['neg_p99']:.3f})\n")
    print("| min score | precision | recall |")
    print("|---:|---:|---:|")
    for tau, p, r in ev["rows"]:
        print(f"| {tau:.2f} | {p:.3f} | {r:.3f} |")
    print(f"\nmachine: {cpu_model()}, {os.cpu_count()} cores ({platform.machine()})")


if __name__ == "__main__":
    main()
