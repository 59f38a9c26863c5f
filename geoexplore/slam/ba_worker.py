"""Local bundle adjustment beside tracking, in a worker process (ORB-SLAM's local-mapping thread).

GTSAM holds the GIL, so a thread would not run BA beside tracking; a process does. A BA
problem is a pure function of its arrays, so where it runs changes nothing: a result from
the worker equals, bit for bit, the inline result of the same problem. When the result
is *applied* is what shapes the run, and :class:`~geoexplore.slam.local_mapping.LocalMapper`
fixes that point by frame count (``MappingConfig.ba_lag_frames``), never by the clock, so a
seeded run is reproducible with or without the worker.

The worker process is shared by every :class:`BundleAdjustRunner` of the interpreter (tests
and the exploration loop build many ``Slam`` objects; one spawn serves them all). It is
started when the first ``Slam`` that uses it is made, and stopped at exit. The global BA of a
loop closure (:mod:`geoexplore.slam.global_ba`) has a worker of its own (``pool="global"``):
queued in front of the local BAs, its second of work would hold them, and so tracking, back.
"""

import atexit
import logging
import queue
import threading
import time
from concurrent.futures import Future
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

import numpy as np

from geoexplore.slam import backend
from geoexplore.slam._spawn import spawn_pool

log = logging.getLogger(__name__)

_POOL: dict = {}  # "pool": the shared executor, "failed": True once a start failed
_GLOBAL_POOL: dict = {}  # the same for the global BA's worker
_POOLS = {"local": _POOL, "global": _GLOBAL_POOL}


@dataclass(frozen=True)
class BAProblem:
    """One local BA, as arrays (cheap to send to the worker).

    Attributes
    ----------
    kf_ids : (k,) int64
    poses : (k, 4, 4) float64
        ``T_cam_world`` of each keyframe in ``kf_ids`` (local and fixed ones).
    fixed_ids : tuple of int
        Keyframes held constant (the gauge).
    pt_ids : (n,) int64
    xyz : (n, 3) float64
        World positions of the local points, metres in the SLAM frame.
    observations : (m, 5) float64
        Rows ``(kf_id, pt_id, u, v, level)``, undistorted pixels.
    K : (3, 3) float64
    iterations : int
        Levenberg-Marquardt iterations of the robust first pass.
    """

    kf_ids: np.ndarray
    poses: np.ndarray
    fixed_ids: tuple
    pt_ids: np.ndarray
    xyz: np.ndarray
    observations: np.ndarray
    K: np.ndarray
    iterations: int


@dataclass(frozen=True)
class BASolution:
    """The optimised problem, as arrays.

    Attributes
    ----------
    ok : bool
    reason : str
    kf_ids : (k,) int64
    poses : (k, 4, 4) float64
        Optimised ``T_cam_world`` (fixed keyframes unchanged).
    pt_ids : (n,) int64
    xyz : (n, 3) float64
    outliers : (o, 2) int64
        ``(kf_id, pt_id)`` observations to erase (chi-square above 5.991 after BA).
    time_ms : float
        Time the optimisation took where it ran.
    """

    ok: bool
    reason: str
    kf_ids: np.ndarray
    poses: np.ndarray
    pt_ids: np.ndarray
    xyz: np.ndarray
    outliers: np.ndarray
    time_ms: float

    @staticmethod
    def from_result(res, pt_ids, xyz) -> "BASolution":
        """A back-end BA result (``res.kf_poses``, ``res.outlier_observations``) as arrays, with its
        optimised points ``pt_ids`` (n,) and ``xyz`` (n, 3)."""
        kf_ids = np.fromiter(res.kf_poses, np.int64, len(res.kf_poses))
        # sorted: erasing observations gives the same map in any order, and arrays need one
        out = np.array(sorted(res.outlier_observations), np.int64).reshape(-1, 2)
        return BASolution(bool(res.ok), res.reason, kf_ids,
                          np.array([res.kf_poses[k] for k in kf_ids.tolist()], np.float64).reshape(-1, 4, 4),
                          np.asarray(pt_ids, np.int64), np.asarray(xyz, np.float64).reshape(-1, 3), out,
                          float(res.time_ms))


def solve(problem: BAProblem) -> BASolution:
    """Run :func:`backend.local_bundle_adjust` on ``problem`` (in whichever process calls it)."""
    poses = {int(k): T for k, T in zip(problem.kf_ids.tolist(), problem.poses)}
    res = backend.local_bundle_adjust(poses, set(problem.fixed_ids), (problem.pt_ids, problem.xyz),
                                      problem.observations, problem.K, iterations=0,
                                      first_pass_iterations=problem.iterations,
                                      release=_RELEASE.put if _RELEASE is not None else None)
    return BASolution.from_result(res, *res.extra.get("point_rows", (problem.pt_ids, problem.xyz)))


#: In a worker process: the GTSAM objects of finished BAs, freed by :func:`_release_later`.
_RELEASE: queue.SimpleQueue | None = None


def _release_later(q: queue.SimpleQueue) -> None:
    """Free each BA's GTSAM objects once its solution has gone back: the tracker waits for the
    solution, not for the worker's clean-up, which then overlaps the tracker's work."""
    while True:
        item = q.get()
        time.sleep(0.002)  # the solution reaches the tracker in ~0.7 ms (session 13); then the worker idles
        del item


def _init_worker() -> None:
    global _RELEASE
    backend._gtsam()  # import GTSAM once, at start-up, not inside the first BA
    _RELEASE = queue.SimpleQueue()
    threading.Thread(target=_release_later, args=(_RELEASE,), name="ba-release", daemon=True).start()


def _shared_pool(name: str = "local"):
    """The interpreter's BA worker ``name`` ("local" or "global"), started on first use; None where
    processes cannot start."""
    state = _POOLS[name]
    if state.get("failed"):
        return None
    pool = state.get("pool")
    if pool is None:
        try:
            pool, state["warm"] = spawn_pool(first=(_init_worker, ()))  # GTSAM imported at start-up
        except (OSError, PermissionError, NotImplementedError, BrokenProcessPool) as exc:
            log.warning("%s BA worker unavailable (%s); bundle adjustment runs in the tracking process", name, exc)
            state["failed"] = True
            return None
        state["pool"] = pool
        atexit.register(_shutdown_pool, name)
    return pool


def _shutdown_pool(name: str = "local") -> None:
    state = _POOLS[name]
    state.pop("warm", None)
    pool = state.pop("pool", None)
    if pool is not None:
        pool.shutdown(wait=False, cancel_futures=True)


class BundleAdjustRunner:
    """Run BA problems in the shared worker process, or inline.

    Parameters
    ----------
    worker : bool
        False solves every problem in the caller, at :meth:`submit` (or, with ``inline_at_result``,
        at :meth:`result`).
    pool : {"local", "global"}
        Which shared worker process: local BA's, or the global BA's own.
    solver : callable(problem) -> BASolution
        A pure function of the problem (module level, so the worker can unpickle it): :func:`solve`
        for :class:`BAProblem`, :func:`geoexplore.slam.global_ba.solve` for a global BA.
    inline_at_result : bool
        Without a worker, solve when the solution is asked for instead of at submission: a
        deferred global BA then stalls the frame that applies it, not the loop's.

    Both ways give the same :class:`BASolution` for the same problem; if the worker dies
    or cannot start, the runner falls back to inline solving with a warning.
    """

    def __init__(self, worker: bool = True, pool: str = "local", solver=None, inline_at_result: bool = False):
        if pool not in _POOLS:
            raise ValueError(f"pool must be one of {sorted(_POOLS)}, got {pool!r}")
        self.worker = bool(worker)
        self.pool = pool
        self.solver = solver if solver is not None else solve
        self.inline_at_result = bool(inline_at_result)
        self.solved = 0  # problems whose solution was taken with result()
        self.solved_in_worker = 0
        self.solve_ms = 0.0  # their optimisation time, summed, where they ran

    def start(self) -> None:
        """Boot the worker now (spawn and GTSAM import take ~1 s), so the first BA does not wait for it."""
        if self.worker and _shared_pool(self.pool) is None:
            self.worker = False  # it could not start: every problem is solved inline

    def submit(self, problem: BAProblem) -> Future:
        """Start solving ``problem``; the returned future's ``result()`` is its :class:`BASolution`."""
        pool = _shared_pool(self.pool) if self.worker else None
        if pool is not None:
            try:
                fut = pool.submit(self.solver, problem)
                fut.problem = problem  # kept to solve inline if the worker dies
                fut.in_worker = True
                return fut
            except (BrokenProcessPool, RuntimeError) as exc:
                self._worker_failed(exc)
        fut = Future()
        fut.problem = problem
        if not self.inline_at_result:
            fut.set_result(self.solver(problem))
        return fut

    def result(self, fut: Future) -> BASolution:
        """The solution of a submitted problem (waits for the worker)."""
        in_worker = getattr(fut, "in_worker", False)
        if not in_worker and not fut.done():  # inline_at_result: solved now, where it is applied
            fut.set_result(self.solver(fut.problem))
        try:
            sol = fut.result()
        except BrokenProcessPool as exc:
            self._worker_failed(exc)
            sol, in_worker = self.solver(fut.problem), False
        self.solved += 1
        self.solved_in_worker += int(in_worker)
        self.solve_ms += sol.time_ms
        return sol

    def stats(self) -> dict:
        """``{"count", "in_worker", "solve_ms_mean"}`` of the solutions taken so far."""
        return {"count": self.solved, "in_worker": self.solved_in_worker,
                "solve_ms_mean": self.solve_ms / self.solved if self.solved else None}

    def _worker_failed(self, exc) -> None:
        log.warning("%s BA worker failed (%s); bundle adjustment runs in the tracking process", self.pool, exc)
        _shutdown_pool(self.pool)
        _POOLS[self.pool]["failed"] = True
        self.worker = False
