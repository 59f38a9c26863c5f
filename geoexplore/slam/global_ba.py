"""The global BA of a loop closure, as a problem of arrays and a correction of the map that grew meanwhile.

ORB-SLAM runs its global BA (GBA) in a thread and lets tracking and local mapping go on
(``LoopClosing::RunGlobalBundleAdjustment``). When the GBA ends, the map has keyframes and
points it never saw, and the ones it saw may have been moved by local BAs since. ORB-SLAM
writes the result back so (this module, :func:`apply_solution`):

* a keyframe of the GBA takes its GBA pose;
* a keyframe made after the GBA started moves rigidly with its spanning-tree parent,
  ``T_child_new = (T_child_now T_parent_now^-1) T_parent_new``;
* a point of the GBA takes its GBA position;
* any other point moves rigidly with its reference keyframe,
  ``X_new = T_ref_new^-1 T_ref_now X_now`` (world coordinates).

The solve (:func:`solve`) is a pure function of the :class:`GlobalBAProblem`'s arrays, so a
worker process and the tracking process give the same bits; *when* the solution is applied is
fixed by frame count in :class:`~geoexplore.slam.loop_closing.LoopCloser`
(``LoopConfig.global_ba_lag_frames``), never by the clock.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from geoexplore.geometry.transforms import invert
from geoexplore.slam import backend
from geoexplore.slam.ba_worker import BASolution

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class GlobalBAProblem:
    """A global BA over a whole map, as arrays (cheap to send to a worker process).

    Attributes
    ----------
    kf_ids : (k,) int64
        Every keyframe, in the map's order.
    poses : (k, 4, 4) float64
        Their ``T_cam_world``.
    fixed_ids : tuple of int
        Keyframes held constant (the gauge; the backend adds the next-oldest for the monocular scale).
    pt_ids : (n,) int64, ascending
    xyz : (n, 3) float64
        World positions, metres in the SLAM frame.
    observations : (m, 5) float64
        Rows ``(kf_id, pt_id, u, v, level)``, undistorted pixels, keyframe by keyframe in ``kf_ids``
        order and by keypoint index within a keyframe.
    K : (3, 3) float64
    iterations : int
        Levenberg-Marquardt iterations (Huber kernel throughout).
    scale_factor : float
        Pyramid scale of the levels (sigma = scale_factor ** level).
    """

    kf_ids: np.ndarray
    poses: np.ndarray
    fixed_ids: tuple
    pt_ids: np.ndarray
    xyz: np.ndarray
    observations: np.ndarray
    K: np.ndarray
    iterations: int
    scale_factor: float


def build_problem(m, K, iterations: int, kf_order=None, fixed_id: int | None = None) -> GlobalBAProblem | None:
    """The global BA problem of map ``m``: every keyframe and every point a keyframe observes; None if none.

    Parameters
    ----------
    kf_order : iterable of int, optional
        The map's keyframe ids in the order their observations enter the problem (default: the
        map's own order, the loop closer's; the atlas merge gives them sorted).
    fixed_id : int, optional
        The gauge keyframe (default: the oldest; the backend adds the next-oldest for the scale).
    """
    order = list(m.keyframes) if kf_order is None else [int(k) for k in kf_order]
    kf_ids = np.array(order, np.int64)
    rows = []
    pts = m.points
    for kid in order:
        kf = m.keyframes[kid]
        idx = np.flatnonzero(kf.point_ids >= 0)
        pids = kf.point_ids[idx]
        live = m.has_points(pids)
        idx, pids = idx[live], pids[live]
        if len(idx) == 0:
            continue
        f = kf.features
        # the float64 values of the (kf, point, u, v, level) tuples the synchronous GBA used to build
        block = np.empty((len(idx), 5))
        block[:, 0] = kid
        block[:, 1] = pids
        block[:, 2:4] = f.uv_un[idx]
        block[:, 4] = f.levels[idx]
        rows.append(block)
    if not rows:
        return None
    obs = np.concatenate(rows)
    pt_ids = np.unique(obs[:, 1].astype(np.int64))
    xyz = np.array([pts[p].xyz for p in pt_ids.tolist()], np.float64).reshape(-1, 3)
    poses = np.array([m.keyframes[k].T_cam_world for k in kf_ids.tolist()], np.float64).reshape(-1, 4, 4)
    scale_factor = float(next(iter(m.keyframes.values())).features.scale_factor)
    fixed = int(kf_ids.min()) if fixed_id is None else int(fixed_id)
    return GlobalBAProblem(kf_ids, poses, (fixed,), pt_ids, xyz, obs, np.asarray(K, np.float64), int(iterations),
                           scale_factor)


def solve(problem: GlobalBAProblem) -> BASolution:
    """Run :func:`backend.global_bundle_adjust` on ``problem`` (in whichever process calls it)."""
    poses = {int(k): T for k, T in zip(problem.kf_ids.tolist(), problem.poses)}
    res = backend.global_bundle_adjust(poses, (problem.pt_ids, problem.xyz), problem.observations, problem.K,
                                       fixed_kf_ids=set(problem.fixed_ids), iterations=problem.iterations,
                                       scale_factor=problem.scale_factor)
    pt_ids = np.fromiter(res.point_xyz, np.int64, len(res.point_xyz))
    return BASolution.from_result(res, pt_ids, [res.point_xyz[p] for p in pt_ids.tolist()])


def keyframe_corrections(gba_poses: dict, now_poses: dict, parent_of: Callable[[int], int | None]) -> dict:
    """World corrections ``W_k = T_k_new^-1 T_k_now`` of every keyframe in ``now_poses`` (rigid, (4, 4)).

    Parameters
    ----------
    gba_poses : dict[int, (4, 4) float64]
        ``T_cam_world`` from the GBA; keyframes missing from ``now_poses`` (culled meanwhile) are ignored.
    now_poses : dict[int, (4, 4) float64]
        ``T_cam_world`` of the keyframes in the map now.
    parent_of : callable(kf_id) -> int or None
        Spanning-tree parent of a keyframe that is not in the GBA.

    Returns
    -------
    dict[int, (4, 4) float64]
        A GBA keyframe's ``W`` takes it to its GBA pose; another keyframe takes its parent's
        (ORB-SLAM's ``T_child_new = T_child_now T_parent_now^-1 T_parent_new`` is exactly
        ``W_child = W_parent``). A keyframe whose parent chain reaches no GBA keyframe (or
        loops) gets no entry: it stays where it is.
    """
    W: dict[int, np.ndarray] = {}
    for k, T in gba_poses.items():
        if k in now_poses:
            W[k] = invert(np.asarray(T, np.float64)) @ now_poses[k]
    unresolved: set[int] = set()  # chains found to reach no GBA keyframe

    def resolve(k):
        chain = []
        while k not in W and k not in unresolved:
            if k in chain:  # a cycle: no anchor
                break
            chain.append(k)
            p = parent_of(k)
            if p is None or p == k or p not in now_poses:
                break
            k = p
        anchor = W.get(k)
        for c in chain:
            if anchor is None:
                unresolved.add(c)
            else:
                W[c] = anchor

    for k in sorted(now_poses):  # parents are older keyframes: ascending ids resolve each chain once
        if k not in W and k not in unresolved:
            resolve(k)
    return W


def repose_corrections(m, W: dict, gba_xyz: dict, new_ids, parent_of: Callable[[int], int | None], K,
                       min_points: int = 15) -> tuple[dict, int]:
    """Refine the corrections of keyframes made after the GBA started against the points it moved.

    Propagation moves a new keyframe with its spanning-tree parent, but at a loop's seam the
    parent can be an old keyframe the GBA barely moved while the keyframe's points moved with
    the newer side (room orbit: keyframe 85, parent 1, 0.09 cm; its points ~1.5 cm). Its pose is
    then re-optimised (:func:`backend.optimize_pose`, from the propagated pose) against the GBA
    positions of the points it observes, as ``LocalMapper._repose`` does after a late local BA;
    without it the next local BA moved that keyframe and dragged the frames recorded against
    it by 6.5 cm. A keyframe with fewer GBA points takes its parent's (refined) correction.

    Parameters
    ----------
    m : Map
    W : dict[int, (4, 4)]
        Corrections from :func:`keyframe_corrections` (not modified).
    gba_xyz : dict[int, (3,) float64]
        GBA positions by point id.
    new_ids : list of int
        Keyframes not in the GBA, ascending (parents before children).
    parent_of : callable(kf_id) -> int or None
    K : (3, 3)
    min_points : int
        GBA points a keyframe must observe to be re-optimised.

    Returns
    -------
    W : dict[int, (4, 4)]
        A copy with the refined corrections.
    n_reposed : int
    """
    W = dict(W)
    new = set(new_ids)
    done: set[int] = set()
    for k in new_ids:
        if k not in W:
            continue
        kf = m.keyframes[k]
        idx = np.flatnonzero(kf.point_ids >= 0)
        idx = idx[np.fromiter((p in gba_xyz for p in kf.point_ids[idx].tolist()), bool, len(idx))]
        if len(idx) >= min_points:
            xyz = np.array([gba_xyz[p] for p in kf.point_ids[idx].tolist()], np.float64)
            T0 = kf.T_cam_world @ invert(W[k])  # the propagated pose is the start
            res = backend.optimize_pose(T0, xyz, kf.features.uv_un[idx], kf.features.levels[idx], K,
                                        scale_factor=m.scale_factor)
            if res.ok:
                W[k] = invert(res.T_cam_world) @ kf.T_cam_world
                done.add(k)
                continue
        p = parent_of(k)
        if p in new and p in W:
            W[k] = W[p]  # a new parent may have been refined (ascending ids: it was done first): stay rigid to it
    return W, len(done)


def apply_solution(m, sol: BASolution, parent_of: Callable[[int], int | None], K=None) -> dict:
    """Write a global BA solution into map ``m``, moving what was made meanwhile with it.

    Keyframes culled and points erased or fused since the problem was built are skipped;
    an outlier observation is erased only if the point still has it. Point normals and
    scale ranges are left to the caller.

    Parameters
    ----------
    m : Map
    sol : BASolution
    parent_of : callable(kf_id) -> int or None
        Spanning-tree parent (:meth:`LoopCloser._parent`), for keyframes not in the solution.
    K : (3, 3), optional
        With it, keyframes not in the solution are re-optimised against the GBA points they
        observe (:func:`repose_corrections`) before their points follow them.

    Returns
    -------
    dict
        ``{"keyframes", "points", "propagated_keyframes", "reposed_keyframes", "propagated_points",
        "outliers"}``: counts.
    """
    kfs, pts = m.keyframes, m.points
    now = {k: kf.T_cam_world for k, kf in kfs.items()}
    gba_poses = dict(zip(sol.kf_ids.tolist(), sol.poses))
    W = keyframe_corrections(gba_poses, now, parent_of)
    in_gba = set(sol.pt_ids.tolist())
    new_ids = [k for k in sorted(kfs) if k not in gba_poses]
    n_repose = 0
    if K is not None and new_ids:
        W, n_repose = repose_corrections(m, W, dict(zip(sol.pt_ids.tolist(), sol.xyz)), new_ids, parent_of, K)
    # points not in the GBA follow their reference keyframe (or, culled, an observer still in the map)
    moved = 0
    by_ref: dict[int, list[int]] = {}
    for p, mp in pts.items():
        if p in in_gba:
            continue
        r = mp.ref_kf if mp.ref_kf in kfs else next((k for k in mp.observations if k in kfs), None)
        if r is not None and r in W:
            by_ref.setdefault(r, []).append(p)
    for r, pids in by_ref.items():
        Wr = W[r]
        X = np.array([pts[p].xyz for p in pids], np.float64) @ Wr[:3, :3].T + Wr[:3, 3]
        for p, x in zip(pids, X):
            pts[p].xyz = x
        moved += len(pids)
    n_kf = n_prop = 0
    for k, kf in kfs.items():
        if k in gba_poses:
            kf.T_cam_world = np.asarray(gba_poses[k], np.float64)
            n_kf += 1
        elif k in W:
            kf.T_cam_world = now[k] @ invert(W[k])
            n_prop += 1
    n_pt = 0
    for p, X in zip(sol.pt_ids.tolist(), sol.xyz):
        mp = pts.get(p)
        if mp is not None:
            mp.xyz = np.asarray(X, np.float64)
            n_pt += 1
    n_out = 0
    for kid, p in sol.outliers.tolist():
        mp, kf = pts.get(p), kfs.get(kid)
        if mp is not None and kf is not None and kid in mp.observations:
            m.erase_observation(mp, kf)
            n_out += 1
    return {"keyframes": n_kf, "points": n_pt, "propagated_keyframes": n_prop, "reposed_keyframes": n_repose,
            "propagated_points": moved, "outliers": n_out}
