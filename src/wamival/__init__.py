"""wamival: a learning-enabled WAMI vehicle tracker and a reliability-validation framework for it.

The tracker (the system under test) is :mod:`wamival.scene` -> :mod:`wamival.detect` ->
:mod:`wamival.track`; the validation is :mod:`wamival.dnntest` (coverage-guided test generation),
:mod:`wamival.validate` (the adversary, Test(s, k), distances, replay), :mod:`wamival.campaign` (many
Test(s, k) at scale) and :mod:`wamival.report`. The records between stages are in :mod:`wamival.types`,
every setting in the one configuration tree of :mod:`wamival.config`, and ``wamival`` (``python -m
wamival``) is the command line.

Importing the package does nothing but define names: no I/O, no downloads, no global state.

Example: the configuration holds the paper's values; dotted overrides are checked where they enter:

>>> from wamival.config import Config
>>> config = Config().with_overrides(["track.sigma_q=4"])
>>> config.track.sigma_q, config.background.n_frames, config.cnn.n_previous
(4.0, 5, 3)
>>> Config().with_overrides(["track.sigma_q=-1"])
Traceback (most recent call last):
...
ValueError: config: track.sigma_q must be > 0...
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
