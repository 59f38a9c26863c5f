"""Evaluation of SLAM output against ground truth (the thesis' first research question).

Modules (import what you need; this package imports nothing, to stay cheap):

* :mod:`~geoexplore.eval.alignment` -- time matching and the alignment modes (sim3, se3, scale, none)
* :mod:`~geoexplore.eval.ape` -- absolute pose error (translation), equal to evo's APE
* :mod:`~geoexplore.eval.rpe` -- relative pose error over a frame or distance delta
* :mod:`~geoexplore.eval.keyframe_error` -- per-keyframe error and error over time (thesis Fig. 10)
* :mod:`~geoexplore.eval.cloud` -- point-cloud accuracy after the trajectory's Sim(3)
* :mod:`~geoexplore.eval.speed` -- total time and FPS excluding initialisation from ``timing.csv``
* :mod:`~geoexplore.eval.tables` -- methods x runs tables (thesis Tables 2 and 3), Markdown and CSV
* :mod:`~geoexplore.eval.plots` -- PNG figures named after thesis Figs. 9-13
* :mod:`~geoexplore.eval.evaluate` -- ``evaluate(...)`` / ``evaluate_files(...)`` behind ``geoexplore evaluate``
* :mod:`~geoexplore.eval.report` -- the report: printed table, JSON, files written atomically
"""
