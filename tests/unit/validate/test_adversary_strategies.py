"""The adversary's choices and goals against their definitions, worked out here by brute force.

- Strategies on the tiny scene's real records: ``miss`` names the associated detection's window (N_dr
  for a direct detection, N_lp with the peak's whole 3x3 neighbourhood clipped to the grid for a
  regressed one); ``decoy`` the rejected candidate nearest the prediction, never the associated one;
  ``shift`` a cell at least two cells from the peak, away from the prediction.
- The output goals: the exact two-class goal of N_dr (``logit_vehicle - logit_other`` against
  ``logit(dr_threshold)``) and the per-unit bounds the engines target, which must imply it; N_lp's
  bounds on the named cells.
- The adversary's settings: defaults from the configuration, checked once with a clear error.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from wamival.validate.adversary import (
    Adversary,
    Decoy,
    Miss,
    OutputGoal,
    Shift,
    WindowAttack,
    engine_for,
    make_strategy,
    perturbation_norms,
)


def _brute_neighbourhood(cell: int, g: int, exclude_near: int | None = None) -> list[int]:
    r, c = divmod(cell, g)
    out = []
    for rr in range(g):
        for cc in range(g):
            if max(abs(rr - r), abs(cc - c)) > 1:
                continue
            if exclude_near is not None:
                er, ec = divmod(exclude_near, g)
                if max(abs(rr - er), abs(cc - ec)) <= 1:
                    continue
            out.append(rr * g + cc)
    return out


def _steps(tiny_replay, source: str):
    """(record, step, detection) of every associated step whose detection came from ``source``."""
    cache = tiny_replay.cache
    for target in (10, 11):
        for i, st in enumerate(cache.track(target).steps):
            if st.detection_index is None:
                continue
            record = cache.record(cache.frame_of_step(i + 1))
            det = record.detections.detections[st.detection_index]
            if det.source == source:
                yield record, st, det


def test_miss_names_the_associated_window(tiny_replay) -> None:
    config = tiny_replay.config
    g = config.cnn.lp_output
    seen = {"direct": 0, "regressed": 0}
    for source in seen:
        for record, st, det in _steps(tiny_replay, source):
            (attack,) = Miss().choose(record, st, config=config)
            if source == "direct":
                assert attack == WindowAttack("dr", det.candidate, "not-vehicle")
            else:
                assert (attack.net, attack.index, attack.goal) == ("lp", det.window, "peak-below")
                assert sorted(attack.cells) == _brute_neighbourhood(det.peak, g)
            seen[source] += 1
    assert seen["direct"] and seen["regressed"], seen
    record, st, _ = next(_steps(tiny_replay, "direct"))
    coasted = dataclasses.replace(st, detection_index=None, detection_key=None)
    assert Miss().choose(record, coasted, config=config) == []
    past_the_end = dataclasses.replace(st, detection_index=len(record.detections.detections))
    assert Miss().choose(record, past_the_end, config=config) == []


@pytest.mark.parametrize("g", [15, 4])
def test_the_neighbourhood_of_every_cell_clipped_to_the_grid(g: int) -> None:
    from wamival.validate.adversary import _neighbourhood

    for cell in range(g * g):
        assert sorted(_neighbourhood(cell, g)) == _brute_neighbourhood(cell, g), cell
        for other in (0, g * g - 1, (g // 2) * g + g // 2):
            assert sorted(_neighbourhood(cell, g, exclude_near=other)) == _brute_neighbourhood(cell, g, other)
    corner = _neighbourhood(0, g)
    assert sorted(corner) == [0, 1, g, g + 1]


def test_decoy_is_the_rejected_candidate_nearest_the_prediction(tiny_replay) -> None:
    config = tiny_replay.config
    checked = 0
    for source in ("direct", "regressed"):
        for record, st, det in _steps(tiny_replay, source):
            rejected = [i for i in range(len(record.candidates))
                        if record.dr_prob[i] < config.refine.dr_threshold and i != det.candidate]
            got = Decoy().choose(record, st, config=config)
            if not rejected:
                assert got == []
                continue
            xy = record.candidates.xy
            dist = [float(np.hypot(*(xy[i] - st.predicted_mean[:2]))) for i in rejected]
            (attack,) = got
            assert (attack.net, attack.goal) == ("dr", "vehicle")
            assert attack.index == rejected[int(np.argmin(dist))]
            assert attack.index != det.candidate
            checked += 1
    assert checked
    # the associated candidate, even when rejected and nearest, is never the decoy: move the
    # prediction onto it and mark it rejected
    record, st, det = next(_steps(tiny_replay, "direct"))
    probs = record.dr_prob.copy()
    probs[det.candidate] = 0.0
    moved = dataclasses.replace(st, predicted_mean=np.r_[record.candidates.xy[det.candidate], 0.0, 0.0])
    attacks = Decoy().choose(dataclasses.replace(record, dr_prob=probs), moved, config=config)
    assert all(a.index != det.candidate for a in attacks)
    none_rejected = dataclasses.replace(record, dr_prob=np.ones_like(record.dr_prob))
    assert Decoy().choose(none_rejected, st, config=config) == []


def test_shift_moves_the_peak_away_from_the_prediction(tiny_replay) -> None:
    config = tiny_replay.config
    g = config.cnn.lp_output
    record, st, det = next(_steps(tiny_replay, "regressed"))
    r, c = divmod(det.peak, g)
    moved = 0
    for dx, dy in ((-5.0, 0.0), (5.0, 0.0), (0.0, -5.0), (0.0, 5.0), (0.0, 0.0)):
        step = dataclasses.replace(st, predicted_mean=np.array([det.x + dx, det.y + dy, 0.0, 0.0]))
        for cells in (2, 3):
            attacks = Shift(cells).choose(record, step, config=config)
            if not attacks:  # clipped at the grid's edge to within one cell of the peak
                continue
            (attack,) = attacks
            assert (attack.net, attack.index, attack.goal) == ("lp", det.window, "peak-move")
            nr, nc = divmod(attack.new_cell, g)
            assert max(abs(nr - r), abs(nc - c)) >= 2
            away = (-dx, -dy) if (dx, dy) != (0.0, 0.0) else (1.0, 0.0)  # no direction: along +x
            assert (nc - c) * away[0] + (nr - r) * away[1] > 0, (dx, dy, cells)
            assert sorted(attack.cells) == _brute_neighbourhood(det.peak, g, attack.new_cell)
            moved += 1
    assert moved >= 5, moved
    record, st, _ = next(_steps(tiny_replay, "direct"))
    assert Shift().choose(record, st, config=config) == []
    with pytest.raises(ValueError, match="shift_cells must be >= 2"):
        Shift(1)
    assert Shift().shift_cells == 2


def test_strategies_and_engines_by_name() -> None:
    assert [type(make_strategy(n)) for n in ("miss", "decoy", "shift")] == [Miss, Decoy, Shift]
    with pytest.raises(ValueError, match="unknown strategy 'hide'; choose"):
        make_strategy("hide")
    assert (engine_for("linf"), engine_for("l2"), engine_for("l0")) == ("gradient", "gradient", "l0")
    assert engine_for("linf", "lp") == "lp"
    with pytest.raises(ValueError, match="engine l0 does not search under the linf norm"):
        engine_for("linf", "l0")


def test_settings_default_to_the_configuration_and_are_checked(tiny_replay) -> None:
    config, models = tiny_replay.config, tiny_replay.models
    adv = Adversary(models, config)
    v, a = config.validate, config.adversary
    assert (adv.norm, adv.attack_budget, adv.engine, adv.criterion) == (v.norm, v.attack_budget, v.engine,
                                                                         v.criterion)
    assert (adv.steps, adv.time_limit, adv.margin, adv.seed) == (a.steps, a.time_limit_s, a.margin, a.seed)
    assert adv.engine_name == engine_for(v.norm, v.engine)
    mine = Adversary(models, config, "l0", 0.5, "auto", "nc", steps=3, time_limit=2.0, margin=0.25, seed=9)
    assert (mine.norm, mine.attack_budget, mine.steps, mine.time_limit, mine.margin, mine.seed) == (
        "l0", 0.5, 3, 2.0, 0.25, 9)
    assert mine.engine_name == "l0"
    assert Adversary(models, config, "l0", 1.0).attack_budget == 1.0
    assert Adversary(models, config, "linf", 1.5).attack_budget == 1.5  # the fraction bound is L_0's only
    with pytest.raises(ValueError, match="^attack budget must be > 0, got 0.0$"):
        Adversary(models, config, "linf", 0.0)
    with pytest.raises(ValueError, match="under l0 the attack budget is the fraction"):
        Adversary(models, config, "l0", 1.5)
    with pytest.raises(ValueError, match="coverage criterion must be one of"):
        Adversary(models, config, criterion="kmnc")


def test_n_dr_goals_are_the_two_class_threshold_and_their_bounds_imply_it(tiny_replay) -> None:
    """not-vehicle: logit_1 - logit_0 <= logit(dr_threshold) - margin (probability below the threshold
    with room); vehicle: >= logit(dr_threshold) + margin. Any logits inside the per-unit bounds meet the
    exact goal (the engines target the bounds)."""
    config, models = tiny_replay.config, tiny_replay.models
    adv = Adversary(models, config)
    record, _, det = next(_steps(tiny_replay, "direct"))
    clean = record.dr_windows[det.candidate].astype(np.float32) / 255.0
    wrapper = adv.wrapper("dr")
    with torch.no_grad():
        logits = models.dr.eval()(torch.from_numpy(clean[None])).double().numpy()[0]
    p = config.refine.dr_threshold
    c = float(np.log(p / (1 - p)))
    rng = np.random.default_rng(0)
    out = torch.from_numpy(logits[None] + rng.normal(0, 4, (4000, 2)))
    acts = {wrapper.layers[-1].name: out}
    for margin in (0.5, 0.05):
        for goal_name, want in (("not-vehicle", lambda d, m=margin: d <= c - m),
                                ("vehicle", lambda d, m=margin: d >= c + m)):
            goal = adv.goal(WindowAttack("dr", det.candidate, goal_name), clean, margin)
            (cond,) = goal.conditions()
            d = (out[:, 1] - out[:, 0]).numpy()
            assert goal.satisfied(cond, acts).tolist() == want(d).tolist()
            (req,) = goal.requirements(cond)
            v = out.numpy()[:, req.units]
            inside = np.all((v > req.low) & (v <= req.high), axis=1)
            assert inside.any() and want(d[inside]).all(), (goal_name, margin)
            assert goal.covered_by(acts) == {"goal"}
            # the box is split evenly about the logits' midpoint; its corner lies a margin inside the goal
            assert req.units.tolist() == [1, 0]
            mid = (logits[0] + logits[1]) / 2
            corner = req.high[0] - req.low[1] if goal_name == "not-vehicle" else req.low[0] - req.high[1]
            assert corner == pytest.approx(c - 2 * margin if goal_name == "not-vehicle" else c + 2 * margin)
            finite = [b for b in (*req.low, *req.high) if np.isfinite(b)]
            assert sum(finite) / 2 == pytest.approx(mid)


def test_n_lp_goals_bound_the_named_cells(tiny_replay) -> None:
    config, models = tiny_replay.config, tiny_replay.models
    adv = Adversary(models, config)
    record, st, det = next(_steps(tiny_replay, "regressed"))
    clean = record.lp_windows[det.window].astype(np.float32) / 255.0
    t = float(np.log(config.refine.lp_threshold / (1 - config.refine.lp_threshold)))
    below = adv.goal(WindowAttack("lp", det.window, "peak-below", (3, 4, 5)), clean, 0.25)
    (req,) = below.requirements(below.conditions()[0])
    assert req.units.tolist() == [3, 4, 5]
    np.testing.assert_allclose(req.high, [t - 0.25] * 3)
    assert np.all(req.low == -np.inf)
    move = adv.goal(WindowAttack("lp", det.window, "peak-move", (3, 4), 40), clean, 0.25)
    (req,) = move.requirements(move.conditions()[0])
    assert req.units.tolist() == [3, 4, 40]
    np.testing.assert_allclose(req.low, [-np.inf, -np.inf, t + 0.25])
    np.testing.assert_allclose(req.high, [t - 0.25, t - 0.25, np.inf])
    out = torch.full((3, 225), t - 1.0, dtype=torch.float64)
    out[1, 4] = t - 0.25  # on the closed upper bound: met
    out[2, 4] = t  # above: not met
    acts = {adv.wrapper("lp").layers[-1].name: out}
    assert below.satisfied(below.conditions()[0], acts).tolist() == [True, True, False]


def test_output_goal_bounds_are_open_below_and_closed_above(tiny_replay) -> None:
    adv = Adversary(tiny_replay.models, tiny_replay.config)
    wrapper = adv.wrapper("dr")
    goal = OutputGoal(wrapper, np.array([0, 1]), np.array([0.0, -np.inf]), np.array([1.0, 2.0]))
    out = torch.tensor([[0.0, 0.0], [0.5, 2.0], [1.0, 2.5], [1e-9, -5.0]], dtype=torch.float64)
    acts = {wrapper.layers[-1].name: out}
    assert goal.satisfied(goal.conditions()[0], acts).tolist() == [False, True, False, True]
    ge = OutputGoal(wrapper, np.array([0]), np.array([0.0]), np.array([1.0]), (1, 0, 1.0, "ge"))
    assert ge.satisfied(ge.conditions()[0], acts).tolist() == [False, True, True, False]
    nothing = {wrapper.layers[-1].name: out[:1]}
    assert goal.covered_by(nothing) == set()
    # the exact two-class goal is closed on both senses: a difference of exactly c meets "le" and "ge"
    on = {wrapper.layers[-1].name: torch.tensor([[0.25, 1.25], [0.25, 1.5]], dtype=torch.float64)}
    le = OutputGoal(wrapper, np.array([0]), np.array([0.0]), np.array([1.0]), (1, 0, 1.0, "le"))
    assert le.satisfied(le.conditions()[0], on).tolist() == [True, False]
    assert ge.satisfied(ge.conditions()[0], on).tolist() == [True, True]
    # its one condition is on the output layer, with no single unit (-1), as the coverage record shows
    (cond,) = goal.conditions()
    assert (cond.id, cond.layer, cond.unit) == ("goal", wrapper.layers[-1].name, -1)
    assert goal.coverage({"goal"}).per_layer == {wrapper.layers[-1].name: (1, 1)}


def test_perturbation_norms_by_hand() -> None:
    clean = np.zeros((2, 2, 2), np.uint8)
    pert = clean.copy()
    pert[0, 0, 0], pert[1, 1, 1] = 51, 255
    n = perturbation_norms(clean, pert)
    assert n["linf"] == pytest.approx(1.0)
    assert n["l2"] == pytest.approx(np.hypot(0.2, 1.0))
    assert n["l0"] == pytest.approx(2 / 8)


class _FixedEngine:
    """An engine stand-in that proposes one fixed candidate and records the budget it was given."""

    name = "fixed"

    def __init__(self, candidate: np.ndarray) -> None:
        self.candidate = candidate
        self.budgets: list[float] = []

    def search(self, wrapper, criterion, cond, seed, *, norm, epsilon):
        from wamival.dnntest.engines.base import EngineResult

        self.budgets.append(epsilon)
        return EngineResult(self.candidate.astype(np.float32), 0.0, "ok")


def _vehicle_window(tiny_replay):
    record, _, det = next(_steps(tiny_replay, "direct"))
    return record.dr_windows[det.candidate], WindowAttack("dr", det.candidate, "not-vehicle")


def test_l0_budget_handed_to_the_engine_is_the_floor_of_the_fraction(tiny_replay) -> None:
    """Under L_0 the engine gets max(1, floor(fraction x elements)) elements; a fraction whose product
    is an exact integer (0.5 of 1,764 = 882) gives that integer, a tiny one gives 1."""
    clean, attack = _vehicle_window(tiny_replay)
    for fraction, want in ((0.5, 882.0), (0.25, 441.0), (1e-6, 1.0), (0.3, float(np.floor(0.3 * 1764)))):
        adv = Adversary(tiny_replay.models, tiny_replay.config, "l0", fraction)
        adv._engine = engine = _FixedEngine(clean.astype(np.float32) / 255.0)
        adv.perturb(attack, clean)
        assert engine.budgets[0] == want, fraction


def test_the_engine_candidate_is_rounded_to_grey_levels_under_each_norm(tiny_replay) -> None:
    """A candidate 0.7 of a grey level above the clean window everywhere rounds up one level under L_0
    and L_inf, and under L_2 too while the rounded window stays within the ball; past it, L_2 rounds
    towards the clean value (truncates) instead. The goal is judged on that uint8 window."""
    clean, attack = _vehicle_window(tiny_replay)
    up = np.clip(clean.astype(np.float64) + 0.7, 0, 255) / 255.0
    rounded = np.clip(np.rint(clean.astype(np.float64) + 0.7), 0, 255).astype(np.uint8)
    for norm, budget, want in (("l0", 1.0, rounded), ("linf", 0.1, rounded), ("l2", 2.0, rounded),
                               ("l2", 0.01, clean)):
        adv = Adversary(tiny_replay.models, tiny_replay.config, norm, budget)
        adv._engine = _FixedEngine(up)
        got = adv._quantise(clean, up.astype(np.float32))
        np.testing.assert_array_equal(got, want, err_msg=f"{norm} {budget}")
    assert np.linalg.norm((rounded.astype(float) - clean) / 255.0) > 0.01  # the ball of the last case


def test_coverage_of_perturbed_windows_pairs_each_with_its_clean_window(tiny_replay) -> None:
    from wamival.dnntest.coverage import make_criterion

    record, _, _ = next(_steps(tiny_replay, "direct"))
    clean = record.dr_windows[:3]
    rng = np.random.default_rng(4)
    perturbed = np.clip(clean.astype(np.int64) + rng.integers(-25, 26, clean.shape), 0, 255).astype(np.uint8)
    for criterion in ("ss", "nc"):
        adv = Adversary(tiny_replay.models, tiny_replay.config, criterion=criterion, seed=5)
        covered, total = adv.coverage("dr", clean, perturbed)
        wrapper = adv.wrapper("dr")
        crit = make_criterion(criterion, wrapper, seed=5)
        acts = wrapper.activations(torch.from_numpy(perturbed.astype(np.float32) / 255.0))
        ref = wrapper.activations(torch.from_numpy(clean.astype(np.float32) / 255.0))
        want = crit.covered_by(acts, ref) if crit.pairwise else crit.covered_by(acts)
        assert covered == want and total == len(crit.conditions()), criterion
        assert adv.coverage_criterion("dr").name == criterion
    assert want, "nothing covered: the check would be vacuous"
