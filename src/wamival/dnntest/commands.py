"""``wamival dnntest``: coverage-guided test generation for a PyTorch model."""

from __future__ import annotations

import argparse
import importlib
import math
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

from wamival import vocab
from wamival.config import Config
from wamival.options import integer, number

__all__ = ["load_model", "pair_network", "register", "run"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "dnntest",
        help="generate a coverage-guided test suite and adversarial examples for a CNN",
        description="Coverage-guided DNN test generation (neuron coverage, MC/DC, DeepGauge) with a "
        "gradient, concolic LP or L0 engine.",
    )
    p.add_argument(
        "--model",
        metavar="SPEC",
        help="one network: ndr / nlp (the package's trained networks) or module:function returning a "
             "model (or give --network, with --models, instead)",
    )
    p.add_argument("--models", metavar="DIR|MODULE:FUNCTION",
                   help="the tracker's pair as detect / track / campaigns take it: a models directory or "
                        "a user's pair as module:function (default: the package's trained pair); with "
                        "--network")
    p.add_argument("--network", choices=("dr", "lp"),
                   help="which network of the pair to test: dr (N_dr) or lp (N_lp; heat-map oracle)")
    p.add_argument("--inputs", required=True, metavar="FILE",
                   help=".npy of inputs (N, C, H, W), or a tests.npz written by dnntest (its inputs)")
    p.add_argument(
        "--criterion",
        metavar="CRIT",
        help=f"{vocab.one_of(vocab.CRITERIA)} (default: dnntest.criterion)",
    )
    p.add_argument("--engine", metavar="ENGINE",
                   help=f"{vocab.one_of(vocab.ENGINES)} (default: dnntest.engine)")
    p.add_argument("--norm", choices=vocab.NORMS, help="distance norm (default: dnntest.norm)")
    p.add_argument("--epsilon", type=number(low=0, low_open=True),
                   help="distance bound (l0: number of elements)")
    p.add_argument("--budget", type=integer(low=1), help="iterations")
    p.add_argument("--seed", type=integer(low=0), help="random seed")

    p.add_argument("--input-range", metavar="LO,HI", help="valid input range (default 0,1)")
    p.add_argument(
        "--granularity",
        choices=("neuron", "feature"),
        help="units: neurons or feature maps (default: nc/DeepGauge neuron, MC/DC feature)",
    )
    p.add_argument("--cond-ratio", type=number(low=0, high=1, low_open=True),
                   help="MC/DC condition-feature size ratio in (0, 1]")
    p.add_argument("--threshold", type=number(), default=0.0, help="neuron-coverage threshold")
    p.add_argument(
        "--profile-inputs",
        metavar="FILE",
        help=".npy of training inputs for the DeepGauge ranges (default: --inputs)",
    )
    p.add_argument(
        "--oracle",
        choices=("classifier", "heatmap"),
        help="classifier: label change; heatmap: N_lp peaks change (default: heatmap for nlp)",
    )
    p.add_argument("--time-limit", type=number(low=0, low_open=True), default=1.0,
                   help="LP engine seconds per search")
    p.add_argument("--max-solves", type=integer(low=1), default=None, metavar="N",
                   help="LP engine: at most N LP solves per search, a limit independent of the machine's "
                        "load (use it with a generous --time-limit for reproducible coverage)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (must not exist)")
    p.add_argument("--force", action="store_true",
                   help="replace --out if an earlier `wamival dnntest` wrote it")
    p.set_defaults(func=run)


def _parse_range(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--input-range must be LO,HI (two numbers), got {text!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"--input-range must be two finite numbers, got {text!r}")
    if not lo < hi:
        raise ValueError(f"--input-range must have LO < HI, got {text!r}")
    return lo, hi


def read_inputs(path: str, option: str) -> np.ndarray:
    """The (N, C, H, W) float32 inputs of ``option``: an ``.npy`` array, or the ``inputs`` of a
    ``tests.npz`` written by dnntest; :class:`~wamival.errors.InputError` naming the file otherwise."""
    import numpy as np

    from wamival.errors import InputError, read_npy

    what = (f"{option}: an .npy array of shape (N, C, H, W) (np.save) or a tests.npz written by "
            "`wamival dnntest`")
    arr = read_npy(path, what, npz_key="inputs")
    if arr.ndim != 4 or arr.shape[0] == 0:
        raise InputError(f"{path} holds an array of shape {arr.shape}; give {what} with N >= 1")
    inputs = arr.astype(np.float32)
    if not np.all(np.isfinite(inputs)):
        raise InputError(f"{path} holds NaN or infinity (or values beyond float32); give {what}")
    return inputs


def load_model(spec: str) -> tuple[object, tuple[int, int, int] | None]:
    """The model named by SPEC and, for the package's networks, its input shape (C, H, W)."""
    if spec in ("ndr", "nlp"):
        try:
            models = importlib.import_module("wamival.detect.models")
        except ImportError:
            raise ValueError(
                f"--model {spec}: the trained weights of the package's networks are not available "
                "yet (wamival.detect.models is missing); pass --model module:function instead"
            ) from None
        loader = getattr(models, "load_default_models", None)
        if loader is None:
            raise ValueError(
                f"--model {spec}: wamival.detect.models has no load_default_models; "
                "pass --model module:function instead"
            )
        try:
            loaded = loader()
        except (FileNotFoundError, OSError) as exc:
            raise ValueError(
                f"--model {spec}: the package's trained weights are not available yet ({exc}); "
                "train them (wamival train) or pass --model module:function"
            ) from None
        model = loaded[spec] if isinstance(loaded, dict) else getattr(loaded, spec[1:])
        n_prev, size = int(model.n_previous), int(model.window)
        return model, (n_prev + 1, size, size)
    from wamival.plugins import is_function_spec, load_function

    if not is_function_spec(spec):
        raise ValueError(f"--model must be ndr, nlp or module:function, got {spec!r}")
    fn = load_function(spec, option="--model")
    return fn(), None


def pair_network(spec: str | None, network: str, config: Config) -> tuple[object, tuple[int, int, int]]:
    """One network of the tracker's pair (``--models`` as the detector takes it, ``network`` dr / lp,
    checked against the configuration's ``cnn`` section as the detector checks it) and its input shape
    (N + 1, window, window)."""
    from wamival.detect.models import resolve_models

    models = resolve_models(spec, config.cnn)
    net = models.dr if network == "dr" else models.lp
    size = int(net.window)
    return net, (int(net.n_previous) + 1, size, size)


def _network_from_args(args: argparse.Namespace, config: Config
                       ) -> tuple[object, tuple[int, ...] | None, str]:
    """(model, input shape or None, the network's kind: dr, lp or user) from --model / --models --network."""
    if args.model is not None and (args.models is not None or args.network is not None):
        raise ValueError("give either --model SPEC (one network) or --network dr|lp (with --models for a "
                         "pair other than the package's), not both")
    if args.model is None and args.network is None:
        if args.models is not None:
            raise ValueError("--models needs --network dr or --network lp: which network of the pair to test")
        raise ValueError("give the network to test: --model SPEC, or --network dr|lp (with --models "
                         "DIR|MODULE:FUNCTION for a user's pair)")
    if args.network is not None:
        net, shape = pair_network(args.models, args.network, config)
        return net, shape, args.network
    model, shape = load_model(args.model)
    return model, shape, {"ndr": "dr", "nlp": "lp"}.get(args.model, "user")


def run(args: argparse.Namespace, config: Config) -> int:
    import torch

    from wamival.dnntest.coverage import make_criterion, profile
    from wamival.dnntest.driver import run_dnntest
    from wamival.dnntest.engines import make_engine
    from wamival.dnntest.model import ModelWrapper
    from wamival.dnntest.oracle import ClassifierOracle, HeatmapOracle
    from wamival.outputs import OutputPlan

    d = config.dnntest
    criterion_name = args.criterion or d.criterion
    engine_name = args.engine or d.engine
    norm = args.norm or d.norm
    epsilon = d.epsilon if args.epsilon is None else args.epsilon
    budget = d.budget if args.budget is None else args.budget
    seed = d.seed if args.seed is None else args.seed
    input_range = _parse_range(args.input_range) if args.input_range else tuple(d.input_range)
    if not epsilon > 0:
        raise ValueError(f"--epsilon must be > 0, got {epsilon}")
    if budget < 1:
        raise ValueError(f"--budget must be >= 1, got {budget}")
    plan = OutputPlan("wamival dnntest", force=args.force,
                      inputs=[args.inputs, args.profile_inputs, args.models])
    plan.directory(args.out)
    plan.check()
    inputs = read_inputs(args.inputs, "--inputs")
    model, shape, kind = _network_from_args(args, config)
    if not isinstance(model, torch.nn.Module):
        raise ValueError(f"--model {args.model} did not return a torch.nn.Module")
    shape = shape or tuple(inputs.shape[1:])
    if tuple(inputs.shape[1:]) != tuple(shape):
        raise ValueError(f"{args.inputs} holds inputs of shape {tuple(inputs.shape[1:])} but the network "
                         f"takes {tuple(shape)} (C, H, W); give windows of that shape")
    wrapper = ModelWrapper(model, input_shape=shape, input_range=input_range)
    torch.manual_seed(seed)
    prof = None
    if criterion_name in vocab.DEEPGAUGE_KINDS:
        prof_inputs = read_inputs(args.profile_inputs, "--profile-inputs") if args.profile_inputs else inputs
        prof = profile(wrapper, prof_inputs, granularity=args.granularity or "neuron")
    criterion = make_criterion(
        criterion_name,
        wrapper,
        granularity=args.granularity,
        threshold=args.threshold,
        cond_ratio=args.cond_ratio,
        prof=prof,
        seed=seed,
    )
    engine = make_engine(engine_name, seed=seed, time_limit=args.time_limit, max_solves=args.max_solves)
    oracle_name = args.oracle or ("heatmap" if kind == "lp" else "classifier")
    if oracle_name == "heatmap":
        from wamival.detect.cnn import heatmap

        out_side = config.cnn.lp_output
        oracle = HeatmapOracle(lambda z: heatmap(z, out_side), delta=config.refine.lp_threshold)
    else:
        oracle = ClassifierOracle()
    suite = run_dnntest(
        wrapper,
        inputs,
        criterion=criterion,
        engine=engine,
        norm=norm,
        epsilon=epsilon,
        budget=budget,
        seed=seed,
        oracle=oracle,
        out_dir=args.out,
        overwrite=args.force,
    )
    plan.mark()
    if suite.settings.get("interrupted"):
        print(f"dnntest: interrupted after {suite.iterations} iterations; the {len(suite.inputs)} tests "
              f"kept so far are in {args.out} (summary.json says interrupted)", file=sys.stderr)
        return 130
    overall = suite.coverage["overall"]
    print(
        f"{suite.iterations} iterations, {len(suite.inputs)} tests, "
        f"{int(suite.adversarial.sum())} adversarial, {criterion_name} coverage "
        f"{100 * overall['ratio']:.2f} % ({overall['covered']}/{overall['total']}), "
        f"{suite.seconds:.1f} s -> {args.out}"
    )
    return 0
