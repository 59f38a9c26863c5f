"""Names for the tables and plots, derived from file paths: estimates, sequences, methods and runs."""

import re
from collections.abc import Sequence
from pathlib import Path

_RUN = re.compile(r"^(?P<method>.*?)[_\-.]?run[_\-]?(?P<run>\d+)$", re.IGNORECASE)


def split_method_run(name) -> tuple[str, str]:
    """Method and run from a file path or name, for the median-over-runs table.

    ``"orb_run2"`` -> ``("orb", "2")``; ``".../orb/run1/trajectory.txt"`` -> ``("orb", "1")``
    (the folder above a ``run<N>`` folder names the method). A name without a
    ``run<N>`` part is its own method with run ``"1"``.
    """
    parts = [p for p in str(name).replace("\\", "/").split("/") if p not in ("", ".")]
    if parts:
        parts[-1] = Path(parts[-1]).stem if "." in parts[-1] and not _RUN.match(parts[-1]) else parts[-1]
    for k in range(len(parts) - 1, -1, -1):
        m = _RUN.match(parts[k])
        if m:
            if m.group("method"):
                return m.group("method"), m.group("run")
            if k > 0:
                return parts[k - 1], m.group("run")
            return ("/".join(parts[1:]) or str(name)), m.group("run")
    return str(name), "1"


def display_names(paths: Sequence[Path]) -> list[str]:
    """Short unique names: the file stems, with as many parent folders as it takes to tell them apart.

    The same file given twice gets ``#2``, ``#3``, ... appended.
    """
    chains = [[q for q in Path(p).parent.parts if q not in ("/", "\\")] + [Path(p).stem] for p in paths]
    deepest = max(len(c) for c in chains)
    for depth in range(1, deepest + 1):
        names = ["/".join(c[-depth:]) for c in chains]
        if len(set(names)) == len(names):
            return names
    seen: dict[str, int] = {}
    out = []
    for name in ("/".join(c[-2:]) for c in chains):
        seen[name] = seen.get(name, 0) + 1
        out.append(name if seen[name] == 1 else f"{name}#{seen[name]}")
    return out


def sequence_name(path: Path) -> str:
    """A name for a ground-truth file: its stem, or the sequence folder for EuRoC's ``.../data.csv``."""
    path = Path(path)
    generic = {"data", "groundtruth", "state_groundtruth_estimate0", "mav0"}
    for part in [path.stem, *reversed(path.parent.parts)]:
        if part.lower() not in generic and part not in ("", "/", "."):
            return part
    return path.stem


def find_timing_log(est_path: Path) -> Path | None:
    """``<stem>_timing.csv``, ``<stem>.timing.csv`` or ``timing.csv`` beside the estimate (the SLAM's output dir)."""
    est_path = Path(est_path)
    for cand in (f"{est_path.stem}_timing.csv", f"{est_path.stem}.timing.csv", "timing.csv"):
        p = est_path.with_name(cand)
        if p.is_file():
            return p
    return None
