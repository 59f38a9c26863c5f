"""Box worlds scanned into a real occupancy map by exact ray casting, for tests, benchmarks and examples.

A world is a list of axis-aligned boxes ``((xlo, ylo, zlo), (xhi, yhi, zhi))``; a scan casts rays
in all directions (a Fibonacci sphere) from an origin and keeps the first hit of each (slab
test), like an ideal omnidirectional depth sensor. numpy only, apart from the map itself.
"""

import numpy as np

from geoexplore.geometry.cuboid import Cuboid

ROOM = Cuboid((0.0, 0.0, 0.0), (8.0, 8.0, 4.0))


def room_boxes(wall=True):
    """Axis-aligned boxes (lo, hi): the shell of the 8 x 8 x 4 m room, plus a wall at x = 4 for y < 6."""
    t = 0.3
    boxes = [
        ((-t, -t, -t), (8 + t, 8 + t, 0.05)),  # floor; hit surfaces fall inside Ω's first voxel layer
        ((-t, -t, 3.95), (8 + t, 8 + t, 4 + t)),  # ceiling
        ((-t, -t, -t), (0.05, 8 + t, 4 + t)),
        ((7.95, -t, -t), (8 + t, 8 + t, 4 + t)),
        ((-t, -t, -t), (8 + t, 0.05, 4 + t)),
        ((-t, 7.95, -t), (8 + t, 8 + t, 4 + t)),
    ]
    if wall:
        boxes.append(((3.85, -t, -t), (4.15, 6.0, 4 + t)))
    return boxes


def fibonacci_dirs(n):
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5**0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)


def cast(origin, dirs, boxes, max_range=20.0):
    """First hits of rays origin + t d on the boxes (slab test), (n, 3); rays that miss are dropped."""
    o = np.asarray(origin, float)
    best = np.full(len(dirs), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        for lo, hi in boxes:
            t1 = (np.asarray(lo) - o) * inv
            t2 = (np.asarray(hi) - o) * inv
            tmin = np.nanmax(np.minimum(t1, t2), axis=1)
            tmax = np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (tmax >= np.maximum(tmin, 0)) & (tmin > 0)
            best = np.where(hit & (tmin < best), tmin, best)
    ok = np.isfinite(best) & (best < max_range)
    return o + best[ok, None] * dirs[ok]


def scanned_map(boxes, origins, n_rays=6000, resolution=0.1, omega=ROOM):
    """A real OccupancyMap after one exact scan of ``boxes`` from each origin."""
    from geoexplore.mapping.occupancy import OccupancyMap  # planning may use mapping (the layer below)

    m = OccupancyMap(resolution=resolution, bounds=omega)
    dirs = fibonacci_dirs(n_rays)
    for o in origins:
        m.insert_scan(cast(o, dirs, boxes), np.asarray(o, float), max_range=20.0)
    return m
