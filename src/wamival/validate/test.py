"""Test(s, k): attack k successive steps of a target's track from step s, replay, measure, judge.

Steps are the track's steps counted from 1: step 1 is the start frame (the tracker's initial state,
``Track.steps[0]``), step i is frame ``start_frame + i - 1``. Test(s, k) attacks steps s .. s+k-1, so
with tracks of 30 steps the paper's grid s in 5..20, k in 1..4 stays inside the track.

Frame selection wraps any strategy (STYLE.md rule 6): for each attacked frame in turn, the tracker is
run on the detections attacked so far up to that frame, the strategy sees the frame's clean record and
the tracker's step there (prediction and association on the clean detections of that frame), the
adversary perturbs the windows it names, and the frame's detections are recomputed. So an attack on
step s+1 targets what the attacked tracker would associate there, not the clean one. The attacked
track is then the replay of all perturbed windows (:func:`wamival.validate.replay.replay`).

A window whose search finds nothing within the budget is left clean; a frame where the strategy finds
nothing to attack (the tracker coasted, no decoy candidate, a direct detection under ``shift``) is
recorded as such in ``extra["frames"]``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from wamival.track.multi import MultiTrackResult
from wamival.validate.adversary import Adversary, Strategy, perturbation_norms
from wamival.validate.records import RunKey, RunRecord
from wamival.validate.replay import ReplayCache, replay_frame, replay_run, resume_target

__all__ = ["multi_damage", "run_test"]


def run_test(
    cache: ReplayCache,
    target: int,
    s: int,
    k: int,
    *,
    strategy: Strategy,
    adversary: Adversary,
    thresholds: Sequence[float],
    distance: str,
    same_location_px: float | None = None,
) -> RunRecord:
    """Run Test(s, k) on ``target``'s clean track in ``cache``.

    Parameters
    ----------
    cache : ReplayCache
    target : int
        Ground-truth vehicle id of the track.
    s, k : int
        First attacked step (1-based step of the track) and number of attacked steps.
    strategy : Strategy
        Which windows of a frame to attack, towards what goal (:func:`~wamival.validate.adversary.
        make_strategy` builds one by name: ``miss``, ``decoy`` or ``shift``).
    adversary : Adversary
        The perturbation search with its settings (norm, budget epsilon_0, engine, coverage criterion),
        its models and configuration: the replay runs the same models under the same configuration.
        One adversary may serve many runs of the same setting (its networks wrapped once).
    thresholds : sequence of float
        Thresholds E of the verdicts ``distance > E``.
    distance : str
        ``sum``, ``mean``, ``max`` or ``count``.
    same_location_px : float, optional
        Epsilon of the epsilon-count (default ``validate.same_location_px`` of the adversary's config).

    Returns
    -------
    RunRecord
        Both tracks, distances, verdicts, the largest perturbation norms, the number of windows
        perturbed, the coverage reached, and in ``extra``: ``start_frame``, per attacked frame what was
        attacked and how it went, the per-layer coverage and timings.
    """
    t0 = time.perf_counter()
    adv, strat = adversary, strategy
    models, config = adv.models, adv.config
    key = RunKey(int(target), int(s), int(k), strat.name, adv.norm, float(adv.attack_budget))
    if s + k - 1 > cache.steps:
        raise ValueError(f"Test(s={s}, k={k}) attacks steps {s}..{s + k - 1} but the tracks have "
                         f"{cache.steps} steps; lower s or k")
    same = config.validate.same_location_px if same_location_px is None else same_location_px
    clean = cache.track(target)
    first = cache.frame_of_step(s)
    perturbed: dict[int, dict[str, dict[int, np.ndarray]]] = {}
    frames_info: list[dict[str, Any]] = []
    norms: dict[str, float] = {"linf": 0.0, "l2": 0.0, "l0": 0.0}
    pairs: dict[str, tuple[list[np.ndarray], list[np.ndarray]]] = {"dr": ([], []), "lp": ([], [])}
    dets = dict(cache.detections)
    for step_no in range(s, s + k):
        frame = cache.frame_of_step(step_no)
        current, _ = resume_target(cache, target, dets, from_frame=first, config=config)
        at = [st for st in current.steps if st.frame == frame]
        info: dict[str, Any] = {"step": step_no, "frame": frame, "attacks": []}
        frames_info.append(info)
        if not at:
            info["note"] = "the attacked track had halted or ended before this step"
            continue
        record = cache.record(frame)
        attacks = strat.choose(record, at[0], config=config)
        if not attacks:
            info["note"] = "nothing to attack (the tracker coasted or the strategy has no target here)"
        for attack in attacks:
            windows = record.dr_windows if attack.net == "dr" else record.lp_windows
            clean_w = windows[attack.index]
            window, reason = adv.perturb(attack, clean_w)
            entry: dict[str, Any] = {"net": attack.net, "index": attack.index, "goal": attack.goal,
                                     "result": reason}
            if window is not None:
                perturbed.setdefault(frame, {}).setdefault(attack.net, {})[attack.index] = window
                n = perturbation_norms(clean_w, window)
                entry.update(n)
                for name in norms:
                    norms[name] = max(norms[name], n[name])
                pairs[attack.net][0].append(clean_w)
                pairs[attack.net][1].append(window)
            info["attacks"].append(entry)
        if frame in perturbed:
            dets[frame] = replay_frame(record, perturbed[frame], models=models, config=config)
    attacked, attacked_run = replay_run(cache, perturbed, models=models, config=config, target=target, s=s)
    multi = {} if attacked_run is None else {
        "multi": multi_damage(cache, attacked_run, target, from_frame=first, same_location_px=same)}
    covered = total = 0
    per_layer: dict[str, float] = {}
    for net, (cl, pe) in pairs.items():
        if not pe:
            continue
        ids, n_total = adv.coverage(net, np.stack(cl), np.stack(pe))
        covered += len(ids)
        total += n_total
        per_layer[net] = len(ids) / n_total if n_total else 0.0
    n_perturbed = sum(len(p) for _, p in pairs.values())
    return RunRecord.from_tracks(
        key, clean.xy, attacked.xy, same_location_px=same, thresholds=tuple(float(t) for t in thresholds),
        distance=distance, original_halt_step=None if clean.halted_at is None else clean.halted_at + 1,
        attacked_halt_step=None if attacked.halted_at is None else attacked.halted_at + 1,
        linf=norms["linf"] if n_perturbed else None, l2=norms["l2"] if n_perturbed else None,
        l0=norms["l0"] if n_perturbed else None, n_perturbed=n_perturbed,
        coverage=covered / total if total else None, wall_s=time.perf_counter() - t0,
        extra={"start_frame": cache.start_frame, "frames": frames_info, "coverage_by_net": per_layer,
               "criterion": adv.criterion, "engine": adv.engine_name, **multi},
    )


def multi_damage(cache: ReplayCache, attacked: MultiTrackResult, target: int, *, from_frame: int,
                 same_location_px: float) -> dict[str, Any]:
    """What an attack did to the multi-target tracker beyond the target's track distance.

    - ``target_switches``: how often the identity on the target's clean path changes from
      ``from_frame`` on. On every frame, the attacked run's track nearest the clean target track's
      position (within ``same_location_px``) holds the target; each change of that track's id (from the
      clean id, frames where no track is near not counted) is one switch.
    - ``other_tracks``: the other confirmed tracks of the clean run alive on the frame before the attack;
      ``other_damaged``: how many of them, on some frame from ``from_frame`` on where the clean one lives,
      are missing in the attacked run or farther than ``same_location_px`` from their clean position;
      ``other_max_px``: the largest such distance where both live (0 when none).
    """
    clean = cache.multi
    assert clean is not None
    tid = cache.multi_ids[target]
    clean_track = cache.track(target)
    holders: list[int] = []
    for step in clean_track.steps:
        if step.frame < from_frame:
            continue
        ft = attacked.frame(step.frame)
        if not len(ft):
            continue
        d = np.hypot(*(ft.mean[:, :2] - step.mean[:2]).T)
        near = int(np.argmin(d))
        if d[near] <= same_location_px:
            holders.append(int(ft.ids[near]))
    switches = int(sum(a != b for a, b in zip([tid, *holders[:-1]], holders, strict=True)))
    before = clean.frame(from_frame - 1) if from_frame > clean.frames[0].frame else None
    others = [] if before is None else [int(i) for i, c, gone in zip(before.ids, before.confirmed,
                                                                      before.deleted, strict=True)
                                        if c and not gone and i != tid]
    damaged, worst = set(), 0.0
    for f in range(from_frame, clean.frames[-1].frame + 1):
        a, b = clean.frame(f), attacked.frame(f)
        for i in others:
            ka = np.flatnonzero(a.ids == i)
            if not ka.size:
                continue
            kb = np.flatnonzero(b.ids == i)
            if not kb.size:
                damaged.add(i)
                continue
            dist = float(np.hypot(*(a.mean[ka[0], :2] - b.mean[kb[0], :2])))
            worst = max(worst, dist)
            if dist > same_location_px:
                damaged.add(i)
    return {"track_id": tid, "target_switches": switches, "other_tracks": len(others),
            "other_damaged": len(damaged), "other_max_px": worst}
