"""ORB features in ORB-SLAM2's way, built on OpenCV primitives.

The ORB-SLAM extractor (Mur-Artal & Tardos 2017, ``ORBextractor.cc``) differs from
``cv2.ORB_create`` in three ways that matter for tracking:

1. the per-level budget is a geometric series ``n_0 (1/s)^i`` with
   ``n_0 = N (1 - 1/s) / (1 - (1/s)^L)``, so every octave contributes;
2. FAST runs with threshold 20, falling back to 7 in cells (30 px) where nothing fires;
3. keypoints are spread evenly over the image (ORB-SLAM: a quadtree) rather than taken
   by the best Harris score, which clumps them on a few textured spots.

Here (2) is done by one FAST pass at the low threshold: OpenCV's FAST response is the
largest threshold at which the pixel is still a corner, so "detected at 20" is
"response >= 20". (3) uses a distribution grid with about one cell per wanted
keypoint and takes keypoints round-robin by in-cell rank, which gives the quadtree's
even spread without its recursion. Orientation is the intensity centroid
(Rosin 1999) over a radius-15 disc; descriptors are OpenCV's rBRIEF, computed on the
Gaussian-blurred level image by ``cv2.ORB.compute`` with the orientations given.

FAST, its cell fallback, the even selection and the centroid moments run as numba kernels
(:mod:`geoexplore.slam._orb_kernels`) that give the same keypoints, scores and angles, bit
for bit, as ``cv2.FastFeatureDetector`` and the numpy code they replaced; the extractor needs
2.3-2.4x less CPU (OpenCV's FAST returns one Python ``KeyPoint`` per corner, which cost more
than the detection).
"""

import functools
import importlib
import logging
import operator
from dataclasses import dataclass

import numpy as np

from geoexplore.errors import SlamError
from geoexplore.slam.config import OrbConfig

log = logging.getLogger(__name__)

PATCH_SIZE = 31
HALF_PATCH = 15
EDGE_THRESHOLD = 19
# KeyPoint attribute read in C by map() instead of a Python generator per keypoint
_CLASS_ID = operator.attrgetter("class_id")


def _kernels():
    """The numba kernels, imported on first use (numba is slow to import; compiled code is cached)."""
    return importlib.import_module("geoexplore.slam._orb_kernels")


@dataclass(frozen=True)
class OrbFeatures:
    """Keypoints and descriptors of one image.

    Attributes
    ----------
    uv : (n, 2) float64
        Keypoint positions in level-0 pixels, as detected (distorted).
    uv_un : (n, 2) float64
        The same, undistorted (pixels of the undistorted camera with the same K).
    levels : (n,) int32
        Pyramid level (octave) of each keypoint.
    angles : (n,) float64
        Orientation, degrees (OpenCV convention).
    responses : (n,) float64
        FAST (or Harris, for the ``opencv`` method) response.
    descriptors : (n, 32) uint8
        rBRIEF descriptors.
    scale_factor : float
        Pyramid scale; level ``l`` has scale ``scale_factor ** l``.
    """

    uv: np.ndarray
    uv_un: np.ndarray
    levels: np.ndarray
    angles: np.ndarray
    responses: np.ndarray
    descriptors: np.ndarray
    scale_factor: float = 1.2

    def __len__(self) -> int:
        return int(self.uv.shape[0])

    @functools.cached_property
    def tree(self):
        """``scipy.spatial.cKDTree`` of ``uv_un``, built on first use (a keyframe reuses its frame's).

        It lives as long as the features (about 34 kB per 1000 keypoints, as much as the descriptors).
        Featureless images get a tree of one far-away point, so radius queries find nothing.
        """
        from scipy.spatial import cKDTree

        return cKDTree(self.uv_un if len(self) else np.full((1, 2), 1e9))

    @staticmethod
    def empty(scale_factor: float = 1.2) -> "OrbFeatures":
        z2 = np.zeros((0, 2))
        return OrbFeatures(z2, z2.copy(), np.zeros(0, np.int32), np.zeros(0), np.zeros(0),
                           np.zeros((0, 32), np.uint8), scale_factor)


def level_budgets(n_features: int, scale_factor: float, n_levels: int) -> np.ndarray:
    """Per-level keypoint budget in a geometric series (ORB-SLAM2 ``ORBextractor``).

    Returns
    -------
    (n_levels,) int
        Sums to ``n_features``; the last level takes the rounding remainder.
    """
    f = 1.0 / scale_factor
    n0 = n_features * (1 - f) / (1 - f**n_levels) if n_levels > 1 else n_features
    out = np.zeros(n_levels, dtype=int)
    acc = 0
    for i in range(n_levels - 1):
        out[i] = int(round(n0 * f**i))
        acc += out[i]
    out[-1] = max(n_features - acc, 0)
    return out


@functools.lru_cache(maxsize=4)
def _disc_offsets(radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer (dx, dy) offsets of the disc used by the intensity centroid."""
    ys, xs = np.mgrid[-radius : radius + 1, -radius : radius + 1]
    inside = xs**2 + ys**2 <= radius * radius + radius  # ORB-SLAM's umax disc, rounded out
    return xs[inside].astype(np.intp), ys[inside].astype(np.intp)


@functools.lru_cache(maxsize=4)
def _disc_umax(radius: int) -> np.ndarray:
    """Half-width of each row ``dy = -radius..radius`` of that disc (its rows are symmetric runs)."""
    dx, dy = _disc_offsets(radius)
    umax = np.zeros(2 * radius + 1, np.int64)
    np.maximum.at(umax, dy + radius, dx)
    return umax


def intensity_centroid_angles(image: np.ndarray, xy: np.ndarray, radius: int = HALF_PATCH) -> np.ndarray:
    """Orientation by the intensity centroid, ``atan2(m01, m10)`` (Rosin 1999), degrees in [0, 360).

    The moments are summed as integers and then converted to float32, which is exact (and so
    equal to any float32 summation order) while ``255 * sum |dx| < 2^24``, i.e. radius <= 35.

    Parameters
    ----------
    image : (h, w) uint8
        Level image (not blurred).
    xy : (n, 2) int
        Keypoint pixels at least ``radius`` from the border.

    Returns
    -------
    (n,) float32
    """
    if len(xy) == 0:
        return np.zeros(0)
    image = np.ascontiguousarray(image)
    if image.dtype != np.uint8 or image.ndim != 2:
        raise SlamError(f"image must be (h, w) uint8, got {image.dtype} {image.shape}")
    xy = np.asarray(xy).astype(np.int64)
    m10, m01 = _kernels().centroid_moments(image, np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1]),
                                           _disc_umax(int(radius)))
    return np.degrees(np.arctan2(m01.astype(np.float32), m10.astype(np.float32))) % 360.0


def _even_select(xy: np.ndarray, score: np.ndarray, n_keep: int, width: int, height: int) -> np.ndarray:
    """Indices (ascending) of up to ``n_keep`` keypoints spread evenly: best-in-cell first, then second-best, ...

    The grid has about ``n_keep`` cells over the detection area, so the result has
    roughly one keypoint per cell, like ORB-SLAM's quadtree leaves. Within a cell keypoints
    rank by score, ties by index; the first ``n_keep`` by (rank, score, index) are kept.

    Parameters
    ----------
    xy : (n, 2) float64
        Positions in the detection area, pixels.
    score : (n,) float64
        Finite scores, higher is better.
    """
    n = len(score)
    if n <= n_keep:
        return np.arange(n)
    cell = max(np.sqrt(width * height / max(n_keep, 1)), 4.0)
    nx = int(np.ceil(width / cell))
    kernels = _kernels()
    score = np.ascontiguousarray(score, np.float64)
    srank = kernels.integer_ranks(score)  # FAST responses are integers: their distance to the top
    if len(srank) != n:
        _, srank = np.unique(-score, return_inverse=True)  # else a dense rank of -score
    return kernels.even_select(np.ascontiguousarray(xy, np.float64), np.ascontiguousarray(srank, np.int64),
                               int(n_keep), float(cell), nx)


class OrbExtractor:
    """ORB extractor: holds the OpenCV objects and the per-level budgets.

    Parameters
    ----------
    config : OrbConfig
    camera : PinholeCamera, optional
        Used to undistort keypoints; without one, ``uv_un == uv``.

    Notes
    -----
    Pickles as ``(config, camera)`` and rebuilds its OpenCV objects on unpickling, so it can
    be sent to a worker process.
    """

    def __init__(self, config: OrbConfig | None = None, camera=None):
        import cv2

        config = config if config is not None else OrbConfig()

        # OrbConfig checked its fields when it was made.
        self.config = config
        self.camera = camera
        self._cv2 = cv2
        self.budgets = level_budgets(config.n_features, config.scale_factor, config.n_levels)
        self.scales = config.scale_factor ** np.arange(config.n_levels)
        # One-level ORB used only for rBRIEF on given keypoints (it blurs 7x7, sigma 2, as ORB-SLAM).
        self._brief = cv2.ORB_create(nfeatures=config.n_features, scaleFactor=config.scale_factor, nlevels=1,
                                     edgeThreshold=EDGE_THRESHOLD, patchSize=PATCH_SIZE)
        self._plain = cv2.ORB_create(nfeatures=config.n_features, scaleFactor=config.scale_factor,
                                     nlevels=config.n_levels, edgeThreshold=EDGE_THRESHOLD,
                                     fastThreshold=config.fast_threshold, patchSize=PATCH_SIZE)
        self._k = _kernels() if config.method == "orbslam" else None

    def __getstate__(self):
        return {"config": self.config, "camera": self.camera}

    def __setstate__(self, state):
        self.__init__(state["config"], state["camera"])

    def pyramid(self, image: np.ndarray) -> list:
        """Level images, each resized from the previous one (bilinear, as ORB-SLAM)."""
        cv2 = self._cv2
        h, w = image.shape[:2]
        levels = [image]
        for i in range(1, self.config.n_levels):
            s = self.scales[i]
            size = (int(round(w / s)), int(round(h / s)))
            if min(size) < 2 * EDGE_THRESHOLD + 2:
                break
            levels.append(cv2.resize(levels[-1], size, interpolation=cv2.INTER_LINEAR))
        return levels

    def __call__(self, image: np.ndarray) -> OrbFeatures:
        """Extract features from a (h, w) uint8 grey image (colour is converted)."""
        img = np.asarray(image)
        if img.ndim == 3:
            img = self._cv2.cvtColor(img, self._cv2.COLOR_BGR2GRAY)
        if img.ndim != 2 or img.size == 0:
            raise SlamError(f"image must be (h, w) grey, got shape {np.asarray(image).shape}")
        if img.dtype != np.uint8:
            img = np.clip(img, 0, 255).astype(np.uint8)
        if self.config.method == "opencv":
            feats = self._extract_opencv(img)
        else:
            feats = self._extract_orbslam(img)
        if self.camera is not None and self.camera.distorted and len(feats):
            uv_un = self.camera.undistort_pixels(feats.uv)
            feats = OrbFeatures(feats.uv, uv_un, feats.levels, feats.angles, feats.responses,
                                feats.descriptors, feats.scale_factor)
        return feats

    def _extract_opencv(self, img) -> OrbFeatures:
        kps, desc = self._plain.detectAndCompute(img, None)
        if desc is None or not kps:
            return OrbFeatures.empty(self.config.scale_factor)
        uv = np.array([k.pt for k in kps], dtype=np.float64)
        return OrbFeatures(uv, uv.copy(), np.array([k.octave for k in kps], np.int32),
                           np.array([k.angle for k in kps]), np.array([k.response for k in kps]),
                           desc, self.config.scale_factor)

    def _extract_orbslam(self, img) -> OrbFeatures:
        cv2 = self._cv2
        cfg = self.config
        out_uv, out_lv, out_ang, out_resp, out_desc = [], [], [], [], []
        border = EDGE_THRESHOLD - 3  # FAST's 3-px ring then keeps corners >= EDGE_THRESHOLD inside
        t_hi, t_lo = (min(max(int(t), 0), 255) for t in (cfg.fast_threshold, cfg.fast_min_threshold))
        umax = _disc_umax(HALF_PATCH)
        for lvl, limg in enumerate(self.pyramid(img)):
            n_want = int(self.budgets[lvl])
            if n_want <= 0:
                continue
            xy, score, m10, m01 = self._k.level_keypoints(limg, border, int(cfg.cell_size), t_hi, t_lo, n_want, umax)
            n = len(score)
            if n == 0:
                continue
            # float32 holds the integer moments exactly: the angles of intensity_centroid_angles
            ang = np.degrees(np.arctan2(m01.astype(np.float32), m10.astype(np.float32))) % 360.0
            # plain Python floats: building KeyPoints from numpy scalars costs a conversion per argument;
            # octave 0 for the one-level ORB, which then keeps the keypoints in order
            kp_list = list(map(cv2.KeyPoint, xy[:, 0].tolist(), xy[:, 1].tolist(), [float(PATCH_SIZE)] * n,
                               ang.tolist()))
            kp_out, desc = self._brief.compute(limg, kp_list)
            if desc is None or not kp_out:
                continue
            if len(kp_out) == n:
                idx = slice(None)
            else:  # ORB dropped some (none are closer than EDGE_THRESHOLD to the border, so it does not)
                kp_list = list(map(cv2.KeyPoint, xy[:, 0].tolist(), xy[:, 1].tolist(), [float(PATCH_SIZE)] * n,
                                   ang.tolist(), score.tolist(), [0] * n, range(n)))
                kp_out, desc = self._brief.compute(limg, kp_list)
                idx = np.fromiter(map(_CLASS_ID, kp_out), dtype=np.intp, count=len(kp_out))
            # level pixel centres to level-0 pixels with the pixel-centre convention, x0 = (x + 0.5) s - 0.5,
            # and the exact per-axis factor of the rounded level size (ORB-SLAM's x * s is biased by
            # 0.5 (s - 1) px, 1.3 px at level 7)
            h, w = limg.shape
            sx, sy = img.shape[1] / w, img.shape[0] / h
            out_uv.append((xy[idx] + 0.5) * (sx, sy) - 0.5)
            out_lv.append(np.full(len(desc), lvl, np.int32))
            out_ang.append(ang[idx])
            out_resp.append(score[idx])
            out_desc.append(desc)
        if not out_uv:
            return OrbFeatures.empty(cfg.scale_factor)
        uv = np.concatenate(out_uv)
        return OrbFeatures(uv, uv.copy(), np.concatenate(out_lv), np.concatenate(out_ang),
                           np.concatenate(out_resp), np.concatenate(out_desc), cfg.scale_factor)
