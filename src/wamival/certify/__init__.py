"""Certified verdicts: sound bounds on the CNNs over the whole perturbation ball, lifted to runs.

:mod:`wamival.certify.bounds` bounds any piecewise-linear network's outputs over an input box
(interval bound propagation and CROWN-style linear relaxations; auto_LiRPA, the field's library, does
not install against torch 2.13, see BENCHMARKS.md). :mod:`wamival.certify.window` proves the three
window properties over every uint8 window the attacker can write (N_dr keeps "vehicle", a rejected
candidate stays rejected, an N_lp peak stays above delta_lp in its 3x3 neighbourhood) and a window's
certified radius. :mod:`wamival.certify.lift` enumerates every tracker path the attacker can cause on
the attacked frames, and :mod:`wamival.certify.run` turns that into a run's verdict per threshold:
``violated`` (an attack found), ``certified`` or ``unknown`` (``certify = true`` in a campaign).

>>> import numpy as np, torch
>>> from wamival.certify.bounds import BoundedNetwork, input_box
>>> from wamival.dnntest.model import ModelWrapper
>>> _ = torch.manual_seed(0)
>>> net = torch.nn.Sequential(torch.nn.Conv2d(1, 2, 3), torch.nn.ReLU(), torch.nn.Flatten(),
...                           torch.nn.Linear(8, 2)).eval()
>>> bounded = BoundedNetwork(ModelWrapper(net, input_shape=(1, 4, 4)))
>>> window = np.full((1, 4, 4), 100, np.uint8)
>>> low, high = bounded.bounds(*input_box(window, 2))
>>> y = net(torch.from_numpy(window[None] / 255.0).float()).detach().numpy()[0]
>>> bool(np.all(low <= y + 1e-6) and np.all(y <= high + 1e-6))
True
"""
