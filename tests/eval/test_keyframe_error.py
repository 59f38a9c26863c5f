"""Per-keyframe positional error and error over time across sequences (thesis Fig. 10)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from geoexplore.errors import EvaluationError
from geoexplore.eval.keyframe_error import concatenate_over_time, keyframe_errors
from geoexplore.geometry import Sim3, Trajectory


def gt_and_keyframes(seed=0, bump=0.0):
    rng = np.random.default_rng(seed)
    t = np.arange(0, 30, 0.005)  # 200 Hz ground truth
    gt = Trajectory.from_positions(t, np.c_[np.cos(t), np.sin(t / 2), 0.1 * t])
    kf_t = np.sort(rng.choice(t[10:-10], 40, replace=False)) + rng.uniform(-0.002, 0.002, 40)
    kf_xyz = np.c_[np.cos(kf_t), np.sin(kf_t / 2), 0.1 * kf_t]
    kf_xyz[5] += [bump, 0, 0]
    S = Sim3(2.0, Rotation.random(random_state=seed).as_matrix(), [3.0, 1.0, -1.0])
    return gt, Trajectory.from_positions(kf_t, S.apply(kf_xyz)), S


def test_keyframe_error_is_small_and_finds_the_bump():
    gt, kf, S = gt_and_keyframes()
    r = keyframe_errors(kf, gt, alignment=S.inverse(), max_diff=0.01)
    assert len(r.errors) == 40
    assert r.stats.max < 0.005  # nearest 200 Hz sample: under 2.5 ms of motion
    gt, kf, S = gt_and_keyframes(bump=0.5)
    r = keyframe_errors(kf, gt, alignment=S.inverse(), max_diff=0.01)
    assert int(np.argmax(r.errors)) == 5 and r.errors[5] == pytest.approx(0.5, abs=0.005)


def test_fitted_alignment_recovers_the_transform():
    gt, kf, S = gt_and_keyframes(seed=3)
    r = keyframe_errors(kf, gt, max_diff=0.01)
    assert r.alignment.s == pytest.approx(0.5, rel=1e-3)
    np.testing.assert_allclose(r.alignment.R, S.R.T, atol=1e-3)


def test_keyframes_without_gt_nearby():
    gt, kf, _ = gt_and_keyframes()
    with pytest.raises(EvaluationError, match="no keyframe"):
        keyframe_errors(Trajectory(kf.timestamps + 1000, kf.poses_se3), gt)


def test_concatenation_boundaries():
    parts = [("seq_a", np.array([10.0, 11.0, 12.0]), np.array([0.1, 0.2, 0.3])),
             ("seq_b", np.array([500.0, 500.5]), np.array([0.4, 0.5]))]
    e = concatenate_over_time(parts)
    np.testing.assert_allclose(e.time, [0, 1, 2, 3, 3.5])
    np.testing.assert_allclose(e.boundaries, [3.0])
    np.testing.assert_array_equal(e.sequence, [0, 0, 0, 1, 1])
    assert e.names == ("seq_a", "seq_b")
    with pytest.raises(EvaluationError):
        concatenate_over_time([])


@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(min_value=1, max_value=20), min_size=1, max_size=5))
def test_concatenated_time_is_increasing(sizes):
    rng = np.random.default_rng(len(sizes))
    parts = [(f"s{k}", np.cumsum(rng.uniform(0.1, 1, n)) + 1e3 * k, rng.uniform(0, 1, n))
             for k, n in enumerate(sizes)]
    e = concatenate_over_time(parts)
    assert np.all(np.diff(e.time) > 0)
    assert e.boundaries.size == len(sizes) - 1
    assert e.time.size == sum(sizes)
