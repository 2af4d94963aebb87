"""Seconds per test of the DNN test generator on general graphs against the chain-only path on N_dr.

The chain-only path is N_dr (an ``nn.Sequential`` chain, the package's trained weights). The general
path runs on two residual networks, both trained here (``--train-steps``, 300 by default) on the tests'
synthetic blob task:

- ``residual N_dr``: N_dr's own layers (conv 32, conv 32, max-pool 2, conv 64, linear 128, linear 2,
  batch norm after each but the last) with two skip connections: the second convolution adds the
  first's activation, the third a 1x1 projection of the pooled maps (:class:`ResidualNdr`). Same neuron
  layers, receptive fields and LP sizes as N_dr, so the ratio is the graph path's own cost;
- ``residual CNN`` (``tests/unit/dnntest/graph_nets.py::ResidualCNN``): two BasicBlocks (one with a
  projection), adaptive average pool; fewer parameters than N_dr but twice its multiply-adds, three
  full-resolution neuron layers where N_dr has two, and larger receptive fields.

``--chain-control`` adds N_dr's architecture trained on the same blob task (weights like the residual
nets', network like N_dr). Every network gets the same seed inputs (windows of that task), the same
engine settings and the same iteration budget; the LP engine runs under ``--max-solves`` LP solves per
search with a generous clock limit, so that every repeat makes the same tests and the seconds compare.
For nc (per neuron) and ss (per feature map) with each engine of ``--engines`` it runs
``generate_tests`` ``--repeats`` times after a warm-up, the networks taking turns within each repeat,
and prints the median seconds per test (and per iteration) with the min-max spread and the ratio to
N_dr (the aim: at most 1.5). With ``--resnet18`` it also runs nc and ss with the gradient engine on a
torchvision-style ResNet-18 (seeded weights, 3 x 32 x 32 inputs, one run each).

It also times the wrapper alone: ``ModelWrapper.activations`` (the traced graph returning every layer)
against the same values read with forward hooks on N_dr's modules (what the chain-only wrapper did).

    .venv/bin/python bench/dnntest_graph.py [--iterations 8] [--inputs 20] [--repeats 5] [--resnet18]
        [--engines lp,lp/highs-ipm] [--criteria nc,ss] [--max-solves 12] [--chain-control]
        [--weights DIR]   # DIR keeps the trained nets between runs
    .venv/bin/python bench/dnntest_graph.py --profile 6      # where an LP search spends its time
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from wamival.dnntest.coverage import make_criterion
from wamival.dnntest.driver import generate_tests
from wamival.dnntest.engines import GradientEngine, LPEngine
from wamival.dnntest.engines.base import torch_threads
from wamival.dnntest.model import ModelWrapper

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import Timing, ratio  # noqa: E402  (the benches' median-of-repeats timing)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "unit" / "dnntest"))
from _toy_task import blob_task, train_classifier  # noqa: E402  (the tests' synthetic task)
from graph_nets import ResidualCNN, resnet18  # noqa: E402  (the tests' non-chain networks)


class ResidualNdr(torch.nn.Module):
    """N_dr's layers with two skip connections (see the module docstring); (B, 4, 21, 21) -> (B, 2)."""

    def __init__(self, n_previous: int = 3) -> None:
        super().__init__()
        nn = torch.nn
        self.conv1 = nn.Sequential(nn.Conv2d(n_previous + 1, 32, 3, padding=1), nn.BatchNorm2d(32), nn.ReLU())
        self.conv2 = nn.Sequential(nn.Conv2d(32, 32, 3, padding=1), nn.BatchNorm2d(32))
        self.pool = nn.MaxPool2d(2)
        self.conv3 = nn.Sequential(nn.Conv2d(32, 64, 3, padding=1), nn.BatchNorm2d(64))
        self.project = nn.Sequential(nn.Conv2d(32, 64, 1, bias=False), nn.BatchNorm2d(64))
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(64 * 10 * 10, 128), nn.BatchNorm1d(128), nn.ReLU(),
                                  nn.Linear(128, 2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv1(x)
        h = self.pool(torch.relu(self.conv2(h) + h))
        return self.head(torch.relu(self.conv3(h) + self.project(h)))


def _engine(name: str, args: argparse.Namespace):
    """``gradient``, ``lp`` (the LP engine's defaults) or ``lp/METHOD`` (its sequential-LP phase on
    ``slp_method=METHOD``, e.g. ``lp/highs-ipm``, the 2n-row LP of session 3)."""
    if name == "gradient":
        return GradientEngine(steps=50, seed=args.seed)
    method = name.partition("/")[2]
    extra = {"slp_method": method} if method else {}
    return LPEngine(time_limit=args.time_limit, max_solves=args.max_solves, **extra)


def _trained(name: str, make, args: argparse.Namespace) -> torch.nn.Module:
    """A network trained on the blob task (or loaded from ``--weights`` where an earlier run kept it)."""
    from safetensors.torch import load_file, save_file

    torch.manual_seed(args.seed)
    net = make()
    path = Path(args.weights) / f"{name}_{args.train_steps}.safetensors" if args.weights else None
    if path is not None and path.is_file():
        net.load_state_dict(load_file(path))
        return net.eval()
    x, y = blob_task(800, seed=1)
    t0 = time.perf_counter()
    with torch_threads(1):  # on the shared machine a second thread slowed this down many times
        net = train_classifier(net, x, y, steps=args.train_steps, seed=1)
    print(f"{name} trained on the blob task in {time.perf_counter() - t0:.0f} s")
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(path))
    return net


def _run(wrapper: ModelWrapper, inputs: np.ndarray, crit: str, gran: str, engine: str,
         args: argparse.Namespace) -> tuple[float, float, int]:
    """(seconds per test, seconds per iteration, tests) of one run."""
    criterion = make_criterion(crit, wrapper, granularity=gran, seed=args.seed)
    suite = generate_tests(wrapper, inputs, criterion=criterion, engine=_engine(engine, args),
                           norm="linf", epsilon=args.epsilon, budget=args.iterations, seed=args.seed,
                           progress=False)
    n = len(suite.inputs)
    return (suite.seconds / n if n else float("inf")), suite.seconds / max(suite.iterations, 1), n


def _hooks_forward(net: torch.nn.Module, x: torch.Tensor,
                   modules: list[torch.nn.Module]) -> list[torch.Tensor]:
    seen: list[torch.Tensor] = []
    handles = [m.register_forward_hook(lambda _m, _i, out: seen.append(out)) for m in modules]
    try:
        with torch.no_grad():
            net(x)
    finally:
        for h in handles:
            h.remove()
    return seen


def _profile(n: int, seed: int) -> None:
    """Where an LP search spends its time: n uncovered nc conditions (drawn with ``seed``) from one seed
    window, on N_dr and on the residual CNN with seeded weights."""
    import cProfile
    import pstats

    from graph_nets import residual_cnn

    from wamival.detect.models import load_default_models

    x, _ = blob_task(4, seed=100)
    for name, net in (("N_dr", load_default_models().dr), ("residual CNN", residual_cnn())):
        wrapper = ModelWrapper(net, input_shape=(4, 21, 21))
        nc = make_criterion("nc", wrapper)
        done = nc.covered_by(wrapper.activations(torch.from_numpy(x[:1])))
        todo = [c for c in nc.conditions() if c.id not in done]
        picks = np.random.default_rng(seed).choice(len(todo), n, replace=False)
        engine = LPEngine(time_limit=1.0)
        prof = cProfile.Profile()
        prof.enable()
        found = sum(engine.search(wrapper, nc, todo[i], x[0], norm="linf", epsilon=0.1).candidate is not None
                    for i in picks)
        prof.disable()
        stats = pstats.Stats(prof).stats
        total = sum(v[2] for v in stats.values())
        backward = "<built-in method torch._ops.aten.convolution_backward>"
        conv_t = [v for k, v in stats.items() if k[2] == backward]
        calls, secs = (conv_t[0][1], conv_t[0][2]) if conv_t else (0, 0.0)
        print(f"{name}: {n} searches, {found} found, {total:.2f} s in all; LP solves "
              f"{sum(engine.solve_times):.2f} s ({len(engine.solve_times)} solves, largest LP "
              f"{max(engine.lp_rows, default=0)} rows); transposed convolutions {secs:.2f} s ({calls} calls)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--iterations", type=int, default=8)
    ap.add_argument("--inputs", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--epsilon", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--engines", default="gradient,lp",
                    help="comma-separated: gradient, lp, lp/SLP_METHOD (e.g. lp/highs-ipm: the LP engine's "
                         "sequential-LP phase on the LP with 2n distance rows)")
    ap.add_argument("--criteria", default="nc,ss", help="comma-separated: nc (per neuron), ss (per map)")
    ap.add_argument("--max-solves", type=int, default=12, help="LP solves per search (LP engine)")
    ap.add_argument("--time-limit", type=float, default=30.0, help="LP engine seconds per search")
    ap.add_argument("--train-steps", type=int, default=300)
    ap.add_argument("--weights", metavar="DIR", help="keep (and reuse) the trained networks here")
    ap.add_argument("--chain-control", action="store_true",
                    help="also N_dr's architecture trained on the blob task")
    ap.add_argument("--resnet18", action="store_true", help="also run the gradient engine on ResNet-18")
    ap.add_argument("--profile", type=int, default=0, metavar="N",
                    help="only profile N LP nc searches on each network (seeded weights) and stop")
    args = ap.parse_args()
    if args.profile:
        _profile(args.profile, args.seed)
        return
    from wamival.detect.cnn import DetectionRefinementNet
    from wamival.detect.models import load_default_models

    ndr = load_default_models().dr.eval()
    nets = {"N_dr (chain)": ModelWrapper(ndr, input_shape=(4, 21, 21))}
    if args.chain_control:
        nets["N_dr, blob-trained (chain)"] = ModelWrapper(
            _trained("ndr_chain", DetectionRefinementNet, args), input_shape=(4, 21, 21))
    nets["residual N_dr (graph)"] = ModelWrapper(_trained("residual_ndr", ResidualNdr, args),
                                                 input_shape=(4, 21, 21))
    nets["residual CNN (graph)"] = ModelWrapper(_trained("residual_cnn", ResidualCNN, args),
                                                input_shape=(4, 21, 21))
    print(f"torch threads {torch.get_num_threads()}; {args.inputs} seeds, {args.iterations} iterations, "
          f"LP engine {args.max_solves} solves / search (clock limit {args.time_limit} s); median of "
          f"{args.repeats} runs after a warm-up (min-max), the networks taking turns")
    inputs, _ = blob_task(args.inputs, seed=100 + args.seed)
    n_params = {k: sum(p.numel() for p in w.model.parameters()) for k, w in nets.items()}
    print("parameters: " + ", ".join(f"{k} {v:,}" for k, v in n_params.items()))

    batch = torch.from_numpy(inputs)
    value_modules = [ndr.layers[i] for i in (1, 4, 8, 12, 14)]  # each layer's BN (or the last Linear)
    times = {"traced": [], "hooks": []}
    for rep in range(args.repeats + 1):
        for key in times:
            t0 = time.perf_counter()
            for _ in range(20):
                if key == "traced":
                    nets["N_dr (chain)"].activations(batch)
                else:
                    _hooks_forward(ndr, batch, value_modules)
            if rep:
                times[key].append((time.perf_counter() - t0) / 20)
    traced, hooks = Timing(tuple(times["traced"])), Timing(tuple(times["hooks"]))
    print(f"N_dr activations of {args.inputs} windows: traced graph {traced.format(digits=4)}, forward hooks "
          f"{hooks.format(digits=4)}, traced / hooks {ratio(traced, hooks)}")

    print(f"{'crit':12} {'engine':13} {'network':28} {'tests':>5} {'s / test':>30} {'s / iteration':>30}")
    base = "N_dr (chain)"
    granularity = {"nc": "neuron", "ss": "feature"}
    for crit in args.criteria.split(","):
        gran = granularity[crit]
        for engine in args.engines.split(","):
            runs: dict[str, list[tuple[float, float, int]]] = {name: [] for name in nets}
            for rep in range(args.repeats + 1):
                for name, wrapper in nets.items():
                    run = _run(wrapper, inputs, crit, gran, engine, args)
                    if rep:  # the first round is the warm-up
                        runs[name].append(run)
            per_test = {name: Timing(tuple(r[0] for r in rs)) for name, rs in runs.items()}
            for name, rs in runs.items():
                tests = sorted({r[2] for r in rs})
                print(f"{crit + ' ' + gran:12} {engine:13} {name:28} {'/'.join(map(str, tests)):>5} "
                      f"{per_test[name].format():>30} {Timing(tuple(r[1] for r in rs)).format():>30}")
            for name in nets:
                if name != base:
                    print(f"{'':21} {name} / N_dr seconds per test: {ratio(per_test[name], per_test[base])}")

    if args.resnet18:
        net = resnet18()
        wrapper = ModelWrapper(net, input_shape=(3, 32, 32))
        seeds = np.random.default_rng(args.seed).random((4, 3, 32, 32)).astype(np.float32)
        print(f"ResNet-18: {sum(p.numel() for p in net.parameters()):,} parameters, {len(wrapper.layers)} "
              "neuron layers, 4 random seeds of 3 x 32 x 32")
        for crit, gran in (("nc", "neuron"), ("ss", "feature")):
            t0 = time.perf_counter()
            criterion = make_criterion(crit, wrapper, granularity=gran, seed=args.seed)
            built = time.perf_counter() - t0
            suite = generate_tests(wrapper, seeds, criterion=criterion, engine=_engine("gradient", args),
                                   norm="linf", epsilon=args.epsilon, budget=args.iterations, seed=args.seed,
                                   progress=False)
            n = len(suite.inputs)
            s_iter = suite.seconds / max(suite.iterations, 1)
            print(f"  {crit} per {gran}: {len(criterion.conditions())} conditions built in {built:.1f} s; "
                  f"{n} tests in {suite.iterations} iterations, {s_iter:.2f} "
                  f"s / iteration, {suite.seconds / n if n else float('inf'):.2f} s / test, coverage "
                  f"{100 * suite.coverage['overall']['ratio']:.3f} %")


if __name__ == "__main__":
    main()
