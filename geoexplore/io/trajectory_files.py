"""Trajectory files: TUM, EuRoC ASL ground truth and KITTI, with format detection.

Conventions
-----------
* TUM: ``t tx ty tz qx qy qz qw`` per line, seconds, ``#`` comments; poses ``T_world_x``.
* EuRoC ASL (``state_groundtruth_estimate0/data.csv``): comma separated, integer
  nanoseconds, ``p_RS_R`` then ``q_RS`` in **w, x, y, z** order; poses ``T_world_body``.
  Nanoseconds become seconds here, once.
* KITTI: 12 numbers per line, the top 3x4 of ``T_world_cam`` row-major, no stamps
  (``timestamps = arange(n)``).

Every problem raises :class:`~geoexplore.errors.InputFormatError` with one line naming the
file, the line number where there is one, and what was wrong. Parsing runs through
:func:`numpy.loadtxt` (C code) on the data lines; only when that fails does a per-line
scan run to name the first bad line.
"""

import logging
import warnings
from pathlib import Path

import numpy as np

from geoexplore.errors import InputFormatError
from geoexplore.geometry.trajectory import Trajectory
from geoexplore.geometry.transforms import make_T, quat_xyzw_to_matrix
from geoexplore.io.atomic import atomic_write_text

log = logging.getLogger(__name__)

FORMATS = ("auto", "tum", "euroc", "kitti")
# Seconds since 1970 are ~1.7e9; nanoseconds ~1.7e18. Anything above 1e12 s (31 700 years) is not seconds.
_NS_THRESHOLD = 1e12
TUM_HEADER = "# timestamp tx ty tz qx qy qz qw"


# --- text helpers ------------------------------------------------------------


def _check_file(path) -> Path:
    """``Path(path)``, or InputFormatError when it is missing or a directory."""
    p = Path(path)
    if not p.exists():
        raise InputFormatError(f"{p}: no such file")
    if p.is_dir():
        raise InputFormatError(f"{p}: is a directory, expected a file")
    return p


def _read_text(path) -> tuple[Path, str]:
    """Return ``(Path, text)``; a missing, directory or binary file raises InputFormatError."""
    p = _check_file(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise InputFormatError(f"{p}: cannot read ({exc.strerror})") from exc
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputFormatError(f"{p}: not a text file (byte {exc.start} is not UTF-8)") from exc
    return p, text


def _data_lines(text: str, comment: str = "#") -> tuple[list[str], np.ndarray]:
    """Data lines (comment text after ``comment`` removed, blank lines dropped) and their 1-based numbers."""
    out, nums = [], []
    for i, line in enumerate(text.splitlines()):
        body = line.split(comment, 1)[0] if comment in line else line
        if body.strip():
            out.append(body)
            nums.append(i + 1)
    return out, np.asarray(nums, dtype=np.int64)


class _LineNumbers:
    """Row index -> 1-based file line number, computed only when a message needs one.

    The fast path never builds it: the per-line Python scan costs as much as the parse.
    """

    def __init__(self, text: str, comment: str = "#"):
        self._text, self._comment, self._nums = text, comment, None

    def __getitem__(self, index):
        if self._nums is None:
            self._nums = _data_lines(self._text, self._comment)[1]
        return self._nums[index]


def _split(line: str, delimiter: str | None) -> list[str]:
    if delimiter is None:
        return line.split()
    return [f.strip() for f in line.split(delimiter)]


def _parse_rows(
    path: Path,
    text: str,
    delimiter: str | None = None,
    ncols: int | None = None,
    min_cols: int | None = None,
    what: str = "numbers",
) -> tuple[np.ndarray, _LineNumbers]:
    """Parse the text of a numeric table into an (m, k) float64 matrix or raise naming the first bad line.

    ``#`` starts a comment (whole line or rest of line); blank lines are skipped.

    Parameters
    ----------
    path : Path
        For messages only.
    text : str
        The file's content.
    delimiter : str or None
        ``None`` splits on whitespace.
    ncols : int, optional
        Exact column count required.
    min_cols : int, optional
        Minimum column count; all rows must still have the same count.

    Returns
    -------
    mat : (m, k) float64
    line_numbers : indexable, row -> 1-based line number
    """
    mat = None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data": handled below
            mat = np.loadtxt(text.splitlines(), delimiter=delimiter, ndmin=2, dtype=np.float64, comments="#")
    except ValueError:
        pass
    if mat is not None:
        if mat.shape[0] == 0:
            raise InputFormatError(f"{path}: empty file (no data lines)")
        k = mat.shape[1]
        if (ncols is None or k == ncols) and (min_cols is None or k >= min_cols):
            return mat, _LineNumbers(text)
    # Slow path: find the first offending line and say what is wrong with it.
    lines, line_numbers = _data_lines(text)
    if not lines:
        raise InputFormatError(f"{path}: empty file (no data lines)")
    want = ncols
    for line, lineno in zip(lines, line_numbers.tolist()):
        fields = _split(line, delimiter)
        if delimiter is not None and fields and fields[-1] == "":
            raise InputFormatError(f"{path} line {lineno}: trailing '{delimiter}' at the end of the line")
        if want is None:
            if min_cols is not None and len(fields) < min_cols:
                raise InputFormatError(f"{path} line {lineno}: expected at least {min_cols} {what}, got {len(fields)}")
            want = len(fields)
        if len(fields) != want:
            raise InputFormatError(f"{path} line {lineno}: expected {want} {what}, got {len(fields)}")
        for f in fields:
            try:
                float(f)
            except ValueError:
                raise InputFormatError(f"{path} line {lineno}: not a number: {f[:40]!r}") from None
    # loadtxt disagreed with our scan (should not happen); report it rather than guess.
    raise InputFormatError(f"{path}: cannot parse as rows of {what}")


def _check_finite(path: Path, mat: np.ndarray, line_numbers) -> None:
    """Raise naming the first line with a NaN or inf value."""
    ok = np.isfinite(mat).all(axis=1)
    if not ok.all():
        i = int(np.flatnonzero(~ok)[0])
        bad = "NaN" if np.isnan(mat[i]).any() else "inf"
        raise InputFormatError(f"{path} line {int(line_numbers[i])}: {bad} value")


def _fmt_stamp(t: float) -> str:
    """A stamp for a message: positional, at most 9 decimals, no trailing zeros."""
    return np.format_float_positional(float(t), precision=9, unique=True, trim="-")


# --- time order ----------------------------------------------------------------------
def _order_rows(path: Path, t: np.ndarray, rows: np.ndarray, line_numbers, sort: bool,
                fmt=None) -> np.ndarray | None:
    """Check the stamps are strictly increasing, or sort them; return the row index to keep.

    Returns None when the rows are already in order (no copy needed). With ``sort``, a
    stable sort runs and exact duplicate rows (same stamp and same values) are dropped;
    a repeated stamp with a different pose is an error either way, since either pose
    could be the right one. ``fmt`` formats a stamp for messages.
    """
    fmt = fmt or _fmt_stamp
    d = np.diff(t)
    if (d > 0).all():
        return None
    if not sort:
        i = int(np.flatnonzero(d <= 0)[0]) + 1  # first offending row
        a, b = int(line_numbers[i - 1]), int(line_numbers[i])
        if d[i - 1] < 0:
            raise InputFormatError(
                f"{path}: timestamps not increasing at line {b} ({fmt(t[i])} after {fmt(t[i - 1])}); "
                "pass sort=True / --sort to sort"
            )
        hint = "; pass sort=True / --sort to drop identical duplicates" if np.array_equal(rows[i], rows[i - 1]) else (
            " with a different pose")
        raise InputFormatError(f"{path}: duplicate timestamp {fmt(t[i])} at line {b} (same as line {a}){hint}")
    order = np.argsort(t, kind="stable")
    ts = t[order]
    dup = np.flatnonzero(np.diff(ts) == 0) + 1  # sorted positions equal to their predecessor
    if dup.size:
        same = (rows[order[dup]] == rows[order[dup - 1]]).all(axis=1)
        if not same.all():
            j = int(dup[np.flatnonzero(~same)[0]])
            a, b = sorted((int(line_numbers[order[j - 1]]), int(line_numbers[order[j]])))
            raise InputFormatError(
                f"{path}: duplicate timestamp {fmt(ts[j])} at lines {a} and {b} with different poses"
            )
        log.info("%s: dropped %d exact duplicate rows", path, dup.size)
        order = np.delete(order, dup)
    log.info("%s: sorted %d rows by timestamp", path, order.size)
    return order


def _poses_from_quat(path, xyz, q_xyzw, line_numbers) -> np.ndarray:
    norms = np.linalg.norm(q_xyzw, axis=1)
    bad = np.flatnonzero(norms < 1e-9)
    if bad.size:
        raise InputFormatError(f"{path} line {int(line_numbers[bad[0]])}: quaternion has zero norm")
    return make_T(quat_xyzw_to_matrix(q_xyzw), xyz)


# --- TUM -----------------------------------------------------------------------------
def read_tum(path, sort: bool = False) -> Trajectory:
    """Read a TUM trajectory ``t tx ty tz qx qy qz qw`` (seconds; ``#`` lines are comments).

    Parameters
    ----------
    path : str or Path
    sort : bool
        Sort by stamp (and drop exact duplicate rows) instead of raising on disorder.

    Returns
    -------
    Trajectory
        ``timestamps`` (n,) s and ``poses_se3`` (n, 4, 4) ``T_world_x``.

    Raises
    ------
    InputFormatError
        Empty file, malformed line, NaN/inf, nanosecond stamps, zero quaternion,
        non-increasing or duplicate stamps (without ``sort``).
    """
    p, text = _read_text(path)
    mat, nums = _parse_rows(p, text, ncols=8)
    _check_finite(p, mat, nums)
    t = mat[:, 0]
    if np.abs(t).max() > _NS_THRESHOLD:
        i = int(np.flatnonzero(np.abs(t) > _NS_THRESHOLD)[0])
        raise InputFormatError(
            f"{p} line {int(nums[i])}: timestamp {t[i]:.0f} looks like nanoseconds; TUM wants seconds"
        )
    poses = _poses_from_quat(p, mat[:, 1:4], mat[:, 4:8], nums)
    order = _order_rows(p, t, mat, nums, sort)
    if order is not None:
        t, poses = t[order], poses[order]
    return Trajectory(t, poses)


def _stamp_strings(t: np.ndarray) -> list[str]:
    """Shortest strings that read back to the same doubles, positional (no exponent) for stamps."""
    out = list(map(repr, t.tolist()))
    for i, s in enumerate(out):
        if "e" in s:  # repr switches to exponents below 1e-4 and from 1e16; some tools cannot read them in stamps
            out[i] = np.format_float_positional(t[i], unique=True, trim="-")
    return out


def _format_table(first: list[str], vals: np.ndarray, sep: str = " ", suffix: str = "") -> list[str]:
    """Rows ``first[i] sep v0 sep v1 ... suffix`` with shortest round-trip ``repr`` values.

    ``repr`` is the shortest string that reads back to the same double ("full precision"
    without ``%.17g``'s noise digits). It costs ~1 us per value, which dominates writing.
    """
    n, k = vals.shape
    tok = list(map(repr, vals.reshape(-1).tolist()))
    return [f"{first[i]}{sep}{sep.join(tok[i * k:(i + 1) * k])}{suffix}" for i in range(n)]


def write_tum(path, traj: Trajectory, header: str = TUM_HEADER) -> Path:
    """Write ``traj`` as TUM ``t tx ty tz qx qy qz qw`` atomically.

    Stamps are written in the shortest positional form that reads back to the same
    float64 (so ``read_tum(write_tum(p, T))`` is exact up to the quaternion conversion);
    values use Python's shortest round-trip ``repr``.

    Parameters
    ----------
    path : str or Path
    traj : Trajectory
    header : str
        A comment line written first ("" for none).
    """
    t = np.asarray(traj.timestamps, dtype=np.float64)
    vals = np.concatenate([traj.positions_xyz, traj.orientations_quat_xyzw], axis=1) if len(t) else np.zeros((0, 7))
    ok = np.isfinite(t) & np.isfinite(vals).all(axis=1)
    if not ok.all():
        raise InputFormatError(f"{path}: cannot write a non-finite pose (index {int(np.flatnonzero(~ok)[0])})")
    body = _format_table(_stamp_strings(t), vals)
    if header:
        body.insert(0, header if header.startswith("#") else f"# {header}")
    return atomic_write_text(path, "\n".join(body) + "\n")


# --- EuRoC ASL -----------------------------------------------------------------------
def ns_to_seconds(ns) -> np.ndarray:
    """Integer nanoseconds (n,) int64 to float64 seconds, rounding once.

    Splitting into whole seconds and remainder keeps the result the float64 nearest
    to the exact value (``float(ns) / 1e9`` rounds twice).
    """
    ns = np.asarray(ns)
    if ns.dtype.kind in "iu":
        ns = ns.astype(np.int64)
        return (ns // 1_000_000_000).astype(np.float64) + (ns % 1_000_000_000).astype(np.float64) * 1e-9
    return ns.astype(np.float64) / 1e9


def seconds_to_ns(t) -> np.ndarray:
    """Float64 seconds (n,) to integer nanoseconds int64, ``round(t * 1e9)``."""
    return np.rint(np.asarray(t, dtype=np.float64) * 1e9).astype(np.int64)


def _parse_ns_column(path: Path, text: str) -> np.ndarray | None:
    """The first comma field as exact int64 nanoseconds, or None when some are not integers."""
    try:
        return np.loadtxt(text.splitlines(), delimiter=",", usecols=0, dtype=np.int64, comments="#", ndmin=1)
    except (ValueError, OverflowError):
        log.warning("%s: timestamps are not integer nanoseconds; reading them as floats", path)
        return None


def read_euroc_groundtruth(path, sort: bool = False) -> Trajectory:
    """Read EuRoC ASL ground truth (``mav0/state_groundtruth_estimate0/data.csv``).

    Columns: ``timestamp [ns], p_RS_R_x, p_RS_R_y, p_RS_R_z, q_RS_w, q_RS_x, q_RS_y, q_RS_z, ...``
    (at least 8; velocities and biases are ignored). ``p_RS_R``/``q_RS`` is the pose of the
    body (IMU) frame S in the world R, i.e. ``T_world_body``.

    Returns
    -------
    Trajectory
        ``timestamps`` (n,) s (converted from ns here, once) and ``T_world_body`` (n, 4, 4).
    """
    p, text = _read_text(path)
    mat, nums = _parse_rows(p, text, delimiter=",", min_cols=8, what="comma-separated values")
    _check_finite(p, mat, nums)
    ns = _parse_ns_column(p, text)
    t = ns_to_seconds(ns if ns is not None else mat[:, 0])
    # Order on the exact integer stamps where we have them (float seconds may tie at 1e-7 s).
    key = ns if ns is not None else t
    poses = _poses_from_quat(p, mat[:, 1:4], mat[:, [5, 6, 7, 4]], nums)  # file order w, x, y, z
    order = _order_rows(p, key, mat, nums, sort, fmt=(lambda v: f"{int(v)} ns") if ns is not None else None)
    if order is not None:
        t, poses = t[order], poses[order]
    same = np.flatnonzero(np.diff(t) <= 0)
    if same.size:  # float64 seconds near 1.4e9 resolve ~240 ns; closer stamps would become duplicates
        i = int(same[0]) + 1
        rows = (order[i - 1], order[i]) if order is not None else (i - 1, i)
        raise InputFormatError(
            f"{p}: timestamps at lines {int(nums[rows[0]])} and {int(nums[rows[1]])} are too close to tell apart "
            "in float64 seconds")
    return Trajectory(t, poses)


# --- KITTI ---------------------------------------------------------------------------
def read_kitti(path) -> Trajectory:
    """Read a KITTI odometry pose file: 12 numbers per line, the 3x4 ``[R | t]`` row-major.

    KITTI files have no stamps; ``timestamps`` are ``arange(n)`` as float64, so a pair
    of KITTI files must have the same length (see :func:`check_same_length`).

    Raises
    ------
    InputFormatError
        Empty file, malformed line, NaN/inf, or a rotation block that is not a rotation
        (``|R^T R - I| > 1e-2``; the files hold 6-9 significant digits).
    """
    p, text = _read_text(path)
    mat, nums = _parse_rows(p, text, ncols=12)
    _check_finite(p, mat, nums)
    n = mat.shape[0]
    P = np.zeros((n, 4, 4))
    P[:, :3, :] = mat.reshape(n, 3, 4)
    P[:, 3, 3] = 1.0
    R = P[:, :3, :3]
    err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero((err > 1e-2) | (np.linalg.det(R) < 0))
    if bad.size:
        raise InputFormatError(f"{p} line {int(nums[bad[0]])}: the 3x3 block is not a rotation matrix")
    return Trajectory(np.arange(n, dtype=np.float64), P)


def check_same_length(a: Trajectory, b: Trajectory, names=("a", "b")) -> None:
    """Raise unless two stamp-less (KITTI) trajectories have the same number of poses."""
    if len(a) != len(b):
        raise InputFormatError(
            f"{names[0]} has {len(a)} poses but {names[1]} has {len(b)}; "
            "KITTI files have no timestamps, so they must have the same length"
        )


# --- detection and dispatch ----------------------------------------------------------
def detect_format(path) -> str:
    """Guess ``"tum"``, ``"euroc"`` or ``"kitti"`` from the file's content.

    Rules (first data line): 8 whitespace-separated numbers -> tum; 12 -> kitti;
    comma separated with >= 8 columns and an integer first column, or an ASL header
    (``#timestamp`` and ``p_RS_R``), -> euroc. Anything else raises.
    """
    p = _check_file(path)
    with open(p, "rb") as fh:  # the head is enough; evaluate reads the file right after
        raw = fh.read(65536)
    head = raw.decode("utf-8-sig", errors="replace")
    if len(raw) == 65536 and "\n" in head:
        head = head[: head.rindex("\n")]  # drop a partial last line
    if "\ufffd" in head:
        raise InputFormatError(f"{p}: not a text file (not UTF-8)")
    if "p_RS_R" in head and head.lstrip().startswith("#"):
        return "euroc"
    lines, nums = _data_lines(head)
    if not lines:
        raise InputFormatError(f"{p}: empty file (no data lines)")
    first, lineno = lines[0], int(nums[0])
    if "," in first:
        fields = [f.strip() for f in first.split(",")]
        if len(fields) >= 8 and fields[0].lstrip("-").isdigit():
            return "euroc"
        kind = f"{len(fields)} comma-separated fields"
    else:
        fields = first.split()
        if len(fields) == 8:
            return "tum"
        if len(fields) == 12:
            return "kitti"
        kind = f"{len(fields)} fields"
    raise InputFormatError(
        f"{p} line {lineno}: cannot tell the trajectory format ({kind}; tum has 8, kitti 12, euroc is "
        "comma separated with integer ns stamps); pass --format tum|euroc|kitti"
    )


def read_trajectory(path, fmt: str = "auto", sort: bool = False) -> Trajectory:
    """Read a trajectory in ``fmt`` (``auto``, ``tum``, ``euroc`` or ``kitti``).

    ``sort`` applies to the stamped formats; KITTI has no stamps to sort.
    """
    if fmt not in FORMATS:
        raise InputFormatError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if fmt == "auto":
        fmt = detect_format(path)
        log.debug("%s: detected format %s", path, fmt)
    if fmt == "tum":
        return read_tum(path, sort=sort)
    if fmt == "euroc":
        return read_euroc_groundtruth(path, sort=sort)
    return read_kitti(path)


__all__ = [
    "FORMATS",
    "check_same_length",
    "detect_format",
    "ns_to_seconds",
    "read_euroc_groundtruth",
    "read_kitti",
    "read_trajectory",
    "read_tum",
    "seconds_to_ns",
    "write_tum",
]
