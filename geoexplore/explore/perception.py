"""SLAM perception for the loop: monocular SLAM, the alignment stage and keyframe scans.

Per frame (the thesis' ORB-SLAM node at the camera rate) the grey image goes into
:class:`geoexplore.slam.system.Slam`. Tracked camera centres go into the
:class:`~geoexplore.mapping.alignment.AlignmentStage` together with reference positions
(the true camera position in simulation, or, with ``real_life``, the dead-reckoned one),
and the Sim(3) is re-estimated at the alignment rate (10 Hz). Each keyframe (its camera
centre and the map points it observes) becomes one scan for the occupancy map once an
alignment exists; keyframes made before that are kept and inserted when it arrives.

Real-life mode follows the thesis' scale initialisation: while the alignment window is
degenerate (a straight forward flight), the scale comes from
:func:`~geoexplore.mapping.dead_reckoning.scale_from_initial_flight` and the rotation and
translation from the first keyframe's dead-reckoned pose (level body, navdata heading).
"""

import logging
from dataclasses import dataclass

import numpy as np

from geoexplore.errors import ExploreError
from geoexplore.explore.oracle import Scan
from geoexplore.geometry import Sim3, invert
from geoexplore.geometry.transforms import T_BODY_CAM, yaw_matrix

log = logging.getLogger(__name__)

T_CAM_BODY = invert(T_BODY_CAM)


def loop_slam_config(seed: int = 0):
    """The SLAM configuration of the exploration loop: the SLAM's defaults, with a loop's global BA at the loop.

    The loop runs on a simulated clock that waits for every frame, so a GBA solved at the loop
    stalls wall time only, and the next planning step already sees the adjusted map. Beside
    tracking (the SLAM's default, for a live camera; measured with a 40-frame lag) the default
    run was worse: its GBAs, of 170-310 keyframes, outlived the lag, and it ended with 565
    keyframes and ATE 5.0 cm against 380 and 2.3 cm (docs/slam.md, Loop closing).
    """
    from geoexplore.slam.config import LoopConfig, SlamConfig

    return SlamConfig(seed=seed, loop=LoopConfig(global_ba_lag_frames=0))


@dataclass(frozen=True)
class SlamFrameResult:
    """What the loop needs from one SLAM frame.

    Attributes
    ----------
    state : str
        SLAM state (``not_initialized``, ``ok``, ``lost``, ``relocalized``).
    T_world_body : (4, 4) float64 or None
        Aligned world pose of the body, None without tracking or alignment.
    scans : tuple of Scan
        Keyframe scans ready for the map (world frame, inside Ω).
    map_changed : bool
        SLAM started a new map (alignment and pending keyframes were dropped).
    """

    state: str
    T_world_body: np.ndarray | None
    scans: tuple = ()
    map_changed: bool = False


class SlamPerception:
    """Monocular SLAM + alignment + keyframe scans.

    Parameters
    ----------
    camera : PinholeCamera
    omega : Cuboid
    slam_config : SlamConfig or None
        Default: :func:`loop_slam_config`.
    alignment_config : AlignmentConfig or None
    alignment_rate_hz : float
    real_life : bool
    max_range : float
        Keyframe points farther than this from the camera are left out of the scan, metres.
    densify : bool
        Add free-only rays between the keyframe's points (:func:`free_space_rays`).
    """

    def __init__(self, camera, omega, slam_config=None, alignment_config=None, alignment_rate_hz: float = 10.0,
                 real_life: bool = False, max_range: float = 6.0, densify: bool = True):
        from geoexplore.mapping.alignment import AlignmentStage
        from geoexplore.slam.system import Slam

        self.slam = Slam(camera, slam_config or loop_slam_config())
        self.camera = camera
        self.densify = bool(densify)
        self.align = AlignmentStage(alignment_config)
        self.omega = omega
        self.real_life = bool(real_life)
        self.period = 1.0 / float(alignment_rate_hz)
        self.max_range = float(max_range)
        self._next_align = 0.0
        self._sim3: Sim3 | None = None
        self._map_id = 0
        self._corrections = 0  # the SLAM's pose_corrections already re-read into the window
        self.n_realigned = 0
        self._pending_kf: list[int] = []
        self._inserted_kf: set = set()
        self._init_slam: list = []  # slam centres during the scale-init flight (real life)
        self._scale_flight = False  # real life: the loop said the drone is airborne (pairs for the scale)
        self._init_ref: list = []
        self._first_kf_ref = None  # (ref position, yaw) at the first keyframe (real life)
        self.n_nan = 0
        self.n_outside = 0
        self.n_keyframes = 0
        self.last_alignment = None
        self.scale_init = None  # real life: the ScaleEstimate of the forward flight, once made
        self.alignment_log: list = []  # (stamp, s, residual) of published estimates

    @property
    def sim3(self) -> Sim3 | None:
        return self._sim3

    def track(self, stamp: float, grey: np.ndarray, ref_position: np.ndarray, ref_yaw: float) -> SlamFrameResult:
        """Track one frame; ``ref_position`` is the reference camera position (true or dead-reckoned)."""
        res = self.slam.track(grey, stamp)
        changed = False
        if res.map_id != self._map_id:
            log.info("t=%.2f: SLAM started map %d; alignment reset", stamp, res.map_id)
            self._map_id = res.map_id
            self.align.reset()
            self._sim3 = None
            self._pending_kf.clear()
            self._init_slam.clear()
            self._init_ref.clear()
            self._first_kf_ref = None
            changed = True
        if self.slam.pose_corrections != self._corrections:
            self._corrections = self.slam.pose_corrections
            self._realign(stamp)
        self.align.add_reference(stamp, ref_position)
        tick = stamp + 1e-9 >= self._next_align
        if res.tracked and tick:
            # pairs at the alignment rate: the window of 50 then spans 5 s of flight, as in the thesis
            c = res.T_world_cam[:3, 3]
            self.align.add_slam(stamp, c)
            if self.real_life and self._sim3 is None and self._scale_flight:
                self._init_slam.append(c.copy())
                self._init_ref.append(np.asarray(ref_position, float).copy())
        if res.is_keyframe:
            self.n_keyframes += 1
            kid = max(self.slam.map.keyframes) if self.slam.map.keyframes else None
            if kid is not None:
                self._pending_kf.append(kid)
                if self.real_life and self._first_kf_ref is None:
                    self._first_kf_ref = (np.asarray(ref_position, float).copy(), float(ref_yaw), kid)
        if tick:
            self._next_align = stamp + self.period
            self._estimate()
        T = None
        if res.tracked and self._sim3 is not None:
            T_wc = self._sim3.apply_pose(res.T_world_cam)
            T = T_wc @ T_CAM_BODY
        scans = self._flush(stamp) if self._sim3 is not None else ()
        return SlamFrameResult(res.state, T, scans, changed)

    def start_scale_flight(self) -> None:
        """Real life: the drone is airborne; the pairs from now on (the forward flight) give the scale."""
        self._scale_flight = True
        self._init_slam.clear()
        self._init_ref.clear()

    def _estimate(self) -> None:
        if self.real_life and self._sim3 is None:
            # the thesis' protocol: the scale from the forward flight after take-off; Umeyama against the
            # dead-reckoned track only refines it (or stands in if no scale came within 5 s of tracking)
            if self._first_kf_ref is not None and len(self._init_slam) >= 10:
                self._scale_init()
            if self._sim3 is not None or len(self._init_slam) < 50:
                return
        self._publish(self.align.estimate())

    def _publish(self, est) -> None:
        """Keep the alignment stage's latest answer; a good estimate becomes the loop's Sim(3)."""
        self.last_alignment = est
        if est:
            self._sim3 = est.sim3
            self.alignment_log.append((est.stamp, est.s, est.residual_rmse))

    def _realign(self, stamp: float) -> None:
        """A loop closure or a global BA moved the SLAM's past poses: the window's SLAM positions are
        re-read at the corrected poses and the Sim(3) re-estimated at once. Left stale, the window
        mixes the map before and after the correction for its 5 s; in the room that put the pose
        estimate 0.8-1 m off for a second after a loop."""
        stamps = self.align.pairs()[0]
        if not len(stamps):
            return
        tr = self.slam.recent_trajectory(float(stamps[0]) - self.align.config.max_gap)
        est = self.align.on_map_changed(tr.timestamps, tr.positions_xyz)
        self._publish(est)
        self.n_realigned += 1
        log.info("t=%.2f: SLAM corrected its poses; alignment re-estimated from %d pairs (%s)", stamp,
                 self.align.n_pairs, "ok" if est else est.reason)

    def _scale_init(self) -> None:
        """The thesis' protocol: scale from the forward flight, pose of the first keyframe from navdata."""
        from geoexplore.mapping.dead_reckoning import scale_from_initial_flight

        sc = scale_from_initial_flight(np.array(self._init_slam), np.array(self._init_ref))
        if not sc:
            return
        p_ref, yaw, kid = self._first_kf_ref
        kf = self.slam.map.keyframes.get(kid)
        if kf is None:
            return
        # world <- cam of the first keyframe: level body at the navdata heading, camera mount
        R_wc = yaw_matrix(yaw) @ T_BODY_CAM[:3, :3]
        R_slam_cam = kf.T_world_cam[:3, :3]
        R = R_wc @ R_slam_cam.T
        t = p_ref - sc.scale * R @ kf.center
        self._sim3 = Sim3(sc.scale, R, t)
        self.scale_init = sc
        self.alignment_log.append((float(kf.timestamp), sc.scale, float("nan")))
        log.info("real-life scale init: s = %.4f from %d pairs", sc.scale, sc.n_pairs)

    def _flush(self, stamp: float) -> tuple:
        from geoexplore.mapping.constraint import transform_and_constrain

        out = []
        m = self.slam.map
        for kid in self._pending_kf:
            kf = m.keyframes.get(kid)
            if kf is None or kid in self._inserted_kf:
                continue
            ids = [int(i) for i in kf.point_ids[kf.point_ids >= 0].tolist() if int(i) in m.points]
            P = np.array([m.points[i].xyz for i in ids]).reshape(-1, 3)
            c = self._sim3.apply(kf.center[None])[0]
            cp = transform_and_constrain(P, self._sim3, self.omega)
            pts = cp.points
            if len(pts):
                pts = pts[np.linalg.norm(pts - c, axis=1) <= self.max_range]
            self.n_nan += cp.n_nan
            self.n_outside += cp.n_outside
            self._inserted_kf.add(kid)
            free = np.zeros((0, 3))
            if self.densify and len(cp.points) >= 4:
                T_wc = self._sim3.apply_pose(kf.T_world_cam)
                free = free_space_rays(cp.points, T_wc, self.camera)
                if len(free):
                    # longer rays clear up to the range (OctoMap's rule for points beyond it)
                    L = np.linalg.norm(free - c, axis=1)
                    free = c + (free - c) * np.minimum(1.0, self.max_range / np.maximum(L, 1e-9))[:, None]
            out.append(Scan(np.array(pts), c, float(kf.timestamp), cp.n_nan, cp.n_outside, free))
        self._pending_kf.clear()
        return tuple(out)


def free_space_rays(points_world: np.ndarray, T_world_cam: np.ndarray, camera, stride: int = 8,
                    max_depth_ratio: float = 1.25, shrink: float = 0.95, margin: float = 0.15,
                    max_edge_px: float = 120.0, bridge_shrink: float = 0.9) -> np.ndarray:
    """Free-space end points between a keyframe's sparse map points (no ground truth involved).

    The keyframe's points are projected into its image and triangulated (Delaunay); inside
    each triangle whose corners lie at similar depths (so it does not bridge an occlusion
    edge) the surface is taken as planar: inverse depth is linear in the image over a planar
    triangle. Rays through a pixel grid get that depth, shortened by ``shrink`` and
    ``margin`` so they stop safely in front of the surface. The loop inserts them as
    free-only rays: the space between the sparse ORB points that the camera saw through.

    Parameters
    ----------
    points_world : (n, 3) float64
        The keyframe's map points, world frame.
    T_world_cam : (4, 4) float64
        The keyframe's camera pose, world frame.
    camera : PinholeCamera
    stride : int
        Pixel grid spacing.
    max_depth_ratio : float
        Largest depth ratio between a triangle's corners.
    shrink, margin : float
        The free ray ends at ``shrink * depth - margin`` along the ray (metres).
    max_edge_px : float
        Longest triangle edge in the image, pixels.

    Returns
    -------
    (m, 3) float64 world points where the free rays end.
    """
    from scipy.spatial import Delaunay, QhullError

    P = np.asarray(points_world, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ExploreError(f"points_world must be (n, 3), got {P.shape}")
    if len(P) < 4:
        return np.zeros((0, 3))
    T_cw = invert(T_world_cam)
    Pc = P @ T_cw[:3, :3].T + T_cw[:3, 3]
    Pc = Pc[Pc[:, 2] > 0.1]
    if len(Pc) < 4:
        return np.zeros((0, 3))
    uv = np.stack([camera.fx * Pc[:, 0] / Pc[:, 2] + camera.cx, camera.fy * Pc[:, 1] / Pc[:, 2] + camera.cy], 1)
    try:
        tri = Delaunay(uv)
    except (QhullError, ValueError):
        return np.zeros((0, 3))
    z = Pc[:, 2]
    s = tri.simplices
    zs = z[s]
    e = np.max(np.linalg.norm(uv[s] - uv[np.roll(s, 1, axis=1)], axis=2), axis=1)
    small = e <= max_edge_px
    good = (zs.max(axis=1) <= max_depth_ratio * zs.min(axis=1)) & small
    gu, gv = np.meshgrid(np.arange(stride // 2, camera.width, stride), np.arange(stride // 2, camera.height, stride))
    g = np.stack([gu.ravel(), gv.ravel()], 1).astype(np.float64)
    simplex = tri.find_simplex(g)
    ok = simplex >= 0
    ok[ok] = small[simplex[ok]] if bridge_shrink > 0 else good[simplex[ok]]
    if not ok.any():
        return np.zeros((0, 3))
    g, simplex = g[ok], simplex[ok]
    Tm = tri.transform[simplex]
    b = np.einsum("ijk,ik->ij", Tm[:, :2], g - Tm[:, 2])
    bary = np.concatenate([b, 1.0 - b.sum(axis=1, keepdims=True)], axis=1)
    inv_z = np.einsum("ij,ij->i", bary, 1.0 / zs[simplex])
    depth = 1.0 / inv_z
    k = np.full(len(g), shrink)
    if bridge_shrink > 0:
        # a triangle with a depth jump may bridge an occlusion edge: only the space in front of its
        # nearest corner is surely free there
        bridge = ~good[simplex]
        depth[bridge] = zs[simplex[bridge]].min(axis=1)
        k[bridge] = bridge_shrink
    rays = np.stack([(g[:, 0] - camera.cx) / camera.fx, (g[:, 1] - camera.cy) / camera.fy, np.ones(len(g))], 1)
    norm = np.linalg.norm(rays, axis=1)
    length = k * depth * norm - margin
    keep = length > 0.2
    ends_c = rays[keep] / norm[keep, None] * length[keep, None]
    return ends_c @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
