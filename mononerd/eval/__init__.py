"""Evaluators (NumPy only, no torch).

- :mod:`mononerd.eval.kitti`: the official KITTI 3D object protocol
  (``evaluate``, ``evaluate_dirs``, the ``mononerd eval-kitti`` command).
(val-sized synthetic labels for timing it: :mod:`mononerd.benchmarks.kitti_annos`)
"""
