"""PLY point clouds: read vertex x, y, z (binary little/big endian or ASCII); write binary or ASCII.

Binary vertex data is read in one :func:`numpy.fromfile` call with a structured dtype
built from the header, so a million points take milliseconds. Extra vertex properties
(colours, normals, ...) are skipped; elements before ``vertex`` are skipped when their
size is fixed (no list properties).
"""

import logging
import os
from pathlib import Path

import numpy as np

from geoexplore.errors import InputFormatError
from geoexplore.geometry.checks import as_points
from geoexplore.io.atomic import atomic_write_bytes

log = logging.getLogger(__name__)

# PLY scalar type names (both spellings) -> numpy type code (without byte order).
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}


def _parse_header(path: Path, data: bytes):
    """Return ``(format, elements, body_offset)``; elements = [(name, count, [(prop, type|None)])].

    A list property is recorded with type None (variable size).
    """
    if not data.startswith(b"ply"):
        raise InputFormatError(f"{path}: not a PLY file (no 'ply' magic line)")
    end = data.find(b"end_header")
    if end < 0:
        raise InputFormatError(f"{path}: PLY header has no end_header line")
    nl = data.find(b"\n", end)
    body = len(data) if nl < 0 else nl + 1
    try:
        header = data[:end].decode("ascii")
    except UnicodeDecodeError:
        raise InputFormatError(f"{path}: PLY header is not ASCII") from None
    fmt, elements = None, []
    for lineno, raw in enumerate(header.splitlines(), start=1):
        tok = raw.split()
        if not tok or tok[0] in ("ply", "comment", "obj_info"):
            continue
        where = f"{path}: PLY header line {lineno}"
        if tok[0] == "format":
            if len(tok) < 2 or tok[1] not in _FORMATS:
                raise InputFormatError(f"{where}: unknown format {' '.join(tok[1:2])!r}")
            fmt = tok[1]
        elif tok[0] == "element":
            if len(tok) != 3 or not tok[2].isdigit():
                raise InputFormatError(f"{where}: expected 'element <name> <count>', got {raw.strip()!r}")
            elements.append((tok[1], int(tok[2]), []))
        elif tok[0] == "property":
            if not elements:
                raise InputFormatError(f"{where}: property before any element")
            if len(tok) == 5 and tok[1] == "list":
                elements[-1][2].append((tok[4], None))
            elif len(tok) == 3 and tok[1] in _PLY_TYPES:
                elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
            else:
                raise InputFormatError(f"{where}: cannot read property {raw.strip()!r}")
        else:
            raise InputFormatError(f"{where}: unknown keyword {tok[0]!r}")
    if fmt is None:
        raise InputFormatError(f"{path}: PLY header has no format line")
    return fmt, elements, body


def read_ply(path) -> np.ndarray:
    """Read the vertex positions of a PLY file.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    (n, 3) float64
        Vertex x, y, z (any numeric PLY type, converted to float64).

    Raises
    ------
    InputFormatError
        Not a PLY, no vertices, no x/y/z properties, truncated data, non-finite values.
    """
    p = Path(path)
    if not p.is_file():
        raise InputFormatError(f"{p}: no such file" if not p.exists() else f"{p}: is a directory, expected a file")
    with open(p, "rb") as fh:
        return _read_open_ply(p, fh)


def _read_open_ply(p: Path, fh) -> np.ndarray:
    head = fh.read(65536)
    while b"end_header" not in head and len(head) < (16 << 20):  # long comment blocks; give up at 16 MiB
        more = fh.read(65536)
        if not more:
            break
        head += more
    fmt, elements, offset = _parse_header(p, head)
    names = [e[0] for e in elements]
    if "vertex" not in names or elements[names.index("vertex")][1] == 0:
        raise InputFormatError(f"{p}: PLY has no vertices")
    vi = names.index("vertex")
    _, n, props = elements[vi]
    prop_names = [name for name, _ in props]
    missing = [c for c in "xyz" if c not in prop_names]
    if missing:
        raise InputFormatError(f"{p}: PLY vertex element has no {'/'.join(missing)} property")
    if any(t is None for _, t in props):
        raise InputFormatError(f"{p}: PLY vertex element has a list property; not supported")
    before = elements[:vi]
    if fmt == "ascii":
        fh.seek(offset)
        xyz = _read_ascii(p, fh.read(), before, n, prop_names)
    else:
        xyz = _read_binary(p, fh, offset, _FORMATS[fmt], before, n, props)
    # one fast reduction; a NaN/inf anywhere makes the sum non-finite (as can a finite overflow: checked below)
    if not np.isfinite(xyz.sum()):
        ok = np.isfinite(xyz).all(axis=1)
        if ok.all():
            return xyz
        raise InputFormatError(f"{p}: PLY vertex {int(np.flatnonzero(~ok)[0])} has a non-finite coordinate")
    return xyz


def _read_binary(p, fh, offset, order, before, n, props) -> np.ndarray:
    for name, count, eprops in before:
        if any(t is None for _, t in eprops):
            raise InputFormatError(f"{p}: PLY element {name!r} before vertex has a list property; not supported")
        offset += count * np.dtype([(f"p{i}", order + t) for i, (_, t) in enumerate(eprops)]).itemsize
    dt = np.dtype([(name, order + t) for name, t in props])
    size = os.fstat(fh.fileno()).st_size
    if size < offset + n * dt.itemsize:
        have = max(0, (size - offset) // dt.itemsize)
        raise InputFormatError(f"{p}: PLY truncated: header says {n} vertices, data holds {have}")
    fh.seek(offset)
    types = {t for _, t in props}
    if [name for name, _ in props] == ["x", "y", "z"] and len(types) == 1:
        # plain xyz of one type (our writer, most tools): read straight into an (n, 3) array
        flat = np.fromfile(fh, dtype=order + types.pop(), count=3 * n)
        return flat.reshape(n, 3).astype(np.float64, copy=False)
    v = np.fromfile(fh, dtype=dt, count=n)
    out = np.empty((n, 3), dtype=np.float64)
    for j, c in enumerate("xyz"):
        out[:, j] = v[c]
    return out


def _read_ascii(p, body: bytes, before, n, prop_names) -> np.ndarray:
    skip = sum(count for _, count, _ in before)  # one line per element in ASCII PLY
    lines = body.decode("ascii", errors="replace").split("\n", skip + n)
    block = [ln for ln in lines[skip : skip + n]]
    if len(block) < n or (block and not block[-1].strip()):
        have = sum(1 for ln in block if ln.strip())
        raise InputFormatError(f"{p}: PLY truncated: header says {n} vertices, data holds {have}")
    cols = [prop_names.index(c) for c in "xyz"]
    try:
        return np.loadtxt(block, usecols=cols, ndmin=2, dtype=np.float64, comments=None)
    except ValueError:
        pass
    k = len(prop_names)
    for i, line in enumerate(block):
        fields = line.split()
        if len(fields) != k:
            raise InputFormatError(f"{p}: PLY vertex {i}: expected {k} values, got {len(fields)}")
        try:
            [float(fields[c]) for c in cols]
        except ValueError:
            raise InputFormatError(f"{p}: PLY vertex {i}: not a number in {line.strip()[:60]!r}") from None
    raise InputFormatError(f"{p}: cannot parse the PLY vertex block")


def write_ply(path, points, colors=None, binary: bool = True) -> Path:
    """Write points (and optional colours) as a PLY file, atomically.

    Parameters
    ----------
    path : str or Path
    points : (n, 3) float
        Written as ``double`` x, y, z.
    colors : (n, 3) uint8, or float in [0, 1], optional
        Written as ``uchar`` red, green, blue.
    binary : bool
        Binary little endian (default) or ASCII.
    """
    pts = as_points(points, "points", allow_empty=True)
    n = pts.shape[0]
    rgb = None
    if colors is not None:
        c = np.asarray(colors)
        if c.shape != (n, 3):
            raise InputFormatError(f"colors must be ({n}, 3), got {tuple(c.shape)}")
        if c.dtype.kind == "f":
            rgb = np.clip(np.rint(c * 255.0), 0, 255).astype(np.uint8)
        else:
            rgb = np.clip(c, 0, 255).astype(np.uint8)
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0", "comment geoexplore",
              f"element vertex {n}", "property double x", "property double y", "property double z"]
    if rgb is not None:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    head = ("\n".join(header) + "\nend_header\n").encode("ascii")
    if binary:
        fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
        if rgb is not None:
            fields += [("r", "u1"), ("g", "u1"), ("b", "u1")]
        rec = np.empty(n, dtype=fields)
        rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
        if rgb is not None:
            rec["r"], rec["g"], rec["b"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
        return atomic_write_bytes(path, head + rec.tobytes())
    if rgb is None:
        rows = [f"{x!r} {y!r} {z!r}" for x, y, z in pts.tolist()]
    else:
        rows = [f"{x!r} {y!r} {z!r} {r} {g} {b}" for (x, y, z), (r, g, b) in zip(pts.tolist(), rgb.tolist())]
    return atomic_write_bytes(path, head + ("\n".join(rows) + ("\n" if rows else "")).encode("ascii"))
