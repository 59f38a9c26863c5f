"""``run_exploration``: run the loop to its end and write the run directory."""

import logging
import math
from pathlib import Path

from geoexplore.errors import InputFormatError
from geoexplore.explore.config import ExploreConfig
from geoexplore.explore.report import ExploreReport, summarize, write_run_directory

log = logging.getLogger(__name__)


def default_out_dir(config: ExploreConfig) -> Path:
    """``runs/explore-<world>-<seed>`` (the world's file stem for a file world); slam real life adds ``-rl``."""
    world = Path(str(config.world)).stem if any(c in str(config.world) for c in "/.\\") else str(config.world)
    mode = "" if config.mode == "slam" else f"-{config.mode}"
    rl = "-rl" if config.real_life else ""
    return Path("runs") / f"explore-{world}{mode}{rl}-{config.seed}"


def run_exploration(config: ExploreConfig, planner=None, progress=None, out_dir=None, *, overwrite: bool = False,
                    on_step=None, world=None) -> ExploreReport:
    """Run the exploration loop until it completes, gets stuck, times out, or SLAM never initialises.

    Parameters
    ----------
    config : ExploreConfig
    planner : Planner, optional
        A planner instance; default ``make_planner(config.policy)``.
    progress : callable(done: int, total: int), optional
        Called after every step with the steps done and the step budget.
    out_dir : str or Path, optional
        Write the run directory there (atomically); None writes nothing.
    overwrite : bool
        Replace an existing ``out_dir`` (otherwise an existing one is an error, raised before the run).
    on_step : callable(StepInfo), optional
        Called after every step (the CLI's progress bar uses it).
    world : World, optional
        An already loaded world.

    Returns
    -------
    ExploreReport
        ``terminated`` is ``complete``, ``timeout``, ``stuck`` or ``no_init``. Ctrl-C stops the
        run and still writes the report: ``terminated`` is then ``timeout`` with
        ``interrupted: true`` and the reason saying so.
    """
    from geoexplore.explore.loop import Explorer

    if out_dir is not None and Path(out_dir).exists() and not overwrite:
        raise InputFormatError(f"{out_dir}: output directory exists (pass --overwrite to replace it)")
    ex = Explorer(config, planner=planner, world=world)
    total = int(math.ceil(config.max_time_s * config.frame_rate_hz - 1e-9))
    try:
        try:
            while not ex.done:
                info = ex.step()
                if progress is not None:
                    progress(min(ex.step_index, total), total)
                if on_step is not None:
                    on_step(info)
        except KeyboardInterrupt:
            ex.interrupted = True
            ex._finish("timeout", f"interrupted (Ctrl-C) at t = {ex.stamp:.2f} s")
            log.warning("interrupted at t = %.2f s; writing the report so far", ex.stamp)
        data = summarize(ex)
        written = None
        if out_dir is not None:
            written = write_run_directory(ex, data, out_dir, overwrite=overwrite)
    finally:
        close = getattr(ex.renderer, "close", None)
        if close is not None:
            close()
    return ExploreReport(data, written, tuple(ex.coverage_rows))
