"""Speed and coverage of the DNN test generator on the N_dr architecture, against DeepConcolic.

For neuron coverage (nc, per neuron) and sign-sign MC/DC (ss, per feature map: all 11,520 pairs; per
neuron: 20,000 sampled connected pairs) with each engine (gradient, concolic LP, L0) it runs
``run_dnntest`` for N iterations from the same seed inputs and prints tests per second, seconds per
test and per iteration, coverage after N iterations, adversarial examples, and seconds per LP solve
(max and median). The baseline is DeepConcolic (TensorFlow + PuLP/CBC) on a Keras network of this
architecture on a 2-core machine, as quoted in the issue (it cannot run here); ratios are DeepConcolic
time / our time, so > 1 means faster.

Weights: ``--weights FILE.safetensors`` (an N_dr state dict), else the package's trained N_dr
(``wamival.detect.models.load_default_models``) when present, else an N_dr trained here for a few
hundred steps on a synthetic task (bright/dark blob present vs absent in 4-channel 21x21 noise).
Seed inputs are windows of that synthetic task.

    .venv/bin/python bench/dnntest_speed.py [--iterations 40] [--inputs 40] [--epsilon 0.1] [--weights F]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

from wamival.detect.cnn import DetectionRefinementNet
from wamival.dnntest.coverage import make_criterion
from wamival.dnntest.driver import run_dnntest
from wamival.dnntest.engines import GradientEngine, L0Engine, LPEngine
from wamival.dnntest.model import ModelWrapper
from wamival.dnntest.oracle import ClassifierOracle

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "unit" / "dnntest"))
from _toy_task import blob_task, train_classifier  # noqa: E402  (the tests' synthetic task)

#: DeepConcolic on a 2-core machine, N_dr architecture in Keras (figures quoted in issue 5)
DEEPCONCOLIC = {
    ("nc", "lp"): {"s_per_test": 30.0, "coverage": 0.58, "note": "8 tests, 58 % nc, 2 adversarial"},
    ("ss", "gradient"): {"s_per_test": 20.0, "coverage": 0.002, "note": "0.2 % ss coverage"},
    ("ss", "lp"): {"s_per_iteration": 338.0, "note": "LPs of 110,929 constraints"},
}


def load_ndr(weights: str | None) -> tuple[DetectionRefinementNet, str]:
    if weights:
        from safetensors.torch import load_file

        net = DetectionRefinementNet()
        net.load_state_dict({k: v.float() for k, v in load_file(weights).items()})
        return net.eval(), f"weights from {weights}"
    try:
        from wamival.detect.models import load_default_models

        return load_default_models().dr.eval(), "the package's trained N_dr (wamival/weights)"
    except (ImportError, FileNotFoundError, ValueError, OSError):
        x, y = blob_task(800, seed=1)
        t0 = time.perf_counter()
        net = train_classifier(DetectionRefinementNet(), x, y, steps=300, seed=1)
        return (
            net,
            f"N_dr trained here on the synthetic blob task (300 steps, {time.perf_counter() - t0:.0f} s)",
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--iterations", type=int, default=40)
    ap.add_argument("--inputs", type=int, default=40)
    ap.add_argument("--epsilon", type=float, default=0.1, help="L_inf / L_2 bound (L0: --l0-pixels)")
    ap.add_argument("--l0-pixels", type=int, default=20)
    ap.add_argument("--weights", help="N_dr state dict (.safetensors)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    net, origin = load_ndr(args.weights)
    wrapper = ModelWrapper(net, input_shape=(4, 21, 21))
    inputs, _ = blob_task(args.inputs, seed=100 + args.seed)
    print(
        f"model: {origin}; {args.inputs} seed windows; {args.iterations} iterations; "
        f"torch threads {torch.get_num_threads()}"
    )
    header = (
        f"{'crit':4} {'engine':8} {'tests':>5} {'adv':>4} {'cov %':>8} {'s/iter':>7} {'s/test':>7} "
        f"{'tests/s':>7} {'LP max s':>8} {'LP med s':>8} {'LP rows':>7}  vs DeepConcolic"
    )
    print(header)
    for crit_name, granularity in (("nc", "neuron"), ("ss", "feature"), ("ss", "neuron")):
        t0 = time.perf_counter()
        built = make_criterion(crit_name, wrapper, granularity=granularity, seed=args.seed)
        if built.pairwise:
            start = "0 % (pairs of inputs)"
        else:
            seeds_covered = built.covered_by(wrapper.activations(torch.from_numpy(inputs)))
            start = f"{100 * built.coverage(seeds_covered).ratio:.3f} %"
        print(
            f"-- {crit_name} per {granularity}: {len(built.conditions())} conditions built in "
            f"{time.perf_counter() - t0:.2f} s; coverage of the seed inputs {start}"
        )
        for engine_name in ("gradient", "lp", "l0"):
            crit = make_criterion(crit_name, wrapper, granularity=granularity, seed=args.seed)
            if engine_name == "gradient":
                engine, norm, eps = GradientEngine(steps=50, seed=args.seed), "linf", args.epsilon
            elif engine_name == "lp":
                engine, norm, eps = LPEngine(time_limit=1.0), "linf", args.epsilon
            else:
                engine, norm, eps = L0Engine(), "l0", float(args.l0_pixels)
            suite = run_dnntest(
                wrapper,
                inputs,
                criterion=crit,
                engine=engine,
                norm=norm,
                epsilon=eps,
                budget=args.iterations,
                seed=args.seed,
                oracle=ClassifierOracle(),
                progress=False,
            )
            n_tests = len(suite.inputs)
            s_iter = suite.seconds / max(suite.iterations, 1)
            s_test = suite.seconds / n_tests if n_tests else float("inf")
            cov = suite.coverage["overall"]["ratio"]
            lp_max = lp_med = "-"
            rows = "-"
            if isinstance(engine, LPEngine) and engine.solve_times:
                lp_max = f"{max(engine.solve_times):.3f}"
                lp_med = f"{statistics.median(engine.solve_times):.4f}"
                rows = str(max(engine.lp_rows))
            base = DEEPCONCOLIC.get((crit_name, engine_name))
            cmp = ""
            if base and "s_per_test" in base and n_tests:
                cmp = f"{base['s_per_test'] / s_test:8.0f}x faster per test ({base['note']})"
            elif base and "s_per_iteration" in base:
                cmp = f"{base['s_per_iteration'] / s_iter:8.0f}x faster per iteration ({base['note']})"
            print(
                f"{crit_name:4} {engine_name:8} {n_tests:5d} {int(suite.adversarial.sum()):4d} "
                f"{100 * cov:8.3f} {s_iter:7.3f} {s_test:7.3f} {n_tests / suite.seconds:7.2f} "
                f"{lp_max:>8} {lp_med:>8} {rows:>7}  {cmp}"
            )
            reasons: dict[str, int] = {}
            for r in suite.not_covered.values():
                key = r.split(":")[0][:60]
                reasons[key] = reasons.get(key, 0) + 1
            if reasons:
                print("      not covered: " + "; ".join(f"{v} x {k}" for k, v in sorted(reasons.items())))


if __name__ == "__main__":
    main()
