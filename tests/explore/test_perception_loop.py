"""The loop's SLAM perception across a loop closure: the alignment window follows the corrected poses."""

import numpy as np
import pytest

pytestmark = pytest.mark.slow


def test_a_loop_closure_realigns_the_window_at_the_corrected_poses():
    from geoexplore.explore.perception import SlamPerception
    from geoexplore.geometry import ARDRONE_FRONT
    from geoexplore.geometry.transforms import T_BODY_CAM
    from geoexplore.sim import load_world, make_renderer
    from geoexplore.sim.patterns import PatternConfig, pattern_trajectory

    world = load_world("room")
    traj = pattern_trajectory("orbit", world, PatternConfig(speed=0.5, rate_hz=20.0))
    n = len(traj.timestamps)
    idx = np.r_[np.arange(n), np.arange(n // 4)]  # one and a quarter laps: the start is seen again
    T_wc = traj.poses_se3[idx] @ T_BODY_CAM
    perception = SlamPerception(ARDRONE_FRONT, world.omega)
    renderer = make_renderer(world, ARDRONE_FRONT)
    checked, errors = [], []
    try:
        for k, T in enumerate(T_wc):
            stamp = k / 20.0
            before = perception.slam.pose_corrections
            res = perception.track(stamp, renderer.render(T).grey, T[:3, 3], 0.0)
            if res.T_world_body is not None:
                errors.append(float(np.linalg.norm((res.T_world_body @ T_BODY_CAM)[:3, 3] - T[:3, 3])))
            if perception.slam.pose_corrections != before:
                stamps, slam_xyz, ref_xyz = perception.align.pairs()
                tr = perception.slam.recent_trajectory(float(stamps[0]))
                at = {round(float(t), 6): p for t, p in zip(tr.timestamps, tr.positions_xyz)}
                corrected = np.array([at[round(float(t), 6)] for t in stamps])
                checked.append((len(stamps), float(np.abs(slam_xyz - corrected).max()),
                                float(np.sqrt(np.mean(np.sum((perception.sim3.apply(slam_xyz) - ref_xyz) ** 2, 1))))))
    finally:
        renderer.close()
    print(f"loops {perception.slam.loops}, realigned {perception.n_realigned}, windows {checked}, "
          f"pose error median {np.median(errors):.4f} m, max {np.max(errors):.4f} m")
    assert perception.slam.loops >= 1 and perception.n_realigned == perception.slam.pose_corrections
    for n_pairs, stale, residual in checked:
        # the window holds the frames' corrected positions, and the Sim(3) fits them
        assert n_pairs >= 40 and stale < 1e-9 and residual < 0.02
    assert np.max(errors) < 0.1
