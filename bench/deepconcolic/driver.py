"""The DeepConcolic side of ``bench/dnntest_vs_deepconcolic.py``; runs in DeepConcolic's own virtual
environment (TensorFlow 2.15, PuLP, ART), never in wamival's, and imports nothing of wamival.

    python driver.py keras WORK     # build the Keras twin of the exported N_dr, check it, save WORK/ndr.h5
    python driver.py run WORK OUT --criterion nc|ssc|ssclp --epsilon E --iterations N --cap S

``keras`` reads ``WORK/ndr_export.npz`` (layer list and BN-folded weights in Keras layout, reference
logits from PyTorch), builds the network as DeepConcolic needs it (linear Conv2D / Dense layers followed
by separate ``Activation('relu')`` layers: its nc reads a conv or dense layer's own output as the
pre-activation) and writes ``WORK/keras_check.json`` with the largest logit difference.

``run`` drives DeepConcolic's own engine in process (``main.deepconcolic``, the function its CLI calls)
on the seeds ``WORK/seeds_nhwc.npy`` with labels ``WORK/seeds_labels.npy``, every seed used once
(``--init``), L_inf with norm factor E, seeded; a wall-clock cap ends the run the way Ctrl-C does (its
engine keeps what it found). Every test it reports is kept as float arrays with its origin and the time
it was found (``OUT/tests.npz``); ``OUT/result.json`` holds its coverage (its own definition), the
numbers of tests and adversarial examples, the times and the peak memory.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import signal
import sys
import time
from pathlib import Path

import numpy as np


def _dc_path() -> Path:
    return Path(os.environ["DEEPCONCOLIC_HOME"]) / "deepconcolic"


def build_keras(spec: list[dict], weights: dict[str, np.ndarray], final_activation: str | None):
    from tensorflow import keras

    layers = keras.layers
    model = keras.Sequential(name="ndr_folded")
    model.add(keras.Input(shape=tuple(spec[0]["input_shape"])))
    for i, lay in enumerate(spec):
        last = i == len(spec) - 1
        if lay["kind"] == "conv":
            model.add(layers.Conv2D(lay["filters"], lay["kernel"], padding="same", name=lay["name"]))
        elif lay["kind"] == "dense":
            model.add(layers.Dense(lay["units"], activation=final_activation if last else None,
                                   name=lay["name"]))
        elif lay["kind"] == "relu":
            model.add(layers.Activation("relu", name=lay["name"]))
        elif lay["kind"] == "maxpool":
            model.add(layers.MaxPooling2D(lay["size"], name=lay["name"]))
        elif lay["kind"] == "flatten":
            model.add(layers.Flatten(name=lay["name"]))
        else:
            raise ValueError(f"layer {lay['name']}: kind {lay['kind']!r} has no Keras twin here")
        if lay["kind"] in ("conv", "dense"):
            name = lay["name"]
            model.get_layer(name).set_weights([weights[f"{name}.w"], weights[f"{name}.b"]])
    return model


def keras_step(work: Path) -> None:
    data = np.load(work / "ndr_export.npz")
    spec = json.loads(str(data["spec"]))
    weights = {k: data[k] for k in data.files}
    x = data["check_nhwc"]
    linear = build_keras(spec, weights, None)
    logits = linear.predict(x, verbose=0, batch_size=256)
    diff = float(np.abs(logits - data["check_logits"]).max())
    agree = float((logits.argmax(1) == data["check_logits"].argmax(1)).mean())
    # DeepConcolic's oracle compares arg-max labels; softmax on the last layer, as its examples have
    model = build_keras(spec, weights, "softmax")
    model.compile(loss="categorical_crossentropy", optimizer="sgd")
    model.save(work / "ndr.h5")
    (work / "keras_check.json").write_text(json.dumps(
        {"inputs": int(len(x)), "max_abs_logit_diff": diff, "argmax_agreement": agree,
         "seed_labels": model.predict(np.load(work / "seeds_nhwc.npy"), verbose=0).argmax(1).tolist()}))


class _Recorder:
    """DeepConcolic's ``save_input_func``: keeps each saved array by name, with the time it came."""

    def __init__(self) -> None:
        self.arrays: dict[str, np.ndarray] = {}
        self.times: dict[str, float] = {}

    def __call__(self, im, name, directory=None, log=None) -> None:
        self.arrays[name] = np.array(im, dtype=np.float32)
        self.times[name] = time.perf_counter()


_SAVED = re.compile(r"^(\d+)-(ok|adv|original|diff)-")


def _tests_of(rec: _Recorder) -> dict[str, np.ndarray]:
    """Tests in the order found: saved as ``{n}-ok-{label}`` / ``{n}-adv-{label}`` beside their origin
    ``{n}-original-{label}`` (see DeepConcolic's ``engine.Report``)."""
    by_kind: dict[str, dict[int, str]] = {}
    for name in rec.arrays:
        m = _SAVED.match(name)
        if m:
            by_kind.setdefault(m.group(2), {})[int(m.group(1))] = name
    found = sorted([(n, name, "ok") for n, name in by_kind.get("ok", {}).items()]
                   + [(n, name, "adv") for n, name in by_kind.get("adv", {}).items()])
    if not found:
        return {"inputs": np.zeros((0,)), "origins": np.zeros((0,)), "adversarial": np.zeros(0, bool),
                "found_at": np.zeros(0)}
    origins = by_kind["original"]
    return {
        "inputs": np.stack([rec.arrays[name] for _, name, _ in found]),
        "origins": np.stack([rec.arrays[origins[n]] for n, _, _ in found]),
        "adversarial": np.array([kind == "adv" for _, _, kind in found]),
        "found_at": np.array([rec.times[name] for _, name, _ in found]),
    }


def run_step(work: Path, out: Path, criterion: str, epsilon: float, iterations: int, cap: float,
             seed: int) -> None:
    t_start = time.perf_counter()
    work, out = work.resolve(), out.resolve()  # before moving into DeepConcolic's folder
    out.mkdir(parents=True, exist_ok=True)
    os.chdir(_dc_path())
    sys.path.insert(0, str(_dc_path()))
    import datasets
    import engine as dc_engine
    from bounds import UniformBounds
    from utils import dataset_dict, load_model, test_objectt
    from utils_funcs import rng_seed
    from utils_io import OutputDir

    seeds = np.load(work / "seeds_nhwc.npy").astype("float32")
    labels = np.load(work / "seeds_labels.npy").astype(int)
    datasets.register_dataset("ndr", lambda **_: ((seeds, labels), (seeds, labels), seeds.shape[1:], "image",
                                                  ["not-vehicle", "vehicle"]))
    if criterion == "ssc":
        import ssc
        # its FGSM draws eps from [2/3 EPS_MAX, EPS_MAX] (0.3 upstream) and its oracle then rejects
        # tests beyond the norm factor: searching within the same epsilon as the other tool
        ssc.EPS_MAX = epsilon
    from main import deepconcolic

    run_started: list[float] = []
    original_run = dc_engine.Engine.run

    def timed_run(self, *a, **k):
        run_started.append(time.perf_counter())
        return original_run(self, *a, **k)

    dc_engine.Engine.run = timed_run
    initial: list = []
    original_init = dc_engine.Engine._initialize_search

    def recorded_init(self, *a, **k):
        done = original_init(self, *a, **k)
        initial.append(self.criterion.coverage())
        return done

    dc_engine.Engine._initialize_search = recorded_init

    def on_alarm(signum, frame):
        raise KeyboardInterrupt  # its engine loop ends on Ctrl-C and keeps its tests

    signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(max(1, int(cap)))
    rng_seed(seed)
    dd = dataset_dict("ndr")
    dnn = load_model(str(work / "ndr.h5"))
    test_object = test_objectt(dnn, dd["train_data"], dd["test_data"])
    test_object.cond_ratio = 0.01
    test_object.postproc_inputs = dd["postproc_inputs"]
    test_object.top_classes = 1
    test_object.inp_ub = 1
    rec = _Recorder()
    interrupted_in_setup = False
    engine = report = None
    try:
        engine, report = deepconcolic(
            criterion, "linf", test_object,
            report_args={"outdir": OutputDir(str(out / "dc"), log=False), "save_new_tests": True,
                         "save_input_func": rec, "amplify_diffs": False},
            norm_args={"factor": epsilon, "LB_hard": 1 / 255, "LB_noise": 1 / 10},
            engine_args={"custom_filters": []}, dbnc_spec={}, input_bounds=UniformBounds(0.0, 1.0),
            postproc_inputs=dd["postproc_inputs"], run_engine=True, initial_test_cases=len(seeds),
            max_iterations=iterations)
    except KeyboardInterrupt:
        interrupted_in_setup = True
    signal.alarm(0)
    t_end = time.perf_counter()
    tests = _tests_of(rec)
    cov = engine.criterion.coverage() if engine is not None else None

    def as_dict(c) -> dict | None:
        if c is None:
            return None
        return {"covered": float(c.c), "total": int(c.total), "ratio": float(c.as_prop)}
    np.savez(out / "tests.npz", **tests)
    self_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    steps = report.num_steps if report is not None else 0
    (out / "result.json").write_text(json.dumps({
        "criterion": criterion, "epsilon": epsilon, "iterations_asked": iterations, "cap_s": cap,
        "iterations": steps, "tests": int(len(tests["adversarial"])),
        "adversarial": int(np.sum(tests["adversarial"])),
        "coverage": as_dict(cov), "initial_coverage": as_dict(initial[0] if initial else None),
        "setup_s": (run_started[0] if run_started else t_end) - t_start,
        "run_s": t_end - run_started[0] if run_started else 0.0,
        "found_after_s": [float(t - run_started[0]) for t in tests["found_at"]] if run_started else [],
        "interrupted_in_setup": interrupted_in_setup,
        "peak_rss_mb": self_kb / 1024,
    }, indent=1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="step", required=True)
    k = sub.add_parser("keras")
    k.add_argument("work", type=Path)
    r = sub.add_parser("run")
    r.add_argument("work", type=Path)
    r.add_argument("out", type=Path)
    r.add_argument("--criterion", choices=("nc", "ssc", "ssclp"), required=True)
    r.add_argument("--epsilon", type=float, required=True)
    r.add_argument("--iterations", type=int, required=True)
    r.add_argument("--cap", type=float, required=True)
    r.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.step == "keras":
        keras_step(args.work)
    else:
        run_step(args.work, args.out, args.criterion, args.epsilon, args.iterations, args.cap, args.seed)


if __name__ == "__main__":
    main()
