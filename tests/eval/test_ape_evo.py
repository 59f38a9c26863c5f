"""APE agrees with evo (the numeric reference) to 1e-9 relative, for every alignment mode.

Both sides get the same inputs: synthetic pairs built in memory, and the real
EuRoC ground truths in ../shared/data, perturbed (random Sim(3), noise, time
offset and jitter, subsampling) and written as TUM files that evo's own reader
and geoexplore's reader both load.
"""

import copy

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from geoexplore.errors import EvaluationError
from geoexplore.eval.ape import ape
from geoexplore.geometry import Sim3, Trajectory

evo_sync = pytest.importorskip("evo.core.sync")
evo_metrics = pytest.importorskip("evo.core.metrics")
evo_traj = pytest.importorskip("evo.core.trajectory")

RTOL = 1e-9
MODES = ("sim3", "se3", "scale", "none")
STATS = ("rmse", "mean", "median", "std", "min", "max", "sse")


def to_evo(traj: Trajectory):
    return evo_traj.PoseTrajectory3D(poses_se3=list(np.array(traj.poses_se3)),
                                     timestamps=np.array(traj.timestamps))


def evo_ape(ref, est, mode, n_align=None, max_diff=0.01, offset=0.0):
    """evo_ape's pipeline: associate, align (or scale only), APE translation part."""
    r, e = evo_sync.associate_trajectories(copy.deepcopy(ref), copy.deepcopy(est), max_diff=max_diff,
                                           offset_2=offset)
    R, t, s = np.eye(3), np.zeros(3), 1.0
    if mode != "none":
        R, t, s = e.align(r, correct_scale=mode == "sim3", correct_only_scale=mode == "scale",
                          n=-1 if n_align is None else n_align)
        if mode == "scale":
            R, t = np.eye(3), np.zeros(3)  # evo applies only the scale
        if mode == "se3":
            s = 1.0
    m = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    m.process_data((r, e))
    return m.get_all_statistics(), (s, R, t), r.num_poses


def assert_agrees(res, ref_stats, ref_alignment, n):
    assert res.n_matched == n
    for k in STATS:
        np.testing.assert_allclose(getattr(res.stats, k), ref_stats[k], rtol=RTOL, atol=0, err_msg=k)
    s, R, t = ref_alignment
    np.testing.assert_allclose(res.alignment.s, s, rtol=RTOL)
    scale_t = max(1.0, float(np.abs(t).max()))
    np.testing.assert_allclose(res.alignment.R, R, rtol=0, atol=RTOL)
    np.testing.assert_allclose(res.alignment.t, t, rtol=0, atol=RTOL * scale_t)


def random_pair(rng, n=400, rate=20.0, sub=2, offset=0.0, jitter=0.003, noise=0.02, scale=None):
    t = 100.0 + np.arange(n) / rate
    xyz = np.c_[4 * np.cos(t / 3), 3 * np.sin(t / 2), 1 + 0.5 * np.sin(t)]
    q = Rotation.from_rotvec(np.c_[0.1 * np.sin(t), 0.2 * np.cos(t), t / 4]).as_quat()
    ref = Trajectory.from_tum_arrays(t, xyz, q)
    S = Sim3(scale or float(rng.uniform(0.2, 5)), Rotation.random(random_state=rng).as_matrix(),
             rng.normal(0, 5, 3))
    P = S.inverse().apply_pose(ref.poses_se3[::sub])
    P[:, :3, 3] += rng.normal(0, noise, (len(P), 3))
    ts = t[::sub] - offset + rng.uniform(-jitter, jitter, len(P))
    return ref, Trajectory(ts, P)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("n_align", [None, 40])
def test_synthetic_pairs_agree_with_evo(mode, n_align):
    rng = np.random.default_rng(7)
    ref, est = random_pair(rng)
    res = ape(ref, est, align=mode, n_align=n_align)
    assert_agrees(res, *evo_ape(to_evo(ref), to_evo(est), mode, n_align))


@pytest.mark.parametrize("mode", MODES)
def test_offset_and_estimate_longer_than_reference(mode):
    """evo walks the shorter trajectory and shifts the other by +-offset: both branches."""
    rng = np.random.default_rng(11)
    ref, est = random_pair(rng, n=300, sub=1, offset=2.5, jitter=0.004)
    ref_short = ref.subset(np.arange(0, len(ref), 3))  # now the estimate is the longer one
    for r in (ref, ref_short):
        res = ape(r, est, align=mode, offset=2.5, max_diff=0.01)
        assert_agrees(res, *evo_ape(to_evo(r), to_evo(est), mode, offset=2.5, max_diff=0.01))


def test_aligned_estimate_matches_evo_aligned_trajectory():
    rng = np.random.default_rng(3)
    ref, est = random_pair(rng)
    res = ape(ref, est, align="sim3")
    r, e = evo_sync.associate_trajectories(to_evo(ref), to_evo(est))
    e.align(r, correct_scale=True)
    np.testing.assert_allclose(res.est_xyz, e.positions_xyz, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.aligned_estimate.poses_se3[res.matches.est_index], np.array(e.poses_se3),
                               rtol=0, atol=1e-9)


def test_exact_copy_recovers_the_sim3():
    rng = np.random.default_rng(5)
    ref, est = random_pair(rng, noise=0.0, jitter=0.0, scale=3.0)
    res = ape(ref, est, align="sim3")
    assert res.stats.rmse < 1e-9
    assert res.alignment.s == pytest.approx(3.0, rel=1e-12)


def test_too_few_matches_and_degenerate_geometry():
    t = np.arange(10.0)
    line = Trajectory.from_positions(t, np.c_[t, 2 * t, 0 * t])
    with pytest.raises(EvaluationError, match="collinear"):
        ape(line, line, align="sim3", ref_name="gt.txt", est_name="est.txt")
    with pytest.raises(EvaluationError, match="at least 3 matched poses, got 2"):
        ape(line, line.subset([0, 1]), align="se3")
    with pytest.raises(EvaluationError, match="no matching stamps.*--offset"):
        ape(line, Trajectory(t + 100, line.poses_se3))
    assert ape(line, line.subset([0, 1]), align="none").n_matched == 2


# --- real trajectories ----------------------------------------------------------------


def perturbed_copy(gt: Trajectory, rng, sub=3, offset=0.0):
    S = Sim3(float(rng.uniform(0.3, 3)), Rotation.random(random_state=rng).as_matrix(), rng.normal(0, 10, 3))
    idx = np.arange(0, len(gt), sub)
    P = S.apply_pose(gt.poses_se3[idx])
    P[:, :3, 3] += rng.normal(0, 0.03, (idx.size, 3))
    # jitter below half the GT period keeps evo's and our nearest stamp unambiguous
    dt = float(np.median(np.diff(gt.timestamps)))
    ts = gt.timestamps[idx] + offset + rng.uniform(-0.2 * dt, 0.2 * dt, idx.size)
    return Trajectory(ts, P)


@pytest.mark.parametrize("seq,max_lines", [("V1_01_easy", None), ("MH_01_easy", 4000)])
def test_real_euroc_trajectories_agree_with_evo(shared_data, tmp_path, seq, max_lines):
    from evo.tools import file_interface

    from geoexplore.io import read_tum, write_tum

    src = shared_data / "euroc_trajectories" / f"{seq}.txt"
    gt_file = src
    if max_lines:  # a slice keeps evo's Python loops fast
        gt_file = tmp_path / "gt.txt"
        gt_file.write_text("".join(src.read_text().splitlines(keepends=True)[: max_lines + 1]))
    gt = read_tum(gt_file)
    rng = np.random.default_rng(sum(map(ord, seq)))  # str hash() is salted per process
    offset = 12.5
    est_file = write_tum(tmp_path / "est.txt", perturbed_copy(gt, rng, offset=offset))
    est = read_tum(est_file)
    evo_gt = file_interface.read_tum_trajectory_file(str(gt_file))
    evo_est = file_interface.read_tum_trajectory_file(str(est_file))
    max_diff = 0.4 * float(np.median(np.diff(gt.timestamps)))
    for mode in MODES:
        for n_align in (None, 200):
            res = ape(gt, est, align=mode, n_align=n_align, max_diff=max_diff, offset=-offset)
            assert_agrees(res, *evo_ape(evo_gt, evo_est, mode, n_align, max_diff=max_diff, offset=-offset))
            assert res.n_matched > 0.9 * len(est)


# --- properties -----------------------------------------------------------------------


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(0.05, 20.0), n=st.integers(5, 80))
def test_sim3_and_scale_alignment_invert_the_transform(seed, scale, n):
    rng = np.random.default_rng(seed)
    t = np.arange(n, dtype=float)
    ref = Trajectory.from_tum_arrays(t, rng.normal(0, 3, (n, 3)), Rotation.random(n, random_state=seed).as_quat())
    S = Sim3(scale, Rotation.random(random_state=rng).as_matrix(), rng.normal(0, 10, 3))
    res = ape(ref, Trajectory(t, S.apply_pose(ref.poses_se3)), align="sim3")
    assert res.stats.rmse <= 1e-8 * max(1.0, scale)
    np.testing.assert_allclose((res.alignment @ S).matrix(), np.eye(4), atol=1e-8)
    only_scaled = ref.poses_se3.copy()
    only_scaled[:, :3, 3] *= scale
    res = ape(ref, Trajectory(t, only_scaled), align="scale")
    assert res.alignment.s == pytest.approx(1 / scale, rel=1e-9)
    assert res.stats.rmse <= 1e-8 * max(1.0, 1 / scale)
