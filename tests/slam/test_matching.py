"""Matching: Hamming helpers, projection search, initialisation search, epipolar triangulation search."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from geoexplore.slam.matching import (
    hamming_matrix,
    hamming_pairs,
    rotation_consistent,
    search_by_projection,
    search_for_initialization,
    search_for_triangulation,
)
from geoexplore.slam.synthetic import make_scene, observe


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_hamming_matches_unpackbits(seed):
    rng = np.random.default_rng(seed)
    a = rng.integers(0, 256, (7, 32), dtype=np.uint8)
    b = rng.integers(0, 256, (7, 32), dtype=np.uint8)
    ref = np.unpackbits(a ^ b, axis=1).sum(1)
    assert np.array_equal(hamming_pairs(a, b), ref)
    assert np.array_equal(np.diag(hamming_matrix(a, b)), ref)


def test_rotation_consistency_keeps_dominant_bins():
    a1 = np.zeros(100)
    a2 = np.r_[np.full(90, 10.0), np.linspace(100, 300, 10)]
    keep = rotation_consistent(a1, a2)
    assert keep[:90].all() and keep[90:].sum() <= 3


def _truth(i1, i2, idx1, idx2):
    return (idx1[i1] == idx2[i2]) & (idx1[i1] >= 0)


def test_search_by_projection_recovers_correspondences():
    scene = make_scene(800, 3, "sideways", step=0.1, seed=1)
    f1, idx1 = observe(scene, 1, seed=2, outlier_fraction=0.1)
    # project the true points with the true pose: every visible point should find its keypoint
    T = scene.T_cam_world(1)
    pc = scene.points_world @ T[:3, :3].T + T[:3, 3]
    uv = pc[:, :2] / pc[:, 2:3] * [scene.camera.fx, scene.camera.fy] + [scene.camera.cx, scene.camera.cy]
    vis = np.flatnonzero(np.isin(np.arange(len(uv)), idx1[idx1 >= 0]))
    lv = np.zeros(len(vis), int)
    q, c = search_by_projection(uv[vis], scene.descriptors[vis], lv, f1.uv_un, f1.descriptors, f1.levels, 5.0,
                                level_window=(-8, 8))
    assert len(q) > 0.95 * len(vis)
    assert np.mean(idx1[c] == vis[q]) > 0.99
    assert len(np.unique(c)) == len(c)


def test_search_for_initialization_small_motion():
    scene = make_scene(1500, 2, "sideways", step=0.1, seed=3)
    f0, i0 = observe(scene, 0, seed=4)
    f1, i1 = observe(scene, 1, seed=5)
    a, b = search_for_initialization(f0, f1, window=100)
    assert len(a) > 300
    assert np.mean(_truth(a, b, i0, i1)) > 0.98


def test_search_for_triangulation_respects_epipolar_line():
    scene = make_scene(1500, 2, "sideways", step=0.2, seed=6)
    f0, i0 = observe(scene, 0, seed=7)
    f1, i1 = observe(scene, 1, seed=8)
    K = scene.camera.K
    T21 = scene.T_cam_world(1) @ scene.poses[0]
    R, t = T21[:3, :3], T21[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F21 = np.linalg.inv(K).T @ tx @ R @ np.linalg.inv(K)
    free0 = np.ones(len(f0), bool)
    free1 = np.ones(len(f1), bool)
    a, b = search_for_triangulation(f0, f1, free0, free1, F21)
    assert len(a) > 300
    assert np.mean(_truth(a, b, i0, i1)) > 0.99
    # keypoints already taken are never returned
    free0[a[:50]] = False
    a2, _ = search_for_triangulation(f0, f1, free0, free1, F21)
    assert not np.isin(a[:50], a2).any()


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(0, 400), st.booleans())
def test_order_by_equals_lexsort(seed, n, integer):
    """The packed-key sort of (query, Hamming distance) is lexsort's order, ties included."""
    from geoexplore.slam.matching import _order_by

    rng = np.random.default_rng(seed)
    q = rng.integers(0, 50, n)
    d = rng.integers(0, 257, n).astype(np.float64)
    if not integer:
        d = d + rng.random(n) * 0.5  # not Hamming distances: falls back to lexsort
    assert np.array_equal(_order_by(q, d), np.lexsort((d, q)))
