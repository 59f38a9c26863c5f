"""The built-in worlds, written as world specs (the same format users write, see docs/world_spec.md).

* ``testworld``: the thesis' ardrone_testworld analogue: houses (gable and flat roofs), a barrier and
  trees on a 100 x 100 m ground plane, Ω = [−30, 30] × [−30, 30] × [0, 15].
* ``room``: an EuRoC Vicon-room analogue: a closed 8 x 8 x 4 m room with a
  ladder of separate rungs, a mattress, boxes and a pillar; Ω is the interior.
* ``maze``: 3 m wide corridors with turns between 3 m high walls, open to the sky.
"""

import math

import numpy as np


def _box(center, size, texture, yaw=0.0):
    return {"type": "box", "center": list(center), "size": list(size), "yaw": yaw, "texture": texture}


def _house(x, y, sx, sy, h, wall, yaw=0.0, gable=True):
    """A house: a body plus a gable roof (ridge along the longer side) or a flat slab, overhanging 0.4 m."""
    body = _box((x, y, h / 2), (sx, sy, h), wall, yaw)
    if not gable:
        return [body, _box((x, y, h + 0.2), (sx + 0.8, sy + 0.8, 0.4), "tiles", yaw)]
    length, width, ridge_yaw = (sx, sy, yaw) if sx >= sy else (sy, sx, yaw + math.pi / 2)
    roof = {"type": "roof", "center": [x, y, h], "size": [length + 0.8, width + 0.8, 0.45 * width],
            "yaw": ridge_yaw, "texture": "tiles"}
    return [body, roof]


def _tree(x, y, trunk_h=2.6, crown_h=4.5, crown_r=1.8):
    return [
        {"type": "cylinder", "base": [x, y, 0.0], "height": trunk_h + 0.3, "radius": 0.22, "texture": "bark",
         "segments": 12},
        {"type": "cylinder", "base": [x, y, trunk_h], "height": crown_h, "radius": crown_r, "radius_top": 0.15,
         "texture": "foliage", "segments": 16},
    ]


def testworld() -> dict:
    objects = [{"type": "plane", "z": 0.0, "lo": [-50, -50], "hi": [50, 50], "thickness": 0.5, "texture": "grass"}]
    # a road across the village, a 2 cm slab so it never z-fights with the grass
    objects.append(_box((0.0, -4.0, 0.01), (100.0, 5.0, 0.02), "asphalt"))
    objects += _house(6.0, 10.0, 10.0, 7.0, 6.0, "brick")
    objects += _house(-9.0, 13.0, 8.0, 8.0, 4.5, "plaster", yaw=0.25)
    objects += _house(19.0, 14.0, 6.0, 6.0, 9.0, "concrete", gable=False)
    objects += _house(8.0, -15.0, 9.0, 6.0, 5.0, "wood", yaw=-0.35)
    objects += _house(-12.0, -17.0, 7.0, 10.0, 6.5, "brick", yaw=0.1)
    objects += _house(22.0, -12.0, 6.0, 8.0, 4.0, "plaster", gable=False)
    # the barrier: a low wall of segments along the road
    for i in range(6):
        objects.append(_box((-6.0 + 3.2 * i, -0.8, 0.55), (3.0, 0.35, 1.1), "metal"))
    for x, y in [(-20.0, 8.0), (-17.0, -6.0), (0.0, 22.0), (13.0, 2.5), (26.0, 3.0), (-3.0, -25.0),
                 (16.0, -25.0), (-25.0, 20.0), (28.0, 24.0)]:
        objects += _tree(x, y)
    return {
        "name": "testworld",
        "description": "ardrone_testworld analogue: houses, a barrier and trees on a 100 x 100 m ground",
        "seed": 0,
        "omega": {"lo": [-30, -30, 0], "hi": [30, 30, 15]},
        "start": {"position": [-22.0, -2.0, 1.0], "yaw": 0.0},
        "sky": {"texture": "sky", "half_size": 150.0, "z_min": -30.0, "z_max": 120.0},
        "objects": objects,
    }


def room() -> dict:
    half, h, t = 4.0, 4.0, 0.2
    objects = [
        _box((0, 0, -t / 2), (2 * half + 2 * t, 2 * half + 2 * t, t), "tiles"),  # floor
        _box((0, 0, h + t / 2), (2 * half + 2 * t, 2 * half + 2 * t, t), "plaster"),  # ceiling
        _box((half + t / 2, 0, h / 2), (t, 2 * half + 2 * t, h), "poster"),
        _box((-half - t / 2, 0, h / 2), (t, 2 * half + 2 * t, h), "poster"),
        _box((0, half + t / 2, h / 2), (2 * half, t, h), "brick"),
        _box((0, -half - t / 2, h / 2), (2 * half, t, h), "concrete"),
    ]
    # the ladder: two rails and nine separate rungs 0.3 m apart, 0.6 m off the +x wall
    lx, lw, lh = 3.2, 0.55, 2.9
    for side in (-1, 1):
        objects.append(_box((lx, side * lw / 2, lh / 2), (0.06, 0.06, lh), "metal"))
    for k in range(9):
        objects.append(_box((lx, 0.0, 0.3 + 0.3 * k), (0.04, lw - 0.06, 0.04), "metal"))
    objects.append(_box((-2.2, 2.3, 0.15), (2.0, 1.4, 0.3), "fabric"))  # mattress
    objects.append(_box((2.6, -2.7, 0.3), (0.6, 0.6, 0.6), "wood"))
    objects.append(_box((2.6, -2.7, 0.85), (0.5, 0.5, 0.5), "poster", yaw=0.3))
    objects.append(_box((-2.8, -2.4, 0.4), (0.8, 0.6, 0.8), "wood", yaw=0.4))
    objects.append(_box((0.9, 3.3, 0.5), (1.2, 0.8, 1.0), "metal", yaw=-0.2))
    objects.append({"type": "cylinder", "base": [-1.5, -1.2, 0.0], "height": h, "radius": 0.2,
                    "texture": "concrete", "segments": 20})
    return {
        "name": "room",
        "description": "EuRoC Vicon-room analogue: closed 8 x 8 x 4 m room with ladder, mattress, boxes, pillar",
        "seed": 0,
        "omega": {"lo": [-half, -half, 0], "hi": [half, half, h]},
        "start": {"position": [-0.5, 0.0, 1.0], "yaw": 0.0},
        "sky": None,
        "objects": objects,
    }


def _maze_walls(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A perfect maze on an n x n grid by the recursive backtracker (seeded, deterministic).

    Returns (east, north): bool (n, n) arrays, True where the wall on that side of cell (i, j) stands.
    """
    rng = np.random.default_rng(seed)
    east = np.ones((n, n), bool)
    north = np.ones((n, n), bool)
    seen = np.zeros((n, n), bool)
    stack = [(0, 0)]
    seen[0, 0] = True
    while stack:
        i, j = stack[-1]
        nbrs = [(i + di, j + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))
                if 0 <= i + di < n and 0 <= j + dj < n and not seen[i + di, j + dj]]
        if not nbrs:
            stack.pop()
            continue
        a, b = nbrs[rng.integers(len(nbrs))]
        if a != i:
            east[min(a, i), j] = False
        else:
            north[i, min(b, j)] = False
        seen[a, b] = True
        stack.append((a, b))
    return east, north


def maze() -> dict:
    n, cell, h, t = 5, 3.0, 3.0, 0.2
    half = n * cell / 2
    east, north = _maze_walls(n, seed=7)
    textures = ["brick", "concrete", "plaster", "wood"]
    objects = [{"type": "plane", "z": 0.0, "lo": [-half - 10, -half - 10], "hi": [half + 10, half + 10],
                "texture": "gravel"}]
    k = 0

    def wall(cx, cy, sx, sy):
        nonlocal k
        objects.append(_box((cx, cy, h / 2), (sx, sy, h), textures[k % len(textures)]))
        k += 1

    # outer walls, outside Ω, so Ω is exactly the corridors' floor plan
    wall(0.0, half + t / 2, 2 * half + 2 * t, t)
    wall(0.0, -half - t / 2, 2 * half + 2 * t, t)
    wall(half + t / 2, 0.0, t, 2 * half)
    wall(-half - t / 2, 0.0, t, 2 * half)
    for i in range(n):
        for j in range(n):
            x0, y0 = -half + i * cell, -half + j * cell
            if i < n - 1 and east[i, j]:
                wall(x0 + cell, y0 + cell / 2, t, cell + t)
            if j < n - 1 and north[i, j]:
                wall(x0 + cell / 2, y0 + cell, cell + t, t)
    # face the open side of the start cell
    yaw = 0.0 if not east[0, 0] else math.pi / 2
    return {
        "name": "maze",
        "description": "maze of 3 m corridors with turns between 3 m walls, open to the sky",
        "seed": 0,
        "omega": {"lo": [-half, -half, 0], "hi": [half, half, h]},
        "start": {"position": [-half + cell / 2, -half + cell / 2, 1.0], "yaw": yaw},
        "sky": {"texture": "sky", "half_size": 80.0, "z_min": -20.0, "z_max": 60.0},
        "objects": objects,
    }


#: name -> function returning the spec mapping
BUILTIN = {"testworld": testworld, "room": room, "maze": maze}
