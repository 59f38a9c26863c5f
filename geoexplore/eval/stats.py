"""Summary statistics of an error vector, computed exactly as evo does."""

import math
from dataclasses import dataclass

import numpy as np

from geoexplore.errors import EvaluationError


@dataclass(frozen=True)
class ErrorStats:
    """Statistics of non-negative errors (metres unless stated otherwise).

    ``std`` is the population standard deviation (``np.std``), as in evo.
    """

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    sse: float
    n: int

    def as_dict(self, with_sse: bool = True) -> dict:
        """JSON-ready ``{"rmse", "mean", "median", "std", "min", "max"[, "sse"]}`` (without ``n``)."""
        d = {"rmse": self.rmse, "mean": self.mean, "median": self.median, "std": self.std,
             "min": self.min, "max": self.max}
        if with_sse:
            d["sse"] = self.sse
        return d


def error_stats(errors, name: str = "errors") -> ErrorStats:
    """Statistics of an (n,) error vector.

    The formulas follow ``evo.core.metrics.PE.get_statistic`` call for call
    (``math.sqrt(np.mean(e**2))`` for the RMSE, ``np.sum(e**2)`` for the SSE,
    ``np.std`` for the standard deviation) so results agree with evo bit for bit
    on the same error vector.

    Raises
    ------
    EvaluationError
        ``errors`` is empty.
    """
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    if e.size == 0:
        raise EvaluationError(f"{name}: no values to summarise")
    sq = np.power(e, 2)
    return ErrorStats(
        rmse=float(math.sqrt(np.mean(sq))),
        mean=float(np.mean(e)),
        median=float(np.median(e)),
        std=float(np.std(e)),
        min=float(np.min(e)),
        max=float(np.max(e)),
        sse=float(np.sum(sq)),
        n=int(e.size),
    )
