"""The exploration loop: short oracle runs in the room, determinism, report files, faults, custom planners."""

import json

import numpy as np
import pytest

from geoexplore.errors import ExploreError, InputFormatError, SimError
from geoexplore.explore import ExploreConfig, Explorer, run_exploration
from geoexplore.explore.oracle import Scan
from geoexplore.explore.report import FILES, REQUIRED_FIELDS
from geoexplore.messages import VelocityCommand
from geoexplore.planning.policies import make_planner, register_planner
from geoexplore.planning.snapshot import PlanFailure, TrackingStatus

SHORT = ExploreConfig(world="room", mode="oracle", max_time_s=3.0, seed=3)


@pytest.fixture(scope="module")
def room():
    from geoexplore.sim import load_world

    return load_world("room")


@pytest.fixture(scope="module")
def short_run(tmp_path_factory, room):
    out = tmp_path_factory.mktemp("explore") / "run"
    return run_exploration(SHORT, out_dir=out, world=room)


def test_short_oracle_run_writes_every_file_and_field(short_run):
    d = short_run.data
    for k in REQUIRED_FIELDS:
        assert k in d, k
    assert d["terminated"] == "timeout" and not d["interrupted"]
    assert d["sim_time_s"] == pytest.approx(3.0)
    assert d["collisions"] == 0
    assert 0.02 < d["coverage"] < 1.0
    assert 0.0 < d["surface_coverage"] <= 1.0
    assert d["ate_rmse_m"] == 0.0  # oracle mode flies by the true pose
    assert d["path_length_m"] > 0.3  # it flew somewhere in 3 s
    assert d["reward"] > 0
    for f in FILES:
        assert (short_run.out_dir / f).stat().st_size > 0, f
    on_disk = json.loads((short_run.out_dir / "report.json").read_text())
    assert on_disk["coverage"] == d["coverage"]
    rows = (short_run.out_dir / "coverage.csv").read_text().splitlines()
    assert rows[0].startswith("t_s,coverage") and len(rows) >= 4
    cov = [float(r.split(",")[1]) for r in rows[1:]]
    assert cov[-1] >= cov[0]  # (a free voxel may later turn occupied, so not strictly monotone)
    gt = np.loadtxt(short_run.out_dir / "trajectory_gt.txt")
    assert gt.shape[1] == 8 and len(gt) == 60  # 3 s at 20 Hz, TUM rows


def test_map_files_read_back(short_run):
    from geoexplore.io import read_ply
    from geoexplore.mapping.octomap_bt import read_bt_counts

    pts = read_ply(short_run.out_dir / "map.ply")
    assert len(pts) == short_run.data["map"]["occupied_voxels"]
    counts = read_bt_counts(short_run.out_dir / "map.bt")
    assert counts is not None


def test_same_seed_same_report_bit_for_bit(short_run, tmp_path, room):
    again = run_exploration(SHORT, out_dir=tmp_path / "again", world=room)
    assert again.deterministic() == short_run.deterministic()
    for f in ("trajectory_gt.txt", "trajectory_est.txt", "coverage.csv", "map.ply"):
        assert (tmp_path / "again" / f).read_bytes() == (short_run.out_dir / f).read_bytes(), f


def test_refuses_to_overwrite(short_run):
    with pytest.raises(InputFormatError, match="exists"):
        run_exploration(SHORT, out_dir=short_run.out_dir)


def test_config_is_validated():
    with pytest.raises(ExploreError, match="mode"):
        ExploreConfig(mode="lidar")
    with pytest.raises(ExploreError, match="real-life"):
        ExploreConfig(mode="oracle", real_life=True)
    with pytest.raises(ExploreError, match="seed"):
        ExploreConfig(seed=-1)
    with pytest.raises(ExploreError, match="max_time_s"):
        ExploreConfig(max_time_s=float("nan"))
    with pytest.raises(ExploreError, match="oracle_follower"):
        ExploreConfig(oracle_follower="fast")
    with pytest.raises(ExploreError, match="landmark_obstacles"):
        ExploreConfig(landmark_obstacles=-1)


def test_oracle_flies_by_the_drone_limits_and_slam_by_the_slam_safe_ones(room):
    from dataclasses import replace

    from geoexplore.planning.follower import FollowerConfig
    from geoexplore.sim.drone import DroneConfig
    from geoexplore.slam.config import SlamConfig

    drone = DroneConfig()
    ex = Explorer(ExploreConfig(world="room", mode="oracle", max_time_s=1.0), world=room)
    fol, pc = ex.follower.config, ex.planner.config
    assert fol == FollowerConfig.without_slam(drone)
    assert (fol.yaw_rate_max, fol.yaw_rate_hover, fol.cruise_speed) == (drone.max_yaw_rate, drone.max_yaw_rate,
                                                                          drone.max_speed)
    # the tour's leg times use the limits the follower flies by, and FUEL's leg model (it yaws in flight)
    assert (pc.v_max, pc.yaw_rate_max, pc.travel_heading) == (fol.cruise_speed, fol.yaw_rate_max, False)
    old = Explorer(ExploreConfig(world="room", mode="oracle", max_time_s=1.0, oracle_follower="slam"), world=room)
    assert old.follower.config == FollowerConfig() and old.planner.config.yaw_rate_max == 1.0
    slam = Explorer(ExploreConfig(world="room", mode="slam", max_time_s=1.0), world=room)
    assert slam.follower.config == FollowerConfig() and slam.follower.config.slam_safe
    assert slam.planner.config.travel_heading and slam.planner.config.yaw_rate_max == 1.0
    # on the loop's simulated clock a loop's global BA runs at the loop (docs/slam.md, Loop closing)
    slam_cfg = slam.slam.slam.config
    assert slam_cfg.loop.global_ba_lag_frames == 0 and slam_cfg.seed == 0
    assert slam_cfg == replace(SlamConfig(), loop=replace(SlamConfig().loop, global_ba_lag_frames=0))


def test_the_opt_in_opening_sweep_climbs_turns_and_sees_more_of_the_room_early(room):
    from geoexplore.messages import VelocityCommand

    def run(sweep):
        ex = Explorer(ExploreConfig(world="room", mode="oracle", max_time_s=4.0, seed=0, coverage_period_s=0.5,
                                    oracle_opening_sweep=sweep), world=room)
        z, cmds = [], []
        while not ex.done:
            ex.step()
            z.append(float(ex.drone.position[2]))
            cmds.append(ex._planner_cmd)
        return ex, np.array(z), cmds

    off, z_off, c_off = run(False)
    on, z_on, c_on = run(True)
    assert not off.planner.config.opening_sweep and on.planner.config.opening_sweep
    assert on.planner.config.vz_max == on.follower.config.vz_max == 1.0
    assert all(c is None for c in c_off)
    sweeping = [c for c in c_on if isinstance(c, VelocityCommand)]
    assert sweeping and all(c.yaw_rate == on.planner.config.yaw_rate_max for c in sweeping)
    assert abs(z_on[-1] - 2.4) < 0.15 and z_off.max() < 2.0  # 60 % of the room's 4 m
    # turning up there sees most of the room at once (measured: 0.71 against 0.41 at 4 s)
    assert on.coverage_rows[-1][1] > off.coverage_rows[-1][1] + 0.2


def test_slam_landmarks_seen_by_enough_keyframe_scans_become_planner_obstacles():
    from geoexplore.sim.world import load_world

    ex = Explorer(ExploreConfig(world="room", mode="slam", max_time_s=1.0, landmark_obstacles=3),
                  world=load_world("room"))
    rail = np.array([[3.17, 0.27, 1.0], [3.17, 0.27, 1.3]])  # two points on the ladder's rail
    stray = np.array([[0.0, 0.0, 2.0]])  # seen once only
    for k in range(3):
        ex._count_landmarks(np.vstack([rail, stray]) if k == 0 else rail)
        obstacles = ex.snapshot(0.0, np.eye(4), False, TrackingStatus.OK).obstacles
        assert len(obstacles) == (2 if k == 2 else 0)
    np.testing.assert_array_equal(ex.map.keys_of(obstacles), ex.map.keys_of(rail))
    ex._count_landmarks(rail)  # a fourth scan adds nothing new
    assert len(ex.snapshot(0.0, np.eye(4), False, TrackingStatus.OK).obstacles) == 2


def _viewpoints_the_slam_planner_refuses(viewpoint=None):
    """Fraction of the slam-mode viewpoints, after rendered scans turning at the room's start, where the
    default slam planner's body (radius grown by the path margin) is invalid."""
    from geoexplore.explore.oracle import OraclePerception
    from geoexplore.geometry.transforms import T_BODY_CAM, yaw_matrix
    from geoexplore.sim.world import load_world

    ex = Explorer(ExploreConfig(world="room", mode="slam", max_time_s=1.0, viewpoint=viewpoint),
                  world=load_world("room"))
    oracle = OraclePerception(ex.camera, 8, 10.0, ex.max_range, 0)
    T0 = ex.drone.T_world_body
    for k, yaw in enumerate(np.radians([0.0, 60.0, 120.0, 180.0, 240.0, 300.0])):
        T = T0.copy()
        T[:3, :3] = yaw_matrix(yaw) @ T0[:3, :3]
        T_cam = T @ T_BODY_CAM
        ex._insert(oracle.scan(0.1 * k, ex.renderer.render(T_cam).depth, T_cam))
    snap = ex.snapshot(1.0, T0, False, TrackingStatus.OK)
    checker = ex.planner.bind(snap)
    vps = [v.position for f in snap.frontiers for v in f.viewpoints]
    assert len(vps) > 20
    return float(np.mean(~checker.are_states_valid(np.array(vps))))


def test_slam_viewpoints_leave_room_for_the_slam_planners_wider_body():
    from geoexplore.mapping.viewpoints import ViewpointConfig

    # the viewpoint layer's own 0.4 m clearance is narrower than the slam planner's 0.5 m body: 22 % of
    # its viewpoints here were goals the planner refused
    assert _viewpoints_the_slam_planner_refuses(ViewpointConfig()) > 0.1
    assert _viewpoints_the_slam_planner_refuses() == 0.0


def test_unknown_world_is_a_clear_error():
    with pytest.raises(SimError, match="unknown world 'atlantis'"):
        Explorer(ExploreConfig(world="atlantis", mode="oracle"))


def test_unknown_policy_is_a_clear_error():
    from geoexplore.errors import PlanningError

    with pytest.raises(PlanningError, match="unknown planner"):
        Explorer(ExploreConfig(mode="oracle", policy="teleport"))


class Spinner:
    """A user planner: turn on the spot, never plan a path (a Planner by protocol)."""

    name = "spinner"

    def __init__(self):
        self.calls = 0

    def plan(self, snapshot):
        self.calls += 1
        assert snapshot.omega is not None and snapshot.map.resolution == 0.1
        return VelocityCommand(yaw_rate=0.8)


def test_custom_planner_plugged_in_by_registry(room):
    register_planner("spinner-test", lambda config: Spinner(), overwrite=True)
    planner = make_planner("spinner-test")
    rep = run_exploration(ExploreConfig(world="room", mode="oracle", max_time_s=1.5), planner=planner, world=room)
    assert rep.data["policy"] == "spinner"
    assert planner.calls >= 29  # a reactive (command) planner is asked every step
    assert rep.data["path_length_m"] < 0.05  # it only turned
    assert rep.data["coverage"] > 0.02


class Cruiser:
    """Flies forward and sideways at a constant command and records what each snapshot says about
    the drone's speed, beside the true velocity and heading."""

    name = "cruiser"
    command = VelocityCommand(vx=0.6, vy=0.2)

    def __init__(self, drone):
        self.drone = drone
        self.seen = []

    def plan(self, snapshot):
        self.seen.append((snapshot.velocity.copy(), snapshot.commanded_velocity.copy(),
                          self.drone.velocity_world, self.drone.yaw))
        return self.command


def test_the_snapshot_carries_the_navdata_velocity_and_the_last_command_in_the_world_frame(room):
    ex = Explorer(ExploreConfig(world="room", mode="oracle", max_time_s=3.0), world=room)
    ex.planner = cruiser = Cruiser(ex.drone)
    while ex.terminated is None:
        ex.step()
    assert len(cruiser.seen) > 20
    for v_snap, _, v_true, _ in cruiser.seen:  # oracle pose: navdata's body velocity turned by it is the truth
        np.testing.assert_allclose(v_snap, v_true, atol=1e-3)  # navdata is in whole mm/s
    for _, u, _, yaw in cruiser.seen[1:]:  # the step before each plan flew the cruiser's command
        c, s = np.cos(yaw), np.sin(yaw)
        np.testing.assert_allclose(u, [0.6 * c - 0.2 * s, 0.6 * s + 0.2 * c, 0.0], atol=1e-9)
    speeds = [np.linalg.norm(v) for v, *_ in cruiser.seen]
    assert max(speeds) > 0.5 and speeds[1] < 0.5  # the drone lags its command as it speeds up


class Hopeless:
    name = "hopeless"

    def plan(self, snapshot):
        return PlanFailure("this planner never finds a path")


def test_no_reachable_frontier_ends_stuck_with_a_report(tmp_path, room):
    cfg = ExploreConfig(world="room", mode="oracle", max_time_s=30.0, stuck_after_s=1.0)
    rep = run_exploration(cfg, planner=Hopeless(), out_dir=tmp_path / "stuck", world=room)
    assert rep.data["terminated"] == "stuck"
    assert "never finds a path" in rep.data["reason"]
    assert rep.data["sim_time_s"] < 2.5
    assert (tmp_path / "stuck" / "report.json").exists()


class HopelessWithVisits(Hopeless):
    """Never finds a path; holds ``regions`` goal regions set aside, which forget_visits hands back once."""

    def __init__(self, regions):
        self.regions, self.forgotten_at = regions, []

    def forget_visits(self):
        n, self.regions = self.regions, 0
        if n:
            self.forgotten_at.append(True)
        return n


def test_a_stuck_planner_forgets_its_visited_goals_once_before_the_run_ends_stuck(tmp_path, room):
    cfg = ExploreConfig(world="room", mode="oracle", max_time_s=30.0, stuck_after_s=1.0)
    planner = HopelessWithVisits(3)
    rep = run_exploration(cfg, planner=planner, out_dir=tmp_path / "stuck", world=room)
    assert rep.data["terminated"] == "stuck" and planner.forgotten_at == [True]
    assert rep.data["planning"]["visits_forgotten"] == 3
    assert 2.0 <= rep.data["sim_time_s"] < 3.5  # one more stuck_after_s after forgetting, then the end
    plain = run_exploration(cfg, planner=Hopeless(), out_dir=tmp_path / "plain", world=room)
    assert plain.data["planning"]["visits_forgotten"] == 0 and plain.data["sim_time_s"] < 2.5


def test_ctrl_c_writes_the_report_so_far(tmp_path, room):
    def interrupt(info):
        if info.stamp >= 0.5:
            raise KeyboardInterrupt

    rep = run_exploration(ExploreConfig(world="room", mode="oracle", max_time_s=30.0), out_dir=tmp_path / "int",
                          on_step=interrupt, world=room)
    assert rep.data["interrupted"] and rep.data["terminated"] == "timeout"
    assert "interrupted" in rep.data["reason"]
    assert rep.data["sim_time_s"] == pytest.approx(0.5)
    assert (tmp_path / "int" / "report.json").exists()


def test_nan_and_outside_points_are_dropped_and_counted(room):
    ex = Explorer(ExploreConfig(world="room", mode="oracle", max_time_s=1.0), world=room)
    pts = np.array([[0.0, 0.0, 1.0], [np.nan, 0.0, 1.0], [0.0, 0.0, 4.5], [1.0, 1.0, np.inf], [2.0, 0.5, 1.5]])
    ex._insert(Scan(pts, np.array([-0.5, 0.0, 1.0]), 0.0))
    assert ex.points_dropped_nan == 2
    assert ex.points_dropped_outside == 1
    assert ex.points_inserted == 2
    assert ex.map.count_occupied() >= 1


def test_slam_that_never_initialises_ends_no_init(room):
    # the bound is shorter than the two-view initialisation needs, so it cannot succeed in time
    cfg = ExploreConfig(world="room", mode="slam", max_time_s=5.0, no_init_after_s=0.1)
    rep = run_exploration(cfg, world=room)
    assert rep.data["terminated"] == "no_init"
    assert "after 0.1 s" in rep.data["reason"]
    assert rep.data["sim_time_s"] < 0.5


@pytest.mark.slow
def test_oracle_room_target(tmp_path):
    rep = run_exploration(ExploreConfig(world="room", mode="oracle", max_time_s=120.0, seed=11))
    assert rep.data["coverage"] >= 0.95
    assert rep.data["collisions"] == 0


@pytest.mark.slow
def test_oracle_testworld_target(tmp_path):
    rep = run_exploration(ExploreConfig(world="testworld", mode="oracle", max_time_s=900.0, seed=11))
    assert rep.data["coverage"] >= 0.90
    assert rep.data["collisions"] == 0


@pytest.mark.slow
def test_slam_room_short_run_is_aligned_and_safe():
    rep = run_exploration(ExploreConfig(world="room", mode="slam", max_time_s=20.0, seed=0))
    d = rep.data
    assert d["terminated"] == "timeout"
    assert d["slam"]["alignment_scale"] is not None
    assert d["ate_rmse_m"] is not None and d["ate_rmse_m"] <= 0.10
    assert d["collisions"] == 0
    assert d["all_losses_recovered"]
    # the first ~8 s are the scripted initialisation and the alignment window: 13 % known at 20 s
    assert d["coverage"] > 0.1


@pytest.mark.slow
def test_real_life_mode_uses_no_ground_truth_and_still_aligns():
    rep = run_exploration(ExploreConfig(world="room", mode="slam", real_life=True, max_time_s=20.0, seed=0))
    d = rep.data
    assert d["slam"]["alignment_scale"] is not None
    assert d["ate_rmse_m"] is not None and d["ate_rmse_m"] <= 0.30
    assert d["collisions"] == 0


def test_a_collision_marks_the_contact_in_the_map(room):
    ex = Explorer(ExploreConfig(world="room", mode="oracle", max_time_s=1.0), world=room)
    T = ex.drone.T_world_body
    ex._bumper_scan(T, VelocityCommand(vx=0.5), 0.0)  # the start faces +x: the contact is 0.3 m ahead
    contact = T[:3, 3] + np.array([0.25 + 0.05, 0.0, 0.0])
    assert ex.map.state_at(contact[None])[0] == 1
    assert ex.map.log_odds_at(contact[None])[0] > 2.0  # three hits: a few rays through it do not clear it


def test_real_life_starts_landed_and_takes_off(room):
    from geoexplore.messages import DroneState

    ex = Explorer(ExploreConfig(world="room", mode="slam", real_life=True, max_time_s=2.0), world=room)
    assert ex.drone.state is DroneState.LANDED
    assert ex.drone.altitude() < 0.01  # on the floor below the world's start
    assert np.allclose(ex.drone.position[:2], room.start_position[:2])
    assert ex.phase == "takeoff"
    for _ in range(4):
        ex.step()
    assert ex.drone.state is DroneState.TAKING_OFF and ex.phase == "takeoff"
    assert ex.dead_reckoning.position[2] > ex.start_pose[2, 3]  # navdata reports the climb


#: Drone attributes that are ground truth (navdata, the bumper and the altimeter are the sensors).
_TRUTH = ("T_world_body", "position", "yaw", "velocity_world", "velocity_body", "pose")
#: The loop's only readers of the true pose in real-life mode: the camera's rendering and the report's logs.
_ALLOWED_TRUTH_READERS = {"Explorer._render", "Explorer._record_truth", "Explorer._record_path"}


def _guarded_drone_class():
    import collections
    import os
    import sys

    from geoexplore.sim.drone import Drone

    class GuardedDrone(Drone):
        readers: collections.Counter = collections.Counter()

    def guard(name):
        attr = getattr(Drone, name)

        def reader(self, *a):
            f = sys._getframe(1)
            if not f.f_code.co_filename.endswith(os.path.join("sim", "drone.py")):
                GuardedDrone.readers[f.f_code.co_qualname] += 1
            return attr.fget(self) if isinstance(attr, property) else attr(self, *a)

        return property(reader) if isinstance(attr, property) else reader

    for n in _TRUTH:
        setattr(GuardedDrone, n, guard(n))
    return GuardedDrone


def test_truth_guard_sees_a_forbidden_read(room):
    # the guard itself can fail: a read from outside the allowed methods is recorded
    ex = Explorer(ExploreConfig(world="room", mode="slam", real_life=True, max_time_s=1.0), world=room)
    ex.drone.__class__ = _guarded_drone_class()
    ex.step()
    _ = ex.drone.position
    readers = set(ex.drone.readers)
    assert "test_truth_guard_sees_a_forbidden_read" in readers
    assert readers - {"test_truth_guard_sees_a_forbidden_read"} <= _ALLOWED_TRUTH_READERS


@pytest.mark.slow
def test_real_life_takes_off_scales_from_navdata_and_explores_without_ground_truth(room):
    from geoexplore.explore.report import summarize

    cfg = ExploreConfig(world="room", mode="slam", real_life=True, max_time_s=16.0, seed=0)
    ex = Explorer(cfg, world=room)
    ex.drone.__class__ = _guarded_drone_class()
    phases = []
    while not ex.done:
        info = ex.step()
        if not phases or phases[-1] != info.phase:
            phases.append(info.phase)
    d = summarize(ex)
    assert phases[:3] == ["takeoff", "init", "explore"]
    assert d["slam"]["takeoff_done_s"] > 1.0  # the automatic take-off from the floor takes seconds
    sc = d["slam"]["scale_init"]
    assert sc is not None and sc["n_pairs"] >= 10 and sc["reference_spread_m"] >= 0.3
    assert sc["scale"] == pytest.approx(d["slam"]["alignment_scale"], rel=0.05)
    assert ex.n_paths >= 1 and d["coverage"] > 0.1  # it explored
    assert d["collisions"] == 0
    assert d["ate_rmse_m"] is not None and d["ate_rmse_m"] <= 0.10
    # structurally: nothing in the loop read the true pose except rendering and the report's logs
    assert set(ex.drone.readers) <= _ALLOWED_TRUTH_READERS, dict(ex.drone.readers)
    assert ex.drone.readers["Explorer._render"] >= int(16.0 * cfg.frame_rate_hz) - 1
