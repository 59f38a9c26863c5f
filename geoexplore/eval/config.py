"""The options of an evaluation, as one frozen value."""

from dataclasses import dataclass

import numpy as np

from geoexplore.errors import EvaluationError
from geoexplore.eval.alignment import ALIGN_MODES
from geoexplore.eval.cloud import CLOUD_MODELS


@dataclass(frozen=True)
class EvalConfig:
    """Options of an evaluation (the ``geoexplore evaluate`` flags).

    Attributes
    ----------
    align : {"sim3", "se3", "scale", "none"}
    n_align : int or None
        Fit the alignment on the first N matched poses (evo ``-n``); None or -1: all.
    max_diff, offset : float
        Stamp association, seconds.
    sample : int or None
        Evaluate only this many cloud points (seeded), the thesis' protocol.
    seed : int
    cloud_model : {"nn", "plane"}
        Distance of a map point to the ground-truth cloud: to its nearest point (the thesis'), or
        to the local plane of its nearest points, for sparse ground truth
        (:mod:`geoexplore.eval.cloud`).
    """

    align: str = "sim3"
    n_align: int | None = None
    max_diff: float = 0.01
    offset: float = 0.0
    sample: int | None = None
    seed: int = 0
    cloud_model: str = "nn"

    def __post_init__(self):
        if self.n_align == -1:  # evo's "all poses"
            object.__setattr__(self, "n_align", None)
        if self.align not in ALIGN_MODES:
            raise EvaluationError(f"align must be one of {', '.join(ALIGN_MODES)}, got {self.align!r}")
        if self.n_align is not None and (int(self.n_align) != self.n_align or self.n_align < 1):
            raise EvaluationError(f"--n-align must be a positive integer, got {self.n_align}")
        if not (np.isfinite(self.max_diff) and self.max_diff >= 0):
            raise EvaluationError(f"--max-diff must be a finite number >= 0, got {self.max_diff}")
        if not np.isfinite(self.offset):
            raise EvaluationError(f"--offset must be finite, got {self.offset}")
        if self.sample is not None and (int(self.sample) != self.sample or self.sample < 1):
            raise EvaluationError(f"--sample must be a positive integer, got {self.sample}")
        if self.cloud_model not in CLOUD_MODELS:
            raise EvaluationError(f"--cloud-model must be one of {', '.join(CLOUD_MODELS)}, got {self.cloud_model!r}")
