"""geoexplore.slam: monocular ORB SLAM on a GTSAM keyframe graph.

Modules (import them directly; this package imports nothing heavy):

- :mod:`~geoexplore.slam.config` frozen configuration (ORB-SLAM's parameters)
- :mod:`~geoexplore.slam.orb` ORB extractor (ORB-SLAM's pyramid, cells, even spread)
- :mod:`~geoexplore.slam.matching` descriptor and projection searches
- :mod:`~geoexplore.slam.initializer` two-view H/F initialisation
- :mod:`~geoexplore.slam.map` keyframes, map points, covisibility graph
- :mod:`~geoexplore.slam.tracking` motion model, reference keyframe, local map, relocalisation
- :mod:`~geoexplore.slam.local_mapping` triangulation, fusion, culling, local BA
- :mod:`~geoexplore.slam.backend` GTSAM pose-only optimisation and bundle adjustment
- :mod:`~geoexplore.slam.system` ``Slam(camera, config).track(image, timestamp)`` and ``run_sequence``
- :mod:`~geoexplore.slam.synthetic` synthetic scenes for tests
"""
