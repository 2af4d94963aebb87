"""The schedule search beside the grid on the demo campaign, side by side in one run.

Writes the demo's campaign file (``wamival demo``: 3 sampled targets, tracks of 30 steps from frame 6,
the paper's grid s in 5..20, k in 1..4, miss under L_inf epsilon_0 = 0.1, E = 50 px) with
``mode = "search"`` and a ``[search]`` table, runs ``wamival campaign`` (the grid, then one search per
target over the grid's steps 5..23) and ``wamival report``, and prints, per setting, whether the search
found every violation the grid found with at most the grid's frames, the violations the grid missed
and the frames saved (the report's ``search_vs_grid.csv``).

Usage::

    PYTHONPATH=src nice -n 10 python bench/search_vs_grid.py out/demo/scene --out /tmp/search_vs_grid \\
        --method beam --strategies miss --targets 3
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scene")
    p.add_argument("--out", required=True)
    p.add_argument("--targets", type=int, default=3)
    p.add_argument("--method", default="beam")
    p.add_argument("--strategies", default="miss", help="the search's strategies (the grid keeps miss)")
    p.add_argument("--thresholds", default="50", help="E values (comma-separated)")
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args()

    from wamival.cli import main as wamival
    from wamival.config import Config
    from wamival.demo import campaign_toml
    from wamival.search.compare import Comparison, summarise

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    text = campaign_toml(Path(args.scene), Config(), args.targets)
    text = text.replace("thresholds = [50]", f"thresholds = [{args.thresholds}]")
    strategies = ", ".join(f'"{s}"' for s in args.strategies.split(","))
    toml = out / "campaign.toml"
    toml.write_text(
        f'mode = "search"\n{text}[search]\nmethod = "{args.method}"\nstrategies = [{strategies}]\n',
        encoding="utf-8",
    )
    t0 = time.perf_counter()
    code = wamival(
        [
            "campaign",
            str(toml),
            "--out",
            str(out / "campaign"),
            "--workers",
            str(args.workers),
            *(["--resume"] if (out / "campaign" / "results.sqlite").exists() else []),
        ]
    )
    if code:
        return code
    code = wamival(["report", str(out / "campaign"), "--force"])
    if code:
        return code
    print(f"campaign and report: {time.perf_counter() - t0:.0f} s")
    with (out / "campaign" / "report" / "search_vs_grid.csv").open(encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))

    def frames(v: str) -> int | None:
        return None if v == "-" else int(v)

    comparisons = []
    for r in rows:
        test = (
            None
            if r["grid Test(s,k)"] == "-"
            else tuple(int(v) for v in r["grid Test(s,k)"][5:-1].split(","))
        )
        steps = None if r["search steps"] == "-" else tuple(int(v) for v in r["search steps"].split())
        comparisons.append(
            Comparison(
                int(r["target"]),
                r["norm"],
                float(r["epsilon_0"]),
                float(r["E"]),
                (),
                int(r["grid runs"]),
                frames(r["grid frames"]),
                test,
                frames(r["search frames"]),
                steps,
            )
        )
        print(
            f"target {r['target']} E={r['E']}: grid {r['grid frames']} frames ({r['grid Test(s,k)']}), "
            f"search {r['search frames']} frames (steps {r['search steps']}): {r['status']}, "
            f"saved {r['frames saved']}"
        )
    for s in summarise(comparisons):
        print(
            f"{s.norm} {s.attack_budget:g} E={s.threshold:g}: {s.targets} targets, grid {s.grid} violations, "
            f"search {s.search}; both {s.both}, grid missed {s.search_only}, search missed {s.grid_only}; "
            f"frames saved {s.frames_saved} (mean {s.mean_frames_saved}); every grid violation found with at "
            f"most the grid's frames: {s.search_at_most_grid}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
