"""Frozen configuration of an exploration run (:class:`ExploreConfig`)."""

import math
from dataclasses import dataclass, field

from geoexplore.errors import ExploreError

MODES = ("slam", "oracle")
ORACLE_FOLLOWERS = ("drone", "slam")
TERMINATIONS = ("complete", "timeout", "stuck", "no_init")


@dataclass(frozen=True)
class ExploreConfig:
    """Everything one exploration run needs; the defaults are the plain ``geoexplore explore``.

    Rates follow the thesis: SLAM on every frame (``frame_rate_hz``), alignment at
    ``alignment_rate_hz``, a map update per keyframe (slam) or per oracle scan, replans on
    events. All of them run on one simulated clock with step ``1 / frame_rate_hz``.

    Attributes
    ----------
    world : str
        Built-in world name (``room``, ``testworld``, ``maze``) or a spec / mesh file.
    mode : {"slam", "oracle"}
        ``slam``: the rendered camera feeds monocular SLAM, aligned to the world.
        ``oracle``: sparse points sampled from the rendered depth at the true pose replace SLAM.
    real_life : bool
        slam mode only: align against dead-reckoned navdata positions instead of ground truth,
        with the thesis' scale-initialisation protocol (take off, short forward flight).
    policy : str
        Planner name for :func:`geoexplore.planning.policies.make_planner`.
    seed : int
        Seeds everything stochastic (oracle sampling, RRT*, SLAM RANSAC); >= 0.
    max_time_s : float
        Simulated seconds before the run ends with ``timeout``.
    frame_rate_hz : float
        Camera / control rate (the loop's step), Hz.
    alignment_rate_hz : float
        Alignment (Umeyama over the window) rate, Hz.
    resolution : float or None
        Occupancy voxel edge, metres. None = 0.1 m, or 0.2 m when Ω exceeds 10,000 m³
        (testworld's 54,000 m³ Ω: rays one voxel apart at 15 m would be 4x as many at 0.1 m).
    max_range : float or None
        Sensor range for the map: longer rays only clear free space up to here, metres.
        None = from Ω: a quarter of its larger horizontal side, within [6, 15] m in oracle mode
        (6 m in the room and the maze, 15 m in testworld's 60 m Ω) and within [8, 15] m in slam
        mode (8 m in the room and the maze: the keyframe points of the far walls count).
    oracle_scan_rate_hz : float
        Oracle mode: depth scans per simulated second.
    oracle_stride_px : int or None
        Oracle mode: pixel grid spacing of the sampled depth; None = rays one voxel apart at
        the sensor range (:func:`geoexplore.explore.oracle.grid_stride`).
    replan_period_s : float
        The planner is asked at least this often (it keeps its path while it stays valid).
    coverage_period_s : float
        Coverage is measured against ground truth this often (for the report only), s.
    stuck_after_s : float
        Planning failing without a break for this long ends the run as ``stuck``, s.
    no_init_after_s : float
        slam mode: no aligned SLAM pose after this long ends the run as ``no_init``, s.
    coverage_samples : int
        Ground-truth free voxels counted for coverage at most (a seeded sample beyond).
    surface_samples : int
        Ground-truth surface points for ``surface_coverage``.
    renderer : {"auto", "gl", "ray"}
    init_speed : float
        slam mode: speed of the scripted initialisation manoeuvre, m/s.
    scale_flight_m : float
        Real-life mode: length of the forward flight after take-off that gives the monocular
        scale (:func:`~geoexplore.mapping.dead_reckoning.scale_from_initial_flight`), metres.
        Exploration starts after it; ``scale_from_initial_flight`` needs a 0.3 m RMS spread of
        the dead-reckoned positions, i.e. at least about 1.05 m of straight flight.
    look_around_rate : float
        Oracle mode: yaw rate while no plan exists (turning in place costs SLAM its track, so
        slam mode only drifts forward slowly instead), rad/s.
    oracle_follower : {"drone", "slam"}
        Oracle mode, when ``follower`` is None: ``drone`` flies by the drone's own limits
        (:meth:`~geoexplore.planning.follower.FollowerConfig.without_slam`: full yaw rate at any
        speed, full speed, turning to the goal's yaw in flight), and the policy's leg times use the
        same limits; ``slam`` keeps the SLAM-safe follower of slam mode (1 m/s, yaw rate tied to
        speed; 1.5 m/s in a large world), as before 2026-12-17. slam mode always uses the SLAM-safe one.
    oracle_travel_heading : bool
        ``oracle_follower="drone"``: the policy's ``travel_heading`` leg times (turn to the direction
        of travel, then to the viewpoint's yaw) instead of FUEL's ``max(distance / v, |Δyaw| / w)``.
    oracle_opening_sweep : bool
        ``oracle_follower="drone"``: ``gain`` opens with a climb to 60 % of Ω's height while turning,
        then a full turn there (``PolicyConfig.opening_sweep``, :mod:`geoexplore.planning.sweep`).
        Off by default: it is faster in the room but slower in testworld, and like a take-off its
        climb goes up into space the front camera has not seen, so it is for worlds known to have
        no overhang above the start (figures: :mod:`geoexplore.planning.sweep`).
    landmark_obstacles : int
        slam mode: a voxel hit by the map points of this many keyframe scans stays an obstacle for
        the planner even when later free-space rays clear it in the map (thin structures such as
        ladder rails give few points, and rays to the wall behind clear their voxels); 0 turns it off.
        4 by measurement in the room: 3 closed passages with stray points (coverage 75-80 % at 130 s),
        6 let the drone touch the ladder's top rung on seed 2.
    keep_trajectory_every : int
        Keep every k-th step's poses in memory for the trajectory files (bounded memory).
    drone, follower, frontier, viewpoint, policy_config, slam, alignment : frozen configs
        None = the layer's defaults (policy_config: deterministic RRT*, seeded from ``seed``; in slam
        mode with ``path_margin`` 0.25 m instead of 0.1 m, for the thin structures a sparse map misses;
        slam: :func:`~geoexplore.explore.perception.loop_slam_config`, the SLAM's defaults with the
        global BA at the loop).
    """

    world: str = "room"
    mode: str = "slam"
    real_life: bool = False
    policy: str = "gain"
    seed: int = 0
    max_time_s: float = 150.0
    frame_rate_hz: float = 20.0
    alignment_rate_hz: float = 10.0
    resolution: float | None = None
    max_range: float | None = None
    oracle_scan_rate_hz: float = 5.0
    oracle_stride_px: int | None = None
    replan_period_s: float = 0.5
    coverage_period_s: float = 1.0
    stuck_after_s: float = 20.0
    no_init_after_s: float = 30.0
    coverage_samples: int = 200_000
    surface_samples: int = 20_000
    renderer: str = "auto"
    init_speed: float = 0.3
    scale_flight_m: float = 1.2
    look_around_rate: float = 0.5
    oracle_follower: str = "drone"
    oracle_travel_heading: bool = False
    oracle_opening_sweep: bool = False
    landmark_obstacles: int = 4
    keep_trajectory_every: int = 1
    drone: object = None
    follower: object = None
    frontier: object = None
    viewpoint: object = None
    policy_config: object = None
    slam: object = None
    alignment: object = None
    extra: dict = field(default_factory=dict, compare=False)

    def __post_init__(self):
        if self.mode not in MODES:
            raise ExploreError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.real_life and self.mode != "slam":
            raise ExploreError("--real-life needs --mode slam (oracle mode uses the true pose by definition)")
        if isinstance(self.seed, bool) or int(self.seed) != self.seed or self.seed < 0:
            raise ExploreError(f"seed must be an integer >= 0, got {self.seed!r}")
        for name in ("max_time_s", "frame_rate_hz", "alignment_rate_hz",
                     "oracle_scan_rate_hz", "replan_period_s", "coverage_period_s", "stuck_after_s",
                     "no_init_after_s", "init_speed", "scale_flight_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ExploreError(f"{name} must be a finite number > 0, got {v!r}")
        if not (isinstance(self.landmark_obstacles, int) and self.landmark_obstacles >= 0):
            raise ExploreError(f"landmark_obstacles must be an int >= 0, got {self.landmark_obstacles!r}")
        for name in ("coverage_samples", "surface_samples", "keep_trajectory_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ExploreError(f"{name} must be an integer >= 1, got {v!r}")
        for name in ("resolution", "oracle_stride_px"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ExploreError(f"{name} must be a finite number > 0 or None, got {v!r}")
        if self.max_range is not None and not (math.isfinite(self.max_range) and self.max_range > 0):
            raise ExploreError(f"max_range must be a finite number > 0 or None, got {self.max_range!r}")
        if self.renderer not in ("auto", "gl", "ray"):
            raise ExploreError(f"renderer must be auto, gl or ray, got {self.renderer!r}")
        if self.oracle_follower not in ORACLE_FOLLOWERS:
            raise ExploreError(f"oracle_follower must be one of {', '.join(ORACLE_FOLLOWERS)}, "
                               f"got {self.oracle_follower!r}")
        if not isinstance(self.policy, str) or not self.policy:
            raise ExploreError(f"policy must be a planner name, got {self.policy!r}")

    @property
    def dt(self) -> float:
        """The loop's step, seconds."""
        return 1.0 / self.frame_rate_hz

    @staticmethod
    def large_world(omega) -> bool:
        """Ω above 10,000 m³ (testworld): coarser voxels, longer range, bigger frontier pieces."""
        return float(omega.volume) > 10_000.0

    def resolution_for(self, omega) -> float:
        """The map resolution used with Ω ``omega`` (see ``resolution``), metres."""
        if self.resolution is not None:
            return float(self.resolution)
        return 0.2 if self.large_world(omega) else 0.1

    def range_for(self, omega) -> float:
        """The sensor range used with Ω ``omega`` (see ``max_range``), metres."""
        if self.max_range is not None:
            return float(self.max_range)
        side = float(max(omega.size[0], omega.size[1]))
        # slam mode: keyframe points and free rays out to 8 m at least (the room's far walls; measured +3 %
        # coverage over 6 m on the same trajectory); the oracle's dense grid stays at 6 m indoors
        lo = 8.0 if self.mode == "slam" else 6.0
        return float(min(15.0, max(lo, 0.25 * side)))

    def as_dict(self) -> dict:
        """The scalar settings (for report.json)."""
        keys = ("world", "mode", "real_life", "policy", "seed", "max_time_s", "frame_rate_hz", "alignment_rate_hz",
                "resolution", "max_range", "oracle_scan_rate_hz", "oracle_stride_px", "replan_period_s",
                "coverage_period_s", "stuck_after_s", "no_init_after_s", "coverage_samples", "surface_samples",
                "renderer", "init_speed", "scale_flight_m", "oracle_follower", "oracle_travel_heading",
                "oracle_opening_sweep", "landmark_obstacles")
        return {k: getattr(self, k) for k in keys}
