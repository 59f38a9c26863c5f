"""The declarative world spec: boxes, gable roofs, cylinders, planes and meshes with textures by name.

A spec is a JSON or YAML mapping (documented in ``docs/world_spec.md``)::

    name: my_world
    omega: {lo: [-5, -5, 0], hi: [5, 5, 3]}
    start: {position: [0, 0, 1], yaw: 0.0}
    seed: 0
    sky: {texture: sky}            # or null for a closed world
    objects:
      - {type: plane, z: 0, lo: [-20, -20], hi: [20, 20], texture: grass}
      - {type: box, center: [2, 0, 1], size: [1, 1, 2], yaw: 0.3, texture: brick}
      - {type: roof, center: [2, 0, 2], size: [1.4, 1.4, 0.6], yaw: 0.3, texture: tiles}
      - {type: cylinder, base: [-2, 1, 0], height: 3, radius: 0.3, texture: bark}
      - {type: mesh, file: statue.obj, texture: concrete}

:func:`parse_spec` turns the mapping into frozen primitive dataclasses and
raises :class:`SimError` naming the offending field (``objects[2].size``).
The built-in worlds are specs too (:mod:`geoexplore.sim.builtin_worlds`).
"""

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from geoexplore.errors import SimError
from geoexplore.sim.textures import check_texture_name


@dataclass(frozen=True)
class Box:
    """A solid box, rotated by ``yaw`` (radians) about the vertical axis through its centre.

    ``center`` (3,) and ``size`` (3,) are in metres.
    """

    center: tuple
    size: tuple
    yaw: float = 0.0
    texture: str = "concrete"
    seed: int = 0


@dataclass(frozen=True)
class Roof:
    """A solid gable roof: a triangular prism, ridge along its local x, rotated by ``yaw`` about the vertical.

    ``center`` (3,) is the centre of the bottom rectangle; ``size`` (3,) = (length along the
    ridge, width, ridge height), metres.
    """

    center: tuple
    size: tuple
    yaw: float = 0.0
    texture: str = "tiles"
    seed: int = 0


@dataclass(frozen=True)
class Cylinder:
    """A solid vertical cylinder or frustum (cone when ``radius_top`` is 0).

    ``base`` (3,) is the centre of the bottom disc; ``height``, ``radius`` and
    ``radius_top`` are in metres; ``segments`` is the facet count.
    """

    base: tuple
    height: float
    radius: float
    radius_top: float | None = None
    segments: int = 24
    texture: str = "bark"
    seed: int = 0

    @property
    def r_top(self) -> float:
        return self.radius if self.radius_top is None else self.radius_top


@dataclass(frozen=True)
class Plane:
    """A horizontal ground rectangle at height ``z``, built as a slab of ``thickness`` below ``z``.

    ``lo`` and ``hi`` (2,) are the x, y corners in metres.
    """

    z: float
    lo: tuple
    hi: tuple
    thickness: float = 0.2
    texture: str = "grass"
    seed: int = 0

    def as_box(self) -> Box:
        lo, hi = np.array(self.lo), np.array(self.hi)
        c = (lo + hi) / 2
        return Box(
            (float(c[0]), float(c[1]), self.z - self.thickness / 2),
            (float(hi[0] - lo[0]), float(hi[1] - lo[1]), self.thickness),
            0.0,
            self.texture,
            self.seed,
        )


@dataclass(frozen=True)
class MeshObject:
    """A triangle mesh from a file trimesh loads (OBJ/PLY/STL/GLB), scaled then translated.

    It counts as a solid (inside = occupied) only when it is watertight.
    """

    file: str
    scale: float = 1.0
    translation: tuple = (0.0, 0.0, 0.0)
    texture: str = "concrete"
    seed: int = 0


@dataclass(frozen=True)
class Sky:
    """An inward-facing textured sky box of half width ``half_size`` from ``z_min`` to ``z_max``, metres.

    ``half_size`` etc. of None are chosen from the other objects' extent.
    """

    texture: str = "sky"
    half_size: float | None = None
    z_min: float | None = None
    z_max: float | None = None
    seed: int = 0


@dataclass(frozen=True)
class WorldSpec:
    """A parsed world spec (see the module docstring)."""

    name: str
    objects: tuple
    omega_lo: tuple | None
    omega_hi: tuple | None
    start_position: tuple | None
    start_yaw: float
    sky: Sky | None
    seed: int = 0
    description: str = ""
    source: str = "<spec>"


_OBJECT_FIELDS = {
    "box": ({"center", "size"}, {"yaw", "texture", "seed"}),
    "roof": ({"center", "size"}, {"yaw", "texture", "seed"}),
    "cylinder": ({"base", "height", "radius"}, {"radius_top", "segments", "texture", "seed"}),
    "plane": ({"z", "lo", "hi"}, {"thickness", "texture", "seed"}),
    "mesh": ({"file"}, {"scale", "translation", "texture", "seed"}),
}
_TOP_FIELDS = {"name", "omega", "start", "objects", "sky", "seed", "description"}


def _vec(value, n: int, where: str) -> tuple:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise SimError(f"{where}: expected {n} numbers, got {value!r}") from None
    if arr.shape != (n,) or not np.isfinite(arr).all():
        raise SimError(f"{where}: expected {n} finite numbers, got {value!r}")
    return tuple(float(v) for v in arr)


def _num(value, where: str, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
        raise SimError(f"{where}: expected a finite number, got {value!r}")
    if positive and value <= 0:
        raise SimError(f"{where}: must be > 0, got {value!r}")
    if nonneg and value < 0:
        raise SimError(f"{where}: must be >= 0, got {value!r}")
    return float(value)


def _int(value, where: str, minimum: int = 0, maximum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise SimError(f"{where}: expected an integer >= {minimum}, got {value!r}")
    if maximum is not None and value > maximum:
        raise SimError(f"{where}: expected an integer <= {maximum}, got {value!r}")
    return int(value)


def _texture(d: dict, where: str, default: str) -> str:
    name = d.get("texture", default)
    if not isinstance(name, str):
        raise SimError(f"{where}.texture: expected a texture name, got {name!r}")
    return check_texture_name(name, f"{where}.texture")


def _parse_object(d, where: str, base_seed: int, index: int, base_dir: Path):
    if not isinstance(d, dict):
        raise SimError(f"{where}: expected a mapping with a 'type', got {type(d).__name__}")
    kind = d.get("type")
    if not isinstance(kind, str) or kind not in _OBJECT_FIELDS:
        raise SimError(f"{where}.type: expected one of {', '.join(sorted(_OBJECT_FIELDS))}, got {kind!r}")
    required, optional = _OBJECT_FIELDS[kind]
    missing = sorted(required - set(d))
    if missing:
        raise SimError(f"{where}.{missing[0]}: required for a {kind}")
    unknown = sorted(str(k) for k in d if k not in required | optional | {"type"})
    if unknown:
        raise SimError(f"{where}.{unknown[0]}: unknown field for a {kind}")
    seed = _int(d.get("seed", base_seed * 1000 + index), f"{where}.seed")
    if kind in ("box", "roof"):
        size = _vec(d["size"], 3, f"{where}.size")
        if min(size) <= 0:
            raise SimError(f"{where}.size: every edge must be > 0, got {list(size)}")
        cls = Box if kind == "box" else Roof
        return cls(
            _vec(d["center"], 3, f"{where}.center"),
            size,
            _num(d.get("yaw", 0.0), f"{where}.yaw"),
            _texture(d, where, "concrete" if kind == "box" else "tiles"),
            seed,
        )
    if kind == "cylinder":
        rt = d.get("radius_top")
        return Cylinder(
            _vec(d["base"], 3, f"{where}.base"),
            _num(d["height"], f"{where}.height", positive=True),
            _num(d["radius"], f"{where}.radius", positive=True),
            None if rt is None else _num(rt, f"{where}.radius_top", nonneg=True),
            _int(d.get("segments", 24), f"{where}.segments", minimum=3, maximum=1024),
            _texture(d, where, "bark"),
            seed,
        )
    if kind == "plane":
        lo, hi = _vec(d["lo"], 2, f"{where}.lo"), _vec(d["hi"], 2, f"{where}.hi")
        if not (hi[0] > lo[0] and hi[1] > lo[1]):
            raise SimError(f"{where}.hi: must exceed lo on x and y, got lo={list(lo)} hi={list(hi)}")
        return Plane(
            _num(d["z"], f"{where}.z"),
            lo,
            hi,
            _num(d.get("thickness", 0.2), f"{where}.thickness", positive=True),
            _texture(d, where, "grass"),
            seed,
        )
    # mesh
    f = d["file"]
    if not isinstance(f, str) or not f:
        raise SimError(f"{where}.file: expected a file name, got {f!r}")
    path = Path(f)
    if not path.is_absolute():
        path = base_dir / path
    return MeshObject(
        str(path),
        _num(d.get("scale", 1.0), f"{where}.scale", positive=True),
        _vec(d.get("translation", (0.0, 0.0, 0.0)), 3, f"{where}.translation"),
        _texture(d, where, "concrete"),
        seed,
    )


def parse_spec(data, source: str = "<spec>", base_dir=None) -> WorldSpec:
    """Validate a spec mapping and return a :class:`WorldSpec`.

    Parameters
    ----------
    data : dict
        The parsed JSON/YAML document.
    source : str
        Name used in error messages (the file name).
    base_dir : path, optional
        Directory relative mesh file names are resolved against.

    Raises
    ------
    SimError
        Naming the field that is missing or malformed, e.g. ``room.yaml: objects[2].size: ...``.
    """
    base = Path(base_dir) if base_dir is not None else Path.cwd()
    try:
        return _parse_spec(data, base)
    except SimError as exc:
        raise SimError(f"{source}: {exc}") from None


def _parse_spec(data, base: Path) -> WorldSpec:
    if not isinstance(data, dict):
        raise SimError(f"expected a mapping at the top level, got {type(data).__name__}")
    unknown = sorted(str(k) for k in data if k not in _TOP_FIELDS)
    if unknown:
        raise SimError(f"{unknown[0]}: unknown top-level field (valid: {', '.join(sorted(_TOP_FIELDS))})")
    name = data.get("name", "world")
    if not isinstance(name, str) or not name:
        raise SimError(f"name: expected a non-empty string, got {name!r}")
    seed = _int(data.get("seed", 0), "seed")
    objs = data.get("objects")
    if not isinstance(objs, list) or not objs:
        raise SimError("objects: expected a non-empty list of objects")
    objects = tuple(_parse_object(o, f"objects[{i}]", seed, i, base) for i, o in enumerate(objs))
    omega_lo = omega_hi = None
    if data.get("omega") is not None:
        om = data["omega"]
        if not isinstance(om, dict) or set(om) != {"lo", "hi"}:
            raise SimError(f"omega: expected {{lo: [x, y, z], hi: [x, y, z]}}, got {om!r}")
        omega_lo, omega_hi = _vec(om["lo"], 3, "omega.lo"), _vec(om["hi"], 3, "omega.hi")
        if not all(h > l for l, h in zip(omega_lo, omega_hi)):
            raise SimError(f"omega: lo must be below hi on every axis, got lo={list(omega_lo)} hi={list(omega_hi)}")
    start_pos, start_yaw = None, 0.0
    if data.get("start") is not None:
        st = data["start"]
        if not isinstance(st, dict) or "position" not in st or set(st) - {"position", "yaw"}:
            raise SimError(f"start: expected {{position: [x, y, z], yaw: radians}}, got {st!r}")
        start_pos = _vec(st["position"], 3, "start.position")
        start_yaw = _num(st.get("yaw", 0.0), "start.yaw")
    sky = None
    if "sky" not in data:
        sky = Sky(seed=seed * 1000 + 999)
    elif data["sky"] is not None:
        sd = data["sky"]
        if not isinstance(sd, dict) or set(sd) - {"texture", "half_size", "z_min", "z_max", "seed"}:
            raise SimError(f"sky: expected a mapping with texture/half_size/z_min/z_max, or null, got {sd!r}")
        sky = Sky(
            _texture(sd, "sky", "sky"),
            None if sd.get("half_size") is None else _num(sd["half_size"], "sky.half_size", positive=True),
            None if sd.get("z_min") is None else _num(sd["z_min"], "sky.z_min"),
            None if sd.get("z_max") is None else _num(sd["z_max"], "sky.z_max"),
            _int(sd.get("seed", seed * 1000 + 999), "sky.seed"),
        )
    desc = data.get("description", "")
    if not isinstance(desc, str):
        raise SimError(f"description: expected a string, got {desc!r}")
    return WorldSpec(name, objects, omega_lo, omega_hi, start_pos, start_yaw, sky, seed, desc)


def load_spec_file(path) -> WorldSpec:
    """Read a ``.json`` / ``.yaml`` / ``.yml`` spec file and parse it."""
    path = Path(path)
    text = path.read_text(encoding="utf-8")
    try:
        if path.suffix.lower() == ".json":
            import json

            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except Exception as exc:  # json.JSONDecodeError, yaml.YAMLError: both carry a position
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise SimError(f"{path}: not valid {path.suffix.lstrip('.').upper()}: {first}") from None
    return replace(parse_spec(data, source=str(path), base_dir=path.parent), source=str(path))
