"""Per-frame stage timings of the SLAM system (milliseconds)."""

import time
from contextlib import contextmanager
from dataclasses import dataclass, field

STAGES = ("extraction", "matching", "pose_optimization", "local_ba", "mapping", "loop_closing")


@dataclass(frozen=True)
class FrameTiming:
    """Wall-clock time of one ``track`` call, ms, split by stage.

    ``matching`` covers every descriptor search (initialisation, motion model, local map,
    triangulation); ``pose_optimization`` the GTSAM pose-only solves; ``local_ba`` local
    mapping's bundle adjustment; ``mapping`` the rest of local mapping (triangulation,
    fusion, culling); ``loop_closing`` place recognition and loop correction.
    ``other`` is the rest (map bookkeeping, culling).
    """

    frame: int
    timestamp: float
    total: float
    state: str
    keyframe: bool
    stages: dict = field(default_factory=dict)

    @property
    def other(self) -> float:
        return max(self.total - sum(self.stages.values()), 0.0)


class StageTimer:
    """Accumulates time per stage for the frame being processed."""

    def __init__(self):
        self.stages = dict.fromkeys(STAGES, 0.0)

    @contextmanager
    def __call__(self, stage: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.stages[stage] = self.stages.get(stage, 0.0) + 1e3 * (time.perf_counter() - t0)

    def add(self, stage: str, ms: float) -> None:
        self.stages[stage] = self.stages.get(stage, 0.0) + float(ms)
