"""Row-parallel runs of the mapping kernels on the machine's cores.

The viewpoint and gain kernels (numba, compiled with ``nogil=True``) treat their rows,
viewpoints or clusters, independently. The helpers here cut the rows into parts, run
one part per thread (numba releases the GIL, so the threads use separate cores) and
join the parts in order. The result is the serial one bit for bit, whatever the thread
count and the timing, so a seeded run stays reproducible.

Threads and not numba's ``prange``: a parallel region inside the kernels measured slower
than serial on the 2-core machine (sessions 5 and 10), while two plain threads over interleaved
rows ran the visible gain 1.8x faster (12 -> 6.6 ms on the testworld replan bench).
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from geoexplore.errors import MappingError

ENV_THREADS = "GEOEXPLORE_THREADS"
MAX_THREADS = 8
# A part is worth a thread when it runs at least this long (a hand-over costs ~30 µs).
MIN_PART_US = 300.0

_pool: ThreadPoolExecutor | None = None
_pool_size = 0
_pool_lock = threading.Lock()


def threads() -> int:
    """Threads the split kernels use: ``$GEOEXPLORE_THREADS``, else the CPUs this process may
    run on, at most 8. ``GEOEXPLORE_THREADS=1`` runs every kernel serially."""
    raw = os.environ.get(ENV_THREADS)
    if raw:
        try:
            n = int(raw)
        except ValueError:
            n = 0
        if n < 1:
            raise MappingError(f"{ENV_THREADS}={raw!r}: expected a positive integer")
        return n
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(MAX_THREADS, cpus))


def n_parts(n_rows: int, row_us: float) -> int:
    """How many parts ``n_rows`` rows of about ``row_us`` µs each are cut into: one per thread,
    each worth at least ``MIN_PART_US``."""
    return max(1, min(threads(), int(n_rows * row_us // MIN_PART_US) if MIN_PART_US > 0 else n_rows))


def _forget_pool():
    """In a forked child the pool's threads do not exist: start a new pool there."""
    global _pool, _pool_size, _pool_lock
    _pool, _pool_size, _pool_lock = None, 0, threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def _executor(workers: int) -> ThreadPoolExecutor:
    global _pool, _pool_size
    with _pool_lock:
        if _pool is None or _pool_size < workers:
            if _pool is not None:
                _pool.shutdown(wait=False)
            _pool, _pool_size = ThreadPoolExecutor(workers, thread_name_prefix="geoexplore-kernel"), workers
        return _pool


def run_parts(fn, arg_lists: list) -> list:
    """``[fn(*args) for args in arg_lists]``: the first in this thread, the others in the pool."""
    if len(arg_lists) <= 1:
        return [fn(*a) for a in arg_lists]
    pool = _executor(len(arg_lists) - 1)
    futures = [pool.submit(fn, *a) for a in arg_lists[1:]]
    try:
        first = fn(*arg_lists[0])
    finally:
        rest = [f.result() for f in futures]  # never leave a part running on arrays the caller frees
    return [first, *rest]


def interleaved(kernel, rows: tuple, shared: tuple, row_us: float) -> np.ndarray:
    """``kernel(*rows, *shared)`` for a kernel with one output value per row, rows split i::k.

    Parameters
    ----------
    rows : tuple of arrays
        The row arguments (first axis n), passed first.
    shared : tuple
        The remaining arguments, the same for every part.
    row_us : float
        About what a row costs, µs (:func:`n_parts`).

    Neighbouring rows (viewpoints of one cluster) cost alike, so taking every k-th row
    balances the parts better than contiguous blocks.
    """
    n = rows[0].shape[0]
    k = n_parts(n, row_us)
    if k == 1:
        return kernel(*rows, *shared)
    outs = run_parts(kernel, [tuple(np.ascontiguousarray(r[p::k]) for r in rows) + tuple(shared) for p in range(k)])
    out = np.empty((n,) + outs[0].shape[1:], outs[0].dtype)
    for p, o in enumerate(outs):
        out[p::k] = o
    return out


def cuts(weights: np.ndarray, k: int) -> np.ndarray:
    """(k + 1,) int64 boundaries cutting rows with these (n,) non-negative weights into k
    contiguous parts of about equal total weight (0 and n at the ends, non-decreasing)."""
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    n = w.shape[0]
    c = np.cumsum(w)
    total = c[-1] if n else 0.0
    if total <= 0:
        inner = np.linspace(0, n, k + 1)[1:-1].round()
    else:
        inner = np.searchsorted(c, total * np.arange(1, k) / k, side="left") + 1
    return np.concatenate([[0], np.clip(inner, 0, n), [n]]).astype(np.int64)
