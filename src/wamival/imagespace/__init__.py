"""The image-space threat model: the attacker writes frame pixels, the plain detector judges.

- :mod:`~wamival.imagespace.threat`: budgets in grey levels and regions (``ImageThreat``);
- :mod:`~wamival.imagespace.warpmap`: windows as linear functions of frame pixels through the warps;
- :mod:`~wamival.imagespace.goals`: what each round asks of the windows (``miss``, or any window-model
  strategy carried into image space);
- :mod:`~wamival.imagespace.attack`: image-space Test(s, k) through the whole detector;
- :mod:`~wamival.imagespace.search`: ``wamival search --threat image``, schedules attacked in image
  space;
- :mod:`~wamival.imagespace.realise`: each attack written as a scene directory, reproduced by
  ``wamival detect`` + ``wamival track``.

>>> from wamival.imagespace import ImageThreat
>>> ImageThreat(region="patch", patch_px=48).patch_px
48
"""

from wamival.imagespace.threat import IMAGE_REGIONS, THREATS, ImageThreat, check_image_budget

__all__ = ["IMAGE_REGIONS", "THREATS", "ImageThreat", "check_image_budget"]
