"""Free-space rays between sparse keyframe points: they stay in front of every surface."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geoexplore.errors import ExploreError
from geoexplore.explore.perception import free_space_rays
from geoexplore.geometry import ARDRONE_FRONT as CAM


def _wall_points(depth, n=12, rng=None, jitter=0.0):
    """Points on a fronto-parallel wall at ``depth`` filling the image (camera frame = world frame)."""
    u, v = np.meshgrid(np.linspace(5, CAM.width - 5, n), np.linspace(5, CAM.height - 5, max(3, n * 9 // 16)))
    z = np.full(u.size, float(depth))
    if rng is not None and jitter:
        z = z + rng.uniform(-jitter, jitter, z.size)
    return np.stack([(u.ravel() - CAM.cx) / CAM.fx * z, (v.ravel() - CAM.cy) / CAM.fy * z, z], 1)


def test_rays_on_a_wall_stop_in_front_of_it_and_cover_the_image():
    P = _wall_points(4.0)
    ends = free_space_rays(P, np.eye(4), CAM)
    assert len(ends) > 0.8 * (CAM.width // 8) * (CAM.height // 8)  # the image is covered
    assert np.all(ends[:, 2] < 4.0 - 0.1)  # never into the wall
    assert np.median(ends[:, 2]) > 0.9 * 4.0 - 0.2  # but close to it (0.95 depth - 0.15 m)


def test_a_foreground_box_edge_is_never_cleared_through():
    # a wall at 5 m, and a box face at 2 m covering the left half of the image: triangles that
    # bridge the two (depth ratio 2.5) may only clear the space in front of their nearest corner
    P = _wall_points(5.0, n=16)
    left = P[:, 0] / P[:, 2] * CAM.fx + CAM.cx < CAM.cx
    P[left] *= 2.0 / 5.0
    ends = free_space_rays(P, np.eye(4), CAM)
    u = ends[:, 0] / ends[:, 2] * CAM.fx + CAM.cx
    assert np.all(ends[u < CAM.cx, 2] < 2.0)
    assert np.all(ends[:, 2] < 5.0)


def test_no_bridge_rays_when_disabled():
    P = _wall_points(5.0, n=16)
    left = P[:, 0] / P[:, 2] * CAM.fx + CAM.cx < CAM.cx
    P[left] *= 2.0 / 5.0
    with_b = free_space_rays(P, np.eye(4), CAM)
    without = free_space_rays(P, np.eye(4), CAM, bridge_shrink=0.0)
    assert len(with_b) > len(without)


@settings(max_examples=10, deadline=None)
@given(depth=st.floats(1.0, 6.0), seed=st.integers(0, 2**31 - 1),
       yaw=st.floats(-np.pi, np.pi), tx=st.floats(-3, 3))
def test_rays_stay_in_front_of_a_noisy_wall_in_any_pose(depth, seed, yaw, tx):
    rng = np.random.default_rng(seed)
    P = _wall_points(depth, rng=rng, jitter=0.01 * depth)
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T[:3, 3] = [tx, 0.5, -1.0]
    ends = free_space_rays(P @ T[:3, :3].T + T[:3, 3], T, CAM)
    back = (ends - T[:3, 3]) @ T[:3, :3]  # camera frame again
    assert np.all(back[:, 2] < depth * 0.99 - 0.1)


def test_too_few_points_give_no_rays():
    assert free_space_rays(np.zeros((3, 3)) + [0, 0, 2.0], np.eye(4), CAM).shape == (0, 3)
    with pytest.raises(ExploreError, match=r"points_world must be \(n, 3\), got \(5, 2\)"):
        free_space_rays(np.zeros((5, 2)), np.eye(4), CAM)
