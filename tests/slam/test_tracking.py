"""Tracking on synthetic features: motion model, reference keyframe, local map, keyframe rule, relocalisation."""

import numpy as np
import pytest

from geoexplore.geometry import rotation_angle
from geoexplore.slam.config import TrackingConfig
from geoexplore.slam.map import Map
from geoexplore.slam.synthetic import make_scene, observe
from geoexplore.slam.tracking import (
    Frame,
    ImageBounds,
    need_new_keyframe,
    relocalize,
    track_local_map,
    track_reference_keyframe,
    track_with_motion_model,
)

pytest.importorskip("gtsam")


@pytest.fixture(scope="module")
def world():
    """A map of two ground-truth keyframes and the observations of later views."""
    scene = make_scene(1500, 6, "sideways", step=0.08, seed=11)
    m = Map()
    obs = [observe(scene, i, noise_px=0.5, seed=100 + i, outlier_fraction=0.05) for i in range(6)]
    kfs = []
    for i in (0, 1):
        f, idx = obs[i]
        kf = m.add_keyframe(float(i), scene.T_cam_world(i), f)
        kfs.append(kf)
    made = {}
    for kf, (_f, idx) in zip(kfs, obs[:2]):
        for k, p in enumerate(idx.tolist()):
            if p < 0:
                continue
            if p not in made:
                made[p] = m.add_point(scene.points_world[p], kf, k)
            else:
                m.add_observation(made[p], kf, k)
    for mp in made.values():
        m.update_point(mp)
    for kf in kfs:
        m.update_connections(kf)
    last = Frame(1.0, obs[1][0])
    last.T_cam_world = scene.T_cam_world(1)
    last.point_ids = kfs[1].point_ids.copy()
    return scene, m, kfs, obs, last


def _pose_err(T_est, T_true):
    dT = T_est @ np.linalg.inv(T_true)
    return np.degrees(rotation_angle(dT[:3, :3])), np.linalg.norm(dT[:3, 3])


def test_motion_model_then_local_map(world):
    scene, m, kfs, obs, last = world
    cfg = TrackingConfig()
    bounds = ImageBounds.of(scene.camera)
    velocity = scene.T_cam_world(1) @ np.linalg.inv(scene.T_cam_world(0))
    fr = Frame(2.0, obs[2][0])
    res = track_with_motion_model(fr, last, velocity, m, scene.camera.K, bounds, cfg)
    assert res, res.reason
    rot, tr = _pose_err(fr.T_cam_world, scene.T_cam_world(2))
    assert rot < 0.2 and tr < 0.01
    # matched map points are the right ones
    matched = np.flatnonzero(fr.point_ids >= 0)
    truth = obs[2][1][matched]  # scene index of each matched keypoint (-1: injected outlier)
    xyz = np.array([m.points[p].xyz for p in fr.point_ids[matched].tolist()])
    right = (truth >= 0) & (np.linalg.norm(xyz - scene.points_world[np.maximum(truth, 0)], axis=1) < 1e-9)
    assert right.mean() > 0.97
    res2, ref = track_local_map(fr, m, scene.camera.K, bounds, cfg)
    assert res2 and res2.n_inliers >= res.n_inliers * 0.9
    assert ref is not None


def test_reference_keyframe_without_motion_model(world):
    scene, m, kfs, obs, last = world
    fr = Frame(3.0, obs[3][0])
    res = track_reference_keyframe(fr, kfs[1], m, scene.camera.K, scene.T_cam_world(1), TrackingConfig())
    assert res, res.reason
    rot, tr = _pose_err(res.T_cam_world, scene.T_cam_world(3))
    assert rot < 0.3 and tr < 0.02


def test_relocalisation_from_far_prior(world):
    scene, m, kfs, obs, last = world
    fr = Frame(4.0, obs[4][0])
    res, kf = relocalize(fr, list(kfs), m, scene.camera.K, TrackingConfig(), seed=0)
    assert res and kf is not None and res.n_inliers >= 50
    rot, tr = _pose_err(res.T_cam_world, scene.T_cam_world(4))
    assert rot < 0.3 and tr < 0.02


def test_relocalisation_fails_on_unrelated_features(world):
    scene, m, kfs, obs, last = world
    other = make_scene(800, 1, "static", seed=99)
    f, _ = observe(other, 0, seed=1)
    res, kf = relocalize(Frame(5.0, f), list(kfs), m, scene.camera.K, TrackingConfig(), seed=0)
    assert not res and kf is None


def test_keyframe_decision(world):
    scene, m, kfs, obs, last = world
    cfg = TrackingConfig()
    fr = Frame(2.0, obs[2][0])
    n_ref = kfs[1].n_tracked(m, 2)
    assert need_new_keyframe(fr, kfs[1], m, int(0.5 * n_ref), 5, cfg)
    assert not need_new_keyframe(fr, kfs[1], m, n_ref, 5, cfg)  # still tracking everything
    assert not need_new_keyframe(fr, kfs[1], m, 10, 5, cfg)  # too few inliers for a keyframe
    assert not need_new_keyframe(fr, kfs[1], m, int(0.5 * n_ref), 0, cfg)  # rate rule



def test_keyframe_while_local_ba_is_in_flight(world):
    """A BA in flight holds keyframes back, unless the frame tracks less than busy_kf_ratio of the reference."""
    from dataclasses import replace

    scene, m, kfs, obs, last = world
    fr = Frame(2.0, obs[2][0])
    n_ref = kfs[1].n_tracked(m, 2)
    strict = replace(TrackingConfig(), busy_kf_ratio=0.0)
    urgent = replace(TrackingConfig(), busy_kf_ratio=0.7)
    assert not need_new_keyframe(fr, kfs[1], m, int(0.5 * n_ref), 5, strict, mapping_busy=True)
    assert need_new_keyframe(fr, kfs[1], m, int(0.5 * n_ref), 5, urgent, mapping_busy=True)
    # tracking 80 % wants a keyframe (< 90 %) but is not urgent: it waits for the BA
    assert not need_new_keyframe(fr, kfs[1], m, int(0.8 * n_ref), 5, urgent, mapping_busy=True)
    assert need_new_keyframe(fr, kfs[1], m, int(0.8 * n_ref), 5, urgent, mapping_busy=False)
    # the rate rule still holds
    assert not need_new_keyframe(fr, kfs[1], m, int(0.5 * n_ref), 0, urgent, mapping_busy=True)
    # max_frames_between_kf forces one whatever the BA
    assert need_new_keyframe(fr, kfs[1], m, int(0.8 * n_ref), strict.max_frames_between_kf, strict,
                             mapping_busy=True)

def test_gather_points_equals_map_point_arrays(world):
    """The staged gather used by the projection searches returns the map's own arrays."""
    from geoexplore.slam.tracking import gather_points

    _scene, m, _kfs, _obs, _last = world
    ids = sorted(m.points)[::3]
    xyz, desc, normal, dmax, dmin = m.point_arrays(ids)
    got = gather_points([m.points[i] for i in ids], "xyz", "descriptor", "normal", "max_distance", "min_distance")
    for a, b in zip(got, (xyz, desc, normal, dmax, dmin)):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    empty = gather_points([], "xyz", "descriptor", "max_distance")
    assert [e.shape for e in empty] == [(0, 3), (0, 32), (0,)]
