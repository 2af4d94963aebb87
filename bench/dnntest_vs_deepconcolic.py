"""wamival's DNN test generator and DeepConcolic side by side on the trained N_dr, in one run.

Both tools get the same 100 real N_dr input windows (candidates of wamival's detector on a simulated
scene: 50 that N_dr calls vehicle, 50 it does not, scaled /255 as the detector does), the same
criterion, norm and epsilon, and each its own engine of the same kind (like with like):

- nc / LP: wamival ``nc`` per neuron with its concolic LP engine (HiGHS, a deterministic limit of LP
  solves per search) against DeepConcolic ``--criterion nc --norm linf`` (its PuLP / CBC LP);
- ss / gradient: wamival ``ss`` (sign-sign MC/DC per feature map, its default, or with
  ``--ss-granularity neuron`` per neuron over 20,000 sampled connected pairs) with its gradient engine
  against DeepConcolic ``--criterion ssc`` (ART's FGSM with its bisection), the two tools' nearest
  criteria: their definitions differ (wamival's pair needs exactly the condition unit to change sign in
  its layer, DeepConcolic's up to 1 % of the condition layer), so each tool's tests are also scored by
  the other definitions;
- ``--pairs ss-lp`` adds wamival ``ss`` / lp against DeepConcolic ``ssclp`` (its LP for ssc).

Setup on first use: DeepConcolic (``../shared/anchors/deepconcolic``, patched to run here) gets its own
virtual environment outside ``.venv`` (TensorFlow 2.15, PuLP, ART from PyPI, pinned as the anchor's
README says), in ``--home`` (default ``~/.cache/wamival``; ``deepconcolic-venv/``, a writable copy
``DeepConcolic/`` and ``deepconcolic-ready.json``). The trained N_dr (the package's shipped weights)
is exported with its batch norms folded into the convolutions and dense layers (computed here from the
modules' running statistics, not through the code under test) and rebuilt in Keras by
``bench/deepconcolic/driver.py``; the run stops unless both give the same logits to 1e-4.

Printed per pair: iterations, tests, tests per second (wamival: the median of ``--repeat`` runs after a
warm-up, with the min-max spread; DeepConcolic: one run, minutes long, with the spread of the intervals
between its tests), adversarial examples (label changed from the test's origin, checked again with the
PyTorch N_dr), peak memory of each tool's process, and coverage: each tool's own figure in its own
definition, both tools' tests scored by wamival's definitions (nc; ss per neuron and per feature map),
and both tools' tests scored by DeepConcolic's nc definition (a pre-activation >= 0 covers the neuron),
computed here from PyTorch and checked against DeepConcolic's own figure for its tests.

    .venv/bin/python bench/dnntest_vs_deepconcolic.py [--pairs nc-lp,ss-gradient] [--epsilon 0.1]
        [--iterations 100] [--repeat 5] [--dc-iterations 6] [--dc-cap 900] [--home ~/.cache/wamival]

It takes about 10-30 minutes on a 2-core machine (DeepConcolic's LPs take tens of seconds each), plus
the one-time setup (about 600 MB from PyPI).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import Timing  # noqa: E402  (bench/)

ROOT = Path(__file__).resolve().parents[1]
DRIVER = Path(__file__).resolve().parent / "deepconcolic" / "driver.py"
#: DeepConcolic's environment, as the anchor's README pins it (an unpinned OpenCV pulls NumPy 2, which
#: breaks TensorFlow 2.15)
REQUIREMENTS = ("tensorflow-cpu==2.15.*", "pulp==2.7.0", "adversarial-robustness-toolbox==1.17.1",
                "numpy==1.26.4", "opencv-python-headless==4.10.0.84", "pandas<2.3", "pyyaml", "parse",
                "xxhash")
#: pair -> (wamival criterion, its engine, DeepConcolic criterion)
PAIRS = {"nc-lp": ("nc", "lp", "nc"), "ss-gradient": ("ss", "gradient", "ssc"),
         "ss-lp": ("ss", "lp", "ssclp")}


# -- DeepConcolic's environment -------------------------------------------------------------------
def ensure_deepconcolic(home: Path, anchor: Path) -> tuple[Path, Path]:
    """DeepConcolic's python and its writable copy, set up in ``home`` on first use."""
    if not (anchor / "DeepConcolic" / "deepconcolic" / "main.py").exists():
        sys.exit(f"error: no DeepConcolic at {anchor}: pass --anchor DIR (the folder holding DeepConcolic/)")
    venv, copy, marker = home / "deepconcolic-venv", home / "DeepConcolic", home / "deepconcolic-ready.json"
    python = venv / "bin" / "python"
    want = {"requirements": list(REQUIREMENTS),
            "patches_sha256": hashlib.sha256((anchor / "patches.diff").read_bytes()).hexdigest()}
    if python.exists() and marker.exists() and json.loads(marker.read_text()) == want and copy.exists():
        return python, copy
    print(f"setting up DeepConcolic's environment in {home} (first use: about 600 MB from PyPI)", flush=True)
    home.mkdir(parents=True, exist_ok=True)
    if not python.exists():
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    subprocess.run([str(python), "-m", "pip", "install", "-q", "--disable-pip-version-check", *REQUIREMENTS],
                   check=True)
    subprocess.run([str(python), "-c", "import tensorflow, pulp, art, cv2"], check=True,
                   env={**os.environ, "TF_CPP_MIN_LOG_LEVEL": "3"})
    if copy.exists():
        shutil.rmtree(copy)
    shutil.copytree(anchor / "DeepConcolic", copy, ignore=shutil.ignore_patterns("__pycache__"))
    for p in [copy, *copy.rglob("*")]:  # the anchor is read-only; DeepConcolic writes beside its code
        p.chmod(p.stat().st_mode | stat.S_IWUSR)
    marker.write_text(json.dumps(want))
    return python, copy


# -- the same inputs for both tools ---------------------------------------------------------------
def detector_windows(n: int, *, preset: str, scene_seed: int, frames: int,
                     seed: int) -> tuple[np.ndarray, str]:
    """``n`` N_dr input windows (n, 4, 21, 21) float32 in [0, 1] from the detector on a simulated scene:
    half that N_dr calls vehicle (probability >= 0.5), half not (as many as there are)."""
    from wamival.config import Config
    from wamival.detect.cnn import normalise_windows
    from wamival.detect.models import load_default_models
    from wamival.detect.pipeline import detect_scene
    from wamival.scene.synthetic import make_scene

    records = detect_scene(list(make_scene(preset, seed=scene_seed, frames=frames)), config=Config(),
                           models=load_default_models(), progress=False)
    wins = np.concatenate([r.dr_windows for r in records if len(r.dr_windows)])
    probs = np.concatenate([r.dr_prob for r in records if len(r.dr_windows)])
    rng = np.random.default_rng(seed)
    vehicle, other = np.nonzero(probs >= 0.5)[0], np.nonzero(probs < 0.5)[0]
    n_veh = min(len(vehicle), n // 2)
    n_other = min(len(other), n - n_veh)
    if n_veh + n_other < n:
        sys.exit(f"error: the scene gave only {len(wins)} candidate windows, fewer than --windows {n}")
    idx = rng.permutation(np.concatenate([rng.choice(vehicle, n_veh, replace=False),
                                          rng.choice(other, n_other, replace=False)]))
    x = normalise_windows(wins[idx]).numpy()
    return x, (f"{len(wins)} candidate windows of the detector on the {preset} scene (seed {scene_seed}, "
               f"{frames} frames); {n_veh} with N_dr probability >= 0.5, {n_other} below")


# -- N_dr with batch norm folded, in Keras layout ------------------------------------------------------
def _bn_scale_shift(bn: nn.Module) -> tuple[np.ndarray, np.ndarray]:
    scale = bn.weight.detach().double() / torch.sqrt(bn.running_var.double() + bn.eps)
    return scale.numpy(), (bn.bias.detach().double() - bn.running_mean.double() * scale).numpy()


def export_folded(net: nn.Module,
                  input_shape: tuple[int, int, int]) -> tuple[list[dict], dict[str, np.ndarray]]:
    """The layers of an ``nn.Sequential`` chain (``net.layers``: Conv2d 'same' stride 1, BatchNorm,
    ReLU, MaxPool2d, Flatten, Linear) as a layer list and weights in Keras layout, each batch norm
    folded into the conv / linear before it: ``w' = w * s``, ``b' = (b - mean) * s + beta`` with
    ``s = gamma / sqrt(var + eps)``. Conv kernels (O, I, kh, kw) -> (kh, kw, I, O); the dense layer
    after a flatten has its rows permuted from PyTorch's (C, H, W) order to Keras's (H, W, C)."""
    mods = list(net.layers)
    spec: list[dict] = []
    weights: dict[str, np.ndarray] = {}
    shape = input_shape  # (C, H, W) of the current feature map
    flat_from: tuple[int, int, int] | None = None
    i = 0
    while i < len(mods):
        m = mods[i]
        name = f"l{len(spec)}"
        if isinstance(m, (nn.Conv2d, nn.Linear)):
            w = m.weight.detach().double().numpy()
            b = m.bias.detach().double().numpy() if m.bias is not None else np.zeros(w.shape[0])
            if i + 1 < len(mods) and isinstance(mods[i + 1], (nn.BatchNorm1d, nn.BatchNorm2d)):
                s, t = _bn_scale_shift(mods[i + 1])
                w = w * s.reshape(-1, *([1] * (w.ndim - 1)))
                b = b * s + t
                i += 1
            if isinstance(m, nn.Conv2d):
                k = m.kernel_size
                if m.stride != (1, 1) or m.padding != ((k[0] - 1) // 2, (k[1] - 1) // 2) or m.groups != 1:
                    raise ValueError(f"{name}: only stride-1 'same' convolutions are exported, got {m}")
                spec.append({"name": name, "kind": "conv", "filters": int(w.shape[0]), "kernel": list(k)})
                weights[f"{name}.w"] = w.transpose(2, 3, 1, 0)
                shape = (int(w.shape[0]), shape[1], shape[2])
            else:
                if flat_from is not None:
                    c, h, wd = flat_from
                    w = w.reshape(w.shape[0], c, h, wd).transpose(0, 2, 3, 1).reshape(w.shape[0], -1)
                    flat_from = None
                spec.append({"name": name, "kind": "dense", "units": int(w.shape[0])})
                weights[f"{name}.w"] = w.T
            weights[f"{name}.b"] = b
        elif isinstance(m, nn.ReLU):
            spec.append({"name": name, "kind": "relu"})
        elif isinstance(m, nn.MaxPool2d):
            if m.kernel_size != m.stride or m.padding != 0:
                raise ValueError(f"{name}: only max-pools with stride = kernel, no padding, got {m}")
            spec.append({"name": name, "kind": "maxpool", "size": int(m.kernel_size)})
            shape = (shape[0], shape[1] // m.kernel_size, shape[2] // m.kernel_size)
        elif isinstance(m, nn.Flatten):
            spec.append({"name": name, "kind": "flatten"})
            flat_from = shape
        else:
            raise ValueError(f"{name}: {type(m).__name__} has no export here")
        i += 1
    spec[0]["input_shape"] = [input_shape[1], input_shape[2], input_shape[0]]
    return spec, {k: v.astype(np.float32) for k, v in weights.items()}


# -- coverage definitions for scoring any tool's tests -----------------------------------------------
def pre_activations(net: nn.Module, x: np.ndarray) -> list[np.ndarray]:
    """The input of every ReLU of ``net`` (the pre-activations), (B, units) each, from PyTorch hooks."""
    seen: list[torch.Tensor] = []
    def keep(_m: nn.Module, inp: tuple[torch.Tensor, ...], _out: torch.Tensor) -> None:
        seen.append(inp[0].detach().reshape(len(inp[0]), -1))

    hooks = [m.register_forward_hook(keep) for m in net.modules() if isinstance(m, nn.ReLU)]
    try:
        with torch.no_grad():
            out: list[list[torch.Tensor]] = []
            for s in range(0, len(x), 256):
                seen.clear()
                net(torch.from_numpy(np.ascontiguousarray(x[s:s + 256], dtype=np.float32)))
                out.append(list(seen))
    finally:
        for h in hooks:
            h.remove()
    return [torch.cat([part[k] for part in out]).numpy() for k in range(len(out[0]))]


def dc_nc(net: nn.Module, x: np.ndarray) -> tuple[int, int]:
    """DeepConcolic's nc over the inputs ``x``: a neuron is covered when some input's pre-activation
    (its conv / dense output, before the ReLU) is >= 0; (covered, total)."""
    acts = pre_activations(net, x)
    return sum(int((a >= 0).any(0).sum()) for a in acts), sum(a.shape[1] for a in acts)


def wamival_nc(wrapper, x: np.ndarray) -> float:
    """wamival's nc per neuron over the inputs ``x``."""
    from wamival.dnntest.coverage import make_criterion

    nc = make_criterion("nc", wrapper)
    return nc.coverage(nc.covered_by(wrapper.activations(torch.from_numpy(x)))).ratio


def wamival_scores(wrapper, seeds: np.ndarray, tests: np.ndarray, origins: np.ndarray) -> dict[str, str]:
    """Both tools' tests under wamival's definitions: nc over seeds + tests; ss per neuron (20,000
    sampled pairs, seed 0) and per feature map over the (test, origin) pairs."""
    from wamival.dnntest.coverage import make_criterion

    out = {"wamival nc": f"{100 * wamival_nc(wrapper, np.concatenate([seeds, tests])):.3f} %"}
    for gran in ("neuron", "feature"):
        ss = make_criterion("ss", wrapper, granularity=gran, seed=0)
        covered = (ss.covered_by(wrapper.activations(torch.from_numpy(tests)),
                                 wrapper.activations(torch.from_numpy(origins))) if len(tests) else set())
        ratio = ss.coverage(covered).ratio
        out[f"wamival ss per {gran}"] = f"{len(covered)} of {len(ss.conditions())} = {100 * ratio:.3f} %"
    return out


# -- wamival's side, in a child process (its own peak memory) ---------------------------------------
def _wamival_engine(engine: str, lp_solves: int, seed: int):
    from wamival.dnntest.engines import GradientEngine, LPEngine

    if engine == "lp":
        return LPEngine(time_limit=120.0, max_solves=lp_solves)  # the clock limit only as a safety net
    return GradientEngine(steps=50, seed=seed)


def wamival_child(args: argparse.Namespace) -> None:
    from wamival.detect.models import load_default_models
    from wamival.dnntest.coverage import make_criterion
    from wamival.dnntest.driver import run_dnntest
    from wamival.dnntest.model import ModelWrapper
    from wamival.dnntest.oracle import ClassifierOracle

    work, out = Path(args.work), Path(args.child_out)
    crit_name, engine_name, _ = PAIRS[args.child]
    net = load_default_models().dr.eval()
    wrapper = ModelWrapper(net, input_shape=(4, 21, 21))
    seeds = np.load(work / "seeds_nchw.npy")
    gran = "neuron" if crit_name == "nc" else args.ss_granularity
    t0 = time.perf_counter()
    make_criterion(crit_name, wrapper, granularity=gran, seed=args.seed)
    build_s = time.perf_counter() - t0
    runs, suites = [], []
    for r in range(args.repeat + 1):  # the first is the warm-up
        crit = make_criterion(crit_name, wrapper, granularity=gran, seed=args.seed)
        t0 = time.perf_counter()
        engine = _wamival_engine(engine_name, args.lp_solves, args.seed)
        suite = run_dnntest(wrapper, seeds, criterion=crit, engine=engine, norm="linf", epsilon=args.epsilon,
                            budget=args.iterations, seed=args.seed,
                            oracle=ClassifierOracle(), progress=False)
        if r:
            runs.append(time.perf_counter() - t0)
        suites.append(suite)
    suite = suites[-1]
    same = all(len(s.inputs) == len(suite.inputs) and s.coverage == suite.coverage for s in suites)
    np.savez(out / "tests.npz", inputs=suite.inputs, origins=seeds[suite.seed_index],
             adversarial=suite.adversarial)
    (out / "result.json").write_text(json.dumps({
        "criterion": crit_name, "engine": engine_name, "iterations": suite.iterations,
        "tests": int(len(suite.inputs)), "adversarial": int(suite.adversarial.sum()),
        "coverage": suite.coverage["overall"], "runs_s": runs, "build_s": build_s,
        "history": suite.history, "repeats_identical": same,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


# -- the run ----------------------------------------------------------------------------------------
def _run_group(cmd: list[str], env: dict[str, str] | None = None, log: Path | None = None) -> None:
    """Run ``cmd`` in its own process group, and end what is left of that group afterwards (solver
    processes DeepConcolic's LP library started)."""
    with open(log, "w") if log else open(os.devnull, "w") as sink:
        proc = subprocess.Popen(cmd, env=env, stdout=sink, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            rc = proc.wait()
        finally:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
    if rc != 0:
        tail = log.read_text()[-3000:] if log else ""
        sys.exit(f"error: {' '.join(cmd[:3])} ... failed (exit {rc}){': ' + tail if tail else ''}")


def _load_tests(d: Path) -> dict[str, np.ndarray]:
    z = np.load(d / "tests.npz")
    return {k: z[k] for k in z.files}


def _nchw(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a.transpose(0, 3, 1, 2)) if len(a) else np.zeros((0, 4, 21, 21), np.float32)


def _load_avg() -> str:
    return " ".join(f"{v:.1f}" for v in os.getloadavg())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", default="nc-lp,ss-gradient", help=f"comma-separated, of {', '.join(PAIRS)}")
    ap.add_argument("--epsilon", type=float, default=0.1, help="L_inf bound, both tools")
    ap.add_argument("--windows", type=int, default=100)
    ap.add_argument("--preset", default="small")
    ap.add_argument("--scene-seed", type=int, default=5)
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--iterations", type=int, default=100, help="wamival: iterations per run")
    ap.add_argument("--repeat", type=int, default=5, help="wamival: timed runs after a warm-up (>= 5)")
    ap.add_argument("--lp-solves", type=int, default=12, help="wamival LP engine: LP solves per search")
    ap.add_argument("--ss-granularity", choices=("feature", "neuron"), default="feature",
                    help="wamival ss: per feature map (its default) or per neuron (sampled pairs)")
    ap.add_argument("--dc-iterations", type=int, default=6,
                    help="DeepConcolic: iterations (its --max-iterations)")
    ap.add_argument("--dc-cap", type=float, default=900.0, help="DeepConcolic: wall-clock cap per run, s")
    ap.add_argument("--home", type=Path,
                    default=Path(os.environ.get("WAMIVAL_CACHE", Path.home() / ".cache" / "wamival")))
    ap.add_argument("--anchor", type=Path, default=ROOT.parent / "shared" / "anchors" / "deepconcolic")
    ap.add_argument("--work", type=Path, default=ROOT / "out" / "dnntest_vs_deepconcolic")
    ap.add_argument("--child", choices=PAIRS, help=argparse.SUPPRESS)
    ap.add_argument("--child-out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        torch.manual_seed(args.seed)
        return wamival_child(args)
    pairs = [p.strip() for p in args.pairs.split(",") if p.strip()]
    bad = [p for p in pairs if p not in PAIRS]
    if bad or not pairs:
        ap.error(f"--pairs: unknown {', '.join(bad) or '(none)'}; choose from {', '.join(PAIRS)}")
    if args.repeat < 5:
        ap.error("--repeat must be >= 5 (a median of fewer is no figure)")

    from wamival.detect.models import load_default_models
    from wamival.dnntest.model import ModelWrapper

    dc_python, dc_home = ensure_deepconcolic(args.home, args.anchor)
    work = args.work.resolve()  # the DeepConcolic side runs in its own folder
    work.mkdir(parents=True, exist_ok=True)
    print(f"load average at the start: {_load_avg()}; {os.cpu_count()} CPUs; DeepConcolic in {dc_home}")

    seeds, origin = detector_windows(args.windows, preset=args.preset, scene_seed=args.scene_seed,
                                     frames=args.frames, seed=args.seed)
    net = load_default_models().dr.eval()
    with torch.no_grad():
        labels = net(torch.from_numpy(seeds)).argmax(1).numpy()
    print(f"seeds: {len(seeds)} windows: {origin}; N_dr labels {int(labels.sum())} vehicle, "
          f"{int((labels == 0).sum())} not")
    np.save(work / "seeds_nchw.npy", seeds)
    np.save(work / "seeds_nhwc.npy", np.ascontiguousarray(seeds.transpose(0, 2, 3, 1)))
    np.save(work / "seeds_labels.npy", labels)

    spec, weights = export_folded(net, (4, 21, 21))
    uniform = np.random.default_rng(args.seed + 1).uniform(0, 1, (100, 4, 21, 21))
    check = np.concatenate([seeds, uniform]).astype(np.float32)
    with torch.no_grad():
        check_logits = net(torch.from_numpy(check)).double().numpy()
    np.savez(work / "ndr_export.npz", spec=json.dumps(spec), check_nhwc=check.transpose(0, 2, 3, 1),
             check_logits=check_logits, **weights)
    dc_env = {**os.environ, "DEEPCONCOLIC_HOME": str(dc_home), "TF_CPP_MIN_LOG_LEVEL": "2",
              "PYTHONPATH": "", "CUDA_VISIBLE_DEVICES": ""}
    _run_group([str(dc_python), str(DRIVER), "keras", str(work)], env=dc_env, log=work / "keras.log")
    kc = json.loads((work / "keras_check.json").read_text())
    print(f"N_dr exported to Keras with batch norm folded ({len(spec)} layers): max |logit difference| "
          f"{kc['max_abs_logit_diff']:.2g} on {kc['inputs']} inputs (the 100 seeds and 100 uniform), "
          f"arg-max agreement {100 * kc['argmax_agreement']:.1f} %")
    if not kc["max_abs_logit_diff"] <= 1e-4:
        sys.exit(f"error: the Keras twin's logits differ from PyTorch's by {kc['max_abs_logit_diff']:.3g} "
                 "> 1e-4")
    if kc["seed_labels"] != labels.tolist():
        sys.exit("error: the Keras twin labels some seed differently from PyTorch")

    wrapper = ModelWrapper(net, input_shape=(4, 21, 21))
    seed_nc_dc = dc_nc(net, seeds)
    print(f"the seeds alone: wamival nc {100 * wamival_nc(wrapper, seeds):.3f} %; "
          f"DeepConcolic nc definition {seed_nc_dc[0]} of {seed_nc_dc[1]} = "
          f"{100 * seed_nc_dc[0] / seed_nc_dc[1]:.3f} %")
    print(f"epsilon {args.epsilon} (L_inf); wamival: {args.iterations} iterations, median of {args.repeat} "
          f"runs after a warm-up; DeepConcolic: one run of at most {args.dc_iterations} iterations or "
          f"{args.dc_cap:.0f} s")
    for pair in pairs:
        crit, engine, dc_crit = PAIRS[pair]
        gran = "neuron" if crit == "nc" else args.ss_granularity
        print(f"\n== {pair}: wamival {crit} per {gran} / {engine}  vs  DeepConcolic {dc_crit} / "
              f"{'FGSM' if dc_crit == 'ssc' else 'LP (PuLP / CBC)'}")
        wam_dir, dc_dir = work / f"wamival_{pair}", work / f"deepconcolic_{pair}"
        for d in (wam_dir, dc_dir):
            shutil.rmtree(d, ignore_errors=True)
            d.mkdir(parents=True)
        load0 = _load_avg()
        _run_group([sys.executable, __file__, "--child", pair, "--child-out", str(wam_dir), "--work",
                    str(work), "--epsilon", str(args.epsilon), "--iterations", str(args.iterations),
                    "--repeat", str(args.repeat), "--lp-solves", str(args.lp_solves),
                    "--seed", str(args.seed), "--ss-granularity", args.ss_granularity],
                   log=wam_dir / "log.txt")
        load1 = _load_avg()
        _run_group([str(dc_python), str(DRIVER), "run", str(work), str(dc_dir), "--criterion", dc_crit,
                    "--epsilon", str(args.epsilon), "--iterations", str(args.dc_iterations), "--cap",
                    str(args.dc_cap), "--seed", str(args.seed)], env=dc_env, log=dc_dir / "log.txt")
        load2 = _load_avg()
        wam = json.loads((wam_dir / "result.json").read_text())
        dc = json.loads((dc_dir / "result.json").read_text())
        report_pair(net, wrapper, seeds, wam, _load_tests(wam_dir), dc, _load_tests(dc_dir),
                    (load0, load1, load2))


def _adversarial_torch(net: nn.Module, tests: np.ndarray, origins: np.ndarray) -> int:
    if not len(tests):
        return 0
    with torch.no_grad():
        a = net(torch.from_numpy(tests)).argmax(1)
        b = net(torch.from_numpy(origins)).argmax(1)
    return int((a != b).sum())


def report_pair(net, wrapper, seeds, wam: dict, wam_tests: dict, dc: dict, dc_tests: dict, loads) -> None:
    dct = {k: (_nchw(v) if k in ("inputs", "origins") else v) for k, v in dc_tests.items()}
    timing = Timing(tuple(wam["runs_s"]))
    n = wam["tests"]
    rates = sorted(n / r for r in timing.runs)
    wam_rate = f"{n / timing.median:.2f} tests/s ({rates[0]:.2f}-{rates[-1]:.2f})" if n else "no test"
    print(f"wamival      : {wam['iterations']} iterations, {n} tests, {wam_rate}; {timing.format('s')} "
          f"per run; criterion built in {wam['build_s']:.2f} s; repeats identical: "
          f"{wam['repeats_identical']}; load {loads[0]} -> {loads[1]}")
    m = len(dct["adversarial"])
    gaps = np.diff([0.0, *dc["found_after_s"]])
    rate = f"{m / dc['run_s']:.4f} tests/s" if dc["run_s"] > 0 and m else "no test"
    spread = (f" (one run; s between tests: median {np.median(gaps):.1f}, {gaps.min():.1f}-{gaps.max():.1f})"
              if m else "")
    print(f"DeepConcolic : {dc['iterations']} iterations, {m} tests, {rate}{spread}; search "
          f"{dc['run_s']:.0f} s after {dc['setup_s']:.0f} s of setup (model load, encoding); "
          f"load {loads[1]} -> {loads[2]}")
    if m:
        dist = np.abs(dct["inputs"] - dct["origins"]).reshape(m, -1).max(1)
        print(f"               its tests' L_inf distance to their origin: {dist.min():.4f}-{dist.max():.4f}")
    if n and dc["run_s"] > 0:
        print(f"tests per second, wamival / DeepConcolic: {(n / timing.median) / (m / dc['run_s']):.0f}x"
              if m else "tests per second, wamival / DeepConcolic: DeepConcolic found no test")
    print(f"adversarial  : wamival {wam['adversarial']} (PyTorch re-check "
          f"{_adversarial_torch(net, wam_tests['inputs'], wam_tests['origins'])}); DeepConcolic "
          f"{dc['adversarial']} (PyTorch re-check {_adversarial_torch(net, dct['inputs'], dct['origins'])})")
    print(f"peak memory  : wamival {wam['peak_rss_mb']:.0f} MB; DeepConcolic {dc['peak_rss_mb']:.0f} MB "
          "(peak RSS of each tool's process; DeepConcolic's CBC solver processes not counted)")
    at_dc = [h for h in wam["history"] if h["iteration"] <= max(dc["iterations"], 1)]
    within = [h for h in wam["history"] if h["seconds"] <= dc["run_s"]] or wam["history"][:1]
    own_dc = dc["coverage"]
    print(f"coverage, own definitions: wamival {wam['criterion']} {100 * wam['coverage']['ratio']:.3f} % "
          f"after {wam['iterations']} iterations ({100 * at_dc[-1]['ratio']:.3f} % after "
          f"{at_dc[-1]['iteration']}, "
          f"DeepConcolic's count; {100 * within[-1]['ratio']:.3f} % within its search time); DeepConcolic "
          + (f"{100 * own_dc['ratio']:.3f} % ({own_dc['covered']:.0f} of {own_dc['total']}; "
             f"{100 * dc['initial_coverage']['ratio']:.3f} % from its seeds)" if own_dc else "n/a"))
    ws, ds = (wamival_scores(wrapper, seeds, t["inputs"], t["origins"]) for t in (wam_tests, dct))
    for key in ws:
        print(f"  scored by {key:22s}: wamival's tests {ws[key]:>24s}; DeepConcolic's {ds[key]:>24s}")
    wn = dc_nc(net, np.concatenate([seeds, wam_tests["inputs"]]))
    dn = dc_nc(net, np.concatenate([seeds, dct["inputs"]]))
    print(f"  scored by DeepConcolic nc (pre-act >= 0): wamival's tests {100 * wn[0] / wn[1]:.3f} %; "
          f"DeepConcolic's {100 * dn[0] / dn[1]:.3f} %" + (f" (its own count: {100 * own_dc['ratio']:.3f} %)"
                                            if own_dc and dc["criterion"] == "nc" else ""))


if __name__ == "__main__":
    main()
