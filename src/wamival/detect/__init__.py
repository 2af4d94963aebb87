"""The WAMI moving-vehicle detector: registration, background, candidates, the two CNNs.

- :mod:`~wamival.detect.registration`: frame-to-frame homography (ORB + RANSAC, Lucas-Kanade refinement);
- :mod:`~wamival.detect.background`: median of the L previous aligned frames;
- :mod:`~wamival.detect.candidates`: thresholded difference, morphology, connected components;
- :mod:`~wamival.detect.windows`, :mod:`~wamival.detect.cnn`: the CNN input windows, N_dr and N_lp;
- :mod:`~wamival.detect.refine`: blob rules, N_lp placement, heat-map peaks, detections from outputs;
- :mod:`~wamival.detect.pipeline`: :class:`~wamival.detect.pipeline.Detector` (one
  :class:`~wamival.types.FrameRecord` per frame) and the replay of substituted CNN outputs;
- :mod:`~wamival.detect.models`, :mod:`~wamival.detect.training`: the trained pair, its card and training;
- :mod:`~wamival.detect.detections_io`: the detections CSV; :mod:`~wamival.detect.evaluate`: P / R / F1.

Example: one bright 6x4 px blob on a flat background is one candidate, centroid (x, y) and bounding
box (x0, y0, width, height) in pixels:

>>> import numpy as np
>>> from wamival.config import Config
>>> from wamival.detect.candidates import find_candidates
>>> background = np.full((64, 64), 100, np.uint8)
>>> image = background.copy()
>>> image[30:34, 20:26] = 160
>>> blobs = find_candidates(image, background, config=Config().candidates)
>>> len(blobs), blobs.xy.tolist(), blobs.bbox.tolist()
(1, [[22.5, 31.5]], [[20, 30, 6, 4]])
"""
