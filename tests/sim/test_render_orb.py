"""Rendered images are rich in ORB features and geometrically faithful (two-view relative pose)."""

import math

import cv2
import numpy as np
import pytest

from geoexplore.geometry import invert, make_T, rotation_angle
from geoexplore.geometry.transforms import T_BODY_CAM, yaw_matrix
from geoexplore.sim import load_world, make_renderer
from geoexplore.sim.world import clearance

WORLDS = ["testworld", "room", "maze"]


def random_flight(world, n: int, step: float, seed: int) -> list[np.ndarray]:
    """Body poses of a seeded random walk from the start: level, collision-free, yaw drifting with travel."""
    rng = np.random.default_rng(seed)
    p = world.start_pose[:3, 3].copy()
    yaw = math.atan2(world.start_pose[1, 0], world.start_pose[0, 0])
    top = min(world.omega.hi[2] - 0.6, world.omega.lo[2] + 4.0)
    poses = [make_T(yaw_matrix(yaw), p)]
    while len(poses) < n:
        for _ in range(50):
            heading = yaw + rng.normal(0.0, 0.8)
            q = p + step * np.array([math.cos(heading), math.sin(heading), rng.normal(0.0, 0.3)])
            q[2] = np.clip(q[2], world.omega.lo[2] + 0.8, top)
            seg = p + np.linspace(0, 1, 8)[:, None] * (q - p)
            if world.omega.contains(q[None], margin=0.5)[0] and clearance(world, seg).min() >= 0.6:
                break
        else:  # boxed in: turn around on the spot
            q, heading = p, yaw + math.pi
        p, yaw = q, heading
        poses.append(make_T(yaw_matrix(yaw), p))
    return poses


@pytest.fixture(scope="module", params=WORLDS)
def world_and_renderer(request):
    w = load_world(request.param)
    r = make_renderer(w, backend="gl")
    yield w, r
    r.close()


def test_orb_finds_300_keypoints_median_over_a_flight(world_and_renderer):
    world, renderer = world_and_renderer
    step = 2.5 if world.name == "testworld" else 0.8
    orb = cv2.ORB_create(1000)
    counts = [len(orb.detect(renderer.render(T @ T_BODY_CAM).grey, None))
              for T in random_flight(world, 16, step, seed=5)]
    assert np.median(counts) >= 300, counts
    assert min(counts) >= 100, counts


def test_orb_keypoints_euroc_camera():
    w = load_world("room")
    orb = cv2.ORB_create(1000)
    with make_renderer(w, "euroc", backend="gl") as r:
        counts = [len(orb.detect(r.render(T @ T_BODY_CAM).grey, None)) for T in random_flight(w, 6, 0.8, seed=2)]
    assert np.median(counts) >= 300, counts


def relative_pose_from_images(g1, g2, K):
    """ORB + Hamming matching with Lowe's ratio test + MAGSAC essential matrix (0.5 px) + recoverPose."""
    orb = cv2.ORB_create(2000)
    k1, d1 = orb.detectAndCompute(g1, None)
    k2, d2 = orb.detectAndCompute(g2, None)
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(d1, d2, k=2)
    matches = [a for a, b in (p for p in pairs if len(p) == 2) if a.distance < 0.8 * b.distance]
    p1 = np.float64([k1[m.queryIdx].pt for m in matches])
    p2 = np.float64([k2[m.trainIdx].pt for m in matches])
    E, mask = cv2.findEssentialMat(p1, p2, K, method=cv2.USAC_MAGSAC, prob=0.9999, threshold=0.5)
    n_in, R, t, _ = cv2.recoverPose(E, p1, p2, K, mask=mask)
    return R, t.ravel(), n_in


# views with depth variety (a single far plane makes two-view geometry ill-conditioned: a sideways
# baseline then trades against rotation, the bas-relief ambiguity), as a SLAM initialiser would pick
VIEWS = {
    "room": [(-3.0, -3.0, 1.5, 45.0), (3.0, 3.0, 1.5, -135.0)],
    "maze": [None],
    "testworld": [(-22.0, -2.0, 3.0, 0.0), (-25.0, -20.0, 5.0, 40.0)],
}


def test_relative_rotation_from_essential_matrix_matches_ground_truth(world_and_renderer):
    world, renderer = world_and_renderer
    baseline = 1.0 if world.name == "testworld" else 0.3
    rng = np.random.default_rng(11)
    errors = []
    for view in VIEWS[world.name]:
        if view is None:
            T1 = world.start_pose @ T_BODY_CAM
        else:
            T1 = make_T(yaw_matrix(math.radians(view[3])), view[:3]) @ T_BODY_CAM
        g1 = renderer.render(T1).grey
        for _ in range(3):  # random 5 degree rotations about random axes, random baseline directions
            rv = rng.normal(size=3)
            tv = rng.normal(size=3)
            T2 = T1 @ make_T(cv2.Rodrigues(math.radians(5.0) * rv / np.linalg.norm(rv))[0],
                             baseline * tv / np.linalg.norm(tv))
            R_est, t_est, n_in = relative_pose_from_images(g1, renderer.render(T2).grey, renderer.camera.K)
            T_c2_c1 = invert(T2) @ T1
            assert n_in > 100
            errors.append(math.degrees(rotation_angle(R_est @ T_c2_c1[:3, :3].T)))
    assert max(errors) < 2.0, errors
    assert np.median(errors) < 0.5, errors


def test_every_texture_is_corner_rich_from_half_a_metre_to_fifteen(tmp_path):
    """One 60 x 60 m wall per texture: ORB finds >= 300 keypoints frontally and at 60 degrees, 0.5-15 m away."""
    import json

    from geoexplore.sim.textures import texture_names

    names = [n for n in texture_names() if n != "sky"]
    spec = {"name": "walls", "sky": None, "start": {"position": [-10, 0, 0]},
            "omega": {"lo": [-40, -30, -30], "hi": [0, 100 * len(names) + 30, 30]},
            "objects": [{"type": "box", "center": [1, 100 * i, 0], "size": [2, 60, 60], "texture": n}
                        for i, n in enumerate(names)]}
    p = tmp_path / "walls.json"
    p.write_text(json.dumps(spec))
    w = load_world(p)
    orb = cv2.ORB_create(1000)
    low = {}
    with make_renderer(w, backend="gl") as r:
        for i, n in enumerate(names):
            for dist in (0.5, 2.0, 15.0):
                for deg in (0.0, 60.0):
                    T = make_T(yaw_matrix(math.radians(deg)), [-dist, 100 * i, 0.0]) @ T_BODY_CAM
                    k = len(orb.detect(r.render(T).grey, None))
                    if k < 300:
                        low[(n, dist, deg)] = k
    assert not low, low
