"""Sources of WAMI imagery with ground truth: the built-in synthetic scene and the WPAFB 2009 reader.

- :mod:`~wamival.scene.synthetic`: :func:`~wamival.scene.synthetic.make_scene` (presets in
  :mod:`~wamival.scene.params`; world, traffic and camera in :mod:`~wamival.scene.world`,
  :mod:`~wamival.scene.traffic`, :mod:`~wamival.scene.camera`);
- :mod:`~wamival.scene.wpafb`: the WPAFB 2009 layout on disk;
- :mod:`~wamival.scene.directory`: a scene written to and opened from a directory (frames, ground truth
  CSV, homographies CSV), :mod:`~wamival.scene.groundtruth` and :mod:`~wamival.scene.homographies`
  being those two files' formats.

Example: a small synthetic scene; each frame has its grey levels, its ground truth (vehicle centres
(x, y) in pixels) and the true homography from the previous frame:

>>> import dataclasses
>>> from wamival.scene.params import preset
>>> from wamival.scene.synthetic import make_scene
>>> params = dataclasses.replace(preset("small"), height=256, width=256)
>>> scene = make_scene(params=params, seed=1, frames=3)
>>> frame = scene.frame(2)
>>> len(scene), frame.image.shape, frame.image.dtype.name, frame.cur_from_prev.shape
(3, (256, 256), 'uint8', (3, 3))
>>> frame.truth.xy.shape[1], bool((frame.truth.xy >= 0).all() and (frame.truth.xy < 256).all())
(2, True)
"""
