"""ORB extraction ahead of tracking, in a worker process (the second core).

Tracking is sequential, but the features of frame i + 1 depend only on its image, so a
worker process can read and extract them while the main process tracks frame i. Threads
would not help: GTSAM and the numpy-heavy tracker hold the GIL (docs/slam.md). The
features are a pure function of the image and the :class:`~geoexplore.slam.config.OrbConfig`,
so a prefetched run gives the same result as an inline one, bit for bit.
"""

import logging
import os
from collections import deque
from concurrent.futures.process import BrokenProcessPool

from geoexplore.errors import InputFormatError
from geoexplore.slam._spawn import spawn_pool

log = logging.getLogger(__name__)

_WORKER = {}  # the worker process' extractor and target size, set by _init_worker


def _init_worker(camera, orb_config, cv_threads: int) -> None:
    import cv2

    from geoexplore.slam.orb import OrbExtractor

    # one OpenCV thread: the main process keeps the other core busy
    cv2.setNumThreads(cv_threads)
    _WORKER["extract"] = OrbExtractor(orb_config, camera)
    _WORKER["size"] = (camera.width, camera.height)


def _extract_job(source):
    """Read (if a path), resize to the camera and extract.

    Returns ("ok", image or None, features, source (h, w)) or ("error", message, None, None).
    """
    import cv2

    from geoexplore.io.images import read_image

    if isinstance(source, (str, os.PathLike)):
        try:
            img = read_image(source)
        except InputFormatError as exc:
            return ("error", str(exc), None, None)
        give_back = True
    else:
        img, give_back = source, False
    shape = img.shape[:2]
    w, h = _WORKER["size"]
    if img.ndim == 2 and shape != (h, w):
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        give_back = True
    return ("ok", img if give_back else None, _WORKER["extract"](img), shape)


class FeaturePrefetcher:
    """Extract ORB features of upcoming frames in one worker process.

    Parameters
    ----------
    sources : sequence of path or (h, w) uint8 array
        The frames in order: image files (read in the worker) or images already in memory.
        Images whose size differs from ``camera`` are resized with INTER_AREA (``downscale``).
    camera : PinholeCamera
        The camera the SLAM runs with (after any downscale).
    orb_config : OrbConfig
        Must be the SLAM's ``config.orb``: the features must be the ones ``Slam`` would extract.
    depth : int
        Frames submitted ahead of the one being tracked.
    worker : bool
        False reads the frames in the caller and returns no features (``Slam`` extracts inline).

    Use ``get(i)`` for i = 0, 1, 2, ... in order, and ``close()`` (or ``with``) at the end.
    When no worker process can be started (a sandbox without process support), ``get``
    falls back to reading in the caller and returns ``None`` features, so ``Slam`` extracts
    inline; a warning says so.
    """

    def __init__(self, sources, camera, orb_config, depth: int = 3, worker: bool = True):
        self.sources = list(sources)
        self.camera = camera
        self.depth = max(int(depth), 1)
        self._pending: deque = deque()
        self._next = 0
        self._pool = None
        if not worker:
            return
        try:
            if self.sources:
                self._pool, first = spawn_pool(_init_worker, (camera, orb_config, 1),
                                               first=(_extract_job, (self.sources[0],)))
                self._pending.append((0, first))
                self._next = 1
            self._fill()
        except (OSError, PermissionError, BrokenProcessPool, NotImplementedError) as exc:
            log.warning("feature prefetching disabled (%s); extracting in the tracking process", exc)
            self._shutdown()

    @property
    def active(self) -> bool:
        """True while a worker process extracts ahead."""
        return self._pool is not None

    def _fill(self) -> None:
        while self._pool is not None and self._next < len(self.sources) and len(self._pending) < self.depth:
            self._pending.append((self._next, self._pool.submit(_extract_job, self.sources[self._next])))
            self._next += 1

    def get(self, i: int):
        """Image and features of frame ``i`` (called in order).

        Returns
        -------
        image : (h, w) uint8
            The frame, resized to the camera.
        features : OrbFeatures or None
            None when the worker is not running (extract inline then).
        source_shape : (int, int)
            The (h, w) of the frame as read, before any resize (to check it against the calibration).

        Raises
        ------
        InputFormatError
            The image file is missing or unreadable (one line naming the file).
        """
        if self._pool is not None:
            try:
                j, fut = self._pending.popleft()
                if j != i:
                    raise ValueError(f"FeaturePrefetcher.get: frames must be taken in order, expected {j}, got {i}")
                status, img, feats, shape = fut.result()
                self._fill()
            except BrokenProcessPool as exc:
                log.warning("feature worker died (%s); extracting in the tracking process from frame %d", exc, i)
                self._shutdown()
            else:
                if status == "error":
                    raise InputFormatError(img)
                if img is None:
                    img = self.sources[i]
                return img, feats, shape
        img, shape = self._inline_image(i)
        return img, None, shape

    def _inline_image(self, i: int):
        import cv2

        from geoexplore.io.images import read_image

        src = self.sources[i]
        img = read_image(src) if isinstance(src, (str, os.PathLike)) else src
        shape = img.shape[:2]
        size = (self.camera.width, self.camera.height)
        if img.ndim == 2 and shape[::-1] != size:
            img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
        return img, shape

    def _shutdown(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
        self._pool = None
        self._pending.clear()

    def close(self) -> None:
        """Stop the worker (pending extractions are dropped)."""
        self._shutdown()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
