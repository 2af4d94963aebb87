"""The demo campaign with ``certify = true``: the fraction of runs decided at each attack budget.

The issue's aim: on the demo scene, at least 90 % of the runs decided (violated or certified) at
epsilon 0.1 and at a small epsilon such as 0.01. This runs the demo's campaign (``out/demo/campaign.toml``,
its replay cache copied so the demo's own is never touched) once per budget with ``certify = true`` and
prints, per budget, the violated / certified / unknown fractions, the decided fraction and why the
undecided runs stayed unknown (the first path over E, or the path limit), with the wall time per run.

Run (after ``make demo``)::

    nice -n 10 python bench/certify_demo.py --demo out/demo --budgets 0.1 0.01 --workers 2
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--demo", type=Path, default=Path("out/demo"), help="the demo's output directory")
    parser.add_argument("--budgets", type=float, nargs="+", default=[0.1, 0.01])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--keep", type=Path, default=None, help="keep the stores under this directory")
    args = parser.parse_args()
    base = CampaignConfig.from_toml(args.demo / "campaign.toml")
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
        counts = collections.Counter(r.verdicts[0] for r in records)
        n = len(records)
        reasons = collections.Counter(
            r.extra["certify"]["reason"].split(":")[0] for r in records if r.verdicts[0] == "unknown")
        decided = counts["violated"] + counts["certified"]
        print(f"epsilon {budget:g}: {n} runs ({result.summary.failed} failed), violated "
              f"{100 * counts['violated'] / n:.1f} %, certified {100 * counts['certified'] / n:.1f} %, "
              f"unknown {100 * counts['unknown'] / n:.1f} %: decided {100 * decided / n:.1f} %; "
              f"unknown because {dict(reasons)}; {wall:.0f} s wall "
              f"({wall / max(result.summary.done, 1):.1f} s per run, {args.workers} workers); "
              f"stores in {work}")


if __name__ == "__main__":
    main()
