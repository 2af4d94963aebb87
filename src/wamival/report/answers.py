"""The words of a campaign's answers: the Q1 and Q2 sentences and the labels of attack settings.

The figures behind them are computed by :func:`wamival.validate.analysis.analyse`; this module only
says them, for the HTML report, the demo and the command line.
"""

from __future__ import annotations

from wamival.validate.analysis import ConvergenceSummary, MonotonicitySummary, Setting, distance_unit

__all__ = ["q1_sentence", "q2_sentence", "setting_label"]


def setting_label(setting: Setting) -> str:
    """A setting (strategy, norm, attack budget) in a few words, e.g. ``miss linf budget 0.1``."""
    strategy, norm, attack_budget = setting
    return f"{strategy} {norm} budget {attack_budget:g}"


def _interval_text(low: float, high: float, confidence: float) -> str:
    return f"{100 * low:.0f}-{100 * high:.0f} % at {100 * confidence:g} % confidence"


def q1_sentence(summary: ConvergenceSummary) -> str:
    """Q1 answered in words for one setting."""
    label = setting_label(summary.setting)
    eps = f"{summary.same_location_px:g} px"
    if summary.deviated == 0:
        return (f"Q1 ({label}): none of the {summary.runs} attacked tracks deviated from the original by "
                f"more than {eps}, so there was no deficit to absorb.")
    text = f"Q1 ({label}): {summary.deviated} of {summary.runs} attacked tracks deviated by more than {eps}"
    if summary.judged == 0:
        return text + "; every one was attacked up to its last step, so none could converge back."
    pct = 100.0 * summary.converged / summary.judged
    ci = _interval_text(summary.low, summary.high, summary.confidence)
    text += (f"; of the {summary.judged} with steps left after the attack, {summary.converged} "
             f"({pct:.0f} %, {ci}) converged back (distance within {eps} and staying there)")
    if summary.median_steps is not None:
        text += (f", a median of {summary.median_steps:g} steps after the last attacked step "
                 f"(at most {summary.max_steps})")
    text += "."
    if summary.mean_last_over_max is not None:
        text += (f" At the last step the distance was on average {100 * summary.mean_last_over_max:.0f} % "
                 "of its maximum.")
    if summary.attacked_halted:
        tracks = "attacked track" if summary.attacked_halted == 1 else "attacked tracks"
        text += f" {summary.attacked_halted} {tracks} halted before the end."
    mostly = summary.converged / summary.judged >= 0.5
    return text + (" The tracker mostly absorbs the CNN's deficits." if mostly else
                   " The tracker mostly does not absorb the CNN's deficits.")


def q2_sentence(summary: MonotonicitySummary) -> str:
    """Q2 answered in words for one setting."""
    label = setting_label(summary.setting)
    if summary.pairs == 0:
        return f"Q2 ({label}): the grid has no pair Test(s, k), Test(s, k+1) of the same target to compare."
    pct = 100.0 * summary.less / summary.pairs
    ci = _interval_text(summary.low, summary.high, summary.confidence)
    unit = distance_unit(summary.distance)
    tol = f"{summary.tolerance:g} {unit}"
    text = (f"Q2 ({label}): in {summary.less} of {summary.pairs} pairs ({pct:.0f} %, {ci}) attacking one "
            f"more frame deviated less under the {summary.distance} distance: Test(s, k+1) below "
            f"Test(s, k) by more than {tol}")
    if summary.ties:
        were = "pair was" if summary.ties == 1 else "pairs were"
        text += f" ({summary.ties} {were} equal within {tol} and not counted as less)"
    if summary.cases:
        worst = max(summary.cases, key=lambda c: c.value_k - c.value_k_plus_1)
        text += (f"; the largest drop: target {worst.target}, Test({worst.s},{worst.k}) = "
                 f"{worst.value_k:.1f} {unit} > Test({worst.s},{worst.k + 1}) = "
                 f"{worst.value_k_plus_1:.1f} {unit}")
    text += (f". On the means over targets, {len(summary.grid_less)} of {summary.grid_pairs} grid pairs "
             f"decrease with k by more than {tol}.")
    answer = ("So attacking more frames does not always deviate more." if summary.less else
              "So in this campaign attacking more frames never deviated less.")
    return f"{text} {answer}"
