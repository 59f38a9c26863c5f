"""End to end: the SLAM system loses a map, starts another, and merges the two when it sees the first map's place."""

import numpy as np
import pytest

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("gba_lag", [None, 0], ids=["gba-beside-tracking", "gba-at-the-merge"])
def test_new_map_after_blackout_is_merged_into_the_first_map(gba_lag):
    from geoexplore.geometry import ARDRONE_FRONT, umeyama
    from geoexplore.geometry.transforms import T_BODY_CAM
    from geoexplore.sim import load_world, make_renderer
    from geoexplore.sim.patterns import PatternConfig, pattern_trajectory
    from geoexplore.slam.config import LoopConfig, SlamConfig
    from geoexplore.slam.system import Slam

    world = load_world("room")
    traj = pattern_trajectory("orbit", world, PatternConfig(speed=0.5, rate_hz=20.0))
    # 8 s of orbit, 3.5 s of black frames (relocalisation gives up, a new map starts), the same 8 s again
    idx = np.r_[np.arange(160), -np.ones(70, int), np.arange(160)]
    T_wc = traj.poses_se3 @ T_BODY_CAM
    renderer = make_renderer(world, ARDRONE_FRONT)
    loop = LoopConfig() if gba_lag is None else LoopConfig(global_ba_lag_frames=gba_lag)
    slam = Slam(ARDRONE_FRONT, SlamConfig(seed=0, loop=loop))
    black = np.zeros((ARDRONE_FRONT.height, ARDRONE_FRONT.width), np.uint8)
    try:
        for k, i in enumerate(idx):
            slam.track(black if i < 0 else renderer.render(T_wc[i]).grey, k / 20.0)
    finally:
        renderer.close()
    slam.sync()
    st = slam.stats()
    assert st["maps"] == 2 and st["merges"] == 1
    if gba_lag is None:  # the merge's global BA ran beside tracking, like a loop's, and landed after its lag
        gba = slam.loop_closer.last_gba
        assert st["global_ba"]["count"] >= 1 and gba["ok"]
        assert gba["lag_frames"] == loop.global_ba_lag(gba["observations"]) >= 40 and gba["frames"] >= 40
    else:  # at the merge, inside the atlas
        assert st["global_ba"]["count"] == 0 and not slam.loop_closer.last_gba
    # after the merge both flights live in one frame: one Sim(3) fits all their frames
    tr = slam.trajectory()
    true = {round(k / 20.0, 4): T_wc[i, :3, 3] for k, i in enumerate(idx) if i >= 0}
    Q = np.array([true[round(float(t), 4)] for t in tr.timestamps])
    first = tr.timestamps < 160 / 20.0
    assert first.sum() > 100 and (~first).sum() > 100
    S = umeyama(tr.positions_xyz, Q)
    rmse = float(np.sqrt(np.mean(np.sum((S.apply(tr.positions_xyz) - Q) ** 2, axis=1))))
    assert rmse < 0.02, rmse
