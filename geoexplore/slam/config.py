"""Frozen configuration of the SLAM system (ORB-SLAM2/3's parameters as defaults).

Every stage takes its own small frozen dataclass; :class:`SlamConfig` bundles them.
Nothing here is mutable or module-global. Each dataclass checks its fields when it is made, so a
bad value fails at once with :class:`~geoexplore.errors.SlamConfigError` naming the field, not
frames later inside a RANSAC or a BA.
"""

import math
import numbers
from dataclasses import dataclass, field

from geoexplore.errors import SlamConfigError


def _fail(config, name: str, what: str):
    raise SlamConfigError(f"{type(config).__name__}.{name} must be {what}, got {getattr(config, name)!r}")


def _integers_at_least(config, low: int, *names: str, none_ok: bool = False) -> None:
    """Each field is an integer >= ``low`` (a bool or a float such as 2.5 is refused), or None with ``none_ok``."""
    for name in names:
        v = getattr(config, name)
        if none_ok and v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < low:
            _fail(config, name, f"{'None or ' if none_ok else ''}an integer >= {low}")


def _numbers_in(config, low: float, high: float, *names: str, open_low: bool = False) -> None:
    """Each field is a real number in [low, high] ((low, high] with ``open_low``); NaN is refused."""
    for name in names:
        v = getattr(config, name)
        real = isinstance(v, numbers.Real) and not isinstance(v, bool)
        if not (real and (v > low if open_low else v >= low) and v <= high):
            _fail(config, name, f"a number in {'(' if open_low else '['}{low}, {high}]")


@dataclass(frozen=True)
class OrbConfig:
    """ORB extractor settings (ORB-SLAM2 ``ORBextractor`` defaults).

    Attributes
    ----------
    n_features : int
        Total keypoint budget over all pyramid levels.
    scale_factor : float
        Pyramid scale between levels (1.2).
    n_levels : int
        Pyramid levels (8).
    fast_threshold, fast_min_threshold : int
        FAST threshold (20) and the fallback used in cells without corners (7).
    cell_size : int
        Cell edge in pixels for the threshold fallback and the even distribution (30).
    method : str
        ``"orbslam"`` (pyramid, cells, even distribution) or ``"opencv"`` (plain ``cv2.ORB_create``).
    """

    n_features: int = 1000
    scale_factor: float = 1.2
    n_levels: int = 8
    fast_threshold: int = 20
    fast_min_threshold: int = 7
    cell_size: int = 30
    method: str = "orbslam"

    def __post_init__(self):
        if self.method not in ("orbslam", "opencv"):
            _fail(self, "method", "'orbslam' or 'opencv'")
        _integers_at_least(self, 1, "n_features", "n_levels", "cell_size")
        _integers_at_least(self, 0, "fast_threshold", "fast_min_threshold")
        _numbers_in(self, 1.0, math.inf, "scale_factor", open_low=True)


@dataclass(frozen=True)
class InitConfig:
    """Two-view monocular initialisation (ORB-SLAM ``Initializer``).

    Attributes
    ----------
    ransac_iterations : int
        RANSAC hypotheses for each of H and F (200).
    sigma : float
        Keypoint noise in pixels used in the scores (1.0).
    rh_threshold : float
        Homography chosen when ``RH = SH / (SH + SF) > rh_threshold`` (0.40).
    min_parallax_deg : float
        The 50th-largest parallax of the triangulated points must exceed this. ORB-SLAM uses 1 degree;
        2 is the default here: on the room orbit at half resolution a 1.1-degree start gave 29 cm ATE
        over 120 frames, a 2.8-degree start 2.2 cm (docs/slam.md).
    max_parallax_deg : float
        :class:`~geoexplore.slam.system.Slam` refuses a start with more parallax than this (10).
        Frames at camera rate pass ``min_parallax_deg`` long before a real scene gives this much, so
        such a jump means the matches are aliases of a repeated texture, each one period off
        (testworld's tiled sky box while the drone turns). Every such start on the easy sequences
        had its translation more than 90 degrees off (docs/benchmarks/slam.md, session 17).
        :func:`~geoexplore.slam.initializer.reconstruct_two_view` itself has no upper bound: two
        views far apart may have any parallax.
    min_triangulated : int
        At least this many good points (50).
    min_matches : int
        Matches needed before trying (100).
    min_median_flow_px : float
        Below this median keypoint displacement the camera is taken as static and
        no initialisation is tried.
    max_frames_apart : int
        Re-pick the initial frame after this many failed attempts.
    min_map_points : int
        The initial map must keep this many points after its bundle adjustment, else it is dropped and
        initialisation starts again (ORB-SLAM2 asks 100 tracked points of the second keyframe, ORB-SLAM3 50).
        50: with 100 testworld V1_01 drops its 94-point map at frame 224 and initialises only at frame 448.
    """

    ransac_iterations: int = 200
    sigma: float = 1.0
    rh_threshold: float = 0.40
    min_parallax_deg: float = 2.0
    max_parallax_deg: float = 10.0
    min_triangulated: int = 50
    min_matches: int = 100
    min_median_flow_px: float = 2.0
    max_frames_apart: int = 30
    min_map_points: int = 50

    def __post_init__(self):
        _integers_at_least(self, 1, "ransac_iterations", "min_triangulated", "max_frames_apart")
        _integers_at_least(self, 8, "min_matches")  # the eight-point fundamental matrix
        _integers_at_least(self, 0, "min_map_points")
        _numbers_in(self, 0.0, math.inf, "sigma", open_low=True)
        _numbers_in(self, 0.0, 1.0, "rh_threshold")
        _numbers_in(self, 0.0, math.inf, "min_parallax_deg", "min_median_flow_px")
        _numbers_in(self, self.min_parallax_deg, math.inf, "max_parallax_deg", open_low=True)


@dataclass(frozen=True)
class TrackingConfig:
    """Frame-to-map tracking (ORB-SLAM ``Tracking``).

    Attributes
    ----------
    motion_search_radius : float
        Window (pixels, times the level scale) around predicted projections (15, as ORB-SLAM mono).
    local_map_search_radius : float
        Window for the local-map search (ORB-SLAM: 1, or 3 just after relocalisation, times the
        viewing-angle factor; we use a few pixels).
    min_motion_matches : int
        Fewer matches from the motion model fall back to the reference keyframe (20).
    min_inliers : int
        Pose accepted with at least this many inliers after the local map (30; 50 after relocalisation).
    min_inliers_kf : int
        A keyframe needs at least this many tracked points (15).
    kf_ratio : float
        New keyframe when tracked < kf_ratio * reference keyframe's points (0.9).
    max_frames_between_kf : int
        Force a keyframe after this many frames (ORB-SLAM: fps).
    min_frames_between_kf : int
        No keyframe sooner than this. ORB-SLAM uses 0 but inserts only while local mapping is idle,
        which at camera rate spaces keyframes by a few frames; 3 reproduces that here.
    busy_kf_ratio : float
        While a local BA is in flight, a keyframe is still inserted (the BA is waited for) when the
        frame tracks fewer than ``busy_kf_ratio`` of the reference keyframe's points: the map is
        running out under a fast camera. ORB-SLAM instead aborts the BA at once, which depends on
        the clock. 0 (the default) never overrides the wait; with ``MappingConfig.ba_lag_frames`` 4,
        0.7 keeps fast flight tracked (session 7, docs/slam.md).
    local_keyframes : int
        At most this many keyframes in the local map (80 in ORB-SLAM; smaller keeps Python fast).
    pose_rounds : int
        Rounds of pose optimisation with chi-square outlier rejection (4).
    chi2 : float
        Chi-square threshold at 95 % for 2 DoF (5.991).
    motion_pose_rounds : int
        Rounds for the pose optimisation after the motion-model search; the local-map optimisation
        that follows always runs ``pose_rounds``.
    reset_max_keyframes : int
        Tracking lost while the map has at most this many keyframes drops the map and initialises
        again instead of relocalising (ORB-SLAM3: 10; 5 kept, the same runs on the study's sequences).
    """

    motion_search_radius: float = 15.0
    local_map_search_radius: float = 4.0
    min_motion_matches: int = 20
    min_inliers: int = 30
    min_inliers_kf: int = 15
    kf_ratio: float = 0.9
    max_frames_between_kf: int = 20
    min_frames_between_kf: int = 3
    busy_kf_ratio: float = 0.0
    local_keyframes: int = 20
    pose_rounds: int = 4
    chi2: float = 5.991
    motion_pose_rounds: int = 2
    reset_max_keyframes: int = 5

    def __post_init__(self):
        _numbers_in(self, 0.0, math.inf, "motion_search_radius", "local_map_search_radius", "chi2", open_low=True)
        _numbers_in(self, 0.0, 1.0, "kf_ratio", "busy_kf_ratio")
        _integers_at_least(self, 0, "min_motion_matches", "min_inliers", "min_inliers_kf", "min_frames_between_kf",
                           "reset_max_keyframes")
        _integers_at_least(self, 1, "local_keyframes", "pose_rounds", "motion_pose_rounds")
        _integers_at_least(self, max(1, self.min_frames_between_kf), "max_frames_between_kf")


@dataclass(frozen=True)
class MappingConfig:
    """Local mapping (ORB-SLAM ``LocalMapping``).

    Attributes
    ----------
    covisibility_min_shared : int
        A covisibility edge needs this many shared points (15).
    triangulation_neighbours : int
        Triangulate against this many best covisible keyframes (20 mono in ORB-SLAM; fewer here).
    min_baseline_depth_ratio : float
        Skip a neighbour when baseline / its median scene depth is below this (0.01, ORB-SLAM).
    min_parallax_deg : float
        Triangulate a match only when its rays meet at more than this angle (ORB-SLAM: cos 0.9998,
        1.15 degrees).
    sparse_keyframe_points : int
        A keyframe tracking fewer map points than this triangulates with the two thresholds below
        instead (0 disables). 100 on testworld V1_01 (slow forward flight, issue 4): tracked after init
        40 -> 92 %, ATE 11.7 -> 4.0 % of the path; the room orbit never has such keyframes (identical run).
    sparse_baseline_depth_ratio, sparse_parallax_deg : float
        The relaxed baseline / depth and parallax of such a keyframe.
    sparse_triangulation_neighbours : int
        Covisible keyframes such a keyframe triangulates against (20, ORB-SLAM's monocular count): on
        testworld V1_01 tracked after init 92 -> 100 %, ATE 4.0 -> 3.3 % of the path, cloud median
        1.73 -> 1.31 m; room, maze and room-medium runs unchanged byte for byte.
    min_found_ratio : float
        Cull a recent point when found/visible < this (0.25).
    min_point_parallax_deg : float
        Cull a recent point when, two keyframes after its creation, the rays of its observers still
        span less than this angle (degrees; 0 disables): its depth, and so the scale it passes on, is
        barely constrained. 0 by measurement: 1 (0.25) degrees raised testworld's ATE from 3.3 to 14.8
        (4.9) % of the path.
    ba_min_parallax_deg : float
        Local BA leaves out points whose observers' rays span less than this (degrees; 0 keeps all):
        far points fix rotation but hardly the scale, and their poorly known depths can pull it. 0 by
        measurement: 1 (0.25) degrees gave testworld 14.2 (5.5) % of the path instead of 3.3 %.
    ba_window : int
        Keyframes optimised in local BA (the current one and its best covisible ones).
    ba_fixed : int
        Oldest keyframes held fixed to fix the gauge when no other observer is outside the window.
    ba_iterations : int
        Levenberg-Marquardt iterations of local BA.
    kf_cull_redundancy : float
        Cull a keyframe when this fraction of its points are seen in >= 3 other keyframes (0.9).
    ba_every : int
        Run local BA on every n-th keyframe (1: every keyframe, as ORB-SLAM when it is not interrupted).
        1 by measurement (session 6, docs/benchmarks/slam.md): 2 saves CPU, but fast blurred flight
        lets the scale collapse between the skipped BAs, 30x within 3 s on the room figure 8
        (difficult): ATE 175 -> 2.3 cm with 1. Over the study's 54 sequences 1 gives lower ATE on 32
        (geometric mean ratio 0.92, room 0.84), but tracks less of three testworld EuRoC flights.
    ba_lag_frames : int
        Let tracking go on while local BA runs, as ORB-SLAM's local-mapping thread does: a BA
        submitted at a keyframe is applied before the frame ``ba_lag_frames`` later is tracked
        (or earlier, at a forced keyframe, a loop, a merge, a save or the end), and until then
        tracking inserts no keyframe but a forced or an urgent one (ORB-SLAM's "local mapping
        busy"; ``TrackingConfig.busy_kf_ratio``). The point is fixed by frame count, not the
        clock, so a run stays reproducible; ``SlamConfig.ba_worker`` runs the BA on the other core
        meanwhile. 0 applies each BA at once. 3 by measurement (docs/slam.md): against 0, 20 % more
        FPS on the room orbit and testworld and 13 % less wall time in the exploration loop. Session
        7 measured 4 (with ``TrackingConfig.busy_kf_ratio`` 0.7): 34 % more FPS on the maze, whose BA
        (~55 ms) outlasts the two frames lag 3 lets it overlap, and ATE within 2x of ORB-SLAM3 on 42
        of the study's 52 sequences (seeds 0-2) against 40, but the fast blurred room figure 8 lost
        its scale on 2 of 3 seeds (170-190 cm; lag 3: 1.7-3.4 cm on all three), so 3 stays.
    """

    covisibility_min_shared: int = 15
    triangulation_neighbours: int = 5
    min_baseline_depth_ratio: float = 0.01
    min_parallax_deg: float = 1.146
    sparse_keyframe_points: int = 100
    sparse_baseline_depth_ratio: float = 0.003
    sparse_parallax_deg: float = 0.5
    sparse_triangulation_neighbours: int = 20
    min_found_ratio: float = 0.25
    min_point_parallax_deg: float = 0.0
    ba_min_parallax_deg: float = 0.0
    ba_window: int = 5
    ba_fixed: int = 2
    ba_iterations: int = 5
    kf_cull_redundancy: float = 0.9
    ba_every: int = 1
    ba_lag_frames: int = 3

    def __post_init__(self):
        _integers_at_least(self, 1, "covisibility_min_shared", "triangulation_neighbours",
                           "sparse_triangulation_neighbours", "ba_window", "ba_every")
        _integers_at_least(self, 0, "sparse_keyframe_points", "ba_fixed", "ba_iterations", "ba_lag_frames")
        _numbers_in(self, 0.0, math.inf, "min_baseline_depth_ratio", "sparse_baseline_depth_ratio")
        _numbers_in(self, 0.0, 180.0, "min_parallax_deg", "sparse_parallax_deg", "min_point_parallax_deg",
                    "ba_min_parallax_deg")
        _numbers_in(self, 0.0, 1.0, "min_found_ratio", "kf_cull_redundancy")


@dataclass(frozen=True)
class LoopConfig:
    """Loop-closing settings (ORB-SLAM's values; :class:`~geoexplore.slam.loop_closing.LoopCloser`).

    Attributes
    ----------
    min_keyframes : int
        No detection before the map has this many keyframes, or within this many keyframes of the last loop (10).
    consistency : int
        Consecutive consistent candidate groups needed (3).
    min_bow_matches : int
        BoW matches needed to try a Sim(3) with a candidate (20).
    min_sim3_inliers : int
        Sim(3) RANSAC inliers (20).
    min_total_matches : int
        Matched loop points after the projection search (40).
    essential_min_weight : int
        Covisibility edges kept in the essential graph (100 shared points).
    pose_graph_iterations, global_ba_iterations : int
        20 and 3. ORB-SLAM runs 10 GBA iterations; on the room orbit's loop (75 keyframes, 39 158
        observations) 3 iterations reach the same reprojection RMS as 10 (0.9202 vs 0.9200 px) in
        0.93 s instead of 1.64 s (docs/benchmarks/slam.md), so the result lands sooner.
    global_ba : bool
        Run a global BA after the pose graph.
    global_ba_lag_frames : int
        Let tracking go on while the global BA runs, as ORB-SLAM's GBA thread does: the GBA
        submitted at a loop (or at a map merge) is applied before the frame :meth:`global_ba_lag` later is tracked
        (or earlier, at the next loop, a merge, a save or the end), waiting for it if it is not
        done; keyframes and points made meanwhile move with their parent and reference keyframe
        (:mod:`geoexplore.slam.global_ba`). Fixed by frame count, not the clock, so a run stays
        reproducible; ``SlamConfig.ba_worker`` solves it in a worker process of its own. This is
        the lag's floor (40): on the 507-frame room orbit the longest frame went 1291 -> 386 ms,
        ATE 0.64 -> 0.72 cm. 0 runs the GBA synchronously at the loop (and in the merge), which the exploration loop
        does: on its simulated clock a stall costs wall time only, and a lagged GBA made its result
        worse (docs/slam.md, Loop closing).
    global_ba_lag_per_kobs : float
        Frames of lag per 1000 observations in the GBA (1.5), so a big map's GBA is done when it
        lands: it solves at 22-53 us per observation alone on this 2-core machine (loops of 39 k to
        139 k observations) and about twice that beside tracking, and tracking runs at 25-35 FPS.
    seed : int
        Seeds the Sim(3) RANSAC (the system sets it from ``SlamConfig.seed``).
    """

    min_keyframes: int = 10
    consistency: int = 3
    min_bow_matches: int = 20
    min_sim3_inliers: int = 20
    min_total_matches: int = 40
    essential_min_weight: int = 100
    pose_graph_iterations: int = 20
    global_ba: bool = True
    global_ba_iterations: int = 3
    global_ba_lag_frames: int = 40
    global_ba_lag_per_kobs: float = 1.5
    seed: int = 0

    def __post_init__(self):
        _integers_at_least(self, 0, "min_keyframes", "min_bow_matches", "min_sim3_inliers", "min_total_matches",
                           "essential_min_weight", "pose_graph_iterations", "global_ba_iterations",
                           "global_ba_lag_frames", "seed")
        _integers_at_least(self, 1, "consistency")
        _numbers_in(self, 0.0, math.inf, "global_ba_lag_per_kobs")

    @property
    def global_ba_beside_tracking(self) -> bool:
        """A loop's (and a map merge's) global BA is solved beside tracking and lands later."""
        return self.global_ba and self.global_ba_lag_frames > 0

    def global_ba_lag(self, n_observations: int) -> int:
        """Frames between a loop and its GBA's landing, for a GBA of ``n_observations``; 0: at the loop."""
        if self.global_ba_lag_frames == 0:
            return 0
        return max(self.global_ba_lag_frames, math.ceil(self.global_ba_lag_per_kobs * n_observations / 1000))


@dataclass(frozen=True)
class SlamConfig:
    """Everything the :class:`~geoexplore.slam.system.Slam` needs.

    Attributes
    ----------
    seed : int
        Seeds every RANSAC: OpenCV's (homography, essential matrix, PnP) through the order of their
        input (:mod:`geoexplore.slam.seeding`), the Sim(3) solver's through its generator. The same
        seed gives the same run; another seed, another run.
    local_ba : bool
        Run GTSAM local bundle adjustment on each new keyframe.
    loop_closing : bool
        Run place recognition and loop closing when the back end provides it.
    localization_only : bool
        Track against a loaded, frozen map (:meth:`Slam.load_map`): relocalise, then track, but never
        initialise, insert keyframes or create points (ORB-SLAM's localisation mode).
    loop : LoopConfig
        Loop closing (its ``seed`` is replaced by ``seed`` above).
    ba_worker : bool
        Solve local BA in a worker process (:mod:`geoexplore.slam.ba_worker`), beside tracking when
        ``mapping.ba_lag_frames`` > 0, and the global BA of a loop in another when
        ``loop.global_ba_lag_frames`` > 0. Where they run does not change the result, only the time it takes.
    cv_threads : int or None
        OpenCV threads of the tracking process (``cv2.setNumThreads``, process-wide; 0 runs OpenCV
        serially, like 1). None: while the BA worker runs, one fewer than the cores this process may
        use (at least 1), so OpenCV's thread pool does not take the worker's core; without the
        worker, OpenCV is left as it is.
        With 2 threads on 2 cores the quick maze ran at 27.5 instead of 32.4 FPS, a BA in the worker
        took 72.6 instead of 65.0 ms (medians of 9 alternating pairs; docs/slam.md, Concurrency).
        The result does not depend on it.
    """

    orb: OrbConfig = field(default_factory=OrbConfig)
    init: InitConfig = field(default_factory=InitConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    seed: int = 0
    local_ba: bool = True
    loop_closing: bool = True
    localization_only: bool = False
    ba_worker: bool = True
    cv_threads: int | None = None

    def __post_init__(self):
        _integers_at_least(self, 0, "seed")  # numpy's generators refuse a negative seed
        _integers_at_least(self, 0, "cv_threads", none_ok=True)  # checked here, so a bad value starts no BA worker
