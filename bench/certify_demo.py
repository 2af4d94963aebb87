"""The demo campaign with ``certify = true``: the fraction of runs decided at each attack budget.

The issue's aim: on the demo scene, at least 90 % of the runs decided (violated or certified) at
epsilon 0.1 and at a small epsilon such as 0.01. This runs the demo's campaign (``out/demo/campaign.toml``,
its replay cache copied so the demo's own is never touched) once per budget with ``certify = true`` and
prints, per budget, the violated / certified / unknown fractions, the decided fraction and why the
undecided runs stayed unknown (the first path over E, or the path limit), with the wall time per run.
``--targets N`` runs the first N of the demo's targets only.

``--direct`` runs the same runs without the campaign machinery, on the demo's replay cache as it is
(no store, no cache rebuild when the package's detector defaults moved since the demo was made), one
process per ``--workers`` slice of the targets.

``--from-store STORE`` instead certifies the runs of an existing campaign store made on the same scene
and cache (the demo's own ``out/demo/campaign/results.sqlite``, attacked at its budget): the attacks are
the store's, the verdicts are computed here (without the per-window radii, ``--radii`` to add them).

Run (after ``make demo``)::

    nice -n 10 python bench/certify_demo.py --demo out/demo --budgets 0.1 0.01 --workers 2
    nice -n 10 python bench/certify_demo.py --demo out/demo --from-store out/demo/campaign/results.sqlite
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import shutil
import tempfile
import time
from pathlib import Path

from wamival.campaign.campaign import prepare_campaign, run_campaign
from wamival.campaign.campaign_config import CampaignConfig
from wamival.campaign.executors import make_executor
from wamival.campaign.store import load_store
from wamival.config import Config


def _print(label: str, records: list, wall: float, detail: str) -> None:
    counts = collections.Counter(r.verdicts[0] for r in records)
    n = len(records)
    reasons = collections.Counter(
        r.extra["certify"]["reason"].split(":")[0] for r in records if r.verdicts[0] == "unknown")
    decided = counts["violated"] + counts["certified"]
    # runs violated by a real attack of the realiser, not by their own (route: worst path or search)
    moved = collections.Counter(
        r.extra["certify"]["realised"]["route"] for r in records
        if r.verdicts[0] == "violated" and not r.violated[0])
    print(f"{label}: {n} runs, violated {100 * counts['violated'] / n:.1f} %, certified "
          f"{100 * counts['certified'] / n:.1f} %, unknown {100 * counts['unknown'] / n:.1f} %: decided "
          f"{100 * decided / n:.1f} %; violated by the realiser's attack (not the run's own), by route: "
          f"{dict(moved)}; unknown because {dict(reasons)}; {wall:.0f} s wall "
          f"({wall / max(n, 1):.1f} s per run{detail})", flush=True)


def from_store(args: argparse.Namespace) -> None:
    import torch

    from wamival.campaign.campaign import campaign_run_config
    from wamival.certify.run import RunCertifier
    from wamival.certify.window import WindowCertifier
    from wamival.detect.models import load_default_models
    from wamival.validate.replay import ReplayCache

    torch.set_num_threads(1)
    base = CampaignConfig.from_toml(args.demo / "campaign.toml")
    config = campaign_run_config(Config(), base)
    cache = ReplayCache.load(args.demo / "campaign" / "cache", config=config)
    certifier = RunCertifier(cache, WindowCertifier(load_default_models(), config), config, radii=args.radii,
                             realise=not args.no_realise)
    with load_store(args.from_store) as store:
        records = [r for r in store.records() if r.ok]
    targets = sorted({r.key.target for r in records})[: args.targets or None]
    records = [r for r in records if r.key.target in targets]
    t0 = time.perf_counter()
    done = [certifier.certify(r) for r in records]
    budgets = sorted({r.key.attack_budget for r in done})
    for budget in budgets:
        _print(f"epsilon {budget:g} (attacks of {args.from_store})",
               [r for r in done if r.key.attack_budget == budget], time.perf_counter() - t0, ", 1 process")


def _direct_runs(args_tuple: tuple) -> list:
    demo, keys, radii = args_tuple
    import torch

    from wamival.campaign.campaign import campaign_run_config
    from wamival.certify.run import RunCertifier
    from wamival.certify.window import WindowCertifier
    from wamival.detect.models import load_default_models
    from wamival.validate.adversary import Adversary, make_strategy
    from wamival.validate.replay import ReplayCache
    from wamival.validate.test import run_test

    torch.set_num_threads(1)
    base = CampaignConfig.from_toml(demo / "campaign.toml")
    config = campaign_run_config(Config(), base)
    models = load_default_models()
    cache = ReplayCache.load(demo / "campaign" / "cache", config=config)
    certifier = RunCertifier(cache, WindowCertifier(models, config), config, radii=radii)
    wrappers: dict = {}
    out = []
    v = config.validate
    for key in keys:
        adversary = Adversary(models, config, key.norm, key.attack_budget, wrappers=wrappers)
        record = run_test(cache, key.target, key.s, key.k, strategy=make_strategy(key.strategy),
                          adversary=adversary, thresholds=tuple(base.thresholds), distance=v.distance,
                          same_location_px=v.same_location_px)
        out.append(certifier.certify(record))
    return out


def direct(args: argparse.Namespace) -> None:
    from concurrent.futures import ProcessPoolExecutor

    base = CampaignConfig.from_toml(args.demo / "campaign.toml")
    with load_store(args.demo / "campaign" / "results.sqlite") as store:
        targets = sorted({r.key.target for r in store.records()})[: args.targets or None]
    for budget in args.budgets:
        keys = [dataclasses.replace(k, attack_budget=budget) for k in base.run_keys(targets)]
        slices = [keys[i::args.workers] for i in range(args.workers)]
        t0 = time.perf_counter()
        with ProcessPoolExecutor(len(slices)) as pool:
            jobs = [(args.demo, part, args.radii) for part in slices]
            done = [r for part in pool.map(_direct_runs, jobs) for r in part]
        _print(f"epsilon {budget:g} (direct, {len(base.strategies)} strategy)", done,
               time.perf_counter() - t0, f", {len(slices)} processes")
        if args.keep is not None:  # each run's verdict and why, for a closer look
            import json

            args.keep.mkdir(parents=True, exist_ok=True)
            rows = [{"target": r.key.target, "s": r.key.s, "k": r.key.k, "verdict": r.verdicts[0],
                     "own": r.distances.value(r.distance), "certify": r.extra.get("certify", {})}
                    for r in done]
            (args.keep / f"direct_{budget:g}.json").write_text(json.dumps(rows, default=float))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--demo", type=Path, default=Path("out/demo"), help="the demo's output directory")
    parser.add_argument("--budgets", type=float, nargs="+", default=[0.1, 0.01])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--keep", type=Path, default=None, help="keep the stores under this directory")
    parser.add_argument("--targets", type=int, default=0, help="the first N targets only (0: all)")
    parser.add_argument("--from-store", type=Path, default=None, help="certify this store's runs")
    parser.add_argument("--radii", action="store_true", help="with --from-store: the window radii too")
    parser.add_argument("--direct", action="store_true", help="run the runs without the campaign")
    parser.add_argument("--no-realise", action="store_true",
                        help="with --from-store: no real attacks on the undecided runs (the baseline)")
    args = parser.parse_args()
    if args.direct:
        direct(args)
        return
    if args.from_store is not None:
        from_store(args)
        return
    base = CampaignConfig.from_toml(args.demo / "campaign.toml")
    if args.targets:
        with load_store(args.demo / "campaign" / "results.sqlite") as store:
            chosen = sorted({r.key.target for r in store.records()})[: args.targets]
        base = dataclasses.replace(base, targets=tuple(chosen), sample_targets=0)
    work = Path(tempfile.mkdtemp(prefix="certify_demo_")) if args.keep is None else args.keep
    for budget in args.budgets:
        campaign = dataclasses.replace(base, axes=tuple((k, v) for k, v in base.axes if k != "attack_budget")
                                       + (("attack_budget", (budget,)),), certify=True)
        out = work / f"budget_{budget:g}"
        if not (out / "cache").exists():
            shutil.copytree(args.demo / "campaign" / "cache", out / "cache")
        prepared = prepare_campaign(campaign, config=Config(), out=out, resume=True)
        t0 = time.perf_counter()
        result = run_campaign(prepared, executor=make_executor("local", workers=args.workers),
                              show_progress=False)
        wall = time.perf_counter() - t0
        with load_store(out / "results.sqlite") as store:
            records = [r for r in store.records() if r.ok]
        _print(f"epsilon {budget:g} ({result.summary.failed} failed)", records, wall,
               f", {args.workers} workers; stores in {work}")


if __name__ == "__main__":
    main()
