"""The trackers: the paper's single-target Kalman tracker and a multi-target tracker.

- :mod:`~wamival.track.kalman`: pure predict / update / camera-motion carry (and batched forms);
- :mod:`~wamival.track.association`: gated nearest-neighbour association;
- :mod:`~wamival.track.tracker`: the single-target tracker (:func:`~wamival.track.tracker.run_tracker`,
  resumable for replays);
- :mod:`~wamival.track.multi`: the multi-target tracker (global assignment, M-of-N confirmation, deletion);
- :mod:`~wamival.track.track_io`, :mod:`~wamival.track.multi_io`: track and tracks CSV files;
- :mod:`~wamival.track.evaluate`, :mod:`~wamival.track.mot`: track quality and multi-object metrics.

Example: a vehicle detected 2 px further right on every frame; the track follows it and its velocity
converges to 2 px per frame (state ``[x, y, vx, vy]``):

>>> import numpy as np
>>> from wamival.track.tracker import run_tracker
>>> from wamival.types import Detection, FrameDetections
>>> frames = [FrameDetections(f, (Detection(10.0 + 2 * f, 20.0, 0.9, "direct", 0),)) for f in range(1, 7)]
>>> track = run_tracker(frames, start_xy=np.array([12.0, 20.0]), start_frame=1)
>>> len(track), sum(s.coasted for s in track.steps)
(6, 0)
>>> track.steps[-1].mean.round(1).tolist()
[22.0, 20.0, 2.0, 0.0]
"""
