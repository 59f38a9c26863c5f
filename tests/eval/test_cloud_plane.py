"""The local-plane cloud distance: the surface a sparse ground-truth cloud samples, not its samples."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from geoexplore.errors import EvaluationError
from geoexplore.eval.cloud import build_gt_index, cloud_accuracy, gt_spacing, plane_distances
from geoexplore.eval.config import EvalConfig
from geoexplore.geometry import Sim3


def wall(n, seed, size=10.0):
    """(n, 3) uniform samples of the square z = 0, |x|, |y| < size / 2."""
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-size / 2, size / 2, (n, 2)), np.zeros(n)])


def test_a_perfect_map_scores_the_sampling_with_nn_and_zero_with_the_plane():
    gt = wall(40_000, 0)  # ~5 cm between samples, like a 200k-point cloud of the maze
    est = wall(3000, 1, size=9.0)  # exactly on the surface, between the samples
    nn = cloud_accuracy(est, gt)
    plane = cloud_accuracy(est, gt, model="plane")
    assert nn.model == "nn" and plane.model == "plane"
    assert 0.02 < nn.gt_spacing < 0.04 and nn.gt_spacing == plane.gt_spacing
    assert nn.stats.median > 0.6 * nn.gt_spacing  # the nearest-point floor the spacing predicts
    assert plane.stats.max < 1e-9


def test_a_known_offset_is_measured_exactly_on_a_plane_and_overestimated_by_nn():
    gt = wall(40_000, 0)
    est = wall(2000, 2, size=9.0) + [0.0, 0.0, 0.02]  # 2 cm in front of the wall
    plane = cloud_accuracy(est, gt, model="plane").distances
    nn = cloud_accuracy(est, gt).distances
    np.testing.assert_allclose(plane, 0.02, atol=1e-9)
    assert np.median(nn) > 0.03


def test_a_sparse_sphere_agrees_with_the_analytic_distance():
    rng = np.random.default_rng(3)
    d = rng.normal(size=(20_000, 3))
    gt = 2.0 * d / np.linalg.norm(d, axis=1, keepdims=True)  # radius 2 m, ~5 cm spacing
    q = rng.normal(size=(2000, 3))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    offset = rng.uniform(-0.05, 0.05, 2000)
    est = (2.0 + offset)[:, None] * q
    plane = plane_distances(cKDTree(gt), est)
    nn, _ = cKDTree(gt).query(est)
    # the local planes are chords of the sphere: a few millimetres off, far closer than the samples
    assert np.median(np.abs(plane - np.abs(offset))) < 0.003
    assert np.median(np.abs(nn - np.abs(offset))) > 0.01


def test_scatter_that_is_no_surface_falls_back_to_the_nearest_point():
    rng = np.random.default_rng(4)
    gt = rng.uniform(-1, 1, (5000, 3))
    est = rng.uniform(-0.9, 0.9, (500, 3))
    tree = cKDTree(gt)
    nn, _ = tree.query(est)
    np.testing.assert_array_equal(plane_distances(tree, est, max_variation=0.0), nn)
    assert np.mean(plane_distances(tree, est) == nn) > 0.5  # most neighbourhoods are not planar


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), k=st.integers(1, 12))
def test_never_more_than_the_nearest_point_and_invariant_to_a_rigid_motion(seed, k):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 400))
    gt = rng.normal(size=(n, 3)) * rng.uniform(0.01, 3.0, 3)  # from isotropic to nearly flat
    est = rng.normal(size=(50, 3)) * 2.0
    tree = cKDTree(gt)
    d = plane_distances(tree, est, k=k)
    nn, _ = tree.query(est)
    assert np.all(d >= 0) and np.all(d <= nn + 1e-12)
    R = Rotation.random(random_state=seed).as_matrix()
    t = rng.uniform(-100, 100, 3)
    moved = plane_distances(cKDTree(gt @ R.T + t), est @ R.T + t, k=k)
    np.testing.assert_allclose(moved, d, atol=1e-8)


def test_the_plane_model_uses_the_trajectory_alignment():
    gt = wall(40_000, 0)
    S = Sim3(0.4, Rotation.random(random_state=5).as_matrix(), [1.0, -2.0, 0.5])  # world -> SLAM
    est = S.apply(wall(1000, 6, size=9.0))
    assert cloud_accuracy(est, gt, S.inverse(), model="plane").stats.max < 1e-9
    assert cloud_accuracy(est, gt, Sim3(S.inverse().s * 1.1, S.inverse().R, S.inverse().t),
                          model="plane").stats.median > 0.05


def test_gt_spacing_of_a_regular_grid():
    g = np.stack(np.meshgrid(np.arange(100) * 0.05, np.arange(100) * 0.05), -1).reshape(-1, 2)
    assert gt_spacing(build_gt_index(np.column_stack([g, np.zeros(len(g))]))) == pytest.approx(0.05)


def test_bad_model_is_a_clear_error():
    with pytest.raises(EvaluationError, match="cloud model must be one of nn, plane, got 'mesh'"):
        cloud_accuracy(wall(10, 0), wall(10, 1), model="mesh")
    with pytest.raises(EvaluationError, match="--cloud-model must be one of nn, plane"):
        EvalConfig(cloud_model="PLANE")
