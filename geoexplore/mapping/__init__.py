"""Mapping: alignment (Sim(3)), dead reckoning, transform + constraint Ω, occupancy map, frontiers.

Importing this package is cheap: the numba-backed modules load on first attribute access.
See docs/mapping.md.
"""

from geoexplore._lazy import lazy_exports

_EXPORTS = {
    "OccupancyMap": "geoexplore.mapping.occupancy",
    "MapSnapshot": "geoexplore.mapping.occupancy",
    "OccupancyParams": "geoexplore.mapping.occupancy",
    "ScanResult": "geoexplore.mapping.occupancy",
    "FREE": "geoexplore.mapping.occupancy",
    "OCCUPIED": "geoexplore.mapping.occupancy",
    "UNKNOWN_STATE": "geoexplore.mapping.occupancy",
    "write_bt": "geoexplore.mapping.octomap_bt",
    "read_bt_counts": "geoexplore.mapping.octomap_bt",
    "AlignmentConfig": "geoexplore.mapping.alignment",
    "AlignmentStage": "geoexplore.mapping.alignment",
    "AlignmentEstimate": "geoexplore.mapping.alignment",
    "AlignmentFailure": "geoexplore.mapping.alignment",
    "estimate_window": "geoexplore.mapping.alignment",
    "DeadReckoning": "geoexplore.mapping.dead_reckoning",
    "ScaleEstimate": "geoexplore.mapping.dead_reckoning",
    "scale_from_initial_flight": "geoexplore.mapping.dead_reckoning",
    "ConstrainedPoints": "geoexplore.mapping.constraint",
    "transform_and_constrain": "geoexplore.mapping.constraint",
    "transform_pose": "geoexplore.mapping.constraint",
    "Frontier": "geoexplore.mapping.frontiers",
    "FrontierConfig": "geoexplore.mapping.frontiers",
    "FrontierTracker": "geoexplore.mapping.frontiers",
    "FrontierUpdate": "geoexplore.mapping.frontiers",
    "frontier_keys_full": "geoexplore.mapping.frontiers",
    "warmup": "geoexplore.mapping.frontiers",
    "Viewpoint": "geoexplore.mapping.viewpoints",
    "ViewpointConfig": "geoexplore.mapping.viewpoints",
    "viewpoints_for_cluster": "geoexplore.mapping.viewpoints",
    "viewpoints_for_clusters": "geoexplore.mapping.viewpoints",
}

__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
