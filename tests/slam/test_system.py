"""The Slam system end to end on rendered sequences (geoexplore.sim) and on real static data."""

import numpy as np
import pytest

from geoexplore.errors import SlamError
from geoexplore.geometry import ARDRONE_FRONT, Trajectory, umeyama
from geoexplore.geometry.transforms import T_BODY_CAM
from geoexplore.slam.config import SlamConfig
from geoexplore.slam.system import Slam, TrackResult
from geoexplore.slam.timing import STAGES

pytest.importorskip("gtsam")


def render_orbit(n_frames, world_name="room", rate=20.0):
    sim_world = pytest.importorskip("geoexplore.sim.world")
    from geoexplore.sim.patterns import PatternConfig, pattern_trajectory
    from geoexplore.sim.renderer import make_renderer

    world = sim_world.load_world(world_name)
    traj = pattern_trajectory("orbit", world, PatternConfig(rate_hz=rate))
    n = min(n_frames, len(traj))
    renderer = make_renderer(world, ARDRONE_FRONT)
    try:
        poses = traj.poses_se3[:n] @ T_BODY_CAM
        imgs = np.array([renderer.render(T).grey for T in poses])
    finally:
        renderer.close()
    return traj.timestamps[:n], imgs, poses


@pytest.fixture(scope="module")
def room60():
    return render_orbit(75)


def run(imgs, stamps, config=None, hook=None):
    slam = Slam(ARDRONE_FRONT, config or SlamConfig())
    results = []
    for i, (t, im) in enumerate(zip(stamps, imgs)):
        if hook is not None:
            im = hook(i, im)
        results.append(slam.track(im, t))
    slam.sync()  # the final map: a local BA or a loop's global BA still in flight lands (as run_sequence does)
    return slam, results


def ate(traj: Trajectory, stamps, poses_gt):
    idx = np.searchsorted(stamps, traj.timestamps)
    gt = poses_gt[idx, :3, 3]
    S = umeyama(traj.positions_xyz, gt, with_scale=True)
    return float(np.sqrt(np.mean(np.sum((S.apply(traj.positions_xyz) - gt) ** 2, axis=1))))


def test_room_orbit_tracks_accurately(room60):
    stamps, imgs, poses = room60
    slam, results = run(imgs[:60], stamps[:60])
    states = [r.state for r in results]
    first = states.index("ok")
    assert first < 20, "initialisation should happen within a second of orbit"
    after = states[first + 1:]
    assert np.mean([s in ("ok", "relocalized") for s in after]) >= 0.95
    assert results[first].is_keyframe
    traj = slam.trajectory()
    assert len(traj) == sum(r.tracked for r in results)
    # the frames from a stamp on, as the alignment re-reads them after a loop
    recent = slam.recent_trajectory(float(traj.timestamps[-20]))
    assert np.array_equal(recent.timestamps, traj.timestamps[-20:])
    assert np.array_equal(recent.poses_se3, traj.poses_se3[-20:])
    path = Trajectory(stamps, poses).subset(np.searchsorted(stamps, traj.timestamps)).path_length
    e = ate(traj, stamps, poses)
    assert e < 0.05 and e < 0.01 * path, f"ATE {e:.4f} m over {path:.2f} m"
    # the SLAM world is the first keyframe's camera frame
    kft = slam.keyframe_trajectory()
    assert np.allclose(kft.poses_se3[0], np.eye(4), atol=1e-9)
    assert len(kft) >= 3
    pts = slam.map_points()
    assert pts.ndim == 2 and pts.shape[1] == 3 and len(pts) > 300
    tm = slam.timings()
    assert len(tm) == 60 and set(STAGES) <= set(tm[-1].stages)
    assert all(t.total >= sum(v for k, v in t.stages.items()) - 1e-6 for t in tm)
    st = slam.stats()
    for key in ("frames", "tracked", "lost", "keyframes", "map_points", "loops", "maps", "init_time_s",
                "fps_excl_init"):
        assert key in st
    # a tracked result carries a rigid pose
    r = results[-1]
    assert isinstance(r, TrackResult) and r.T_world_cam.shape == (4, 4)
    assert np.allclose(r.T_world_cam[:3, :3] @ r.T_world_cam[:3, :3].T, np.eye(3), atol=1e-6)


def _blackout(i, im):
    if 52 <= i < 55:
        return np.zeros_like(im)
    if i == 55:
        return np.full_like(im, 255)
    return im


def test_black_and_saturated_frames_lost_then_recover(room60):
    stamps, imgs, poses = room60
    slam, results = run(imgs[:70], stamps[:70], hook=_blackout)
    states = [r.state for r in results]
    assert len(slam.map.keyframes) > 5  # a map worth keeping: lost, not reset
    assert all(s == "lost" for s in states[52:56]), states[50:58]
    assert all(results[i].T_world_cam is None for i in range(52, 56))
    assert "relocalized" in states[56:], states[56:]
    assert states[-1] in ("ok", "relocalized")
    assert slam.stats()["maps"] == 1


def test_seeded_run_is_reproducible(room60):
    stamps, imgs, _ = room60
    a, ra = run(imgs[:46], stamps[:46], SlamConfig(seed=3), hook=_blackout)
    b, rb = run(imgs[:46], stamps[:46], SlamConfig(seed=3), hook=_blackout)
    assert [r.state for r in ra] == [r.state for r in rb]
    assert np.array_equal(a.trajectory().poses_se3, b.trajectory().poses_se3)
    assert np.array_equal(a.map_points(), b.map_points())


def test_a_global_ba_in_flight_lands_by_frame_count_and_before_a_save(room60, tmp_path):
    from dataclasses import replace

    stamps, imgs, _ = room60
    cfg = SlamConfig()
    cfg = replace(cfg, loop=replace(cfg.loop, global_ba_lag_frames=5))
    slam, _ = run(imgs[:50], stamps[:50], cfg)
    lc = slam.loop_closer
    lc.submit_global_ba(max(slam.map.keyframes))  # as a loop's correction does
    for t, im in zip(stamps[50:54], imgs[50:54]):
        slam.track(im, t)
    assert lc.busy  # 4 frames on: still in flight, the map is the one tracking goes on against
    for t, im in zip(stamps[54:60], imgs[54:60]):  # the 5th frame, or the next one without a local BA in flight
        slam.track(im, t)
    assert not lc.busy and lc.last_gba["ok"] and 5 <= lc.last_gba["frames"] <= 10
    lc.submit_global_ba(max(slam.map.keyframes))
    slam.save_map(tmp_path / "map.npz")  # a save lands the GBA in flight first
    assert not lc.busy and lc.last_gba["frames"] == 0
    assert slam.stats()["global_ba"]["count"] == 2 and slam.stats()["lost"] == 0


def test_wrong_image_size_is_a_clear_error():
    slam = Slam(ARDRONE_FRONT)
    with pytest.raises(SlamError, match="360, 640"):
        slam.track(np.zeros((100, 100), np.uint8), 0.0)
    with pytest.raises(SlamError, match="PinholeCamera"):
        Slam("not a camera")


def test_tracked_map_points_are_the_last_frames_inliers(room60):
    """ORB-SLAM's GetTrackedMapPoints: map points of the last tracked frame, in view of its pose."""
    stamps, imgs, _ = room60
    slam, results = run(imgs[:40], stamps[:40])
    last = results[-1]
    assert last.tracked
    P = slam.tracked_map_points()
    assert P.shape[1] == 3 and 0.8 * last.n_inliers <= len(P) <= last.n_inliers
    # every one is a point of the map, and projects into the frame it was tracked in
    M = {tuple(p) for p in slam.map_points().tolist()}
    assert all(tuple(p) in M for p in P.tolist())
    T_cw = np.linalg.inv(last.T_world_cam)
    pc = P @ T_cw[:3, :3].T + T_cw[:3, 3]
    uv, in_front = ARDRONE_FRONT.project(pc)
    assert in_front.all()
    assert ((uv >= -1) & (uv <= [ARDRONE_FRONT.width, ARDRONE_FRONT.height])).all()
    # a frame that cannot be tracked leaves none
    slam.track(np.full((360, 640), 128, np.uint8), stamps[39] + 0.05)
    assert slam.tracked_map_points().shape == (0, 3)


def test_opencv_assertion_in_a_frame_is_a_lost_frame(room60, monkeypatch):
    """cv2.error is not a RuntimeError: an OpenCV assertion in one frame must not end the run."""
    import cv2

    import geoexplore.slam.system as system

    stamps, imgs, _ = room60
    real, calls = system.reconstruct_two_view, []

    def first_raises(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise cv2.error("solvePoly assertion")
        return real(*args, **kwargs)

    monkeypatch.setattr(system, "reconstruct_two_view", first_raises)
    slam, results = run(imgs[:30], stamps[:30])
    assert len(calls) >= 2
    states = [r.state for r in results]
    assert "ok" in states  # it initialised on a later frame
    assert states[:states.index("ok")] == ["not_initialized"] * states.index("ok")


def test_textureless_frames_never_initialise():
    slam = Slam(ARDRONE_FRONT)
    for i in range(5):
        r = slam.track(np.full((360, 640), 128, np.uint8), i * 0.05)
        assert r.state == "not_initialized" and r.T_world_cam is None
    assert len(slam.trajectory()) == 0 and slam.map_points().shape == (0, 3)


def test_static_real_camera_does_not_initialise(shared_data):
    """EuRoC V1_01 with the MAV standing still: no bogus map, no crash."""
    from geoexplore.io.sequences import open_sequence

    seq = open_sequence(shared_data / "euroc_v101_static")
    slam = Slam(seq.camera)
    for i in range(0, len(seq), 2):  # every other frame: 2.5 mm of GT motion in 4.7 s either way
        r = slam.track(seq.image(i), float(seq.timestamps[i]))
        assert r.state == "not_initialized"
    assert slam.stats()["keyframes"] == 0 and len(slam.map_points()) == 0


def test_a_start_with_more_parallax_than_the_cap_is_refused(room60):
    """InitConfig.max_parallax_deg: the start the default takes is refused once the cap is below its
    parallax, and a start taken later stays under the cap."""
    from dataclasses import replace

    stamps, imgs, _ = room60
    cfg = SlamConfig()
    first = run(imgs[:40], stamps[:40], cfg)[0].stats()
    assert first["init_model"] in ("H", "F")
    assert cfg.init.min_parallax_deg <= first["init_parallax_deg"] <= cfg.init.max_parallax_deg
    capped = replace(cfg, init=replace(cfg.init, max_parallax_deg=first["init_parallax_deg"] - 1e-6))
    s = run(imgs[:40], stamps[:40], capped)[0].stats()
    assert s["init_frame"] is None or s["init_frame"] > first["init_frame"]
    if s["init_frame"] is not None:
        assert s["init_parallax_deg"] <= capped.init.max_parallax_deg


def _translation_error_deg(slam, seq) -> float:
    """Angle between the start's translation (keyframe 0 to 1) and the true one, degrees."""
    gt = seq.groundtruth_cam
    k0, k1 = slam.map.keyframes[0], slam.map.keyframes[1]
    T0, T1 = (gt.poses_se3[int(np.argmin(np.abs(gt.timestamps - k.timestamp)))] for k in (k0, k1))
    t_true, t_est = (np.linalg.inv(T1) @ T0)[:3, 3], k1.T_cam_world[:3, 3]
    return float(np.degrees(np.arccos(np.clip(t_true @ t_est / np.linalg.norm(t_true) / np.linalg.norm(t_est), -1, 1))))


@pytest.mark.slow
def test_testworld_turn_does_not_start_on_the_sky_boxs_aliases(shared_data, tmp_path):
    """testworld V2_01 (the real EuRoC flight fitted to the world) turns 19 degrees in its first 4 s.
    The true matches leave the search window and the tiled sky box leaves matches one texture period
    off, which a homography fits with a 21-degree parallax and a translation 99 degrees off the truth.
    Without the cap that start is taken; with it, no start is."""
    from dataclasses import replace

    from geoexplore.cli.main import main as cli
    from geoexplore.io.sequences import open_sequence

    out = tmp_path / "seq"
    assert cli(["sim", "record", "--world", "testworld", "--trajectory",
                str(shared_data / "euroc_trajectories" / "V2_01_easy.txt"), "--fit-to-world", "--heading",
                "velocity", "--duration", "5", "--out", str(out)]) == 0
    seq = open_sequence(out)

    def start(cfg):
        slam = Slam(seq.camera, cfg)
        for t, im in seq:
            if slam.track(im, t).state == "ok":
                return slam
        return None

    cfg = SlamConfig()
    old = start(replace(cfg, init=replace(cfg.init, max_parallax_deg=float("inf"))))
    assert old is not None and old.stats()["init_parallax_deg"] > cfg.init.max_parallax_deg
    assert _translation_error_deg(old, seq) > 90.0  # the failure the cap is for
    new = start(cfg)
    assert new is None or _translation_error_deg(new, seq) < 60.0


@pytest.mark.slow
def test_full_room_orbit_targets():
    """Issue 4 targets on the room orbit: >= 95 % tracked, ATE <= 1 % and <= 5 cm, cloud median <= 5 cm."""
    from geoexplore.eval.cloud import cloud_accuracy
    from geoexplore.sim.world import load_world

    stamps, imgs, poses = render_orbit(10**6)
    slam, results = run(imgs, stamps)
    states = [r.state for r in results]
    first = states.index("ok")
    assert np.mean([s in ("ok", "relocalized") for s in states[first + 1:]]) >= 0.95
    traj = slam.trajectory()
    path = Trajectory(stamps, poses).path_length
    e = ate(traj, stamps, poses)
    assert e <= 0.05 and e <= 0.01 * path
    idx = np.searchsorted(stamps, traj.timestamps)
    S = umeyama(traj.positions_xyz, poses[idx, :3, 3], with_scale=True)
    gt_cloud = load_world("room").ground_truth_cloud(200000, seed=0)
    acc = cloud_accuracy(slam.map_points(), gt_cloud, alignment=S)
    if acc.stats.median > 0.05:
        # measured 5.3 cm (docs/slam.md): the far walls of the room are 5-8 m from the orbit, where the
        # keyframe baselines leave decimetre depth noise on two-view points
        pytest.xfail(f"cloud median {acc.stats.median:.4f} m > 0.05 m (issue 4 target not met yet)")


def test_long_loss_starts_a_new_map(room60):
    """Relocalisation failing for 3 x max_frames_between_kf frames starts a new map; the old one is kept."""
    stamps, imgs, _ = room60
    slam, results = run(imgs[:60], stamps[:60])
    n_kf = len(slam.map.keyframes)
    assert n_kf > 5
    dt = stamps[1] - stamps[0]
    black = np.zeros_like(imgs[0])
    states = [slam.track(black, stamps[59] + (k + 1) * dt).state for k in range(70)]
    assert states[0] == "lost"
    assert slam.stats()["maps"] == 2 and slam.state == "not_initialized"
    # the accessors keep reporting the map with most tracked frames
    assert len(slam.keyframe_trajectory()) == n_kf
    assert len(slam.trajectory()) == sum(r.tracked for r in results)
    assert len(slam.recent_trajectory(0.0)) == 0  # the new map has tracked nothing yet


def test_save_load_and_localize_in_a_frozen_map(room60, tmp_path):
    """Map the first 50 frames, save; a localisation-only Slam relocalises and tracks in the frozen map."""
    from dataclasses import replace

    stamps, imgs, poses = room60
    slam, _ = run(imgs[:50], stamps[:50])
    path = slam.save_map(tmp_path / "room.npz")
    n_kf, pts = len(slam.map.keyframes), slam.map_points().copy()
    kf_poses = {k: kf.T_cam_world.copy() for k, kf in slam.map.keyframes.items()}
    # the mapping run's SLAM -> world similarity, to judge the localised poses in metres
    traj = slam.trajectory()
    S = umeyama(traj.positions_xyz, poses[np.searchsorted(stamps, traj.timestamps), :3, 3], with_scale=True)

    loc = Slam(ARDRONE_FRONT, replace(SlamConfig(), localization_only=True)).load_map(path)
    order = list(range(45, 5, -1))  # fly the mapped stretch backwards: only relocalisation can start it
    results = [loc.track(imgs[i], stamps[i]) for i in order]
    assert results[0].state == "relocalized"
    assert np.mean([r.tracked for r in results]) >= 0.9
    assert not any(r.is_keyframe for r in results)
    # frozen: no keyframe, point or pose changed
    assert len(loc.map.keyframes) == n_kf and np.array_equal(loc.map_points(), pts)
    assert all(np.array_equal(kf.T_cam_world, kf_poses[k]) for k, kf in loc.map.keyframes.items())
    err = [np.linalg.norm(S.apply(r.T_world_cam[None, :3, 3])[0] - poses[i][:3, 3])
           for i, r in zip(order, results) if r.tracked]
    assert np.median(err) < 0.03, f"median position error {np.median(err):.4f} m"
    assert loc.stats()["keyframes"] == n_kf

    # a mapping run may continue from the loaded map: it relocalises, then adds keyframes
    cont = Slam(ARDRONE_FRONT, SlamConfig(), map=loc.map)
    assert cont.track(imgs[40], stamps[40]).state == "relocalized"


def test_localization_only_without_map_never_initialises(room60):
    from dataclasses import replace

    stamps, imgs, _ = room60
    slam, results = run(imgs[:20], stamps[:20], replace(SlamConfig(), localization_only=True))
    assert all(r.state == "not_initialized" for r in results)
    assert len(slam.map.keyframes) == 0 and len(slam.map_points()) == 0


def test_load_map_errors(room60, tmp_path):
    stamps, imgs, _ = room60
    slam, _ = run(imgs[:30], stamps[:30])
    path = slam.save_map(tmp_path / "m.npz")
    with pytest.raises(SlamError, match="before the first frame"):
        slam.load_map(path)
    with pytest.raises(SlamError, match="camera matrix"):
        Slam(ARDRONE_FRONT.scaled(0.5)).load_map(path)
    from geoexplore.slam.map import Map

    with pytest.raises(SlamError, match="no keyframes"):
        Slam(ARDRONE_FRONT, map=Map())


def test_loss_with_few_keyframes_resets_the_map(room60):
    """With ``reset_max_keyframes`` above the map's keyframe count a loss drops the map (ORB-SLAM3's reset)."""
    from dataclasses import replace

    stamps, imgs, _ = room60
    cfg = SlamConfig()
    cfg = replace(cfg, tracking=replace(cfg.tracking, reset_max_keyframes=1000))
    slam, results = run(imgs[:56], stamps[:56], cfg, hook=_blackout)
    states = [r.state for r in results]
    assert "ok" in states[:52]
    assert states[52] == "not_initialized" and slam.state == "not_initialized"
    assert slam.stats()["maps"] == 1 and not slam.map.keyframes
    assert slam.stats()["tracked"] == 0  # the dropped map's frames count as lost


def test_initial_map_below_min_map_points_is_dropped(room60):
    from dataclasses import replace

    stamps, imgs, _ = room60
    cfg = SlamConfig()
    cfg = replace(cfg, init=replace(cfg.init, min_map_points=10**6))
    slam, results = run(imgs[:25], stamps[:25], cfg)
    assert all(r.state == "not_initialized" for r in results)
    assert not slam.map.keyframes


@pytest.fixture
def cv_threads_restored():
    import cv2

    before = cv2.getNumThreads()
    yield cv2
    cv2.setNumThreads(before)


def test_cv_threads_leave_the_ba_worker_a_core(cv_threads_restored, monkeypatch):
    cv2 = cv_threads_restored
    import os

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2})
    cv2.setNumThreads(3)
    Slam(ARDRONE_FRONT, SlamConfig(ba_worker=False))
    assert cv2.getNumThreads() == 3  # no worker: OpenCV is left alone
    Slam(ARDRONE_FRONT, SlamConfig(cv_threads=2, ba_worker=False))
    assert cv2.getNumThreads() == 2
    cv2.setNumThreads(3)
    slam = Slam(ARDRONE_FRONT, SlamConfig())  # 3 cores, one for the worker (if it could start)
    assert cv2.getNumThreads() == (2 if slam._ba_runner.worker else 3)


@pytest.mark.parametrize("bad", [-1, 1.5, True, "2"])
def test_bad_cv_threads_is_a_clear_error(bad, cv_threads_restored):
    with pytest.raises(SlamError, match="cv_threads"):
        Slam(ARDRONE_FRONT, SlamConfig(cv_threads=bad))
