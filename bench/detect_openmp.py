#!/usr/bin/env python3
"""The CNNs under OpenMP wait policies and thread counts (why the CLI sets ``OMP_WAIT_POLICY=PASSIVE``).

OpenMP reads its wait policy once, when PyTorch loads it, so each setting runs in its own child
process; the children alternate (ACTIVE, PASSIVE, ACTIVE, ...) so that both see the same load. Each
child times N_dr on ``--dr-windows`` windows and N_lp on ``--lp-windows`` in the package's path for
``--precision`` and prints one line; the parent prints the median [min-max] over ``--repeats``
children per setting (each child's figure is itself the median of 3 calls after a warm-up call).

    python bench/detect_openmp.py [--precision bf16] [--repeats 5] [--threads 1,2]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

POLICIES = ("ACTIVE", "PASSIVE")


def child(precision: str, threads: int, dr_windows: int, lp_windows: int) -> dict[str, float]:
    import torch

    from wamival.detect.inference import InferenceNets
    from wamival.detect.models import load_default_models

    torch.set_num_threads(threads)
    models = load_default_models()
    nets = InferenceNets(models, precision=precision, device="cpu")
    rng = np.random.default_rng(0)
    out = {}
    for name, run, n, size in (("dr", nets.dr_prob, dr_windows, models.dr.window),
                               ("lp", nets.lp_heatmaps, lp_windows, models.lp.window)):
        x = rng.integers(0, 256, (n, models.n_previous + 1, size, size), dtype=np.uint8)
        run(x)
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            run(x)
            times.append(time.perf_counter() - t0)
        out[name] = float(np.median(times))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--precision", default="bf16")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--dr-windows", type=int, default=512)
    ap.add_argument("--lp-windows", type=int, default=64)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.precision, int(args.threads), args.dr_windows, args.lp_windows)))
        return 0
    settings = [(p, int(t)) for t in args.threads.split(",") for p in POLICIES]
    results: dict[tuple[str, int], list[dict[str, float]]] = {s: [] for s in settings}
    for _ in range(args.repeats):
        for policy, threads in settings:
            cmd = [sys.executable, __file__, "--child", "--precision", args.precision,
                   "--threads", str(threads), "--dr-windows", str(args.dr_windows),
                   "--lp-windows", str(args.lp_windows)]
            done = subprocess.run(cmd, capture_output=True, text=True, check=True,
                                  env={**os.environ, "OMP_WAIT_POLICY": policy})
            results[(policy, threads)].append(json.loads(done.stdout.strip().splitlines()[-1]))
    load = os.getloadavg()
    print(f"CNNs by OpenMP wait policy, {args.precision}, {args.repeats} child processes per setting; "
          f"load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}")
    for (policy, threads), runs in results.items():
        cells = []
        for net, n in (("dr", args.dr_windows), ("lp", args.lp_windows)):
            ms = [1e3 * r[net] for r in runs]
            cells.append(f"N_{net} {n} windows {np.median(ms):.0f} [{min(ms):.0f}-{max(ms):.0f}] ms")
        print(f"  {policy:7s} {threads} threads: " + ", ".join(cells))
    return 0


if __name__ == "__main__":
    sys.exit(main())
