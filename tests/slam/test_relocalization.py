"""Relocalisation on rendered views: place recognition, PnP RANSAC and pose optimisation against a map."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geoexplore.geometry import ARDRONE_FRONT, invert, make_T, rotation_angle
from geoexplore.geometry.transforms import T_BODY_CAM


def body_pose(x, y, z, yaw_deg):
    return make_T(Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix(), [x, y, z])


@pytest.fixture(scope="module")
def room():
    pytest.importorskip("trimesh")
    from geoexplore.sim import load_world, make_renderer

    world = load_world("room")
    r = make_renderer(world, ARDRONE_FRONT)
    yield r
    r.close()


def map_from_rendered_views(renderer, T_world_cams, map_=None):
    """A Map whose keyframes are rendered views and whose points come from the rendered depth.

    Every keypoint with a clean depth (no depth edge in its 5x5 neighbourhood) gets a map point; keypoints of
    later keyframes are associated with earlier points by their 3-D position (within 2 cm), so the
    keyframes share points and the covisibility graph is meaningful.
    """
    from scipy.spatial import cKDTree

    from geoexplore.slam.map import Map
    from geoexplore.slam.orb import OrbExtractor

    cam = renderer.camera
    K = cam.K
    ex = OrbExtractor()
    m = map_ if map_ is not None else Map()
    all_xyz, all_ids = [], []
    for t, T_wc in enumerate(T_world_cams):
        frame = renderer.render(T_wc)
        f = ex(frame.grey)
        kf = m.add_keyframe(float(t), invert(T_wc), f)
        u = np.round(f.uv[:, 0]).astype(int)
        v = np.round(f.uv[:, 1]).astype(int)
        d = frame.depth
        ok = (u >= 2) & (v >= 2) & (u < cam.width - 2) & (v < cam.height - 2)
        z = np.zeros(len(f))
        for i in np.flatnonzero(ok):
            patch = d[v[i] - 2: v[i] + 3, u[i] - 2: u[i] + 3]
            if patch.min() > 0 and patch.max() - patch.min() < 0.03 * patch.min():
                z[i] = d[v[i], u[i]]
        good = np.flatnonzero(z > 0)
        pc = np.column_stack([(f.uv[good, 0] - K[0, 2]) / K[0, 0], (f.uv[good, 1] - K[1, 2]) / K[1, 1],
                              np.ones(len(good))]) * z[good, None]
        pw = pc @ T_wc[:3, :3].T + T_wc[:3, 3]
        tree = cKDTree(np.array(all_xyz)) if all_xyz else None
        for i, p in zip(good.tolist(), pw):
            if tree is not None:
                dist, j = tree.query(p)
                if dist < 0.02 and all_ids[j] in m.points and kf.id not in m.points[all_ids[j]].observations:
                    m.add_observation(m.points[all_ids[j]], kf, i)
                    continue
            mp = m.add_point(p, kf, i)
            all_xyz.append(p)
            all_ids.append(mp.id)
        for pid in set(kf.point_ids[kf.point_ids >= 0].tolist()):
            m.update_point(m.points[pid])
        m.update_connections(kf)
    return m


def test_relocalize_recovers_the_pose_of_a_lost_frame(room):
    from geoexplore.slam.bow import KeyframeDatabase, Vocabulary
    from geoexplore.slam.orb import OrbExtractor
    from geoexplore.slam.relocalization import relocalize

    views = [body_pose(-0.5, 0.0, 1.2, 0.0) @ T_BODY_CAM, body_pose(-0.3, 0.4, 1.2, 20.0) @ T_BODY_CAM,
             body_pose(0.5, 0.5, 1.5, 160.0) @ T_BODY_CAM]  # the last one looks the other way
    m = map_from_rendered_views(room, views)
    db = KeyframeDatabase(Vocabulary.load())
    for kid, kf in m.keyframes.items():
        db.add_descriptors(kid, kf.features.descriptors)
    T_true = body_pose(-0.35, 0.15, 1.3, 8.0) @ T_BODY_CAM
    f = OrbExtractor()(room.render(T_true).grey)
    res = relocalize(f, m, db, room.camera.K, seed=0)
    assert res.ok, res.reason
    assert res.kf_id in (0, 1) and res.n_inliers >= 50
    T_est = invert(res.T_cam_world)
    assert np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]) < 0.02
    assert np.degrees(rotation_angle(T_est[:3, :3] @ T_true[:3, :3].T)) < 0.5
    assert (res.point_ids >= 0).sum() == res.n_inliers
    # deterministic for a seed
    res2 = relocalize(f, m, db, room.camera.K, seed=0)
    np.testing.assert_array_equal(res.T_cam_world, res2.T_cam_world)


def test_relocalize_fails_cleanly_elsewhere(room):
    from geoexplore.slam.bow import KeyframeDatabase, Vocabulary
    from geoexplore.slam.orb import OrbExtractor, OrbFeatures
    from geoexplore.slam.relocalization import relocalize

    m = map_from_rendered_views(room, [body_pose(-0.5, 0.0, 1.2, 0.0) @ T_BODY_CAM])
    db = KeyframeDatabase(Vocabulary.load())
    res = relocalize(OrbFeatures.empty(), m, db, room.camera.K)
    assert not res and res.kf_id == -1
    for kid, kf in m.keyframes.items():
        db.add_descriptors(kid, kf.features.descriptors)
    # a view of the opposite wall shares no structure with the map's only keyframe
    f = OrbExtractor()(room.render(body_pose(0.5, 0.0, 1.2, 180.0) @ T_BODY_CAM).grey)
    res = relocalize(f, m, db, room.camera.K)
    assert not res and res.reason
