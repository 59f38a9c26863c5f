"""Coverage against ground truth, for the report only (nothing in the loop reads it).

* ``coverage``: the fraction of Ω's ground-truth free voxels that the map knows as free
  (voxels with OctoMap keys, as the map's; a seeded sample when Ω holds many voxels).
* ``surface_coverage``: the fraction of ground-truth surface points inside Ω that lie within
  two voxels of an occupied map voxel (distance to the voxel's box).
"""

import numpy as np

from geoexplore.mapping.occupancy import FREE

#: Grids up to this many voxels are counted in full; larger ones by a seeded sample.
FULL_COUNT_LIMIT = 4_000_000


class CoverageEvaluator:
    """Ground-truth free voxels and surface points of a world, and the two coverage measures.

    Parameters
    ----------
    world : World
    occupancy_map : OccupancyMap
        Only its domain and key helpers are used here; the map passed to the
        measures may be any view with the same geometry.
    max_samples : int
        Free voxels counted at most.
    surface_samples : int
        Surface points sampled from the world mesh.
    seed : int
    """

    def __init__(self, world, occupancy_map, max_samples: int = 200_000, surface_samples: int = 20_000,
                 seed: int = 0):
        res = occupancy_map.resolution
        grid = world.ground_truth_occupancy(res)
        rng = np.random.default_rng([int(seed), 9001])
        occ = grid.occupied.reshape(-1)
        if occ.size <= FULL_COUNT_LIMIT:
            flat = np.flatnonzero(~occ)
        else:
            draw = np.unique(rng.integers(0, occ.size, int(2.5 * max_samples)))
            flat = draw[~occ[draw]]
        if flat.size > max_samples:
            flat = np.sort(rng.choice(flat, max_samples, replace=False))
        idx = np.stack(np.unravel_index(flat, grid.shape), axis=1).astype(np.int64)
        keys = idx + grid.key_origin
        self.free_keys = np.ascontiguousarray(keys[occupancy_map.in_domain(keys)])
        self.n_gt_free_total = int(occ.size - np.count_nonzero(occ))
        self.sampled = bool(occ.size > FULL_COUNT_LIMIT or flat.size >= max_samples)
        cloud = world.ground_truth_cloud(int(surface_samples), seed=rng)
        self.surface_points = np.ascontiguousarray(cloud[world.omega.contains(cloud)])
        self.resolution = res

    def coverage(self, view) -> float:
        """Fraction of the ground-truth free voxels that ``view`` knows as free."""
        if self.free_keys.shape[0] == 0:
            return 0.0
        return float(np.count_nonzero(view.state_at_keys(self.free_keys) == FREE) / self.free_keys.shape[0])

    def surface_coverage(self, view) -> float:
        """Fraction of ground-truth surface points within 2 voxels of an occupied voxel of ``view``."""
        if self.surface_points.shape[0] == 0 or view.count_occupied() == 0:
            return 0.0
        r = 2.0 * self.resolution
        d = view.distance_to_obstacle(self.surface_points, unknown_is_obstacle=False, max_distance=r + 1e-6)
        return float(np.count_nonzero(d <= r + 1e-9) / self.surface_points.shape[0])
