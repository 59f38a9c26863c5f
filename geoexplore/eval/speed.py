"""SLAM speed from the per-frame timing log (thesis Table 3).

The SLAM writes ``timing.csv`` with the header ``frame,timestamp,ms,state,keyframe``:
frame index, image stamp (s), processing time (ms), tracking state
(``not_initialized``, ``ok``, ``lost``, ``relocalized``) and a 0/1 keyframe flag.
As in the thesis, initialisation is excluded: the frames before the first ``ok``
do not count towards the total time nor the frames per second.
"""

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geoexplore.errors import EvaluationError, InputFormatError

TIMING_COLUMNS = ("frame", "timestamp", "ms", "state", "keyframe")
STATES = ("not_initialized", "ok", "lost", "relocalized")


@dataclass(frozen=True)
class TimingLog:
    """Per-frame timings.

    Attributes
    ----------
    frame : (n,) int64
    timestamp : (n,) float64
        Seconds.
    ms : (n,) float64
        Processing time of each frame, milliseconds.
    state : (n,) int8
        Index into :data:`STATES`.
    keyframe : (n,) bool
    """

    frame: np.ndarray
    timestamp: np.ndarray
    ms: np.ndarray
    state: np.ndarray
    keyframe: np.ndarray

    def __len__(self) -> int:
        return int(self.frame.shape[0])


@dataclass(frozen=True)
class SpeedStats:
    """Speed excluding initialisation.

    Attributes
    ----------
    total_time_s : float
        Sum of per-frame times from the first ``ok`` frame on, seconds.
    fps : float
        Frames from the first ``ok`` on divided by ``total_time_s``.
    n_frames, n_init_frames, n_tracked, n_lost, n_keyframes : int
        All frames; frames before the first ``ok``; ``ok`` or ``relocalized``; ``lost``; keyframes.
    init_time_s : float
        Time spent before the first ``ok`` frame, seconds.
    """

    total_time_s: float
    fps: float
    n_frames: int
    n_init_frames: int
    n_tracked: int
    n_lost: int
    n_keyframes: int
    init_time_s: float

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def parse_timing_log(text: str, name: str = "timing.csv") -> TimingLog:
    """Parse the text of a timing log; raises :class:`InputFormatError` naming the line."""
    lines = text.splitlines()
    rows = []
    header_seen = False
    for lineno, raw in enumerate(lines, start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        cells = [c.strip() for c in line.split(",")]
        if not header_seen:
            header_seen = True
            if tuple(cells) != TIMING_COLUMNS:
                raise InputFormatError(
                    f"{name} line {lineno}: expected header {','.join(TIMING_COLUMNS)}, got {line[:80]!r}"
                )
            continue
        if len(cells) != 5:
            raise InputFormatError(f"{name} line {lineno}: expected 5 columns, got {len(cells)}")
        try:
            frame, stamp, ms = int(cells[0]), float(cells[1]), float(cells[2])
            kf = int(cells[4])
        except ValueError as exc:
            raise InputFormatError(f"{name} line {lineno}: {exc}") from exc
        if cells[3] not in STATES:
            raise InputFormatError(f"{name} line {lineno}: state must be one of {', '.join(STATES)}, got {cells[3]!r}")
        if kf not in (0, 1):
            raise InputFormatError(f"{name} line {lineno}: keyframe must be 0 or 1, got {cells[4]!r}")
        if not (np.isfinite(stamp) and np.isfinite(ms)) or ms < 0:
            raise InputFormatError(f"{name} line {lineno}: timestamp and ms must be finite, ms >= 0")
        rows.append((frame, stamp, ms, STATES.index(cells[3]), kf))
    if not rows:
        raise InputFormatError(f"{name}: no timing rows")
    arr = list(zip(*rows))
    return TimingLog(np.asarray(arr[0], np.int64), np.asarray(arr[1], np.float64), np.asarray(arr[2], np.float64),
                     np.asarray(arr[3], np.int8), np.asarray(arr[4], bool))


def read_timing_log(path) -> TimingLog:
    """Read ``timing.csv`` written by the SLAM."""
    path = Path(path)
    return parse_timing_log(path.read_text(encoding="utf-8", errors="replace"), str(path))


def speed_stats(log: TimingLog, name: str = "timing log") -> SpeedStats:
    """Total time and FPS excluding initialisation (thesis Table 3).

    Raises
    ------
    EvaluationError
        The log never reaches ``ok`` (the SLAM did not initialise), or the time after it is zero.
    """
    ok = np.flatnonzero(log.state == STATES.index("ok"))
    if ok.size == 0:
        raise EvaluationError(f"{name}: no frame reached state 'ok', so the speed after initialisation is undefined")
    first = int(ok[0])
    total_s = float(log.ms[first:].sum()) / 1000.0
    n_after = len(log) - first
    if total_s <= 0:
        raise EvaluationError(f"{name}: the frames after initialisation took 0 ms in total")
    tracked = np.isin(log.state, (STATES.index("ok"), STATES.index("relocalized")))
    return SpeedStats(
        total_time_s=total_s,
        fps=n_after / total_s,
        n_frames=len(log),
        n_init_frames=first,
        n_tracked=int(tracked.sum()),
        n_lost=int((log.state == STATES.index("lost")).sum()),
        n_keyframes=int(log.keyframe.sum()),
        init_time_s=float(log.ms[:first].sum()) / 1000.0,
    )
