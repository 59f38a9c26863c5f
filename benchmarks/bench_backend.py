"""Benchmark the GTSAM back end: pose-only optimisation, local BA, Sim(3) pose graph, global BA, Sim3 RANSAC.

Each row times one way of building the same problem in GTSAM, so the choices in
geoexplore/slam/backend.py are measured, not guessed:

* pose-only: the numba LM kernel (geoexplore's default, ``solver="numba"``) vs GTSAM's LM on
  one vectorised CustomFactor (``solver="gtsam"``, the reference) side by side in CPU time,
  and vs one GenericProjectionFactorCal3_S2 per point with the points pinned by
  NonlinearEqualityPoint3 or by tight priors;
* local BA: Levenberg–Marquardt with landmarks-first (Schur) ordering, with the fixed keyframes as
  constant cameras (TriangulationFactor, geoexplore since session 7) vs as pose variables pinned by
  gauge priors (before), vs COLAMD ordering, vs NonlinearEqualityPose3 gauge, vs iSAM2 (one
  batch update plus relinearising updates);
* pose graph and global BA at the sizes of a small loop.

    python benchmarks/bench_backend.py [--repeat N] [--pose-only]

Prints a Markdown table (median ms of N runs; the numba/gtsam pose-only rows in CPU ms,
``time.process_time``) and the machine. The machine is shared with other jobs while this
runs, so the wall-clock figures are pessimistic.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _machine import cpu_model, machine_line
from scipy.spatial.transform import Rotation  # noqa: E402

from geoexplore.geometry import Sim3, invert, make_T  # noqa: E402
from geoexplore.slam import backend  # noqa: E402
from geoexplore.slam.sim3_solver import estimate_sim3  # noqa: E402

K = np.array([[400.0, 0.0, 320.0], [0.0, 400.0, 180.0], [0.0, 0.0, 1.0]])




def timeit(fn, repeat):
    ts = []
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        ts.append(1e3 * (time.perf_counter() - t))
    return float(np.median(ts)), out


def cpu_timeit(fn, repeat):
    """Median CPU ms of ``repeat`` calls (process_time: less sensitive to other jobs than wall time)."""
    ts = []
    out = None
    for _ in range(repeat):
        t = time.process_time()
        out = fn()
        ts.append(1e3 * (time.process_time() - t))
    return float(np.median(ts)), out


def project(T, P):
    pc = P @ T[:3, :3].T + T[:3, 3]
    return np.column_stack([K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2], K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]])


# ---------------------------------------------------------------------------------------------------
def pose_problem(n, rng):
    P = rng.uniform([-3, -2, 4], [3, 2, 8], (n, 3))
    T = make_T(Rotation.from_rotvec([0.1, -0.05, 0.02]).as_matrix(), [0.2, 0.1, -0.1])
    lv = rng.integers(0, 8, n)
    uv = project(T, P) + rng.normal(size=(n, 2)) * 1.2 ** lv[:, None]
    out = rng.random(n) < 0.15
    uv[out] += rng.uniform(-40, 40, (out.sum(), 2))
    T0 = make_T(Rotation.from_rotvec([0.12, -0.04, 0.0]).as_matrix(), [0.25, 0.05, -0.15])
    return T, T0, P, uv, lv


def pose_with_projection_factors(T0, P, uv, lv, pin, rounds=4):
    """ORB-SLAM's 4 rounds with one GenericProjectionFactor per point (landmarks pinned)."""
    import gtsam
    from gtsam.symbol_shorthand import L, X

    cal = gtsam.Cal3_S2(K[0, 0], K[1, 1], 0.0, K[0, 2], K[1, 2])
    huber = gtsam.noiseModel.mEstimator.Huber.Create(backend.HUBER_2DOF)
    inl = np.ones(len(P), bool)
    T_wc = invert(T0)
    for r in range(rounds):
        g = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        v.insert(X(0), gtsam.Pose3(invert(T0)))
        for j in np.flatnonzero(inl):
            base = gtsam.noiseModel.Isotropic.Sigma(2, 1.2 ** lv[j])
            model = gtsam.noiseModel.Robust.Create(huber, base) if r < 2 else base
            g.add(gtsam.GenericProjectionFactorCal3_S2(uv[j], model, X(0), L(int(j)), cal))
            if pin == "equality":
                g.add(gtsam.NonlinearEqualityPoint3(L(int(j)), P[j]))
            else:
                g.add(gtsam.PriorFactorPoint3(L(int(j)), P[j], gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
            v.insert(L(int(j)), P[j])
        p = gtsam.LevenbergMarquardtParams()
        p.setMaxIterations(10)
        T_wc = gtsam.LevenbergMarquardtOptimizer(g, v, p).optimize().atPose3(X(0)).matrix()
        e = (project(invert(T_wc), P) - uv) / (1.2 ** lv[:, None])
        inl = (e**2).sum(1) <= backend.CHI2_2DOF
    return invert(T_wc)


# ---------------------------------------------------------------------------------------------------
def ba_problem(nk, n, rng):
    # the cameras move 0.3 m per keyframe along x and turn slowly: spread the points along with them
    P = rng.uniform([-4, -3, 4], [4 + 0.3 * max(nk - 10, 0), 3, 10], (n, 3))
    poses = {i: invert(make_T(Rotation.from_rotvec([0, 0.03 * i, 0]).as_matrix(), [0.3 * i, 0.02 * i, 0]))
             for i in range(nk)}
    obs = []
    for i, T in poses.items():
        uv = project(T, P)
        for j in np.flatnonzero((uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 360)):
            lv = int(rng.integers(0, 4))
            u = uv[j] + rng.normal(size=2) * 1.2**lv
            if rng.random() < 0.03:
                u += rng.uniform(-30, 30, 2)
            obs.append((i, int(j), float(u[0]), float(u[1]), lv))
    # as in a SLAM map, every point is seen by at least two keyframes (one view leaves the depth free)
    cnt = np.bincount([o[1] for o in obs], minlength=n)
    obs = [o for o in obs if cnt[o[1]] >= 2]
    pert = {i: T if i < 2 else make_T(Rotation.from_rotvec(rng.normal(size=3) * 0.01).as_matrix(),
                                        rng.normal(size=3) * 0.05) @ T for i, T in poses.items()}
    pts = {j: P[j] + rng.normal(size=3) * 0.05 for j in range(n) if cnt[j] >= 2}
    return pert, pts, obs


def ba_variant(pert, pts, obs, variant, iters=10):
    """One robust LM/iSAM2 run of the same local BA in several GTSAM set-ups (no outlier pass)."""
    import gtsam
    from gtsam.symbol_shorthand import L, X

    cal = gtsam.Cal3_S2(K[0, 0], K[1, 1], 0.0, K[0, 2], K[1, 2])
    huber = gtsam.noiseModel.mEstimator.Huber.Create(backend.HUBER_2DOF)
    models = {lv: gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Isotropic.Sigma(2, 1.2**lv))
              for lv in range(8)}
    fixed = (0, 1)
    # "constants": the fixed keyframes as constant cameras, with no pose variable and no gauge prior
    cams = ({i: gtsam.PinholeCameraCal3_S2(gtsam.Pose3(invert(pert[i])), cal) for i in fixed}
            if variant == "constants" else {})
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    for i, T in pert.items():
        if i not in cams:
            v.insert(X(i), gtsam.Pose3(invert(T)))
    for j, p in pts.items():
        v.insert(L(j), p)
    for i, j, u, vv, lv in obs:
        if i in cams:
            g.add(gtsam.TriangulationFactorCal3_S2(cams[i], np.array([u, vv]), models[lv], L(j)))
        else:
            g.add(gtsam.GenericProjectionFactorCal3_S2(np.array([u, vv]), models[lv], X(i), L(j), cal))
    for i in fixed if not cams else ():
        if variant == "equality":
            g.add(gtsam.NonlinearEqualityPose3(X(i), v.atPose3(X(i))))
        else:
            g.add(gtsam.PriorFactorPose3(X(i), v.atPose3(X(i)), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    if variant.startswith("isam2"):
        params = gtsam.ISAM2Params()
        if variant == "isam2-relinearise-every-update":
            params.relinearizeSkip = 1  # the defaults (skip 10, threshold 0.1) never relinearise in 10 updates
            params.setRelinearizeThreshold(0.0)
        isam = gtsam.ISAM2(params)
        isam.update(g, v)
        for _ in range(iters - 1):
            isam.update()  # relinearise and re-solve (the pending batch was cleared by the first update)
        r = isam.calculateEstimate()
        return g.error(r)
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(iters)
    if variant in ("schur", "equality", "constants"):
        o = gtsam.Ordering()
        for j in pts:
            o.push_back(L(j))
        for i in pert:
            if i not in cams:
                o.push_back(X(i))
        p.setOrdering(o)
    r = gtsam.LevenbergMarquardtOptimizer(g, v, p).optimize()
    return g.error(r)  # the constants variant has no gauge priors, whose error is ~0 at the optimum


def report(rows, pose_rows):
    """Print the Markdown tables and the machine."""
    print("| operation | size | median ms | result |")
    print("|---|---|---:|---|")
    for name, size, ms, res in rows:
        print(f"| {name} | {size} | {ms:.1f} | {res} |")
    print("\n| pose-only | gtsam CPU ms | numba CPU ms | gtsam / numba |")
    print("|---|---:|---:|---:|")
    for n, g, nb in pose_rows:
        print(f"| {n} points, 4 rounds | {g:.2f} | {nb:.3f} | {g / nb:.1f}x |")
    print(f"\nmachine: {cpu_model()}, {os.cpu_count()} cores ({platform.machine()}), "
          f"load average {os.getloadavg()[0]:.1f} (shared with other jobs: figures are pessimistic)")
    print(f"machine: {machine_line()}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--pose-only", action="store_true", help="only the pose-only rows (fast)")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    rows = []

    # pose-only optimisation: the numba kernel and the GTSAM reference side by side
    from geoexplore.slam.pose_kernels import warmup

    warmup()  # compile (or load from the cache) before timing
    pose_rows = []
    for n in (100, 300, 1000):
        T, T0, P, uv, lv = pose_problem(n, rng)
        res = {}
        ms = {}
        for solver in ("gtsam", "numba"):
            fn = functools.partial(backend.optimize_pose, T0, P, uv, lv, K, solver=solver)
            fn()
            # process_time ticks in ~1 ms steps on some kernels: time batches of 10 calls
            ms[solver], res[solver] = cpu_timeit(lambda fn=fn: [fn() for _ in range(10)][-1],
                                                 max(args.repeat, 5))
            ms[solver] /= 10
        err = np.linalg.norm(res["numba"].T_cam_world[:3, 3] - T[:3, 3])
        same = np.abs(res["numba"].T_cam_world - res["gtsam"].T_cam_world).max()
        masks = int((res["numba"].inlier_mask != res["gtsam"].inlier_mask).sum())
        rows.append(("optimize_pose, solver=gtsam (LM on one vectorised CustomFactor), CPU ms", f"{n} points",
                     ms["gtsam"], f"{1e3 * np.linalg.norm(res['gtsam'].T_cam_world[:3, 3] - T[:3, 3]):.1f} mm"))
        rows.append(("optimize_pose, solver=numba (geoexplore default), CPU ms", f"{n} points", ms["numba"],
                     f"{1e3 * err:.1f} mm; max |dT| vs gtsam {same:.1e}, {masks} mask differences"))
        pose_rows.append((n, ms["gtsam"], ms["numba"]))
        if n <= 300 and not args.pose_only:
            for pin in ("equality", "prior"):
                ms2, T2 = timeit(functools.partial(pose_with_projection_factors, T0, P, uv, lv, pin), 1)
                rows.append((f"pose-only, ProjectionFactor per point + {pin} on points", f"{n} points", ms2,
                             f"{1e3 * np.linalg.norm(T2[:3, 3] - T[:3, 3]):.1f} mm"))
    if args.pose_only:
        report(rows, pose_rows)
        return

    # local BA
    for nk, n in ((10, 1500),):
        pert, pts, obs = ba_problem(nk, n, rng)
        ms, res = timeit(functools.partial(backend.local_bundle_adjust, pert, {0, 1}, pts, obs, K),
                         max(1, args.repeat // 2))
        rows.append(("local_bundle_adjust (geoexplore: LM, Schur order, fixed keyframes as constants, 5+10 it.)",
                     f"{nk} kf, {n} pts, {len(obs)} obs", ms,
                     f"rms {res.initial_rms_px:.2f} -> {res.final_rms_px:.2f} px"))
        for variant in ("schur", "constants", "colamd", "equality", "isam2-defaults",
                        "isam2-relinearise-every-update"):
            ms2, e = timeit(functools.partial(ba_variant, pert, pts, obs, variant), 1)
            rows.append((f"robust BA 10 it., {variant}", f"{nk} kf, {n} pts", ms2, f"error {e:.0f}"))

    # pose graph on a drifted loop of 100 keyframes
    nk = 100
    truth = []
    for k in range(nk):
        a = 2 * np.pi * k / nk
        truth.append(invert(make_T(Rotation.from_euler("z", a).as_matrix(), [10 * np.cos(a), 10 * np.sin(a), 0])))
    est = [truth[0]]
    for k in range(1, nk):
        rel = truth[k] @ invert(truth[k - 1])
        rel[:3, 3] *= 0.995**k
        est.append(make_T(Rotation.from_rotvec([0, 0.003, 0]).as_matrix(), np.zeros(3)) @ rel @ est[-1])
    c = 0.995 ** (nk - 1)
    corrected = {nk - 1: Sim3(c, truth[-1][:3, :3], c * truth[-1][:3, 3])}
    edges = [(k - 1, k) for k in range(1, nk)] + [(k - 2, k) for k in range(2, nk)]
    ms, pg = timeit(lambda: backend.pose_graph_sim3(dict(enumerate(est)), edges, [(nk - 1, 0)], corrected, {0}),
                    args.repeat)
    rows.append(("pose_graph_sim3 (BetweenFactorSimilarity3, LM 20 it.)", f"{nk} kf, {len(edges) + 1} edges", ms,
                 f"error {pg.initial_error:.1f} -> {pg.final_error:.3f}"))

    # global BA
    pert, pts, obs = ba_problem(30, 3000, rng)
    ms, res = timeit(lambda: backend.global_bundle_adjust(pert, pts, obs, K), 1)
    rows.append(("global_bundle_adjust (LM 10 it., Huber)", f"30 kf, 3000 pts, {len(obs)} obs", ms,
                 f"rms {res.initial_rms_px:.2f} -> {res.final_rms_px:.2f} px"))

    # Sim3 RANSAC
    S12 = Sim3(0.7, Rotation.from_rotvec([0.05, 0.4, -0.1]).as_matrix(), np.array([0.3, -0.1, 0.5]))
    P1 = rng.uniform([-2, -1.5, 3], [2, 1.5, 7], (200, 3))
    P2 = S12.inverse().apply(P1)
    uv1, uv2 = project(np.eye(4), P1), project(np.eye(4), P2)
    bad = rng.random(200) < 0.4
    P2[bad] = P2[rng.permutation(np.flatnonzero(bad))]
    lv = np.zeros(200, int)
    ms, r = timeit(lambda: estimate_sim3(P1, P2, uv1, uv2, lv, lv, K, rng=0), args.repeat)
    rows.append(("estimate_sim3 (RANSAC + Umeyama)", "200 matches, 40 % wrong", ms,
                 f"{r.n_inliers} inliers, {r.iterations} hypotheses, scale {r.S12.s:.4f}"))

    report(rows, pose_rows)


if __name__ == "__main__":
    main()
