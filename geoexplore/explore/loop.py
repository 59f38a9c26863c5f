"""The closed exploration loop: one deterministic :meth:`Explorer.step` over all stages.

One step is one camera frame on the simulated clock (``1 / frame_rate_hz``):

1. render the camera at the drone's true pose (every frame in slam mode; at the scan rate
   in oracle mode: that is all the oracle needs);
2. perception: SLAM tracking + alignment (slam) or sparse depth points at the true pose
   (oracle) give the world-frame pose estimate and, per keyframe or scan, a scan;
3. map: each scan goes into the occupancy map (Ω-bounded), then the frontier tracker;
4. planning on events: the path is done or asks for a replan, a collision, the periodic
   check (the planner keeps its path while it is valid and its frontier lives);
5. the path follower turns the path into a velocity command (or the planner's own
   command is sent as is), the drone flies it for one step; the bumper reports contact.

The loop's sensors are the camera image, navdata and the bumper. It reads the true pose only
to render the camera and to log the report's trajectory, plus oracle mode's pose and depth
and the alignment reference in slam mode without ``real_life`` (tests/explore asserts that
a real-life run reads it nowhere else). Coverage against ground truth is measured on the
side, for the report only. With ``real_life`` the drone starts landed below the world's
start: take-off, the forward flight that gives the scale, then exploration. Everything is
seeded and single-threaded, so a run is a pure function of its configuration (bit for bit,
except wall-clock fields).
"""

import logging
import math
import time
from dataclasses import dataclass, replace

import numpy as np

from geoexplore.errors import ExploreError
from geoexplore.explore.config import ExploreConfig
from geoexplore.explore.oracle import Scan
from geoexplore.geometry.transforms import T_BODY_CAM, yaw_matrix

log = logging.getLogger(__name__)

SLAM_PATH_MARGIN = 0.25  # m beyond the body radius for planned paths in slam mode (PolicyConfig.path_margin)
# m beyond the body radius for slam mode's unplanned square (move_guard): the viewpoint layer's clearance, 0.4 m
MOVE_GUARD_MARGIN = 0.15


@dataclass(frozen=True)
class StepInfo:
    """What one step did (for progress displays and tests).

    Attributes
    ----------
    stamp : float
        Simulated time at the end of the step, s.
    phase : str
        ``init`` (slam: waiting for SLAM and alignment), ``explore``, or ``done``.
    state : str
        Short status: follower mode, tracking, or the termination reason.
    coverage : float or None
        Last measured coverage (ground truth, report only).
    n_frontiers : int
    terminated : str or None
    """

    stamp: float
    phase: str
    state: str
    coverage: float | None
    n_frontiers: int
    terminated: str | None


def _level(p, yaw) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = yaw_matrix(yaw)
    T[:3, 3] = p
    return T


class Explorer:
    """The exploration loop's state: simulator, perception, map, frontiers, planner, follower.

    Parameters
    ----------
    config : ExploreConfig
    planner : Planner, optional
        A planner instance (anything with ``name`` and ``plan(snapshot)``); default
        ``make_planner(config.policy, policy_config)``.
    world : World, optional
        An already loaded world (default: ``load_world(config.world)``).
    """

    def __init__(self, config: ExploreConfig, planner=None, world=None):
        from geoexplore.explore.coverage import CoverageEvaluator
        from geoexplore.explore.oracle import OraclePerception, grid_stride
        from geoexplore.mapping.dead_reckoning import DeadReckoning
        from geoexplore.mapping.frontiers import FrontierConfig, FrontierTracker
        from geoexplore.mapping.occupancy import OccupancyMap
        from geoexplore.mapping.viewpoints import ViewpointConfig
        from geoexplore.planning.follower import FollowerConfig, PathFollower
        from geoexplore.planning.policies import Planner, PolicyConfig, make_planner
        from geoexplore.planning.reward import RewardTracker
        from geoexplore.planning.rrt_star import RRTStarConfig
        from geoexplore.sim import load_world, make_renderer
        from geoexplore.sim.collision import collision_world_for
        from geoexplore.sim.drone import Drone, DroneConfig

        if not isinstance(config, ExploreConfig):
            raise ExploreError(f"config must be an ExploreConfig, got {type(config).__name__}")
        self.config = cfg = config
        self.world = world if world is not None else load_world(cfg.world)
        self.omega = self.world.omega
        self.camera = self.world_camera()
        self.renderer = make_renderer(self.world, self.camera, backend=cfg.renderer)
        cworld = collision_world_for(self.world)
        start = self.world.start_pose
        if cfg.real_life:
            start = self._landed_below(cworld, start, (cfg.drone or DroneConfig()).body.radius)
        #: where the run starts (the take-off spot in real-life mode): it defines the world frame, as the
        #: operator who puts the drone down knows it; dead reckoning starts there
        self.start_pose = start.copy()
        self.drone = Drone(cfg.drone or DroneConfig(), cworld, start)
        self.map = OccupancyMap(cfg.resolution_for(self.omega), bounds=self.omega)
        large = cfg.large_world(self.omega)
        self.max_range = cfg.range_for(self.omega)
        # a large outdoor Ω: bigger frontier pieces, viewpoints farther out and at more heights, gain over
        # the longer range (fewer, better goals); indoors the mapping layer's defaults
        fcfg = cfg.frontier or (FrontierConfig(max_cluster_extent=5.0) if large else FrontierConfig())
        vcfg = cfg.viewpoint or (ViewpointConfig(radii=(1.5, 3.0, 5.0), heights=(0.0, -1.0, 1.0),
                                                 max_range=min(self.max_range, 10.0)) if large else ViewpointConfig())
        if cfg.viewpoint is None and cfg.mode == "slam":
            # viewpoints the slam planner's body fits at: its radius grown by the path margin, plus half a
            # voxel's diagonal, as the clearance is measured to voxel centres and the body to the voxels'
            # boxes. With the layer's 0.4 m, 22 % of the viewpoints after a turn at the room's start were
            # goals the slam planner refused
            body = self.drone.config.body.radius + SLAM_PATH_MARGIN + 0.5 * math.sqrt(3) * self.map.resolution
            vcfg = replace(vcfg, clearance=max(vcfg.clearance, body))
        self.frontiers = FrontierTracker(fcfg, vcfg, camera=self.camera, T_body_cam=T_BODY_CAM)
        fol = cfg.follower
        drone_limits = cfg.mode == "oracle" and cfg.oracle_follower == "drone"
        if fol is None:
            if drone_limits:
                # no SLAM to protect: the drone's own yaw rate and speed, turning while it flies
                fol = FollowerConfig.without_slam(cfg.drone or DroneConfig())
            elif large and cfg.mode == "oracle":
                # the oracle has no motion blur or tracking to lose: full speed in a large world
                fol = FollowerConfig(cruise_speed=1.5)
            else:
                fol = FollowerConfig()
        if planner is None:
            # slam mode plans with a wider berth: the sparse SLAM map barely sees thin structures (the
            # room's 6 cm ladder rails are mostly cleared by rays to the wall behind), and 0.1 m grazed a
            # rail on every seed where 0.25 m did not
            pc_kw = {"path_margin": SLAM_PATH_MARGIN} if cfg.mode == "slam" else {}
            if drone_limits:  # (also with a given follower)
                # the tour's leg times with the limits the follower flies by: it yaws while it flies, so
                # a leg takes about max(distance / v, |yaw change| / yaw rate) (FUEL's model)
                pc_kw.update(v_max=fol.cruise_speed, yaw_rate_max=fol.yaw_rate_max,
                             travel_heading=cfg.oracle_travel_heading, look_along=fol.look_along,
                             opening_sweep=cfg.oracle_opening_sweep, vz_max=fol.vz_max, rollout=fol)
            pc = cfg.policy_config or PolicyConfig(seed=cfg.seed + 1, rrt=RRTStarConfig(time_budget_s=None), **pc_kw)
            planner = make_planner(cfg.policy, pc)
        elif not isinstance(planner, Planner):
            raise ExploreError(f"planner must have a name and a plan(snapshot) method, got {type(planner).__name__}")
        self.planner = planner
        self.follower = PathFollower(fol)
        self.move_guard = None
        if cfg.mode == "slam":
            from geoexplore.explore.move_guard import MoveGuard

            self.move_guard = MoveGuard(self.omega, self.drone.config.body.radius + MOVE_GUARD_MARGIN)
        self.reward = RewardTracker()
        self.dead_reckoning = DeadReckoning(start[:3, 3], use_altitude=False)
        self.coverage_eval = CoverageEvaluator(self.world, self.map, cfg.coverage_samples, cfg.surface_samples,
                                               cfg.seed)
        if cfg.mode == "oracle":
            stride = cfg.oracle_stride_px or grid_stride(self.camera, self.map.resolution, self.max_range)
            self.oracle = OraclePerception(self.camera, stride, cfg.oracle_scan_rate_hz, self.max_range, cfg.seed)
            self.slam = None
        else:
            from geoexplore.explore.perception import SlamPerception, loop_slam_config

            slam_cfg = cfg.slam if cfg.slam is not None else loop_slam_config(cfg.seed)
            self.oracle = None
            self.slam = SlamPerception(self.camera, self.omega, slam_cfg, cfg.alignment, cfg.alignment_rate_hz,
                                       cfg.real_life, self.max_range)
        # --- loop state
        self.step_index = 0
        self.stamp = 0.0
        # real life starts landed: take off, then the forward flight of the scale initialisation
        self.phase = ("takeoff" if cfg.real_life else "init") if self.slam is not None else "explore"
        self._takeoff_sent = False
        self.takeoff_done_s: float | None = None if cfg.real_life else 0.0
        self.terminated: str | None = None
        self.reason = ""
        self.interrupted = False
        self._init_started = 0.0
        self._next_replan = 0.0
        self._next_coverage = 0.0
        self._planner_cmd = None
        self._last_path = None
        self._fail_since = None
        self._empty_since = None
        self._last_failure = ""
        self._failed = False
        self._recovering = False  # a back-off or retrace ran since the last replan
        self._last_points = np.zeros((0, 3))
        self._v_body = np.zeros(3)  # navdata body velocity of the current step, m/s
        self._cmd_world = np.zeros(3)  # the last step's linear command in the estimate's frame, m/s
        self._hit_scans: dict = {}  # slam mode: packed voxel key -> keyframe scans whose points hit it
        self._landmarks: list = []  # voxel centres that stay obstacles for the planner
        self._est = start.copy() if self.slam is None else None
        self._last_est = start.copy()
        self._ever_aligned = False
        self._was_colliding = False
        self._was_lost = False
        self._lost_open = False
        self._known = 0
        self._p_prev = start[:3, 3].copy()
        # --- counters and logs (bounded: one row per kept step / per coverage period)
        self.path_length = 0.0
        self.collisions = 0
        self.tracking_lost_events = 0
        self.tracking_recovered_events = 0
        self.n_replans = 0
        self.n_paths = 0
        self.n_plan_failures = 0
        self.n_visits_forgotten = 0  # goal regions forgotten before a stuck end (FrontierPlanner.forget_visits)
        self.replan_wall_s: list = []
        self.scans = 0
        self.points_inserted = 0
        self.points_dropped_nan = 0
        self.points_dropped_outside = 0
        self.coverage_rows: list = []  # (t, coverage, known voxels, path length, collisions)
        self._traj_t: list = []
        self._traj_gt: list = []
        self._traj_est: list = []
        self.wall_time_s = 0.0

    # ------------------------------------------------------------------ helpers
    def world_camera(self):
        from geoexplore.geometry import ARDRONE_FRONT

        return ARDRONE_FRONT

    @property
    def done(self) -> bool:
        return self.terminated is not None

    def _finish(self, how: str, reason: str) -> None:
        if self.terminated is None:
            self.terminated, self.reason = how, reason
            self.phase = "done"
            log.info("t=%.2f: %s (%s)", self.stamp, how, reason)

    def _insert(self, scan) -> None:
        r = self.map.insert_scan(scan.points, scan.origin, max_range=self.max_range)
        changed = [r.changed_keys]
        if len(scan.free_ends):
            changed += self._insert_free(scan.origin, np.asarray(scan.free_ends))
        self.frontiers.update(self.map, changed_keys=np.concatenate(changed) if len(changed) > 1 else None)
        self.scans += 1
        self.points_inserted += r.n_points - r.n_nan - r.n_outside
        self.points_dropped_nan += r.n_nan + scan.n_nan
        self.points_dropped_outside += r.n_outside + scan.n_outside
        self._last_points = np.asarray(scan.points)
        if self.slam is not None and self.config.landmark_obstacles > 0 and len(scan.points):
            self._count_landmarks(np.asarray(scan.points))

    def _count_landmarks(self, points: np.ndarray) -> None:
        """Count the keyframe scans that hit each voxel; those reaching ``landmark_obstacles`` become obstacles.

        A map point seen by several keyframes is a surface the map may later lose to free rays
        that pass through a sparsely sampled thin structure; the planner keeps avoiding it.
        """
        keys = np.unique(self.map.keys_of(points), axis=0)
        need = self.config.landmark_obstacles
        for k in map(tuple, keys.tolist()):
            n = self._hit_scans.get(k, 0) + 1
            self._hit_scans[k] = n
            if n == need:
                self._landmarks.append(k)

    def _insert_free(self, origin, ends, bin_m: float = 0.25) -> list:
        """Free-only rays of different lengths: one insert per length bin, with the bin's lower edge as
        ``max_range`` and the end point placed beyond it (OctoMap's rule: clear up to the range, mark nothing)."""
        d = ends - origin
        L = np.linalg.norm(d, axis=1)
        u = d / np.maximum(L, 1e-9)[:, None]
        b = np.floor(L / bin_m).astype(np.int64)
        out = []
        for k in np.unique(b[b >= 1]).tolist():
            sel = b == k
            rng = k * bin_m
            r = self.map.insert_scan(origin + u[sel] * (2.0 * rng + 1.0), origin, max_range=rng)
            out.append(r.changed_keys)
        return out

    def _bumper_scan(self, T_ctrl, cmd, yaw: float) -> None:
        """The bumper is a sensor too: mark the contact as occupied, so the planner does not send the
        drone into the same unseen obstacle again (thin structures such as ladder rungs give SLAM
        few points). The contact lies one body radius ahead along the commanded motion (body frame,
        turned by the navdata heading ``yaw``) from the estimated pose ``T_ctrl``."""
        c, s_ = np.cos(yaw), np.sin(yaw)
        v = np.array([c * cmd.vx - s_ * cmd.vy, s_ * cmd.vx + c * cmd.vy, cmd.vz])
        n = float(np.linalg.norm(v))
        if n < 1e-6:
            return
        u = v / n
        p = T_ctrl[:3, 3]
        a = np.cross(u, [0.0, 0.0, 1.0] if abs(u[2]) < 0.9 else [1.0, 0.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(u, a)
        r = self.drone.config.body.radius + 0.5 * self.map.resolution
        offs = [(i, j) for i in (-1, 0, 1) for j in (-1, 0, 1)]
        pts = np.array([p + r * u + self.map.resolution * (i * a + j * b) for i, j in offs])
        for _ in range(3):  # three hits: later rays through it need seven misses to clear it again
            self._insert(Scan(pts, p.copy(), self.stamp))

    # ------------------------------------------------------------------ ground truth
    # The simulator's true pose is read in these five methods only (a test asserts it for real life):
    # the camera is rendered there, the report logs it, and two modes use it by definition (oracle: the
    # pose; slam without real_life: the alignment reference, as the thesis' simulation did).
    def _render(self):
        """The camera image at the drone's true pose: the simulated camera's physics, not an input."""
        return self.renderer.render(self.drone.T_world_body @ T_BODY_CAM)

    def _record_truth(self) -> None:
        """Log the true body pose for ``trajectory_gt.txt`` and the ATE (report only)."""
        self._traj_gt.append(self.drone.T_world_body)

    def _record_path(self) -> None:
        """Add the true step length to ``path_length_m`` (report only)."""
        p = self.drone.position
        self.path_length += float(np.linalg.norm(p - self._p_prev))
        self._p_prev = p

    def _oracle_pose(self) -> np.ndarray:
        """Oracle mode's pose: the true one, by definition."""
        return self.drone.T_world_body

    def _slam_reference(self, nav, p_dr) -> np.ndarray:
        """The alignment reference: the dead-reckoned camera position (real life) or the true one."""
        if self.config.real_life:
            return (_level(p_dr, nav.yaw) @ T_BODY_CAM)[:3, 3]
        return (self.drone.T_world_body @ T_BODY_CAM)[:3, 3]

    def _landed_below(self, cworld, T_start, radius: float) -> np.ndarray:
        """Simulation setup for real life: the drone rests on the surface below the world's start."""
        h = cworld.height_above(T_start[:3, 3])
        if not math.isfinite(h):
            raise ExploreError(f"world {self.world.name!r}: no ground below the start to take off from")
        T = T_start.copy()
        T[2, 3] = T_start[2, 3] - h + radius + 1e-3  # resting on the surface (1 mm clear of contact)
        return T

    def measure_coverage(self) -> float:
        """Coverage of the current map against ground truth (report only)."""
        return self.coverage_eval.coverage(self.map)

    # ------------------------------------------------------------------ step
    def step(self) -> StepInfo:
        """Advance the loop by one frame on the simulated clock."""
        if self.terminated is not None:
            return self._info()
        t0 = time.perf_counter()
        cfg = self.config
        dt = cfg.dt
        t = self.step_index * dt
        self.stamp = t
        kept = self.step_index % cfg.keep_trajectory_every == 0
        if kept:
            self._record_truth()
        # the loop's sensors: navdata, the bumper (/colliding) and the camera image
        nav = self.drone.navdata()
        p_dr = self.dead_reckoning.update(nav)
        self._v_body = nav.velocity_body
        colliding = self.drone.colliding

        # --- perception
        tracking = "ok"
        if self.oracle is not None:
            T_true = self._oracle_pose()
            self._est = T_true
            if self.oracle.due(t):
                frame = self._render()
                self._insert(self.oracle.scan(t, frame.depth, T_true @ T_BODY_CAM))
        else:
            tracking = self._slam_step(t, nav, p_dr)
        if self._est is not None:
            self._last_est = self._est
        # the pose the controller flies by: the estimate, else dead reckoning from the last estimate
        T_ctrl = self._est if self._est is not None else self._dead_reckoned_pose(nav)

        # --- planning on events, then control
        from geoexplore.messages import VelocityCommand
        from geoexplore.planning.follower import FollowerMode
        from geoexplore.planning.snapshot import TrackingStatus, yaw_of

        status = {"ok": TrackingStatus.OK, "lost": TrackingStatus.LOST}.get(tracking, TrackingStatus.NOT_INITIALIZED)
        if self.phase == "takeoff":
            cmd = self._takeoff_command(t, nav)
        elif self.phase == "init":
            cmd = self._init_command(t, T_ctrl)
            if colliding:
                cmd = self.follower.command(t, T_ctrl, True, TrackingStatus.OK)
        else:
            recovering = self.follower.mode in (FollowerMode.BACKOFF, FollowerMode.RETRACE)
            self._recovering = self._recovering or recovering
            busy = recovering or status == TrackingStatus.LOST
            # after a failure only the periodic check asks again (a failing replan can cost several RRT* runs)
            idle = self.follower.done and self._planner_cmd is None and not self._failed
            need = self.follower.needs_replan or idle or t + 1e-9 >= self._next_replan
            if need and not busy and not colliding:
                if self._recovering and hasattr(self.planner, "invalidate"):
                    # the path that led into the bumper may still look valid in the map: drop it
                    self.planner.invalidate()
                self._recovering = False
                self._replan(t, T_ctrl, colliding, status)
            cmd_f = self.follower.command(t, T_ctrl, colliding, status)
            if self.follower.mode in (FollowerMode.BACKOFF, FollowerMode.RETRACE) or colliding:
                cmd = cmd_f
            elif self._planner_cmd is not None:
                cmd = self._planner_cmd
            elif self.follower.path is not None:
                cmd = cmd_f
            else:
                cmd = self._look_around(T_ctrl)
            if not isinstance(cmd, VelocityCommand):
                raise ExploreError(f"planner command must be a VelocityCommand, got {type(cmd).__name__}")
        self._cmd_world = cmd.linear_world(yaw_of(T_ctrl))

        # --- fly
        self.drone.step(cmd, dt)
        self._record_path()
        now_colliding = self.drone.colliding
        if now_colliding and not self._was_colliding:  # an event: the rising edge of /colliding
            self.collisions += 1
            log.info("t=%.2f: collision at %s (estimate)", t, np.round(T_ctrl[:3, 3], 2).tolist())
            self._bumper_scan(T_ctrl, cmd, nav.yaw)
        self._was_colliding = now_colliding

        # --- bookkeeping: reward, trajectories, coverage, termination
        known = self.map.count_known()
        lost = tracking == "lost"
        self.reward.step(max(0, known - self._known), lost, now_colliding)
        self._known = known
        if kept:
            self._traj_t.append(t)
            self._traj_est.append(None if self._est is None else self._est)
        self.step_index += 1
        self.stamp = self.step_index * dt
        if self.stamp + 1e-9 >= self._next_coverage:
            self._next_coverage = self.stamp + cfg.coverage_period_s
            self.coverage_rows.append((self.stamp, self.measure_coverage(), known, self.path_length,
                                       self.collisions))
        if self.terminated is None and self.stamp + 1e-9 >= cfg.max_time_s:
            self._finish("timeout", f"reached max_time_s = {cfg.max_time_s:g}")
        self.wall_time_s += time.perf_counter() - t0
        return self._info()

    def _info(self) -> StepInfo:
        cov = self.coverage_rows[-1][1] if self.coverage_rows else None
        state = self.terminated or (self.phase if self.phase == "init" else self.follower.mode.value)
        return StepInfo(self.stamp, self.phase, state, cov, self.frontiers.n_clusters, self.terminated)

    def _dead_reckoned_pose(self, nav) -> np.ndarray:
        """Last estimate moved by the navdata velocity over one step (no ground truth)."""
        p = self._last_est[:3, 3] + self.dead_reckoning.world_velocity(nav) * self.config.dt
        T = _level(p, nav.yaw)
        self._last_est = T
        return T

    def _look_around(self, T_ctrl):
        """What to do without a plan: turn (oracle); in slam mode fly the small closed square of the
        initialisation again, because turning in place loses monocular tracking and hovering makes
        no new keyframes, so the map (and with it the planner) would never get new input. Its legs
        are checked in the map first (:mod:`geoexplore.explore.move_guard`)."""
        from geoexplore.messages import VelocityCommand

        if self.slam is None:
            return VelocityCommand(yaw_rate=self.config.look_around_rate)
        return self._init_command(self.stamp, T_ctrl)

    # ------------------------------------------------------------------ slam
    def _slam_step(self, t, nav, p_dr) -> str:
        cfg = self.config
        frame = self._render()
        out = self.slam.track(t, frame.grey, self._slam_reference(nav, p_dr), nav.yaw)
        for scan in out.scans:
            self._insert(scan)
        self._est = out.T_world_body
        tracked = out.state in ("ok", "relocalized")
        if out.map_changed and self._ever_aligned:
            self.phase, self._init_started = "init", t
            self.follower.clear()
        if self._est is not None and self.phase == "init" and t - self._init_started >= self._scale_flight_s():
            self.phase = "explore"
            self._ever_aligned = True
            self._next_replan = t
            log.info("t=%.2f: SLAM aligned (s = %.4f); exploring", t, self.slam.sim3.s)
        if self.phase == "init" and not self._ever_aligned and t - self._init_started > cfg.no_init_after_s:
            st = self.slam.slam.state
            why = (f"SLAM state {st!r} after {cfg.no_init_after_s:g} s" if st == "not_initialized"
                   else f"no alignment after {cfg.no_init_after_s:g} s: "
                   f"{getattr(self.slam.last_alignment, 'reason', 'no estimate')}")
            self._finish("no_init", why)
        if out.state == "lost" and self._ever_aligned:
            if not self._lost_open:
                self.tracking_lost_events += 1
                self._lost_open = True
            return "lost"
        if tracked and self._lost_open:
            self._lost_open = False
            self.tracking_recovered_events += 1
        return "ok" if tracked else "not_initialized"

    def _takeoff_command(self, t, nav):
        """Real life: send take-off while landed, wait (commands are ignored) until navdata reports
        the drone airborne, then start the initialisation flight (the thesis' protocol)."""
        from geoexplore.messages import DroneState, VelocityCommand

        if nav.state is DroneState.LANDED and not self._takeoff_sent:
            self.drone.takeoff()
            self._takeoff_sent = True
            log.info("t=%.2f: take-off", t)
        elif nav.state in (DroneState.HOVERING, DroneState.FLYING):
            self.phase, self._init_started = "init", t
            self.takeoff_done_s = t
            self.slam.start_scale_flight()
            log.info("t=%.2f: airborne at %.2f m (navdata); forward flight for the scale", t, nav.altitude_m)
        return VelocityCommand()

    def _scale_flight_s(self) -> float:
        """Duration of the real-life forward flight after take-off (0 otherwise, or after a new SLAM map,
        when the alignment has the navdata track of the square to work with), s."""
        if not self.config.real_life or self._ever_aligned:
            return 0.0
        return self.config.scale_flight_m / self.config.init_speed

    def _init_command(self, t, T_ctrl):
        """Scripted initialisation flight: translation with parallax, then a closed square.

        Monocular SLAM initialises from translation (never from rotation in place), and the
        alignment needs motion that is not collinear. The thesis' protocol (take off, short
        forward flight) comes first, then the square's sides (left, back, right), repeated.
        In slam mode each step's remaining leg is checked against the map's obstacles at the
        estimated pose ``T_ctrl`` (:mod:`geoexplore.explore.move_guard`; before the first
        alignment the map is empty and every leg is flown).
        """
        from geoexplore.messages import VelocityCommand

        v = self.config.init_speed
        side = 2.0  # seconds per leg
        dt0 = t - self._init_started
        fwd = self._scale_flight_s()
        if dt0 < fwd:
            cmd, left = VelocityCommand(vx=v), fwd - dt0
        else:
            k = int(((dt0 - fwd) // side) % 6)
            legs = [(v, 0.0), (0.0, v), (-v, 0.0), (0.0, -v), (v, 0.0), (-v, 0.0)]
            vx, vy = legs[k]
            cmd, left = VelocityCommand(vx=vx, vy=vy), side - (dt0 - fwd) % side
        if self.move_guard is None:
            return cmd
        return self.move_guard.command(cmd, T_ctrl, left, self.map, self._landmarks)

    # ------------------------------------------------------------------ planning
    def snapshot(self, t, T_world_body, colliding, tracking):
        """The planner's immutable input at ``t``."""
        from geoexplore.planning.snapshot import PlannerSnapshot

        # the frontiers first: their new viewpoints build the map's free bit set, which the snapshot then shares
        frontiers = self.frontiers.frontiers
        # navdata's body velocity turned into the frame the planner plans in (the estimate's)
        velocity = np.asarray(T_world_body)[:3, :3] @ self._v_body
        return PlannerSnapshot(t, T_world_body, self.map.snapshot(), self.omega, frontiers=frontiers,
                               points=self._last_points, colliding=bool(colliding), tracking=tracking,
                               obstacles=self._landmark_points(),
                               map_version=self.map.scan_count, velocity=velocity,
                               commanded_velocity=self._cmd_world)

    def _landmark_points(self) -> np.ndarray:
        """(k, 3) centres of the landmark voxels (slam mode), world frame, metres."""
        if not self._landmarks:
            return np.zeros((0, 3))
        return self.map.centers_of(np.array(self._landmarks, dtype=np.int64))

    def _replan(self, t, T, colliding, tracking) -> None:
        from geoexplore.messages import VelocityCommand
        from geoexplore.planning.snapshot import Path

        snap = self.snapshot(t, T, colliding, tracking)
        w0 = time.perf_counter()
        res = self.planner.plan(snap)
        self.replan_wall_s.append(time.perf_counter() - w0)
        self.n_replans += 1
        self._next_replan = t + self.config.replan_period_s
        self._failed = not isinstance(res, (Path, VelocityCommand))
        if isinstance(res, Path):
            if res is not self._last_path or self.follower.done or self.follower.needs_replan:
                self.follower.set_path(res)
                self.n_paths += 1
            self._last_path = res
            self._planner_cmd = None
            self._fail_since = self._empty_since = None
        elif isinstance(res, VelocityCommand):
            self._planner_cmd = res
            self.follower.clear()
            self._fail_since = self._empty_since = None
            self._next_replan = t  # a reactive planner is asked every step
        elif not res:
            self.follower.clear()
            self._planner_cmd = None
            self._last_path = None
            self.n_plan_failures += 1
            self._last_failure = getattr(res, "reason", str(res))
            if not snap.frontiers:
                self._fail_since = None
                if self._empty_since is None:
                    self._empty_since = t
                # look around once more before calling it complete (a new view may open a frontier)
                if t - self._empty_since >= min(3.0, self.config.stuck_after_s):
                    self._finish("complete", "no frontier left in Ω")
            else:
                self._empty_since = None
                if self._fail_since is None:
                    self._fail_since = t
                if t - self._fail_since >= self.config.stuck_after_s:
                    # goals reached often without clearing their frontier were set aside: try them again
                    # before giving up (the run is the same as before up to here)
                    forget = getattr(self.planner, "forget_visits", None)
                    n = forget() if callable(forget) else 0
                    if n:
                        self.n_visits_forgotten += n
                        self._fail_since = t
                        log.info("t=%.2f s: no frontier reachable for %g s; %d visited goal regions forgotten",
                                 t, self.config.stuck_after_s, n)
                    else:
                        self._finish("stuck", f"no frontier reachable for {self.config.stuck_after_s:g} s: "
                                              f"{self._last_failure}")
        else:
            raise ExploreError(f"planner {getattr(self.planner, 'name', '?')!r} returned {type(res).__name__}; "
                               "expected a Path, a VelocityCommand or a PlanFailure")

    # ------------------------------------------------------------------ results
    def trajectories(self):
        """(gt, est) Trajectory objects (est only where an estimate existed), T_world_body."""
        from geoexplore.geometry.trajectory import Trajectory

        t = np.asarray(self._traj_t, dtype=np.float64)
        gt = Trajectory(t, np.asarray(self._traj_gt, dtype=np.float64).reshape(-1, 4, 4))
        keep = [i for i, T in enumerate(self._traj_est) if T is not None]
        est = Trajectory(t[keep], np.asarray([self._traj_est[i] for i in keep], dtype=np.float64).reshape(-1, 4, 4))
        return gt, est

    def ate_rmse(self) -> float | None:
        """RMS of |p_est - p_true| over the steps with an estimate (the loop's world frame), metres."""
        d = [np.linalg.norm(e[:3, 3] - g[:3, 3]) for e, g in zip(self._traj_est, self._traj_gt) if e is not None]
        if not d:
            return None
        return float(math.sqrt(float(np.mean(np.square(d)))))


