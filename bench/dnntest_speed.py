"""Speed and coverage of the DNN test generator on the N_dr architecture, engine by engine.

For neuron coverage (nc, per neuron) and sign-sign MC/DC (ss, per feature map: all 11,520 pairs; per
neuron: 20,000 sampled connected pairs) with each engine (gradient, concolic LP, L0) it runs
``run_dnntest`` for N iterations from the same seed inputs, ``--repeat`` times after a warm-up run, and
prints the median wall time per iteration and tests per second with their min-max spread, the coverage
after N iterations, adversarial examples, and seconds per LP solve (max and median).

Like with like: no figure here is a ratio of one kind of engine to another (gradient, LP and L0 search
different norms with different guarantees). The LP engine runs with a deterministic limit
(``--lp-solves`` LP solves per search, with a generous clock limit only as a safety net), so its coverage
does not depend on the machine's load: every repeat must give the same tests, which the script checks.
The comparison with DeepConcolic, same windows, same criterion, each tool's LP and gradient engines, is
``bench/dnntest_vs_deepconcolic.py``'s job (it needs TensorFlow in its own virtual environment); its
measured figures are in BENCHMARKS.md, "DNN test generation beside DeepConcolic".

Weights: ``--weights FILE.safetensors`` (an N_dr state dict), else the package's trained N_dr
(``wamival.detect.models.load_default_models``) when present, else an N_dr trained here for a few
hundred steps on a synthetic task (bright/dark blob present vs absent in 4-channel 21x21 noise).
Seed inputs are windows of that synthetic task.

    .venv/bin/python bench/dnntest_speed.py [--iterations 40] [--inputs 40] [--epsilon 0.1] [--weights F]
        [--repeat 5] [--lp-solves 12]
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

from _timing import timed  # noqa: E402  (bench/)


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
    ap.add_argument("--repeat", type=int, default=5, help="timed runs after a warm-up run (>= 5)")
    ap.add_argument("--lp-solves", type=int, default=12, help="LP engine: LP solves per search")
    ap.add_argument("--lp-time-limit", type=float, default=120.0,
                    help="LP engine: clock limit per search, a safety net above the solve limit")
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
        f"{'crit':4} {'engine':8} {'tests':>5} {'adv':>4} {'cov %':>8} {'s/iter median (min-max)':>26} "
        f"{'tests/s median (min-max)':>26} {'LP max s':>8} {'LP med s':>8} {'LP rows':>7}"
    )
    print(f"median of {args.repeat} runs after a warm-up run; LP engine: at most {args.lp_solves} LP solves "
          f"per search ({args.lp_time_limit:g} s clock limit as a safety net)")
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
            engines: list = []

            def one_run(engine_name: str = engine_name, crit_name: str = crit_name,
                        granularity: str = granularity, engines: list = engines):
                crit = make_criterion(crit_name, wrapper, granularity=granularity, seed=args.seed)
                if engine_name == "gradient":
                    engine, norm, eps = GradientEngine(steps=50, seed=args.seed), "linf", args.epsilon
                elif engine_name == "lp":
                    engine = LPEngine(time_limit=args.lp_time_limit, max_solves=args.lp_solves)
                    norm, eps = "linf", args.epsilon
                else:
                    engine, norm, eps = L0Engine(), "l0", float(args.l0_pixels)
                engines.append(engine)
                return run_dnntest(wrapper, inputs, criterion=crit, engine=engine, norm=norm, epsilon=eps,
                                   budget=args.iterations, seed=args.seed, oracle=ClassifierOracle(),
                                   progress=False)

            suites: list = []
            timing, _ = timed(lambda one_run=one_run, suites=suites: suites.append(one_run()),
                              repeats=args.repeat)
            suite = suites[-1]
            if any(len(s.inputs) != len(suite.inputs) or s.coverage != suite.coverage for s in suites):
                print(f"   !! {engine_name}: the repeats gave different tests (the figures depend on load)")
            n_tests = len(suite.inputs)
            per_iter = timing.scaled(1 / max(suite.iterations, 1)).format("", digits=3)
            rate = "-"
            if n_tests:
                rates = sorted(n_tests / r for r in timing.runs)
                rate = f"{n_tests / timing.median:.2f} ({rates[0]:.2f}-{rates[-1]:.2f})"
            cov = suite.coverage["overall"]["ratio"]
            lp_max = lp_med = rows = "-"
            engine = engines[-1]
            if isinstance(engine, LPEngine) and engine.solve_times:
                lp_max = f"{max(engine.solve_times):.3f}"
                lp_med = f"{statistics.median(engine.solve_times):.4f}"
                rows = str(max(engine.lp_rows))
            print(
                f"{crit_name:4} {engine_name:8} {n_tests:5d} {int(suite.adversarial.sum()):4d} "
                f"{100 * cov:8.3f} {per_iter:>26} {rate:>26} {lp_max:>8} {lp_med:>8} {rows:>7}"
            )
            reasons: dict[str, int] = {}
            for r in suite.not_covered.values():
                key = r.split(":")[0][:60]
                reasons[key] = reasons.get(key, 0) + 1
            if reasons:
                print("      not covered: " + "; ".join(f"{v} x {k}" for k, v in sorted(reasons.items())))


if __name__ == "__main__":
    main()
