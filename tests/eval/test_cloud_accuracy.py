"""Cloud accuracy: the trajectory's Sim(3), every point, equal to a plain cKDTree reference."""

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from geoexplore.errors import EvaluationError
from geoexplore.eval.cloud import build_gt_index, cloud_accuracy
from geoexplore.geometry import Sim3


def scene(seed=0, n_gt=20000, n_est=3000, noise=0.01):
    rng = np.random.default_rng(seed)
    gt = rng.uniform([-5, -5, 0], [5, 5, 3], (n_gt, 3))
    picked = gt[rng.choice(n_gt, n_est, replace=False)] + rng.normal(0, noise, (n_est, 3))
    S = Sim3(0.3, Rotation.random(random_state=seed).as_matrix(), [1.0, 2.0, 3.0])  # world -> SLAM
    return gt, S.apply(picked), S.inverse()


def test_equal_to_plain_ckdtree_reference():
    gt, est, align = scene()
    r = cloud_accuracy(est, gt, align)
    ref, _ = cKDTree(gt).query(align.apply(est))
    np.testing.assert_array_equal(r.distances, ref)
    assert r.n_points == 3000 and not r.sampled
    assert r.stats.median == float(np.median(ref))
    assert r.stats.rmse == pytest.approx(float(np.sqrt(np.mean(ref**2))), rel=1e-15)
    assert r.stats.median < 0.02  # noise 1 cm per axis


def test_uses_the_given_alignment_never_its_own():
    gt, est, align = scene(noise=0.0)
    assert cloud_accuracy(est, gt, align).stats.max < 1e-9
    wrong = Sim3(align.s * 1.1, align.R, align.t)  # a 10 % scale error must show
    assert cloud_accuracy(est, gt, wrong).stats.median > 0.05


def test_sampled_mode_is_seeded():
    gt, est, align = scene()
    tree = build_gt_index(gt)
    a = cloud_accuracy(est, tree=tree, alignment=align, sample=500, seed=4)
    b = cloud_accuracy(est, tree=tree, alignment=align, sample=500, seed=4)
    c = cloud_accuracy(est, tree=tree, alignment=align, sample=500, seed=5)
    assert a.sampled and a.distances.size == 500 and a.n_points == 3000
    np.testing.assert_array_equal(a.distances, b.distances)
    assert not np.array_equal(a.distances, c.distances)
    assert cloud_accuracy(est, tree=tree, alignment=align, sample=10**6).distances.size == 3000


def test_progress_is_reported():
    gt, est, align = scene(n_est=5000, n_gt=5000)
    est = np.tile(est, (30, 1))  # 150k points: three query chunks
    calls = []
    cloud_accuracy(est, gt, align, progress=lambda d, t: calls.append((d, t)))
    assert calls[-1] == (150000, 150000) and len(calls) >= 3


@pytest.mark.parametrize("est,gt,match", [
    (np.zeros((0, 3)), np.ones((5, 3)), "has no points"),
    (np.ones((5, 3)), np.zeros((0, 3)), "has no points"),
    (np.ones((5, 2)), np.ones((5, 3)), r"must be \(n, 3\)"),
    (np.array([[0, 0, np.nan]]), np.ones((5, 3)), "non-finite"),
])
def test_bad_clouds(est, gt, match):
    with pytest.raises(EvaluationError, match=match):
        cloud_accuracy(est, gt)


def test_bad_sample():
    with pytest.raises(EvaluationError, match="sample"):
        cloud_accuracy(np.ones((5, 3)), np.ones((5, 3)), sample=0)
