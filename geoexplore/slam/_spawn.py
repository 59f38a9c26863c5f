"""Worker processes for the SLAM (feature prefetching, local BA), started with ``spawn``.

``spawn``, not ``fork``: the parent holds OpenCV and GTSAM thread pools that a fork would copy
mid-state. A spawned child normally re-runs the parent's ``__main__`` script first, so a user's
script without an ``if __name__ == "__main__":`` guard would run again inside the worker (and the
worker die when that script starts a ``Slam``). The workers only need geoexplore's own functions,
so they are started with the main script hidden from the child.
"""

import sys
from concurrent.futures import ProcessPoolExecutor


def spawn_pool(initializer=None, initargs=(), first=None):
    """A one-process ``ProcessPoolExecutor`` whose worker is started now, without the caller's ``__main__``.

    Parameters
    ----------
    initializer, initargs
        Run once in the worker (as ``ProcessPoolExecutor``'s).
    first : (callable, args) or None
        A first job to submit (the executor starts its process at the first submit); its future is
        returned. Default: a no-op.

    Returns
    -------
    pool : ProcessPoolExecutor
    future : concurrent.futures.Future
        Of ``first``.
    """
    import multiprocessing as mp

    pool = ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"), initializer=initializer,
                               initargs=initargs)
    fn, args = first if first is not None else (_nothing, ())
    main = sys.modules.get("__main__")
    hidden = {k: main.__dict__[k] for k in ("__file__", "__spec__") if main is not None and k in main.__dict__}
    try:
        # multiprocessing.spawn reads __spec__.name or __file__ to re-import the main script in the child
        for k in hidden:
            if k == "__file__":
                del main.__file__
            else:
                main.__spec__ = None
        fut = pool.submit(fn, *args)
    finally:
        if main is not None:
            main.__dict__.update(hidden)
    return pool, fut


def _nothing() -> None:
    return None
