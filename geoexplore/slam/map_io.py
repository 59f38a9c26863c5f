"""Save and load a SLAM map (:class:`geoexplore.slam.map.Map`) as one ``.npz`` file.

The format is documented in docs/slam_backend.md ("Map file format"); in short, a
NumPy ``.npz`` (zip of ``.npy`` arrays, no pickles) with

===================  ==================  ==================================================
array                shape / dtype       meaning
===================  ==================  ==================================================
format               str                 ``"geoexplore-map"``
version              int                 1
meta_json            str                 JSON: map settings, next ids, K, user metadata
kf_id                (nk,) int64         keyframe ids
kf_timestamp         (nk,) float64       seconds
kf_T_cam_world       (nk, 4, 4) float64  world -> camera, SLAM units
kf_offset            (nk + 1,) int64     keyframe i owns feature rows offset[i]:offset[i+1]
feat_uv, feat_uv_un  (N, 2) float64      keypoints as detected / undistorted, pixels
feat_level           (N,) int32          pyramid level
feat_angle           (N,) float64        degrees
feat_response        (N,) float64
feat_descriptor      (N, 32) uint8       ORB
feat_point_id        (N,) int64          map point of the keypoint, -1 none
kf_edges             (E, 3) int64        covisibility edges (kf a, kf b, shared points), a < b
pt_id                (np,) int64
pt_xyz               (np, 3) float64     world position, SLAM units
pt_descriptor        (np, 32) uint8
pt_normal            (np, 3) float64
pt_min_distance,     (np,) float64       scale-invariance range
pt_max_distance
pt_visible, pt_found (np,) int64
pt_first_kf,         (np,) int64
pt_ref_kf
===================  ==================  ==================================================

Observations are not stored twice: point ``p`` is observed by keyframe ``k`` at
keypoint ``i`` exactly when ``feat_point_id`` of that row is ``p``.
"""

from __future__ import annotations

import io
import json
import logging
from pathlib import Path

import numpy as np

from geoexplore.errors import InputFormatError

log = logging.getLogger(__name__)

FORMAT = "geoexplore-map"
VERSION = 1


def map_to_bytes(map_, K=None, metadata: dict | None = None) -> bytes:
    """Serialise a map (see the module docstring) to ``.npz`` bytes."""
    kids = sorted(map_.keyframes)
    kfs = [map_.keyframes[k] for k in kids]
    counts = [len(kf.features) for kf in kfs]
    offset = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    def cat(get, shape, dtype):
        parts = [np.asarray(get(kf), dtype).reshape((-1,) + shape) for kf in kfs]
        return np.concatenate(parts) if parts else np.zeros((0,) + shape, dtype)

    edges = sorted({(min(k.id, o), max(k.id, o), w) for k in kfs for o, w in k.connections.items()
                    if o in map_.keyframes})
    pids = sorted(map_.points)
    pts = [map_.points[p] for p in pids]

    def col(attr, shape, dtype):
        return np.array([getattr(p, attr) for p in pts], dtype).reshape((-1,) + shape)

    meta = {
        "scale_factor": float(map_.scale_factor),
        "n_levels": int(map_.n_levels),
        "covisibility_min_shared": int(map_.min_shared),
        "next_kf_id": int(getattr(map_, "_next_kf", (max(kids) + 1) if kids else 0)),
        "next_point_id": int(getattr(map_, "_next_pt", (max(pids) + 1) if pids else 0)),
        "feature_scale_factor": float(kfs[0].features.scale_factor) if kfs else float(map_.scale_factor),
        "K": None if K is None else np.asarray(K, float).tolist(),
        "units": "SLAM units (monocular: arbitrary scale); poses T_cam_world map world -> camera",
        "user": metadata or {},
    }
    arrays = {
        "format": np.array(FORMAT), "version": np.array(VERSION), "meta_json": np.array(json.dumps(meta)),
        "kf_id": np.array(kids, np.int64), "kf_timestamp": np.array([kf.timestamp for kf in kfs], np.float64),
        "kf_T_cam_world": np.array([kf.T_cam_world for kf in kfs], np.float64).reshape(-1, 4, 4),
        "kf_offset": offset,
        "feat_uv": cat(lambda k: k.features.uv, (2,), np.float64),
        "feat_uv_un": cat(lambda k: k.features.uv_un, (2,), np.float64),
        "feat_level": cat(lambda k: k.features.levels, (), np.int32),
        "feat_angle": cat(lambda k: k.features.angles, (), np.float64),
        "feat_response": cat(lambda k: k.features.responses, (), np.float64),
        "feat_descriptor": cat(lambda k: k.features.descriptors, (32,), np.uint8),
        "feat_point_id": cat(lambda k: k.point_ids, (), np.int64),
        "kf_edges": np.array(edges, np.int64).reshape(-1, 3),
        "pt_id": np.array(pids, np.int64),
        "pt_xyz": col("xyz", (3,), np.float64),
        "pt_descriptor": col("descriptor", (32,), np.uint8),
        "pt_normal": col("normal", (3,), np.float64),
        "pt_min_distance": col("min_distance", (), np.float64),
        "pt_max_distance": col("max_distance", (), np.float64),
        "pt_visible": col("visible", (), np.int64),
        "pt_found": col("found", (), np.int64),
        "pt_first_kf": col("first_kf", (), np.int64),
        "pt_ref_kf": col("ref_kf", (), np.int64),
    }
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def save_map(path, map_, K=None, metadata: dict | None = None) -> Path:
    """Write ``map_`` atomically to ``path`` (``.npz``); ``K`` and ``metadata`` are stored in ``meta_json``."""
    from geoexplore.io.atomic import atomic_write_bytes

    return atomic_write_bytes(Path(path), map_to_bytes(map_, K, metadata))


_REQUIRED = ("kf_id", "kf_timestamp", "kf_T_cam_world", "kf_offset", "feat_uv", "feat_uv_un", "feat_level",
             "feat_angle", "feat_response", "feat_descriptor", "feat_point_id", "kf_edges", "pt_id", "pt_xyz",
             "pt_descriptor", "pt_normal", "pt_min_distance", "pt_max_distance", "pt_visible", "pt_found",
             "pt_first_kf", "pt_ref_kf")


def load_map(path):
    """Read a map written by :func:`save_map`.

    Returns
    -------
    map_ : Map
    meta : dict
        The stored settings (``K`` as a (3, 3) array or None, ``user`` metadata, ...).

    Raises
    ------
    InputFormatError
        Not a geoexplore map, another version, or inconsistent arrays (the message names the file).
    """
    from geoexplore.io.npz_files import read_versioned_npz
    from geoexplore.slam.map import Keyframe, Map, MapPoint
    from geoexplore.slam.orb import OrbFeatures

    path = Path(path)
    a = read_versioned_npz(path, FORMAT, VERSION, "map", (*_REQUIRED, "meta_json"))
    meta = json.loads(str(a.pop("meta_json")))
    nk = len(a["kf_id"])
    N = len(a["feat_uv"])
    off = a["kf_offset"]
    if off.shape != (nk + 1,) or off[0] != 0 or off[-1] != N or np.any(np.diff(off) < 0):
        raise InputFormatError(f"{path}: kf_offset does not partition the {N} feature rows of {nk} keyframes")
    if a["kf_T_cam_world"].shape != (nk, 4, 4):
        raise InputFormatError(f"{path}: kf_T_cam_world must be ({nk}, 4, 4), got {a['kf_T_cam_world'].shape}")
    for k in ("feat_uv_un", "feat_level", "feat_angle", "feat_response", "feat_descriptor", "feat_point_id"):
        if len(a[k]) != N:
            raise InputFormatError(f"{path}: {k} has {len(a[k])} rows, expected {N}")
    n_pt = len(a["pt_id"])
    for k in ("pt_xyz", "pt_descriptor", "pt_normal", "pt_min_distance", "pt_max_distance", "pt_visible",
              "pt_found", "pt_first_kf", "pt_ref_kf"):
        if len(a[k]) != n_pt:
            raise InputFormatError(f"{path}: {k} has {len(a[k])} rows, expected {n_pt}")
    m = Map(meta["scale_factor"], meta["n_levels"], meta["covisibility_min_shared"])
    sf = float(meta.get("feature_scale_factor", meta["scale_factor"]))
    for i in range(nk):
        s, e = int(off[i]), int(off[i + 1])
        f = OrbFeatures(a["feat_uv"][s:e].copy(), a["feat_uv_un"][s:e].copy(), a["feat_level"][s:e].copy(),
                        a["feat_angle"][s:e].copy(), a["feat_response"][s:e].copy(),
                        a["feat_descriptor"][s:e].copy(), sf)
        kf = Keyframe(int(a["kf_id"][i]), float(a["kf_timestamp"][i]), a["kf_T_cam_world"][i], f)
        kf.point_ids = a["feat_point_id"][s:e].astype(np.int64).copy()
        m.keyframes[kf.id] = kf
    for j in range(n_pt):
        mp = MapPoint(int(a["pt_id"][j]), a["pt_xyz"][j], a["pt_descriptor"][j], int(a["pt_first_kf"][j]))
        mp.normal = a["pt_normal"][j].copy()
        mp.min_distance = float(a["pt_min_distance"][j])
        mp.max_distance = float(a["pt_max_distance"][j])
        mp.visible = int(a["pt_visible"][j])
        mp.found = int(a["pt_found"][j])
        mp.ref_kf = int(a["pt_ref_kf"][j])
        m.points[mp.id] = mp
    for kid, kf in m.keyframes.items():
        for idx in np.flatnonzero(kf.point_ids >= 0).tolist():
            p = int(kf.point_ids[idx])
            if p not in m.points:
                raise InputFormatError(f"{path}: keyframe {kid} keypoint {idx} refers to unknown point {p}")
            m.points[p].observations[kid] = idx
    for ka, kb, w in a["kf_edges"].tolist():
        if ka in m.keyframes and kb in m.keyframes:
            m.keyframes[ka].connections[kb] = int(w)
            m.keyframes[kb].connections[ka] = int(w)
    # the map hands out fresh ids after the stored ones
    m._next_kf = int(meta.get("next_kf_id", max(m.keyframes, default=-1) + 1))
    m._next_pt = int(meta.get("next_point_id", max(m.points, default=-1) + 1))
    if meta.get("K") is not None:
        meta["K"] = np.asarray(meta["K"], float)
    log.info("loaded map %s: %d keyframes, %d points", path, nk, n_pt)
    return m, meta


def database_for_map(map_, vocabulary=None):
    """A :class:`~geoexplore.slam.bow.KeyframeDatabase` indexing every keyframe of a (loaded) map."""
    from geoexplore.slam.bow import KeyframeDatabase, Vocabulary

    db = KeyframeDatabase(vocabulary if vocabulary is not None else Vocabulary.load())
    for kid in sorted(map_.keyframes):
        db.add_descriptors(kid, map_.keyframes[kid].features.descriptors)
    return db
