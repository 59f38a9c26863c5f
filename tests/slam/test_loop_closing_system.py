"""End to end: the SLAM system on a rendered orbit that revisits its start, with and without loop closing,
then relocalisation of rendered views in the saved and reloaded map."""

import numpy as np
import pytest

pytestmark = pytest.mark.slow


def run_orbit(with_loops: bool, gba_lag: int | None = None, reloc: bool = True, keep: dict | None = None):
    """Run the orbit; ``gba_lag`` sets ``LoopConfig.global_ba_lag_frames``; ``keep`` receives the trajectory,
    the map points and what the last global BA did."""
    from dataclasses import replace

    from geoexplore.geometry import ARDRONE_FRONT, umeyama
    from geoexplore.geometry.transforms import T_BODY_CAM
    from geoexplore.sim import load_world, make_renderer
    from geoexplore.sim.patterns import PatternConfig, pattern_trajectory
    from geoexplore.slam.config import SlamConfig
    from geoexplore.slam.system import Slam

    world = load_world("room")
    traj = pattern_trajectory("orbit", world, PatternConfig(speed=0.5, rate_hz=20.0))
    n = len(traj.timestamps)
    idx = np.r_[np.arange(n), np.arange(n // 4)]  # one and a quarter laps: the start is seen again
    T_wc = traj.poses_se3[idx] @ T_BODY_CAM
    stamps = np.arange(len(idx)) / 20.0
    renderer = make_renderer(world, ARDRONE_FRONT)
    config = SlamConfig(seed=0, loop_closing=with_loops)
    if gba_lag is not None:
        config = replace(config, loop=replace(config.loop, global_ba_lag_frames=gba_lag))
    slam = Slam(ARDRONE_FRONT, config)
    closed = []
    wrapped = {"closer": None}

    def record_loops():
        """Record what the system's loop closer does (a new map gets a new closer)."""
        closer = slam.loop_closer
        if closer is None or closer is wrapped["closer"]:
            return
        process = closer.process

        def recording(kf):
            res = process(kf)
            if res:
                closed.append(res)
            return res

        closer.process = recording
        wrapped["closer"] = closer

    reloc_err = []
    try:
        for t, T in zip(stamps, T_wc):
            record_loops()
            slam.track(renderer.render(T).grey, float(t))
        slam.sync()
        tr = slam.trajectory()
        if keep is not None:
            keep.update(trajectory=tr, points=slam.map_points(),
                        gba=dict(slam.loop_closer.last_gba) if slam.loop_closer is not None else {})
        gt = {round(float(t), 4): T[:3, 3] for t, T in zip(stamps, T_wc)}
        P = tr.positions_xyz
        Q = np.array([gt[round(float(t), 4)] for t in tr.timestamps])
        S = umeyama(P, Q)
        e = np.linalg.norm(S.apply(P) - Q, axis=1)
        if with_loops and reloc:
            reloc_err = relocalise_in_saved_map(slam, renderer, T_wc[::150], S)
    finally:
        renderer.close()
    return float(np.sqrt((e**2).mean())), closed, slam.stats(), traj.path_length, reloc_err


def relocalise_in_saved_map(slam, renderer, poses, S_world_slam, tmp_dir=None):
    """Save the map, load it, and relocalise rendered views against the loaded (frozen) map."""
    import tempfile
    from pathlib import Path

    from geoexplore.slam.map_io import database_for_map, load_map, save_map
    from geoexplore.slam.relocalization import relocalize

    with tempfile.TemporaryDirectory() as d:
        path = save_map(Path(d) / "map.npz", slam.map, slam.K)
        m, meta = load_map(path)
    assert len(m.keyframes) == len(slam.map.keyframes) and len(m.points) == len(slam.map.points)
    db = database_for_map(m)
    errs = []
    for i, T in enumerate(poses):
        f = slam.extractor(renderer.render(T).grey)
        res = relocalize(f, m, db, meta["K"], seed=i)
        if not res:
            errs.append(np.inf)
            continue
        c_slam = np.linalg.inv(res.T_cam_world)[:3, 3]
        errs.append(float(np.linalg.norm(S_world_slam.apply(c_slam[None])[0] - T[:3, 3])))
    return errs


def test_orbit_closes_its_loop_and_the_ate_drops():
    ate_on, closed, stats, length, reloc_err = run_orbit(True)
    ate_off, _, stats_off, _, _ = run_orbit(False)
    print(f"ATE loop closing on {ate_on:.4f} m, off {ate_off:.4f} m, path {length:.1f} m; loops "
          f"{[(r.kf_id, r.loop_kf_id, round(r.S_cur_loop.s, 4), r.n_matches) for r in closed]}; "
          f"relocalisation errors {np.round(reloc_err, 4).tolist()} m; {stats}")
    assert len(closed) >= 1 and stats["loops"] == len(closed) and stats_off["loops"] == 0
    assert closed[0].loop_kf_id < 10  # matched against the start of the orbit
    assert stats["tracked"] >= 0.95 * (stats["frames"] - stats["init_frame"])
    assert ate_on <= 0.01 * length
    assert ate_on < ate_off
    # views along the orbit relocalise in the saved and reloaded map, within 5 cm of the truth
    assert len(reloc_err) >= 4 and np.mean(np.isfinite(reloc_err)) >= 0.75
    assert np.median(reloc_err) < 0.05


def test_global_ba_beside_tracking_is_reproducible_and_lag_0_runs_it_at_the_loop():
    from geoexplore.slam.config import LoopConfig

    runs = [{}, {}, {}]
    ate, closed, stats, length, _ = run_orbit(True, reloc=False, keep=runs[0])  # the default: beside tracking
    run_orbit(True, reloc=False, keep=runs[1])
    ate_sync, closed_sync, _, _, _ = run_orbit(True, gba_lag=0, reloc=False, keep=runs[2])
    print(f"ATE global BA beside tracking {ate:.4f} m, at the loop {ate_sync:.4f} m; {runs[0]['gba']}")
    a, b, sync = runs
    assert len(closed) >= 1 and stats["global_ba"]["count"] == len(closed)
    # the GBA landed by frame count, at least 40 frames and 1.5 per 1000 observations late (the end of the
    # run comes later), and moved what was made meanwhile
    lag = a["gba"]["lag_frames"]
    assert lag == LoopConfig().global_ba_lag(a["gba"]["observations"]) >= 40
    assert a["gba"]["ok"] and a["gba"]["frames"] >= lag and a["gba"]["propagated_keyframes"] > 0
    # the same seed, the same bits: where and how fast the GBA ran did not shape the run
    assert np.array_equal(a["trajectory"].timestamps, b["trajectory"].timestamps)
    assert np.array_equal(a["trajectory"].poses_se3, b["trajectory"].poses_se3)
    assert np.array_equal(a["points"], b["points"])
    # lag 0 is the synchronous GBA: applied inside the loop's correction, nothing made meanwhile
    assert len(closed_sync) >= 1 and sync["gba"]["ok"] and "frames" not in sync["gba"]
    assert sync["gba"]["propagated_keyframes"] == 0
    assert not np.array_equal(sync["trajectory"].poses_se3[-50:], a["trajectory"].poses_se3[-50:])
    assert ate <= 0.01 * length and ate_sync <= 0.01 * length
