"""Reliability validation, the science: adversary, strategies, Test(s, k), distances, replay, analysis.

- :mod:`~wamival.validate.adversary`: strategies (which windows of a frame, towards which goal) and the
  :class:`~wamival.validate.adversary.Adversary` (the perturbation within the attack budget);
- :mod:`~wamival.validate.test`: Test(s, k), which wraps any strategy over frames s .. s+k-1;
- :mod:`~wamival.validate.replay`: the clean run's cache and the attacked replay (CNNs of the perturbed
  windows and the tracker only);
- :mod:`~wamival.validate.distance`: location and track distances; :mod:`~wamival.validate.records`:
  the record of one run; :mod:`~wamival.validate.analysis`: Q1 and Q2 from many runs.

Running many Test(s, k) as a campaign (its file, store, runner and executors) is :mod:`wamival.campaign`.

Example: the distances between an original and an attacked track, per step and over the track (steps
farther apart than ``same_location_px`` are counted):

>>> import numpy as np
>>> from wamival.validate.distance import track_distances
>>> original = np.array([[0.0, 0.0], [2.0, 0.0], [4.0, 0.0]])
>>> attacked = np.array([[0.0, 0.0], [2.0, 12.0], [4.0, 5.0]])
>>> d = track_distances(original, attacked, same_location_px=10.0)
>>> d.max, d.mean, d.count, d.per_step
(12.0, 5.666666666666667, 1, (0.0, 12.0, 5.0))
"""
