#!/usr/bin/env python3
"""Detector throughput: the full pipeline (registration to detections) against the reference baseline.

One run measures, on the same frames and under the same load:

- the reference-style baseline ``../shared/bench/reference_candidates.py`` (SIFT registration, L float
  warps with per-template brightness compensation, float64 median, scikit-image labelling; it stops at
  candidates, so it is the cheaper side), on a central crop of at most ``--reference-max-mpx``;
- the package's detector in each precision of ``--precisions``: seconds per frame of each stage and
  its share, peak extra memory (resident set size sampled every 5 ms above the level with the frames
  loaded);
- for each CNN: GFLOP/s (multiply-adds x 2 per window, counted from the layers, times the windows it
  ran on, over the seconds of the network alone) as a fraction of this machine's GEMM rate in the same
  precision (a square matmul timed in the same run with the same threads);
- optionally (``--backends``) each CNN on a fixed batch under the package's path, eager autocast,
  TorchScript freezing and ``torch.compile``, the measurement behind the choice of the inference path;
  (``--batch-sweep``) the package's networks at several batch sizes, behind ``cnn.batch_size``.

Every figure is the median of the timed frames (``--timed``, >= 5 by default) after the warm-up, with
the min-max spread. The last line is ``full pipeline: X Mpx/s = R x the reference baseline`` for the
last preset and precision with the default configuration (``--variant`` legs are printed before it).

    python bench/detect_throughput.py [--presets default,wpafb,pan12000x10000] [--timed 5]
        [--precisions fp32,bf16] [--variant 'registration.max_features=1000']
        [--threads 2] [--backends] [--batch-sweep]
"""

from __future__ import annotations

import argparse
import copy
import importlib.util
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "bench" / "reference_candidates.py"
STAGES = ("registration", "background", "candidates", "windows", "dr", "lp", "refine")


def _load_reference():
    if not REFERENCE.is_file():
        raise SystemExit(f"baseline {REFERENCE} is absent; it lives in ../shared/bench beside the checkout")
    spec = importlib.util.spec_from_file_location("reference_candidates", REFERENCE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _rss() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class PeakMemory:
    """Peak resident set size above the level at entry, sampled in a thread."""

    def __enter__(self) -> PeakMemory:
        self.base = _rss()
        self.peak = self.base
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss())
            time.sleep(0.005)

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss())

    @property
    def extra_mb(self) -> float:
        return (self.peak - self.base) / 2**20


def spread(values: list[float]) -> str:
    """``median [min-max]`` of a list of figures."""
    return f"{np.median(values):.3g} [{min(values):.3g}-{max(values):.3g}]"


def network_flops(layers, input_shape: tuple[int, ...]) -> float:
    """FLOP of one input through ``layers`` (2 per multiply-add of each Conv2d and Linear)."""
    import torch

    total = 0.0

    def hook(module, inputs, output) -> None:
        nonlocal total
        if isinstance(module, torch.nn.Conv2d):
            k = module.kernel_size[0] * module.kernel_size[1] * module.in_channels // module.groups
            total += 2.0 * output[0].numel() * k
        elif isinstance(module, torch.nn.Linear):
            total += 2.0 * module.in_features * module.out_features

    handles = [m.register_forward_hook(hook) for m in layers.modules()
               if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear))]
    with torch.inference_mode():
        was = layers.training
        layers.eval()
        layers(torch.zeros((1, *input_shape)))
        layers.train(was)
    for h in handles:
        h.remove()
    return total


def gemm_rate(precision: str, size: int = 2048, repeat: int = 5) -> list[float]:
    """GFLOP/s of ``size``-square matmuls in ``precision``, one figure per repeat (after a warm-up)."""
    import torch

    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    gen = torch.Generator().manual_seed(0)
    a = torch.rand(size, size, generator=gen).to(dtype)
    b = torch.rand(size, size, generator=gen).to(dtype)
    a @ b
    rates = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        a @ b
        rates.append(2.0 * size**3 / (time.perf_counter() - t0) / 1e9)
    return rates


def run_ours(frames: list[np.ndarray], warm: int, precision: str, overrides: tuple[str, ...] = ()) -> dict:
    from wamival.config import Config
    from wamival.detect.models import load_default_models
    from wamival.detect.pipeline import Detector

    config = Config().with_overrides([f"cnn.precision={precision}", *overrides])
    det = Detector(config, load_default_models())
    for f in frames[:warm]:
        det.step(f)
    per_frame, stages = [], {k: [] for k in STAGES}
    windows = {"dr": 0, "lp": 0}
    n_det = 0
    with PeakMemory() as mem:
        for f in frames[warm:]:
            t0 = time.perf_counter()
            rec = det.step(f)
            per_frame.append(time.perf_counter() - t0)
            n_det += len(rec.detections)
            windows["dr"] += len(rec.dr_windows)
            windows["lp"] += len(rec.lp_windows)
            for k in STAGES:
                stages[k].append(rec.timings.get(k, 0.0))
    return {"per_frame": per_frame, "stages": stages, "windows": windows, "mem_mb": mem.extra_mb,
            "outputs": n_det}


def run_reference(ref, frames: list[np.ndarray], warm: int, templates: int) -> dict:
    base = ref.ReferenceCandidates(templates=templates)
    for f in frames[:warm]:
        base.step(f)
    per_frame, n = [], 0
    with PeakMemory() as mem:
        for f in frames[warm:]:
            t0 = time.perf_counter()
            out = base.step(f)
            per_frame.append(time.perf_counter() - t0)
            n += 0 if out is None else len(out)
    return {"per_frame": per_frame, "mem_mb": mem.extra_mb, "outputs": n}


def _central_crop(shape: tuple[int, int], max_mpx: float) -> tuple[slice, slice]:
    h, w = shape
    if h * w <= max_mpx * 1e6:
        return slice(0, h), slice(0, w)
    f = (max_mpx * 1e6 / (h * w)) ** 0.5
    ch, cw = int(h * f), int(w * f)
    return slice((h - ch) // 2, (h - ch) // 2 + ch), slice((w - cw) // 2, (w - cw) // 2 + cw)


SPARSE_PER_MPX = 2.5  # one vehicle per 0.4 Mpx
DENSE_PER_MPX = 117.0  # a real WPAFB 2009 frame: about 14,000 N_dr windows in 120 Mpx


def panning_frames(width: int, height: int, n: int, step: int = 40, seed: int = 0,
                   per_mpx: float = SPARSE_PER_MPX) -> list[np.ndarray]:
    """Crops of one textured ground panning ``step`` px per frame, with bright 8x4 px vehicles moving on it.

    Smooth blobs plus fine detail (grey levels ~60..190) and ``per_mpx`` vehicles per Mpx, so that
    every stage runs (registration, the L warps, the border strips, candidates, both CNNs) on frames
    of any size without the scene renderer (which takes minutes per 120 Mpx frame).
    """
    import cv2

    rng = np.random.default_rng(seed)
    w = width + step * n
    coarse = cv2.resize(rng.normal(0, 1, (height // 16 + 2, w // 16 + 2)).astype(np.float32), (w, height),
                        interpolation=cv2.INTER_CUBIC)
    ground = np.clip(125 + 25 * coarse + rng.normal(0, 6, (height, w)).astype(np.float32), 0, 255)
    ground = ground.astype(np.uint8)
    count = max(50, round(width * height * per_mpx / 1e6))
    cars = rng.uniform([0, 0], [w - 8, height - 4], (count, 2)).astype(int)
    out = []
    for t in range(n):
        img = ground[:, step * t:step * t + width].copy()
        for x, y in cars:
            x = x + 3 * t - step * t
            if 0 <= x < width - 8 and 0 <= y < height - 4:
                img[y:y + 4, x:x + 8] = 230
        out.append(img)
    return out


def median_bench(shape: tuple[int, int], n: int = 5, repeat: int = 5) -> tuple[list[float], float]:
    """Seconds of the uint8 median network (each repeat) and of one ``np.median`` of the float stack."""
    from wamival.detect.background import median_uint8

    stack = np.random.default_rng(0).integers(0, 256, (n, *shape), dtype=np.uint8)
    ours = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        median_uint8(stack)
        ours.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    np.median(stack.astype(np.float64), axis=0)
    return ours, time.perf_counter() - t0


def _interleaved(candidates: list[tuple], repeat: int) -> list[tuple[str, list[float], float]]:
    """Time ``(label, f, x)`` candidates in rounds (each once per round, so a change of load hits all).

    Returns each label with its ``repeat`` times in ms (after two warm-up calls) and its first call's
    seconds (which includes any compilation).
    """
    first = {}
    for label, f, x in candidates:
        t0 = time.perf_counter()
        f(x)
        first[label] = time.perf_counter() - t0
        f(x)
    times: dict[str, list[float]] = {label: [] for label, _, _ in candidates}
    for _ in range(repeat):
        for label, f, x in candidates:
            t0 = time.perf_counter()
            f(x)
            times[label].append(1e3 * (time.perf_counter() - t0))
    return [(label, times[label], first[label]) for label, _, _ in candidates]


def backend_table(precisions: list[str], repeat: int = 7) -> None:
    """Each CNN on one fixed batch: the package's path against the alternatives of issue 11.

    fp32: the trained network (the package), TorchScript freeze, ``torch.compile``. bf16: the
    package's fused oneDNN chain, the folded channels-last network under autocast, TorchScript freeze
    and ``torch.compile`` (inductor, weights frozen) of the folded network with bfloat16 weights.
    """
    import torch
    import torch._inductor.config as inductor_config

    from wamival.detect.inference import InferenceNets, fold_batch_norm
    from wamival.detect.models import load_default_models

    inductor_config.freezing = True
    models = load_default_models()
    rng = np.random.default_rng(0)
    print("CNN backends on a fixed batch (median [min-max] ms of", repeat, "rounds after 2 warm-up calls; "
          "each round calls every backend once)")
    for name, net, batch in (("N_dr", "dr", 512), ("N_lp", "lp", 64)):
        size = getattr(models, net).window
        x8 = rng.integers(0, 256, (batch, models.n_previous + 1, size, size), dtype=np.uint8)
        x = (torch.from_numpy(x8).float() / 255.0).contiguous(memory_format=torch.channels_last)
        grey = torch.from_numpy(x8).to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
        for precision in precisions:
            package = InferenceNets(models, precision=precision, device="cpu")._net(net)
            if precision == "fp32":
                plain, x_plain = package, x
                candidates = [("package (eager)", package, x)]
            else:
                folded = fold_batch_norm(getattr(models, net).layers).to(memory_format=torch.channels_last)
                plain, x_plain = copy.deepcopy(folded).to(torch.bfloat16), x.to(torch.bfloat16)

                def autocast(t, folded=folded):
                    with torch.autocast("cpu", dtype=torch.bfloat16):
                        return folded(t)

                candidates = [("package (oneDNN)", package, grey), ("autocast eager", autocast, x)]
            with torch.inference_mode():
                scripted = torch.jit.freeze(torch.jit.trace(copy.deepcopy(plain).eval(), x_plain))
                compiled = torch.compile(copy.deepcopy(plain))
                candidates += [("torchscript", scripted, x_plain), ("torch.compile", compiled, x_plain)]
                for label, times, first in _interleaved(candidates, repeat):
                    print(f"  {name} {precision} batch {batch} {label:17s} {spread(times)} ms  (first call "
                          f"{first:.1f} s)", flush=True)


def batch_sweep(precision: str, repeat: int = 5) -> None:
    """The package's networks over fixed windows in batches of several sizes (``cnn.batch_size``,
    ``cnn.lp_batch_size``), each as GFLOP/s and as a fraction of a GEMM timed in the same rounds."""
    import torch

    from wamival.detect.cnn import DetectionRefinementNet, LocationPredictionNet
    from wamival.detect.inference import InferenceNets
    from wamival.detect.models import load_default_models

    models = load_default_models()
    nets = InferenceNets(models, precision=precision, device="cpu")
    rng = np.random.default_rng(0)
    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    ga, gb = (torch.rand(2048, 2048, generator=torch.Generator().manual_seed(s)).to(dtype) for s in (0, 1))
    print(f"batch size, {precision} (median [min-max] ms for all windows, {repeat} rounds; each round times "
          "every size and a 2048^3 GEMM in the same precision)")
    plan = (("dr", 2048, (64, 128, 256, 512, 1024, 2048)), ("lp", 256, (8, 16, 32, 64, 128, 256)))
    for net, total, sizes in plan:
        layers = (DetectionRefinementNet() if net == "dr" else LocationPredictionNet()).layers
        size = getattr(models, net).window
        flop = network_flops(layers, (models.n_previous + 1, size, size)) * total
        x8 = rng.integers(0, 256, (total, models.n_previous + 1, size, size), dtype=np.uint8)
        run = nets.dr_prob if net == "dr" else nets.lp_heatmaps
        times: dict[object, list[float]] = {b: [] for b in (*sizes, "gemm")}
        with torch.inference_mode():
            ga @ gb
            for b in sizes:
                run(x8, batch_size=b)
            for _ in range(repeat):
                for b in (*sizes, "gemm"):
                    t0 = time.perf_counter()
                    if b == "gemm":
                        ga @ gb
                    else:
                        run(x8, batch_size=b)
                    times[b].append(time.perf_counter() - t0)
        gemm = 2.0 * 2048**3 / float(np.median(times["gemm"])) / 1e9
        print(f"  GEMM {precision} in these rounds: {gemm:.0f} GFLOP/s")
        for b in sizes:
            rate = flop / float(np.median(times[b])) / 1e9
            ms = spread([1e3 * t for t in times[b]])
            print(f"  N_{net} {total} windows in batches of {b:4d}: {ms} ms, {rate:.0f} GFLOP/s = "
                  f"{100 * rate / gemm:.0f} % of the GEMM")


def candidates_bench(width: int, height: int, repeat: int = 5) -> None:
    """The candidates stage on one ``panning_frames`` frame: the package against the full-frame baseline.

    Baseline: the valid region applied by boolean indexing and the whole mask labelled (what
    ``find_candidates`` did before); the package labels only the occupied rows and columns. The two
    alternate, and must give the same blobs.
    """
    import cv2

    from wamival.config import Config
    from wamival.detect.candidates import connected_components, difference_mask
    from wamival.detect.pipeline import FrontEnd

    config = Config()
    frames = panning_frames(width, height, config.background.n_frames + 1)
    image = frames[-1]
    front = FrontEnd(config)
    for f in frames[:-1]:
        front.step(f)
    captured = {}
    update = front.background.update

    def capture(img, hom):
        captured["r"] = update(img, hom)
        return captured["r"]

    front.background.update = capture
    front.step(image)
    r, cand = captured["r"], config.candidates

    def baseline():
        _, mask = cv2.threshold(cv2.absdiff(image, r.background), cand.threshold, 1, cv2.THRESH_BINARY)
        mask[~r.valid] = 0
        if cand.opening > 1:
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((cand.opening, cand.opening), np.uint8))
        if cand.closing > 1:
            mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((cand.closing, cand.closing), np.uint8))
        n, _, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_32S)
        return stats[1:n], centroids[1:n]

    def package():
        return connected_components(difference_mask(image, r.background, r.valid, config=cand))

    want, got = baseline(), package()
    if not all(np.array_equal(a, b) for a, b in zip(want, got, strict=True)):
        raise SystemExit("candidates bench: the package's blobs differ from the baseline's")
    times: dict[str, list[float]] = {"full-frame labelling (before)": [], "occupied lines (package)": []}
    for _ in range(repeat):
        for label, f in zip(times, (baseline, package), strict=True):
            t0 = time.perf_counter()
            f()
            times[label].append(time.perf_counter() - t0)
    print(f"candidates stage on a {width}x{height} panning frame ({len(got[0])} blobs), {repeat} interleaved "
          f"repeats, load average {os.getloadavg()[0]:.1f}:")
    for label, v in times.items():
        print(f"  {label}: {spread(v)} s")


def _preset_frames(name: str, n: int, seed: int, make_scene) -> list[np.ndarray]:
    for prefix, per_mpx in (("pan", SPARSE_PER_MPX), ("dense", DENSE_PER_MPX)):
        if name.startswith(prefix):
            width, height = (int(v) for v in name[len(prefix):].lower().split("x"))
            return panning_frames(width, height, n, seed=seed, per_mpx=per_mpx)
    return [f.image for f in make_scene(name, seed=seed, frames=n)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", default="default,wpafb",
                    help="comma-separated scene presets ('' for none), or panWIDTHxHEIGHT (e.g. "
                         "pan12000x10000: panning_frames, a WPAFB-size frame without the scene renderer, "
                         f"{SPARSE_PER_MPX:g} vehicles per Mpx) or denseWIDTHxHEIGHT ({DENSE_PER_MPX:g} per "
                         "Mpx, the N_dr windows of a real WPAFB frame)")
    ap.add_argument("--variant", default="", metavar="KEY=VALUE[;KEY=VALUE]",
                    help="also run the last precision with these config overrides (e.g. "
                         "'registration.max_features=1000'), in the same run, against the same baseline")
    ap.add_argument("--timed", type=int, default=5, help="timed frames after the warm-up (the repeats)")
    ap.add_argument("--precisions", default="fp32,bf16")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--backends", action="store_true", help="also time the CNN backends (eager, "
                    "TorchScript, torch.compile) on a fixed batch")
    ap.add_argument("--candidates-frame", metavar="WxH", help="also time the candidates stage on one "
                    "panning frame of this size against full-frame labelling")
    ap.add_argument("--batch-sweep", action="store_true", help="also time the package's networks at "
                    "several batch sizes (cnn.batch_size)")
    ap.add_argument("--reference-max-mpx", type=float, default=25.0,
                    help="run the baseline on a central crop of at most this many Mpx (its SIFT doubles "
                         "the frame first: a full 120 Mpx frame needs well over 10 GB)")
    args = ap.parse_args(argv)
    from wamival.cli import OMP_WAIT_POLICY

    os.environ.setdefault("OMP_WAIT_POLICY", OMP_WAIT_POLICY)  # as the CLI runs, before torch loads

    import cv2
    import torch

    from wamival.config import BackgroundConfig, CNNConfig
    from wamival.detect.cnn import DetectionRefinementNet, LocationPredictionNet
    from wamival.scene.synthetic import make_scene

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    precisions = args.precisions.split(",")
    ref = _load_reference()
    warm = BackgroundConfig().n_frames
    cnn = CNNConfig()
    flop = {"dr": network_flops(DetectionRefinementNet().layers, (cnn.n_previous + 1, cnn.dr_window,
                                                                  cnn.dr_window)),
            "lp": network_flops(LocationPredictionNet().layers, (cnn.n_previous + 1, cnn.lp_window,
                                                                 cnn.lp_window))}
    print(f"detector throughput: {args.threads} threads, {args.timed} timed frames after {warm} warm-up "
          f"frames, seed {args.seed}; torch {torch.__version__}, {os.cpu_count()} CPUs seen")
    print(f"CNN cost per window: N_dr {flop['dr'] / 1e6:.1f} MFLOP, N_lp {flop['lp'] / 1e6:.1f} MFLOP")
    if args.backends:
        backend_table(precisions)
    if args.batch_sweep:
        for precision in precisions:
            batch_sweep(precision)
    if args.candidates_frame:
        candidates_bench(*(int(v) for v in args.candidates_frame.lower().split("x")))
    summary = []
    for name in filter(None, args.presets.split(",")):
        frames = _preset_frames(name, warm + args.timed, args.seed, make_scene)
        mpx = frames[0].size / 1e6
        crop = _central_crop(frames[0].shape, args.reference_max_mpx)
        ref_frames = [f[crop] for f in frames]
        base = run_reference(ref, ref_frames, warm, templates=warm)
        del ref_frames
        ref_mpx = (crop[0].stop - crop[0].start) * (crop[1].stop - crop[1].start) / 1e6
        b_rates = [ref_mpx / s for s in base["per_frame"]]
        b_rate = float(np.median(b_rates))
        where = "" if ref_mpx == mpx else f" (central {crop[0].stop - crop[0].start}x" \
                                          f"{crop[1].stop - crop[1].start} crop)"
        print(f"\n{name} {frames[0].shape[1]}x{frames[0].shape[0]}: reference baseline{where}: "
              f"{spread(b_rates)} Mpx/s, {spread(base['per_frame'])} s/frame, extra "
              f"{base['mem_mb']:.0f} MB, {base['outputs']} candidates")
        legs = [(precision, ()) for precision in precisions]
        if args.variant:
            legs.append((precisions[-1], tuple(filter(None, args.variant.split(";")))))
        for precision, overrides in legs:
            label = precision + "".join(f" {o}" for o in overrides)
            gemm = gemm_rate(precision)
            ours = run_ours(frames, warm, precision, overrides)
            rates = [mpx / s for s in ours["per_frame"]]
            rate = float(np.median(rates))
            print(f"  wamival {label}: {spread(rates)} Mpx/s, {spread(ours['per_frame'])} s/frame, "
                  f"{rate / b_rate:.1f} x the baseline, extra {ours['mem_mb']:.0f} MB, {ours['outputs']} "
                  "detections")
            total = sum(float(np.median(v)) for v in ours["stages"].values())
            print(f"    {'stage':13s} {'s/frame median [min-max]':28s} share")
            for k in STAGES:
                med = float(np.median(ours["stages"][k]))
                print(f"    {k:13s} {spread(ours['stages'][k]):28s} {100 * med / total:4.0f} %")
            g = float(np.median(gemm))
            print(f"    GEMM {precision} (2048^3 matmul): {spread(gemm)} GFLOP/s")
            for net in ("dr", "lp"):
                seconds = sum(ours["stages"][net])
                n = ours["windows"][net]
                if n == 0 or seconds == 0:
                    print(f"    N_{net}: no windows")
                    continue
                gf = flop[net] * n / seconds / 1e9
                print(f"    N_{net}: {n} windows, {gf:.1f} GFLOP/s = {100 * gf / g:.0f} % of the GEMM rate")
            summary.append((name, label, rate, rate / b_rate))
        ours_med, np_med = median_bench(frames[0].shape)
        print(f"  median of 5 frames: uint8 network {spread([1e3 * t for t in ours_med])} ms, np.median "
              f"of the float stack {1e3 * np_med:.0f} ms ({np_med / float(np.median(ours_med)):.0f}x)")
        del frames
    if not summary:  # --presets "": only the optional measurements above
        return 0
    print()
    for name, label, rate, ratio in summary:
        print(f"{name} {label} full pipeline: {rate:.2f} Mpx/s = {ratio:.1f} x the reference baseline")
    name, label, rate, ratio = [leg for leg in summary if " " not in leg[1]][-1]  # the defaults
    print(f"full pipeline: {rate:.2f} Mpx/s = {ratio:.1f} x the reference baseline")
    return 0


if __name__ == "__main__":
    sys.exit(main())
