"""Evaluators (NumPy only, no torch).

- :mod:`mononerd.eval.kitti`: the official KITTI 3D object protocol
  (``evaluate``, ``evaluate_dirs``, the ``mononerd eval-kitti`` command).
(val-sized synthetic labels for timing it: :mod:`mononerd.benchmarks.kitti_annos`)
- :mod:`mononerd.eval.waymo`: the official Waymo Open Dataset 3D detection metrics
  (AP / APH at LEVEL_1 / LEVEL_2, overall and per range; ``evaluate``,
  ``validate_frame``, ``make_frame``, the ``mononerd eval-waymo`` command).
"""
