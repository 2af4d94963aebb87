"""Coverage-guided test generation for PyTorch models (the DeepConcolic role).

- :mod:`wamival.dnntest.model`: :class:`~wamival.dnntest.model.ModelWrapper` (any ``nn.Module`` traced
  with torch.fx: neuron layers, which layers feed which, activations, gradients, the piecewise-linear
  graph with batch norm folded in for the LP engine, train/eval mode restored);
- :mod:`wamival.dnntest.coverage`: one module per criterion family: neuron coverage, MC/DC for DNNs
  (ss, ds, sv, dv), DeepGauge (kmnc, nbc, snac, topk) and misclassification, all with
  ``conditions()`` / ``covered_by`` / ``satisfied`` / ``requirements`` / ``coverage``;
- :mod:`wamival.dnntest.engines`: gradient (L_inf, L_2), concolic LP (L_inf) and L_0 engines behind
  ``Engine.search(wrapper, criterion, condition, seed_input, *, norm, epsilon) -> EngineResult``
  (checks the arguments once, then calls the engine's ``_search``);
- :mod:`wamival.dnntest.oracle`: classifier and heat-map oracles;
- :mod:`wamival.dnntest.driver`: ``generate_tests`` (the loop; returns a ``TestSuite``),
  ``write_results`` (the result files) and ``run_dnntest`` (both); ``wamival dnntest`` is in
  :mod:`wamival.dnntest.commands`.

Example: one hidden neuron that the seeds never switch on, covered by the LP engine with the smallest
L_inf change (0.45 + t > 0.9):

>>> import numpy as np, torch
>>> from wamival.dnntest.coverage import make_criterion
>>> from wamival.dnntest.driver import generate_tests
>>> from wamival.dnntest.engines import make_engine
>>> from wamival.dnntest.model import ModelWrapper
>>> net = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.ReLU(), torch.nn.Linear(2, 1))
>>> with torch.no_grad():
...     _ = net[0].weight.copy_(torch.tensor([[1.0, 1.0], [1.0, 0.0]]))
...     _ = net[0].bias.copy_(torch.tensor([0.0, -0.9]))
>>> wrapper = ModelWrapper(net.eval(), input_shape=(2,))
>>> seeds = np.array([[0.2, 0.3], [0.45, 0.1]], np.float32)
>>> suite = generate_tests(wrapper, seeds, criterion=make_criterion("nc", wrapper),
...                        engine=make_engine("lp"), norm="linf", epsilon=0.5, budget=4, progress=False)
>>> suite.coverage["overall"]
{'covered': 2, 'total': 2, 'ratio': 1.0}
>>> [str(c) for c in suite.condition], round(float(suite.distance[0]), 3)
(['nc:0:1'], 0.45)
"""
