"""RPE (translation part) over a frame delta or a distance delta agrees with evo's RPE."""

import copy

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geoexplore.errors import EvaluationError
from geoexplore.eval.rpe import pairs_by_distance, pairs_by_frames, rpe
from geoexplore.geometry import Sim3, Trajectory

evo_sync = pytest.importorskip("evo.core.sync")
evo_metrics = pytest.importorskip("evo.core.metrics")
evo_traj = pytest.importorskip("evo.core.trajectory")


def make_pair(seed=0, n=300):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.05
    xyz = np.c_[3 * np.cos(t / 2), 2 * np.sin(t / 3), 0.5 * t]
    q = Rotation.from_rotvec(np.c_[0.2 * np.sin(t), 0.1 * t, t / 3]).as_quat()
    ref = Trajectory.from_tum_arrays(t, xyz, q)
    S = Sim3(0.7, Rotation.random(random_state=rng).as_matrix(), [1.0, -2.0, 0.5])
    P = S.apply_pose(ref.poses_se3)
    P[:, :3, 3] += rng.normal(0, 0.01, (n, 3))
    P[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.01, (n, 3))).as_matrix() @ P[:, :3, :3]
    return ref, Trajectory(t + rng.uniform(-0.003, 0.003, n), P)


def evo_rpe(ref, est, delta, unit, align):
    r = evo_traj.PoseTrajectory3D(poses_se3=list(ref.poses_se3), timestamps=np.array(ref.timestamps))
    e = evo_traj.PoseTrajectory3D(poses_se3=list(est.poses_se3), timestamps=np.array(est.timestamps))
    r, e = evo_sync.associate_trajectories(r, copy.deepcopy(e))
    if align == "sim3":
        e.align(r, correct_scale=True)
    m = evo_metrics.RPE(evo_metrics.PoseRelation.translation_part, delta=delta,
                        delta_unit=evo_metrics.Unit.frames if unit == "frames" else evo_metrics.Unit.meters,
                        all_pairs=False)
    m.process_data((r, e))
    return m


@pytest.mark.parametrize("delta,unit", [(1, "frames"), (10, "frames"), (0.25, "m"), (1.5, "m")])
@pytest.mark.parametrize("align", ["sim3", "none"])
def test_rpe_agrees_with_evo(delta, unit, align):
    ref, est = make_pair()
    res = rpe(ref, est, delta=delta, delta_unit=unit, align=align)
    m = evo_rpe(ref, est, delta, unit, align)
    np.testing.assert_array_equal(res.pairs[:, 1], m.delta_ids)
    np.testing.assert_allclose(res.errors, m.error, rtol=1e-9, atol=1e-12)
    for k, v in m.get_all_statistics().items():
        np.testing.assert_allclose(getattr(res.stats, k), v, rtol=1e-9)


def test_pairs_helpers_and_bad_delta():
    np.testing.assert_array_equal(pairs_by_frames(7, 3), [[0, 3], [3, 6]])
    xyz = np.c_[np.arange(6.0), np.zeros(6), np.zeros(6)]
    np.testing.assert_array_equal(pairs_by_distance(xyz, 2.0), [[0, 2], [2, 4]])
    ref, est = make_pair(n=20)
    with pytest.raises(EvaluationError, match="integer"):
        rpe(ref, est, delta=1.5, delta_unit="frames")
    with pytest.raises(EvaluationError, match="no pose pair"):
        rpe(ref, est, delta=1000.0, delta_unit="m")
    with pytest.raises(EvaluationError, match="delta_unit"):
        rpe(ref, est, delta_unit="deg")


def test_rpe_on_real_euroc_agrees_with_evo(shared_data):
    from geoexplore.io import read_tum

    gt = read_tum(shared_data / "euroc_trajectories" / "V1_01_easy.txt")
    rng = np.random.default_rng(1)
    S = Sim3(2.0, Rotation.random(random_state=rng).as_matrix(), [1.0, 2.0, 3.0])
    P = S.apply_pose(gt.poses_se3)
    P[:, :3, 3] += rng.normal(0, 0.02, (len(gt), 3))
    P[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.01, (len(gt), 3))).as_matrix() @ P[:, :3, :3]
    est = Trajectory(gt.timestamps + rng.uniform(-0.003, 0.003, len(gt)), P)
    for delta, unit in ((5, "frames"), (1.0, "m")):
        res = rpe(gt, est, delta=delta, delta_unit=unit, align="sim3")
        m = evo_rpe(gt, est, delta, unit, "sim3")
        np.testing.assert_array_equal(res.pairs[:, 1], m.delta_ids)
        for k, v in m.get_all_statistics().items():
            np.testing.assert_allclose(getattr(res.stats, k), v, rtol=1e-9)
