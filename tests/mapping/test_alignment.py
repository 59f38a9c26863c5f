"""Alignment stage, dead reckoning, scale initialisation, transform + constraint."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geoexplore.errors import MappingError
from geoexplore.geometry import Cuboid, Sim3
from geoexplore.mapping import (
    AlignmentConfig,
    AlignmentStage,
    DeadReckoning,
    scale_from_initial_flight,
    transform_and_constrain,
    transform_pose,
)
from geoexplore.messages import DroneState, Navdata


def _true_path(t):
    """A non-planar 3D path (metres)."""
    return np.stack([2.0 * np.cos(0.5 * t), 1.5 * np.sin(0.7 * t), 1.0 + 0.4 * np.sin(0.3 * t) + 0.05 * t], axis=1)


def test_recovers_known_sim3_from_noisy_matched_poses():
    rng = np.random.default_rng(0)
    truth = Sim3(2.5, Rotation.from_rotvec([0.3, -0.5, 1.1]).as_matrix(), np.array([1.0, -2.0, 0.5]))
    inv = truth.inverse()
    t_ref = np.arange(0, 20, 0.05)  # 20 Hz ground truth
    t_slam = np.arange(0.013, 20, 1 / 15)  # 15 Hz SLAM, offset stamps
    ref = _true_path(t_ref)
    slam = inv.apply(_true_path(t_slam) + rng.normal(0, 0.01, (t_slam.size, 3)))
    stage = AlignmentStage(AlignmentConfig(window=50, max_gap=0.03))
    k = 0
    for ts, ps in zip(t_slam, slam):
        while k < t_ref.size and t_ref[k] <= ts:
            stage.add_reference(t_ref[k], ref[k])
            k += 1
        stage.add_slam(ts, ps)
    while k < t_ref.size:
        stage.add_reference(t_ref[k], ref[k])
        k += 1
    est = stage.estimate()
    assert est and est.n_pairs == 50
    assert est.s == pytest.approx(2.5, rel=0.02)
    assert np.degrees(np.linalg.norm(Rotation.from_matrix(est.R @ truth.R.T).as_rotvec())) < 1.0
    assert np.linalg.norm(est.sim3.apply(slam[-50:]) - _true_path(t_slam[-50:]), axis=1).mean() < 0.1
    # matched pairs differ by < max_gap in time: 1.5 m/s * 0.025 s plus noise
    assert est.residual_rmse < 0.08
    assert stage.current is est
    assert set(est.as_dict()) >= {"scale", "rotation", "translation", "stamp", "residual_rmse"}


def test_degenerate_windows_fail_with_reason():
    stage = AlignmentStage(AlignmentConfig(min_pairs=5, window=10))
    r = stage.estimate()
    assert not r and "pairs" in r.reason
    for i in range(10):  # hovering: no motion
        stage.add_reference(i * 0.1, [1.0, 2.0, 1.0])
        stage.add_slam(i * 0.1, [0.0, 0.0, 0.0])
    stage.add_reference(5.0, [1, 2, 1])
    r = stage.estimate()
    assert not r and "motion" in r.reason
    stage.reset()
    for i in range(10):  # straight line: rotation about it unobservable
        stage.add_reference(6 + i * 0.1, [i * 0.1, 0.0, 1.0])
        stage.add_slam(6 + i * 0.1, [i * 0.3, 0.0, 0.0])
    stage.add_reference(9.0, [1, 2, 1])
    r = stage.estimate()
    assert not r and "collinear" in r.reason
    assert not stage.current


def test_unmatched_stamps_are_not_paired():
    stage = AlignmentStage(AlignmentConfig(max_gap=0.01, min_pairs=3))
    stage.add_reference(0.0, [0, 0, 0])
    stage.add_reference(1.0, [1, 0, 0])
    stage.add_slam(0.5, [0, 0, 0])  # 0.5 s from both
    stage.add_slam(0.995, [1, 0, 0])
    assert stage.n_pairs == 1 and stage.n_unmatched == 1


def test_on_map_changed_reestimates_with_corrected_positions():
    truth = Sim3(0.5, Rotation.from_rotvec([0, 0, 0.7]).as_matrix(), np.array([0.0, 1.0, 0.0]))
    t = np.arange(0, 5, 0.1)
    ref = _true_path(t)
    stage = AlignmentStage(AlignmentConfig(window=50, min_pairs=10))
    for ti, pi in zip(t, ref):
        stage.add_reference(ti, pi)
        stage.add_slam(ti, truth.inverse().apply(pi[None])[0] + [0.05 * ti * ti, 0, 0])  # a drifted SLAM map
    stage.add_reference(10.0, ref[-1])
    drifted = stage.estimate()
    corrected = truth.inverse().apply(ref)
    est = stage.on_map_changed(t, corrected)
    assert est and est.residual_rmse < 1e-9 and est.s == pytest.approx(0.5)
    assert drifted and drifted.residual_rmse > 1e-2
    assert not stage.on_map_changed()  # without corrected positions: wait for new pairs
    assert stage.n_pairs == 0


def _navdata_from_path(t, xyz, yaw):
    """Body-frame navdata (mm/s) that integrates to the path xyz with heading yaw."""
    v_world = np.gradient(xyz, t, axis=0)
    out = []
    for ti, v, y, z in zip(t, v_world, yaw, xyz[:, 2]):
        c, s = np.cos(y), np.sin(y)
        vb = np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]]) * 1000.0
        out.append(Navdata(float(ti), *vb.tolist(), altitude_m=float(z), yaw=float(y), state=DroneState.FLYING))
    return out


@pytest.mark.parametrize("use_altitude", [True, False])
def test_dead_reckoning_returns_the_true_path(use_altitude):
    t = np.arange(0, 20, 0.005)
    xyz = np.stack([np.cos(0.3 * t) * 3, np.sin(0.2 * t) * 2, 1 + 0.1 * t], axis=1)
    yaw = 0.4 * t  # turning while flying: the body velocities must be rotated
    dr = DeadReckoning(start_position=xyz[0], use_altitude=use_altitude)
    for nav in _navdata_from_path(t, xyz, yaw):
        dr.update(nav)
    ts, pos = dr.trajectory()
    assert ts.shape == t.shape
    err = np.linalg.norm(pos - xyz, axis=1)
    assert err.max() < 0.02


def test_dead_reckoning_uses_vx_not_vz():
    dr = DeadReckoning(use_altitude=False)
    dr.update(Navdata(0.0, 1000.0, 0.0, 0.0, 0.0, np.pi / 2, DroneState.FLYING))
    p = dr.update(Navdata(1.0, 1000.0, 0.0, 0.0, 0.0, np.pi / 2, DroneState.FLYING))
    # 1 m/s forward while heading +y: one metre along world y, nothing along z
    assert np.allclose(p, [0.0, 1.0, 0.0], atol=1e-12)
    with pytest.raises(MappingError, match="increase"):
        dr.update(Navdata(0.5, 0.0, 0.0, 0.0, 0.0, 0.0, DroneState.FLYING))


def test_scale_from_initial_flight():
    rng = np.random.default_rng(1)
    # take off (up 1 m) then 2 m forward: nearly a line
    up = np.stack([np.zeros(20), np.zeros(20), np.linspace(0, 1, 20)], 1)
    fwd = np.stack([np.linspace(0, 2, 40), np.zeros(40), np.ones(40)], 1)
    ref = np.concatenate([up, fwd])
    R = Rotation.from_rotvec([0.2, 0.1, -0.4]).as_matrix()
    slam = (ref @ R.T) / 3.7 + 5.0 + rng.normal(0, 0.002, ref.shape)
    est = scale_from_initial_flight(slam, ref)
    assert est and est.scale == pytest.approx(3.7, rel=0.01)
    bad = scale_from_initial_flight(slam[:5] * 0, ref[:5] * 0)
    assert not bad and "motion" in bad.reason


def test_transform_and_constrain_counts_drops():
    omega = Cuboid((0, 0, 0), (10, 10, 5))
    sim = Sim3(2.0, np.eye(3), np.array([1.0, 1.0, 0.0]))
    pts = np.array([[1.0, 1.0, 1.0], [np.nan, 0, 0], [10.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    out = transform_and_constrain(pts, sim, omega)
    assert out.n_input == 4 and out.n_nan == 1 and out.n_outside == 1
    assert np.allclose(out.points, [[3, 3, 2], [1, 1, 0]]) and out.index.tolist() == [0, 3]
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    Tw = transform_pose(T, sim)
    assert np.allclose(Tw[:3, 3], [3, 5, 6]) and np.allclose(Tw[:3, :3], np.eye(3))
    with pytest.raises(MappingError):
        transform_and_constrain(np.zeros((3, 2)), sim, omega)


def test_real_life_alignment_from_dead_reckoning():
    # navdata -> dead reckoning -> reference for the alignment stage; no ground truth in the loop
    t = np.arange(0, 12, 0.02)
    xyz = np.stack([2 * np.sin(0.4 * t), 1.5 * (1 - np.cos(0.3 * t)), 1.0 + 0.3 * np.sin(0.5 * t)], axis=1)
    yaw = 0.2 * t
    dr = DeadReckoning(start_position=xyz[0])
    truth = Sim3(1.7, Rotation.from_rotvec([0.1, 0.2, -0.9]).as_matrix(), np.array([0.5, 0.0, -1.0]))
    stage = AlignmentStage(AlignmentConfig(window=50, max_gap=0.011))
    for i, nav in enumerate(_navdata_from_path(t, xyz, yaw)):
        stage.add_reference(nav.stamp, dr.update(nav))
        if i % 3 == 0:  # SLAM at a third of the navdata rate, in its own frame and scale
            stage.add_slam(nav.stamp, truth.inverse().apply(xyz[i][None])[0])
    est = stage.estimate()
    assert est and est.s == pytest.approx(1.7, rel=0.01)
    assert est.residual_rmse < 0.02
