"""The monocular SLAM system: ``Slam(camera, config).track(image, timestamp)``.

Design (docs/slam.md): one tracking thread (``run_sequence`` extracts the next frames' features
in a worker process, :mod:`geoexplore.slam.prefetch`). Tracking runs on every frame; when it decides on a
keyframe, local mapping runs before the next frame, and its bounded GTSAM local BA is solved in
another worker process (:mod:`geoexplore.slam.ba_worker`) and applied a fixed number of frames
later. Python threads would only interleave under the GIL (pySLAM's local mapping falls behind
tracking that way); applying by frame count, not by the clock, makes a seeded run reproducible
bit for bit. A loop's global BA runs the same way, in a worker of its own, landing a number of frames
after the loop that grows with its size (``LoopConfig.global_ba_lag``; with ``global_ba_lag_frames=0``
at the loop). The SLAM world frame is the first keyframe's camera frame; the scale is fixed by the initial
map's median depth 1.
"""

import bisect
import logging
import time
from dataclasses import dataclass, replace

import numpy as np

from geoexplore.errors import SlamError
from geoexplore.geometry.trajectory import Trajectory
from geoexplore.geometry.transforms import invert
from geoexplore.slam import backend, global_ba, pose_kernels
from geoexplore.slam.ba_worker import BundleAdjustRunner
from geoexplore.slam.config import SlamConfig
from geoexplore.slam.initializer import TwoViewResult, reconstruct_two_view
from geoexplore.slam.local_mapping import LocalMapper
from geoexplore.slam.map import Map
from geoexplore.slam.matching import search_for_initialization
from geoexplore.slam.orb import OrbExtractor, OrbFeatures
from geoexplore.slam.timing import FrameTiming, StageTimer
from geoexplore.slam.tracking import (
    Frame,
    ImageBounds,
    need_new_keyframe,
    relocalize,
    track_local_map,
    track_reference_keyframe,
    track_with_motion_model,
)

log = logging.getLogger(__name__)

STATES = ("not_initialized", "ok", "lost", "relocalized")


@dataclass(frozen=True)
class TrackResult:
    """Outcome of one :meth:`Slam.track` call.

    Attributes
    ----------
    state : str
        ``"not_initialized"``, ``"ok"``, ``"lost"`` or ``"relocalized"``.
    T_world_cam : (4, 4) float64 or None
        Camera pose in the SLAM world when tracked (``ok`` or ``relocalized``), else None.
    n_inliers : int
        Map point matches that survived pose optimisation.
    is_keyframe : bool
    timestamp : float
    map_id : int
        Index of the map the frame was tracked in (a new map starts after a long loss).
    """

    state: str
    T_world_cam: np.ndarray | None
    n_inliers: int
    is_keyframe: bool
    timestamp: float
    map_id: int = 0

    @property
    def tracked(self) -> bool:
        return self.state in ("ok", "relocalized")


def _cv2_error():
    """``cv2.error`` (not a RuntimeError), imported only when an exception is being matched."""
    import cv2

    return cv2.error


def _set_cv_threads(cv_threads, ba_worker: bool) -> None:
    """Size OpenCV's thread pool in this process (``SlamConfig.cv_threads``; None: leave the BA worker a core)."""
    import os

    if cv_threads is None:
        if not ba_worker:
            return
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        cv_threads = max(cores - 1, 1)
    import cv2

    cv2.setNumThreads(int(cv_threads))


class Slam:
    """Monocular ORB SLAM on a GTSAM back end.

    Parameters
    ----------
    camera : geoexplore.geometry.PinholeCamera
        Intrinsics and distortion of the images that will be passed to :meth:`track`.
    config : SlamConfig
    map : Map, optional
        Start from this map (e.g. from :func:`geoexplore.slam.map_io.load_map`) instead of an empty one:
        the first frames relocalise in it. With ``config.localization_only`` the map stays frozen.
    """

    def __init__(self, camera, config: SlamConfig | None = None, map: Map | None = None):  # noqa: A002
        config = config if config is not None else SlamConfig()
        for attr in ("K", "width", "height", "undistort_pixels"):
            if not hasattr(camera, attr):
                raise SlamError(f"camera must be a PinholeCamera, got {type(camera).__name__}")
        self.camera = camera
        self.config = config
        self.K = np.asarray(camera.K, np.float64)
        self.bounds = ImageBounds.of(camera)
        self.extractor = OrbExtractor(config.orb, camera)
        # compile (or load from numba's cache) the pose solver now, not inside the first tracked frame
        pose_kernels.warmup()
        # ORB-SLAM doubles the feature budget while initialising a monocular map
        self.init_extractor = OrbExtractor(replace(config.orb, n_features=2 * config.orb.n_features), camera)
        self.maps: list[Map] = []
        self._records: list = []  # per frame: (timestamp, state, map_id, ref_kf_id, T_frame_ref or None)
        self._timings: list[FrameTiming] = []
        self._frame_index = -1
        self._init_time_s = None
        self._start = None  # (model, parallax in degrees) of the first map's two-view start
        self._t_first = None
        self.loops = 0
        self.merges = 0
        self.pose_corrections = 0  # loops closed and global BAs landed: past poses moved as a whole
        self._map_db = None  # keyframe database of a loaded map, for relocalisation without a loop closer
        self._ba_runner = BundleAdjustRunner(worker=config.ba_worker and config.local_ba
                                             and config.mapping.ba_lag_frames > 0)
        self._ba_runner.start()  # boots while the map initialises
        # the global BA of a loop gets a worker of its own: queued in front of the local BAs, its second of
        # work would hold them, and so tracking, back (docs/slam.md, Loop closing)
        gba_deferred = config.loop_closing and config.loop.global_ba_beside_tracking
        self._gba_runner = BundleAdjustRunner(worker=config.ba_worker and gba_deferred and not config.localization_only,
                                              pool="global", solver=global_ba.solve, inline_at_result=True)
        self._gba_runner.start()
        _set_cv_threads(config.cv_threads, self._ba_runner.worker)
        self._start_map()
        self.atlas = self._make_atlas() if config.loop_closing and not config.localization_only else None
        if map is not None:
            self._adopt_map(map)

    # --- map lifecycle -----------------------------------------------------------------------
    def _start_map(self) -> None:
        cfg = self.config
        m = Map(cfg.orb.scale_factor, cfg.orb.n_levels, cfg.mapping.covisibility_min_shared)
        self.maps.append(m)
        self.map = m
        self.map_id = len(self.maps) - 1
        self.mapper = self._make_mapper(m)
        self.loop_closer = self._make_loop_closer(m) if cfg.loop_closing else None
        self.state = "not_initialized"
        self._init_ref: Frame | None = None
        self._init_ref_index = 0
        self._last: Frame | None = None
        self._velocity = None
        self._ref_kf = None
        self._last_kf_index = 0
        self._lost_since = None
        self._last_reloc_index = -(10**9)
        self._kf_cache: dict[int, np.ndarray] = {}
        self._kf_parent: dict[int, int] = {}
        self._kf_rel: dict[int, tuple] = {}  # culled kf -> (parent id, T_kf_parent)

    def _adopt_map(self, m: Map) -> None:
        """Replace the current (empty) map by ``m``: index its keyframes and wait to relocalise in it."""
        if not isinstance(m, Map):
            raise SlamError(f"map must be a geoexplore.slam.map.Map, got {type(m).__name__}")
        if not m.keyframes:
            raise SlamError("map has no keyframes; there is nothing to localise against")
        self.maps[-1] = m
        self.map = m
        self.mapper = self._make_mapper(m)
        self.loop_closer = self._make_loop_closer(m) if self.config.loop_closing else None
        try:
            from geoexplore.slam.bow import Vocabulary
            from geoexplore.slam.map_io import database_for_map

            if getattr(self, "_vocabulary", None) is None:
                self._vocabulary = Vocabulary.load()
            self._map_db = database_for_map(m, self._vocabulary)
            if self.loop_closer is not None:
                self.loop_closer.database = self._map_db
        except ImportError as exc:  # relocalisation then falls back to the latest keyframes
            log.warning("place recognition unavailable for the loaded map: %s", exc)
        kids = sorted(m.keyframes)
        # spanning tree for trajectory bookkeeping: each keyframe hangs on the previous one
        self._kf_parent = {k: (kids[i - 1] if i else k) for i, k in enumerate(kids)}
        self._cache_keyframes()
        self.state = "lost"

    def load_map(self, path) -> "Slam":
        """Load a map saved by :meth:`save_map` and relocalise in it from the next frame on.

        Must be called before the first :meth:`track`. The map's camera matrix must equal this camera's
        (its keypoints are pixels of that camera).

        Raises
        ------
        SlamError
            Frames were already tracked, or the map was made with another camera matrix.
        InputFormatError
            The file is not a readable geoexplore map.
        """
        from geoexplore.slam.map_io import load_map

        if self._records:
            raise SlamError(f"load_map({path}): call it before the first frame, {len(self._records)} tracked")
        m, meta = load_map(path)
        K_map = meta.get("K")
        if K_map is not None and not np.allclose(K_map, self.K, rtol=1e-6, atol=1e-6):
            raise SlamError(f"{path}: map camera matrix {np.round(K_map, 3).tolist()} differs from this camera's "
                            f"{np.round(self.K, 3).tolist()}")
        self._adopt_map(m)
        return self

    def save_map(self, path, metadata: dict | None = None):
        """Write the current map to ``path`` (``.npz``, format in docs/slam_backend.md), atomically.

        A local BA still in flight is applied first (:meth:`sync`).

        Returns
        -------
        pathlib.Path
        """
        from geoexplore.slam.map_io import save_map

        self.sync()
        meta = {"width": int(self.camera.width), "height": int(self.camera.height)}
        meta.update(metadata or {})
        return save_map(path, self.map, self.K, metadata=meta)

    def _make_mapper(self, m: Map) -> LocalMapper:
        return LocalMapper(m, self.K, self.config.mapping, self.config.local_ba, runner=self._ba_runner)

    def sync(self) -> None:
        """Apply the local BA (``MappingConfig.ba_lag_frames``) and the global BA of a loop
        (``LoopConfig.global_ba_lag_frames``) still in flight to the active map.

        :func:`run_sequence` calls it after the last frame; call it before reading the final map
        of a run driven by :meth:`track`. The accessors do not call it, so reading the map mid-run
        leaves the run as it would have been.
        """
        self.mapper.sync()
        self._land_global_ba(self.loop_closer.sync() if self.loop_closer is not None else False)

    def _sync_local_ba(self) -> None:
        self.mapper.sync()

    def _land_global_ba(self, applied: bool, ref_before=None) -> None:
        """After a deferred global BA moved the map: the last frame follows its reference keyframe."""
        if not applied:
            return
        self.pose_corrections += 1
        ref = self._ref_kf
        if ref_before is not None and ref is not None and ref.id in self.map.keyframes and self._last is not None \
                and self._last.T_cam_world is not None:
            # the same world correction as the keyframe's (global_ba.keyframe_corrections), so the motion
            # model predicts the next frame in the corrected map
            self._last.T_cam_world = self._last.T_cam_world @ invert(ref_before) @ ref.T_cam_world
        self._cache_keyframes()

    def _make_loop_closer(self, m):
        """The back end's loop closer (BoW place recognition, Sim(3), pose graph) for map ``m``, or None."""
        try:
            from geoexplore.slam.bow import Vocabulary
            from geoexplore.slam.loop_closing import LoopCloser
        except ImportError as exc:  # the back end is optional for tracking
            log.warning("loop closing unavailable: %s", exc)
            return None
        if getattr(self, "_vocabulary", None) is None:
            self._vocabulary = Vocabulary.load()
        lc = LoopCloser(m, self.K, replace(self.config.loop, seed=self.config.seed), vocabulary=self._vocabulary,
                        parent_of=lambda k: self._kf_parent.get(k), gba_runner=self._gba_runner)
        lc.settle_map = self._sync_local_ba  # a loop or a GBA is applied on the map with its last BA applied
        return lc

    def _make_atlas(self):
        """ORB-SLAM3's Atlas for the retired maps (needs the BoW vocabulary), or None."""
        try:
            from geoexplore.slam.atlas import Atlas, AtlasConfig
            from geoexplore.slam.bow import Vocabulary
        except ImportError as exc:
            log.warning("map merging unavailable: %s", exc)
            return None
        if getattr(self, "_vocabulary", None) is None:
            self._vocabulary = Vocabulary.load()
        return Atlas(self.K, self._vocabulary, AtlasConfig(seed=self.config.seed))

    def _try_merge(self, kf, frame, timer) -> bool:
        """Merge the active map with a retired one that sees the same place as keyframe ``kf``."""
        if self.atlas is None or len(self.atlas) == 0 or kf.id not in self.map.keyframes:
            return False
        from geoexplore.slam.atlas import global_ba_problem, spanning_parents, transform_pose, transform_records
        from geoexplore.slam.map_io import database_for_map

        with timer("loop_closing"):
            cand = self.atlas.detect(kf, self.map)
            if not cand:
                return False
            self.sync()
            other = self.atlas.maps[cand.map_index]
            other_id = next(i for i, m in enumerate(self.maps) if m is other)
            # like a loop's, the merge's global BA runs beside tracking when the loops' do
            defer = self.loop_closer is not None and self.loop_closer.config.global_ba_beside_tracking
            res = self.atlas.merge(self.map, cand, global_ba=False if defer else None)
            if not res:
                log.info("keyframe %d: merge with map %d failed: %s", kf.id, other_id, res.reason)
                return False
            src, tgt = (self.map_id, other_id) if res.source_is_active else (other_id, self.map_id)
            self._records = transform_records(self._records, src, tgt, res)
            self.maps[src] = res.map
            if res.source_is_active:  # the tracking state moves with the active map into the merged frame
                S = res.S_target_source
                for fr in (frame, self._last):  # the frame being tracked and the previous one
                    if fr is not None and fr.T_cam_world is not None:
                        fr.T_cam_world = transform_pose(fr.T_cam_world, S)
                        fr.point_ids = np.array([res.point_ids.get(int(p), -1) for p in fr.point_ids.tolist()],
                                                np.int64)
                self._ref_kf = res.map.keyframes.get(res.kf_ids.get(self._ref_kf.id, -1)) if self._ref_kf else None
                self.map, self.map_id = res.map, tgt
                self.mapper = self._make_mapper(res.map)
                self.loop_closer = self._make_loop_closer(res.map)
                if self.loop_closer is not None:
                    self.loop_closer.database = database_for_map(res.map, self._vocabulary)
                self._kf_parent, self._kf_rel, self._kf_cache = {}, {}, {}
            elif self.loop_closer is not None:
                for new in res.kf_ids.values():
                    if new in self.map.keyframes:
                        self.loop_closer.database.add_descriptors(new, self.map.keyframes[new].features.descriptors)
            for k, p in spanning_parents(self.map).items():
                self._kf_parent.setdefault(k, p)
            for k in self.map.keyframes:
                self._kf_parent.setdefault(k, k)
            self._velocity = None
            if res.global_ba_due:
                problem = global_ba_problem(self.map, self.K, self.atlas.config, res.gauge_kf)
                if problem is not None:  # (None would make the loop closer build its own)
                    kf_id = res.kf_ids.get(kf.id, kf.id) if res.source_is_active else kf.id
                    self.loop_closer.submit_global_ba(kf_id, problem)
            self._cache_keyframes()
        self.merges += 1
        log.info("keyframe %d: merged map %d into map %d (scale %.3f, %d fused)", kf.id, src, tgt,
                 res.S_target_source.s, res.n_fused)
        return True

    def _close_loops(self, kf, timer) -> bool:
        """Run the loop closer on a new keyframe (it also indexes the keyframe for relocalisation)."""
        if self.loop_closer is None:
            return False
        landed = self.loop_closer.gbas_landed
        with timer("loop_closing"):
            res = self.loop_closer.process(kf)
        if res:
            self.loops += 1
            self.pose_corrections += 1
            log.info("loop closed: keyframe %d <-> %d (%d matches)", res.kf_id, res.loop_kf_id, res.n_matches)
        if res or self.loop_closer.gbas_landed != landed:  # a loop candidate lands the GBA in flight first
            self._cache_keyframes()
        return bool(res)

    def _reset_map(self) -> None:
        """Drop the current map (it was too small to keep) and start initialising again."""
        dropped = self.map_id
        self.maps.pop()
        self._records = [r if r[2] != dropped else (r[0], "lost", -1, -1, None) for r in self._records]
        self._start_map()

    # --- public API --------------------------------------------------------------------------
    def track(self, image, timestamp: float, features: OrbFeatures | None = None) -> TrackResult:
        """Track one image; never raises on image content (black, saturated, textureless -> lost).

        Parameters
        ----------
        image : (h, w) uint8 or (h, w, 3) uint8
            Must match the camera's size.
        timestamp : float
            Seconds, increasing from frame to frame (the motion model and the trajectory accessors
            take the frames in time order).
        features : OrbFeatures, optional
            The image's features, already extracted with ``OrbExtractor(config.orb, camera)``
            (e.g. by :class:`~geoexplore.slam.prefetch.FeaturePrefetcher` on the other core).
            They replace the tracker's own extraction; while initialising, the tracker still
            extracts with its doubled budget and ignores them.
        """
        img = np.asarray(image)
        if img.ndim not in (2, 3) or img.shape[:2] != (self.camera.height, self.camera.width):
            raise SlamError(f"image must be ({self.camera.height}, {self.camera.width}) to match the camera, "
                            f"got {img.shape}")
        if features is not None and not isinstance(features, OrbFeatures):
            raise SlamError(f"features must be OrbFeatures, got {type(features).__name__}")
        self._frame_index += 1
        t0 = time.perf_counter()
        timer = StageTimer()
        try:
            result = self._track(img, float(timestamp), timer, features)
        except (np.linalg.LinAlgError, RuntimeError, ValueError, FloatingPointError, _cv2_error()) as exc:
            # numerical trouble in one frame (an OpenCV assertion included) must not end the run: count it as lost
            log.warning("frame %d (t=%.6f): tracking failed: %s", self._frame_index, timestamp, exc)
            self.state = "lost" if self.map.keyframes else "not_initialized"
            self._velocity = None
            result = TrackResult(self.state, None, 0, False, float(timestamp), self.map_id)
            self._record(result, None)
        total = 1e3 * (time.perf_counter() - t0)
        self._timings.append(FrameTiming(self._frame_index, float(timestamp), total, result.state,
                                         result.is_keyframe, dict(timer.stages)))
        return result

    def skip(self, timestamp: float) -> TrackResult:
        """Record a frame that could not be read: it counts as lost, the motion model is dropped."""
        self._frame_index += 1
        self._velocity = None
        state = "lost" if self.state != "not_initialized" else "not_initialized"
        result = TrackResult("lost", None, 0, False, float(timestamp), self.map_id)
        self._records.append((float(timestamp), "lost", self.map_id, -1, None))
        self._timings.append(FrameTiming(self._frame_index, float(timestamp), 0.0, "lost", False, {}))
        if state == "lost":
            self.state = "lost"
            if self._lost_since is None:
                self._lost_since = self._frame_index
        return result

    def _record(self, result: TrackResult, frame: Frame | None) -> None:
        if result.tracked and frame is not None and self._ref_kf is not None:
            rel = frame.T_cam_world @ self._ref_kf.T_world_cam
            self._records.append((result.timestamp, result.state, self.map_id, self._ref_kf.id, rel))
        else:
            self._records.append((result.timestamp, result.state, self.map_id, -1, None))

    def _charge_wait(self, ms: float) -> None:
        """Add time spent waiting for prefetched features to the last frame's timing, as extraction."""
        t = self._timings[-1]
        stages = dict(t.stages)
        stages["extraction"] = stages.get("extraction", 0.0) + float(ms)
        self._timings[-1] = replace(t, total=t.total + float(ms), stages=stages)

    def _track(self, img, timestamp, timer, features=None) -> TrackResult:
        if self._t_first is None:
            self._t_first = time.perf_counter()
        if self.state == "not_initialized":
            if self.config.localization_only:  # nothing to localise against, and no map may be made
                result = TrackResult("not_initialized", None, 0, False, timestamp, self.map_id)
                self._record(result, None)
                return result
            return self._initialize(img, timestamp, timer)
        with timer("extraction"):
            feats = features if features is not None else self.extractor(img)
        frame = Frame(timestamp, feats)
        with timer("local_ba"):  # a deferred BA lands before this frame is tracked once it is old enough
            self.mapper.tick()
        if self.loop_closer is not None and self.loop_closer.busy:
            with timer("loop_closing"):  # and so does a loop's global BA
                ref = self._ref_kf
                ref_before = ref.T_cam_world.copy() if ref is not None and ref.id in self.map.keyframes else None
                self._land_global_ba(self.loop_closer.tick(self.mapper.busy), ref_before)
        cfg = self.config.tracking
        state = "lost"
        res = None
        is_kf = False
        if self.state in ("ok", "relocalized") and self._last is not None and len(feats) > 0:
            if self._velocity is not None:
                with timer("matching"):
                    res = track_with_motion_model(frame, self._last, self._velocity, self.map, self.K, self.bounds,
                                                  cfg)
            if res is None or not res.ok:
                ref = self._ref_kf if self._ref_kf is not None and self._ref_kf.id in self.map.keyframes else None
                if ref is None and self.map.keyframes:
                    ref = self.map.keyframes[max(self.map.keyframes)]
                if ref is not None:
                    with timer("matching"):
                        res = track_reference_keyframe(frame, ref, self.map, self.K, self._last.T_cam_world, cfg)
            if res is not None and res.ok:
                state = "ok"
        elif self.state == "lost" and len(feats) > 0:
            with timer("matching"):
                res, kf = self._relocalize(frame)
            if res.ok:
                state = "relocalized"
                self._ref_kf = kf
                self._last_reloc_index = self._frame_index
        n_inl = 0
        if state != "lost":
            with timer("pose_optimization"):
                th = 3.0 if self._frame_index - self._last_reloc_index < 2 else 1.0
                res2, ref = track_local_map(frame, self.map, self.K, self.bounds, cfg, th=th)
            n_inl = res2.n_inliers
            recently = self._frame_index - self._last_reloc_index < 20
            need = 50 if recently else cfg.min_inliers
            if not res2.ok or n_inl < need:
                state = "lost"
            else:
                if ref is not None:
                    self._ref_kf = ref
        if state == "lost":
            return self._on_lost(frame, timestamp)
        # tracked
        if self._last is not None and self._last.T_cam_world is not None and self.state != "lost":
            self._velocity = frame.T_cam_world @ invert(self._last.T_cam_world)
        else:
            self._velocity = None
        self._lost_since = None
        frames_since = self._frame_index - self._last_kf_index
        if not self.config.localization_only and need_new_keyframe(frame, self._ref_kf, self.map, n_inl,
                                                                   frames_since, cfg, self.mapper.busy):
            t_kf = time.perf_counter()
            kf = self._insert_keyframe(frame)
            dt = 1e3 * (time.perf_counter() - t_kf)
            # local BA on its own; triangulation, fusion and culling as "mapping"
            timer.add("local_ba", self.mapper.last_ba_ms)
            timer.add("mapping", dt - self.mapper.last_ba_ms)
            is_kf = kf is not None
            if kf is not None and kf.id in self.map.keyframes:
                loop = self._close_loops(kf, timer)
                if not loop and self._try_merge(kf, frame, timer):
                    kf = self.map.keyframes.get(self._ref_kf.id, kf) if self._ref_kf is not None else kf
                    loop = True
                # the frame is the keyframe: take its pose after local BA (and loop correction)
                frame.T_cam_world = self.map.keyframes[kf.id].T_cam_world.copy()
                if loop:
                    self._velocity = None
        self.state = state
        self._last = frame
        result = TrackResult(state, invert(frame.T_cam_world), n_inl, is_kf, timestamp, self.map_id)
        self._record(result, frame)
        return result

    def _on_lost(self, frame: Frame, timestamp: float) -> TrackResult:
        self._velocity = None
        if self._lost_since is None:
            self._lost_since = self._frame_index
        n_kf = len(self.map.keyframes)
        if self.config.localization_only:  # the map is frozen: keep relocalising in it
            self.state = "lost"
            self._records.append((timestamp, "lost", self.map_id, -1, None))
            return TrackResult("lost", None, 0, False, timestamp, self.map_id)
        if n_kf <= self.config.tracking.reset_max_keyframes and self.state != "lost":
            # ORB-SLAM: lost right after initialisation -> the map is not worth keeping
            log.info("frame %d: tracking lost with %d keyframes; reinitialising", self._frame_index, n_kf)
            self._reset_map()
            self.state = "not_initialized"
            result = TrackResult("not_initialized", None, 0, False, timestamp, self.map_id)
            self._records.append((timestamp, "lost", self.map_id, -1, None))
            return result
        self.state = "lost"
        if self._frame_index - self._lost_since > self.config.tracking.max_frames_between_kf * 3:
            log.info("frame %d: relocalisation failed for %d frames; starting a new map", self._frame_index,
                     self._frame_index - self._lost_since)
            self.sync()  # the retired map keeps its last BA
            if self.atlas is not None and self.map.keyframes:
                self.atlas.add(self.map, self.loop_closer.database if self.loop_closer is not None else None)
            self._start_map()
        result = TrackResult("lost", None, 0, False, timestamp, self.map_id)
        self._records.append((timestamp, "lost", self.map_id, -1, None))
        return result

    def _relocalize(self, frame: Frame):
        """BoW candidates from the loop closer's keyframe database, else the recent keyframes."""
        seed = self.config.seed + self._frame_index
        db = self.loop_closer.database if self.loop_closer is not None else self._map_db
        if db is not None and len(db.ids()) > 0:
            from geoexplore.slam.relocalization import relocalize as bow_relocalize

            r = bow_relocalize(frame.features, self.map, db, self.K, seed=seed)
            if r.ok and r.kf_id in self.map.keyframes:
                frame.point_ids = np.asarray(r.point_ids, np.int64).copy()
                frame.T_cam_world = np.asarray(r.T_cam_world, np.float64)
                from geoexplore.slam.backend import PoseOptResult

                return (PoseOptResult(frame.T_cam_world, frame.point_ids >= 0, r.n_inliers, True),
                        self.map.keyframes[r.kf_id])
        return relocalize(frame, self._relocalization_candidates(), self.map, self.K, self.config.tracking, seed=seed)

    def _relocalization_candidates(self) -> list:
        m = self.map
        if not m.keyframes:
            return []
        ids = sorted(m.keyframes)[-5:]
        if self._ref_kf is not None and self._ref_kf.id in m.keyframes:
            ids = [self._ref_kf.id] + [k.id for k in m.covisible(self._ref_kf, 4)] + ids
        seen, out = set(), []
        for k in ids:
            if k not in seen and k in m.keyframes:
                seen.add(k)
                out.append(m.keyframes[k])
        return out[:8]

    # --- initialisation ----------------------------------------------------------------------
    def _initialize(self, img, timestamp, timer) -> TrackResult:
        with timer("extraction"):
            feats = self.init_extractor(img)
        frame = Frame(timestamp, feats)
        icfg = self.config.init
        not_init = TrackResult("not_initialized", None, 0, False, timestamp, self.map_id)
        if self._init_ref is None:
            if len(feats) > icfg.min_matches:
                self._init_ref = frame
                self._init_ref_index = self._frame_index
            self._records.append((timestamp, "not_initialized", self.map_id, -1, None))
            return not_init
        ref = self._init_ref
        with timer("matching"):
            window = 100.0 * max(self.camera.width, self.camera.height) / 640.0
            i1, i2 = search_for_initialization(ref.features, feats, window=window)
        if len(i1) < icfg.min_matches:
            if len(feats) > icfg.min_matches:
                self._init_ref = frame
                self._init_ref_index = self._frame_index
            self._records.append((timestamp, "not_initialized", self.map_id, -1, None))
            return not_init
        with timer("pose_optimization"):
            tv = reconstruct_two_view(ref.features.uv_un[i1], feats.uv_un[i2], self.K, icfg,
                                      seed=self.config.seed + self._frame_index)
        if tv.ok and tv.parallax_deg > icfg.max_parallax_deg:
            tv = TwoViewResult(False, f"parallax {tv.parallax_deg:.1f} deg (> {icfg.max_parallax_deg} deg): "
                               "matches of a repeated texture", tv.model, rh=tv.rh)
        if not tv.ok:
            log.debug("frame %d: no initialisation: %s", self._frame_index, tv.reason)
            if self._frame_index - self._init_ref_index > icfg.max_frames_apart and "static" not in tv.reason:
                self._init_ref = frame
                self._init_ref_index = self._frame_index
            self._records.append((timestamp, "not_initialized", self.map_id, -1, None))
            return not_init
        with timer("local_ba"):
            ok = self._create_initial_map(ref, frame, i1[tv.good], i2[tv.good], tv)
        if not ok:
            self._reset_map()
            self._records.append((timestamp, "not_initialized", self.map_id, -1, None))
            return TrackResult("not_initialized", None, 0, False, timestamp, self.map_id)
        for kf in sorted(self.map.keyframes.values(), key=lambda k: k.id):
            self._close_loops(kf, timer)  # indexes them for place recognition (too few keyframes for a loop)
        self._init_time_s = time.perf_counter() - self._t_first
        if self._start is None:  # the first map's start, as init_frame counts it
            self._start = (tv.model, float(tv.parallax_deg))
        self.state = "ok"
        log.info("frame %d: initialised (%s, %d points, parallax %.1f deg)", self._frame_index, tv.model,
                 tv.n_good, tv.parallax_deg)
        result = TrackResult("ok", invert(frame.T_cam_world), int(tv.n_good), True, timestamp, self.map_id)
        self._record(result, frame)
        return result

    def _create_initial_map(self, ref: Frame, cur: Frame, i1, i2, tv) -> bool:
        m = self.map
        kf0 = m.add_keyframe(ref.timestamp, np.eye(4), ref.features)
        kf1 = m.add_keyframe(cur.timestamp, tv.T_c2_c1, cur.features)
        pts = tv.points_c1[tv.good]
        for X, a, b in zip(pts, i1.tolist(), i2.tolist()):
            mp = m.add_point(X, kf0, a)
            m.add_observation(mp, kf1, b)
            m.update_point(mp)
        m.update_connections(kf0)
        m.update_connections(kf1)
        # Initial BA over the points (ORB-SLAM runs a global BA here); the two keyframes fix the gauge.
        obs = []
        for mp in m.points.values():
            for kid, idx in mp.observations.items():
                f = m.keyframes[kid].features
                obs.append((kid, mp.id, f.uv_un[idx, 0], f.uv_un[idx, 1], f.levels[idx]))
        res = backend.local_bundle_adjust({0: kf0.T_cam_world, 1: kf1.T_cam_world}, {0, 1},
                                          {p.id: p.xyz for p in m.points.values()}, obs, self.K, iterations=10)
        if res.ok:
            for p, X in res.point_xyz.items():
                if p in m.points:
                    m.points[p].xyz = np.asarray(X, np.float64)
            for _kid, p in res.outlier_observations:
                if p in m.points:
                    m.erase_point(m.points[p])
        for mp in list(m.points.values()):
            m.update_point(mp)
        if len(m.points) < self.config.init.min_map_points:
            log.info("initial map has %d points after BA: reset", len(m.points))
            return False
        cur.T_cam_world = kf1.T_cam_world.copy()
        cur.point_ids = kf1.point_ids.copy()
        self._ref_kf = kf1
        self._last = cur
        self._last_kf_index = self._frame_index
        self._kf_parent = {0: 0, 1: 0}
        self._cache_keyframes()
        return True

    # --- keyframes ---------------------------------------------------------------------------
    def _insert_keyframe(self, frame: Frame):
        m = self.map
        kf = m.add_keyframe(frame.timestamp, frame.T_cam_world, frame.features)
        good = (frame.point_ids >= 0) & ~frame.outlier
        kf.point_ids[:] = -1
        for idx in np.flatnonzero(good).tolist():
            if int(frame.point_ids[idx]) in m.points:
                kf.point_ids[idx] = frame.point_ids[idx]
        self._kf_parent[kf.id] = self._ref_kf.id if self._ref_kf is not None else kf.id
        stats = self.mapper.run(kf)
        log.debug("keyframe %d: %s", kf.id, stats)
        self._last_kf_index = self._frame_index
        if kf.id in m.keyframes:
            self._ref_kf = kf
        self._cache_keyframes()
        return kf

    def _cache_keyframes(self) -> None:
        """Remember poses so frames referenced to a culled keyframe can still be placed."""
        m = self.map
        for kid in list(self._kf_cache):
            if kid not in m.keyframes and kid not in self._kf_rel:
                parent = self._kf_parent.get(kid, 0)
                while parent not in m.keyframes and parent in self._kf_rel and parent != kid:
                    parent = self._kf_rel[parent][0]
                pose_parent = m.keyframes[parent].T_cam_world if parent in m.keyframes else self._kf_cache.get(parent)
                if pose_parent is not None:
                    self._kf_rel[kid] = (parent, self._kf_cache[kid] @ invert(pose_parent))
        for kid, kf in m.keyframes.items():
            self._kf_cache[kid] = kf.T_cam_world.copy()

    def _kf_pose_now(self, kid: int, map_id: int):
        """Current T_cam_world of keyframe ``kid`` (following culled keyframes to their parents)."""
        if map_id != self.map_id:
            return None
        m = self.map
        T = np.eye(4)
        seen = set()
        while kid not in m.keyframes:
            if kid in seen or kid not in self._kf_rel:
                return None
            seen.add(kid)
            parent, rel = self._kf_rel[kid]
            T = T @ rel
            kid = parent
        return T @ m.keyframes[kid].T_cam_world

    # --- accessors ---------------------------------------------------------------------------
    def _main_map_id(self) -> int:
        counts = {}
        for r in self._records:
            if r[1] in ("ok", "relocalized") and r[2] >= 0:
                counts[r[2]] = counts.get(r[2], 0) + 1
        if not counts:
            return self.map_id
        return max(counts, key=lambda k: (counts[k], k))

    def trajectory(self) -> Trajectory:
        """Every tracked frame's ``T_world_cam`` (of the map with most tracked frames), after local BA."""
        return self._map_trajectory(self._main_map_id())

    def recent_trajectory(self, since: float) -> Trajectory:
        """The current map's tracked frames stamped ``since`` (seconds) or later, at the keyframe poses
        of now: after a loop closure or a global BA (``pose_corrections``) they are the corrected ones.
        Frames are taken to be tracked in time order, as :meth:`track` asks."""
        start = bisect.bisect_left(self._records, float(since), key=lambda r: r[0])
        return self._map_trajectory(self.map_id, start)

    def _map_trajectory(self, mid: int, start: int = 0) -> Trajectory:
        """The tracked frames of map ``mid`` among the records from index ``start`` on."""
        ts, poses = [], []
        for t, _state, map_id, ref_id, rel in self._records[start:]:
            if map_id != mid or rel is None:
                continue
            T_ref = self._kf_pose_now(ref_id, map_id) if map_id == self.map_id else None
            if T_ref is None:
                T_ref = self._frozen_pose(map_id, ref_id)
            if T_ref is None:
                continue
            poses.append(invert(rel @ T_ref))
            ts.append(t)
        return Trajectory(np.asarray(ts, np.float64), np.asarray(poses).reshape(-1, 4, 4))

    def _frozen_pose(self, map_id, kid):
        if 0 <= map_id < len(self.maps):
            kf = self.maps[map_id].keyframes.get(kid)
            if kf is not None:
                return kf.T_cam_world
        return None

    def keyframe_trajectory(self) -> Trajectory:
        """Keyframe poses ``T_world_cam`` of the main map, sorted by time."""
        m = self.maps[self._main_map_id()] if self.maps else self.map
        kfs = sorted(m.keyframes.values(), key=lambda k: k.timestamp)
        return Trajectory(np.array([k.timestamp for k in kfs], np.float64),
                          np.array([k.T_world_cam for k in kfs]).reshape(-1, 4, 4))

    def tracked_map_points(self) -> np.ndarray:
        """(n, 3) float64 map points the last frame tracked (ORB-SLAM's ``GetTrackedMapPoints``).

        The matches that survived the frame's pose optimisation and are still in the map, at
        their current positions in the SLAM world; empty unless the last frame was tracked.
        """
        f = self._last
        if f is None or self.state not in ("ok", "relocalized"):
            return np.zeros((0, 3))
        ids = f.point_ids[(f.point_ids >= 0) & ~f.outlier]
        pts = self.map.points
        ids = np.fromiter((i for i in ids.tolist() if i in pts), np.int64)
        return self.map.gather(ids, "xyz")[0] if ids.size else np.zeros((0, 3))

    def map_points(self) -> np.ndarray:
        """(n, 3) float64 map points of the main map, SLAM world frame."""
        m = self.maps[self._main_map_id()] if self.maps else self.map
        return m.points_xyz()

    def timings(self) -> list:
        """Per-frame :class:`~geoexplore.slam.timing.FrameTiming` records (ms)."""
        return list(self._timings)

    @property
    def init_time_s(self):
        """Seconds from the first frame to a successful initialisation (None if never)."""
        return self._init_time_s

    def stats(self) -> dict:
        """Counts for ``stats.json``.

        ``local_ba`` holds the number of local BAs applied, how many were solved in the worker
        process, and their mean optimisation time (ms) where they ran; ``global_ba`` the same for
        the deferred global BAs of loops (``LoopConfig.global_ba_lag_frames`` > 0; a GBA run at
        the loop is not counted). ``init_model`` ("H" or "F") and ``init_parallax_deg`` describe the
        first map's two-view start, as ``init_frame`` does (None before one, or for a loaded map).
        """
        n = len(self._records)
        tracked = sum(1 for r in self._records if r[1] in ("ok", "relocalized"))
        lost = sum(1 for r in self._records if r[1] == "lost")
        m = self.maps[self._main_map_id()] if self.maps else self.map
        init_i = next((i for i, r in enumerate(self._records) if r[1] == "ok"), None)
        after = self._timings[init_i + 1:] if init_i is not None else []
        ms = sum(t.total for t in after)
        return {
            "frames": n,
            "tracked": tracked,
            "lost": lost,
            "not_initialized": n - tracked - lost,
            "keyframes": len(m.keyframes),
            "map_points": len(m.points),
            "loops": self.loops,
            "maps": len(self.maps),
            "merges": self.merges,
            "init_time_s": self._init_time_s,
            "init_frame": init_i,
            "init_model": self._start[0] if self._start else None,
            "init_parallax_deg": self._start[1] if self._start else None,
            "fps_excl_init": (len(after) / (ms / 1e3)) if ms > 0 else None,
            # the solver's own time (the per-frame ``local_ba`` stage is what the tracker spent on it)
            "local_ba": self._ba_runner.stats(),
            "global_ba": self._gba_runner.stats(),
        }


@dataclass(frozen=True)
class SequenceRun:
    """A finished run over a sequence (see :func:`run_sequence`).

    Attributes
    ----------
    results : tuple of TrackResult
        One per frame fed (unreadable frames count as lost).
    trajectory, keyframes : Trajectory
        ``T_world_cam`` in the SLAM frame.
    map_points : (n, 3) float64
    timings : tuple of FrameTiming
    stats : dict
        :meth:`Slam.stats` plus ``unreadable`` (frames skipped for a decode error).
    camera : PinholeCamera
        The camera after ``downscale``.
    """

    results: tuple
    trajectory: Trajectory
    keyframes: Trajectory
    map_points: np.ndarray
    timings: tuple
    stats: dict
    camera: object


def run_sequence(sequence, config: SlamConfig | None = None, downscale: float = 1.0, max_frames=None,
                 progress=None, load_map=None, save_map=None, prefetch: bool = True) -> SequenceRun:
    """Run the SLAM over a :class:`geoexplore.io.sequences.Sequence` (EuRoC ASL or TUM).

    Parameters
    ----------
    sequence : Sequence
    config : SlamConfig
    downscale : float
        Resize factor for every image (thesis Fig. 14: 1.0, 0.75, 0.5); the camera is scaled to match.
    max_frames : int, optional
        Use only the first N frames.
    progress : callable(done, total), optional
    load_map : path, optional
        Start from this saved map (:meth:`Slam.load_map`); with ``config.localization_only`` it stays frozen.
    save_map : path, optional
        Write the final map there (:meth:`Slam.save_map`).
    prefetch : bool
        Read and extract the next frames in a worker process while tracking
        (:class:`~geoexplore.slam.prefetch.FeaturePrefetcher`); the result is the same as
        without. The time the tracker waits for a frame's features counts as its extraction.

    Raises
    ------
    SlamError
        Fewer than 2 frames, or fewer than 2 readable frames.
    """
    from geoexplore.errors import InputFormatError
    from geoexplore.slam.prefetch import FeaturePrefetcher

    config = config if config is not None else SlamConfig()

    n = len(sequence) if max_frames is None else min(len(sequence), int(max_frames))
    if n < 2:
        raise SlamError(f"{sequence.name}: {n} frame(s); SLAM needs at least 2")
    if not downscale > 0:
        raise SlamError(f"downscale must be > 0, got {downscale}")
    camera = sequence.camera if downscale == 1.0 else sequence.camera.scaled(downscale)
    slam = Slam(camera, config)
    if load_map is not None:
        slam.load_map(load_map)
    results = []
    unreadable = 0
    source = FeaturePrefetcher(sequence.image_paths[:n], camera, config.orb, worker=prefetch)
    try:
        for i in range(n):
            t = float(sequence.timestamps[i])
            t_wait = time.perf_counter()
            try:
                img, feats, shape = source.get(i)
            except InputFormatError as exc:
                log.warning("frame %d: %s; skipped (counted as lost)", i, exc)
                unreadable += 1
                results.append(slam.skip(t))
                if progress is not None:
                    progress(i + 1, n)
                continue
            wait_ms = 1e3 * (time.perf_counter() - t_wait)
            if shape != (sequence.camera.height, sequence.camera.width):
                raise SlamError(f"{sequence.image_paths[i]}: image is {shape[1]}x{shape[0]} but the calibration "
                                f"says {sequence.camera.width}x{sequence.camera.height}")
            results.append(slam.track(img, t, features=feats))
            if feats is not None:
                # the worker's extraction overlaps tracking; only the time spent waiting for it is charged
                slam._charge_wait(wait_ms)
            if progress is not None:
                progress(i + 1, n)
        slam.sync()
    finally:
        source.close()
    if n - unreadable < 2:
        raise SlamError(f"{sequence.name}: only {n - unreadable} readable frame(s); SLAM needs at least 2")
    stats = slam.stats()
    stats["frames"] = n
    stats["unreadable"] = unreadable
    stats["localization_only"] = bool(config.localization_only)
    if save_map is not None:
        slam.save_map(save_map, metadata={"sequence": str(sequence.name)})
    return SequenceRun(tuple(results), slam.trajectory(), slam.keyframe_trajectory(), slam.map_points(),
                       tuple(slam.timings()), stats, camera)
