import numpy as np
import pytest
import torch
from torch import nn

from wamival.dnntest.coverage import Misclassification, NeuronCoverage, make_criterion
from wamival.dnntest.engines import GradientEngine, L0Engine, LPEngine
from wamival.dnntest.model import ModelWrapper


def _one_layer(w: list[float], b: float) -> nn.Sequential:
    net = nn.Sequential(nn.Linear(len(w), 1), nn.ReLU())
    with torch.no_grad():
        net[0].weight.copy_(torch.tensor([w]))
        net[0].bias.fill_(b)
    return net.eval()


@pytest.mark.parametrize("threshold", [0.0, 0.2])
def test_lp_minimal_linf_equals_analytic(threshold):
    w, b = [0.5, -1.0, 0.25], -0.4
    wrapper = ModelWrapper(_one_layer(w, b), input_shape=(3,))
    crit = NeuronCoverage(wrapper, threshold=threshold)
    x0 = np.full(3, 0.5, np.float32)
    engine = LPEngine(margin=1e-4)
    res = engine.search(wrapper, crit, crit.conditions()[0], x0, norm="linf", epsilon=0.5)
    gap = threshold + 1e-4 - (float(np.dot(w, x0)) + b)
    t_star = gap / float(np.abs(w).sum())
    assert res.reason == "ok"
    assert res.distance == pytest.approx(t_star, abs=1e-6)
    np.testing.assert_allclose(res.candidate, x0 + t_star * np.sign(w), atol=1e-6)
    # the range can bind: from the corner (1, 0, 0) elements 0 and 1 cannot move towards the target
    # (w_0 > 0 at the top, w_1 < 0 at the bottom), so only element 2 (weight 0.25) closes the gap, which
    # the bias puts at 0.05 + margin: t = gap / 0.25, not gap / sum |w| as when nothing binds
    x1 = np.array([1.0, 0.0, 0.0], np.float32)
    b1 = threshold - 0.05 - float(np.dot(w, x1))
    wrapper1 = ModelWrapper(_one_layer(w, b1), input_shape=(3,))
    crit1 = NeuronCoverage(wrapper1, threshold=threshold)
    gap1 = threshold + 1e-4 - (float(np.dot(w, x1)) + b1)
    assert gap1 > 0.05
    res1 = engine.search(wrapper1, crit1, crit1.conditions()[0], x1, norm="linf", epsilon=0.9)
    assert res1.reason == "ok"
    assert res1.distance == pytest.approx(gap1 / 0.25, abs=1e-5)
    np.testing.assert_allclose(res1.candidate, [1.0, 0.0, gap1 / 0.25], atol=1e-5)


def test_lp_infeasible_and_time_limit_are_reasons():
    wrapper = ModelWrapper(_one_layer([0.5, -1.0, 0.25], -0.4), input_shape=(3,))
    crit = NeuronCoverage(wrapper)
    x0 = np.full(3, 0.5, np.float32)
    res = LPEngine().search(wrapper, crit, crit.conditions()[0], x0, norm="linf", epsilon=0.2)
    assert res.candidate is None and "infeasible" in res.reason and res.reason.startswith("not covered")
    res = LPEngine(time_limit=1e-9).search(wrapper, crit, crit.conditions()[0], x0, norm="linf", epsilon=0.5)
    assert res.candidate is None and "time limit" in res.reason


@pytest.mark.parametrize("engine", [LPEngine(), GradientEngine(), L0Engine()])
def test_bad_epsilon_and_norm(engine):
    wrapper = ModelWrapper(_one_layer([1.0, 1.0], -0.5), input_shape=(2,))
    crit = NeuronCoverage(wrapper)
    norm = engine.norms[0]
    with pytest.raises(ValueError, match="epsilon"):
        engine.search(wrapper, crit, crit.conditions()[0], np.zeros(2, np.float32), norm=norm, epsilon=0.0)
    with pytest.raises(ValueError, match="epsilon"):
        engine.search(wrapper, crit, crit.conditions()[0], np.zeros(2, np.float32), norm=norm, epsilon=-1.0)
    with pytest.raises(ValueError, match="norm"):
        engine.search(wrapper, crit, crit.conditions()[0], np.zeros(2, np.float32), norm="l1", epsilon=1.0)
    with pytest.raises(ValueError, match="input range"):
        engine.search(
            wrapper, crit, crit.conditions()[0], np.full(2, 2.0, np.float32), norm=norm, epsilon=1.0
        )


@pytest.mark.parametrize(("name", "granularity"), [("nc", "neuron"), ("nc", "feature")])
def test_lp_candidates_meet_their_condition(tiny_cnn, name, granularity):
    wrapper = ModelWrapper(tiny_cnn, input_shape=(1, 6, 6))
    crit = make_criterion(name, wrapper, granularity=granularity)
    x = torch.rand(4, 1, 6, 6, generator=torch.Generator().manual_seed(7)).numpy()
    acts = wrapper.activations(torch.from_numpy(x))
    done = crit.covered_by(acts)
    engine = LPEngine(time_limit=2.0)
    found = 0
    reasons = set()
    open_conds = [c for c in crit.conditions() if c.id not in done][:40]
    assert open_conds
    for cond in open_conds:
        res = engine.search(wrapper, crit, cond, x[0], norm="linf", epsilon=0.3)
        if res.candidate is None:
            assert res.reason.startswith("not covered (")
            reasons.add(res.reason)
            continue
        found += 1
        assert crit.satisfied(cond, wrapper.activations(torch.from_numpy(res.candidate)[None]))[0]
        assert res.distance <= 0.3 + 1e-6
        assert np.abs(res.candidate - x[0]).max() == pytest.approx(res.distance, abs=1e-6)
    assert found > 0, reasons
    assert max(engine.solve_times) < 1.0


@pytest.mark.parametrize("name", ["ss", "ds", "sv", "dv"])
def test_lp_pairwise_against_sampling(tiny_mlp, name):
    """Conditions that dense sampling of the epsilon ball covers: the LP finds them when the condition
    layer is the first (the fixed pattern is then exact) and every candidate meets its condition."""
    wrapper = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1, 1))
    crit = make_criterion(name, wrapper, granularity="neuron")
    x0, eps = np.array([0.1, 0.2], np.float32), 0.5
    grid = np.stack(np.meshgrid(*[np.linspace(-eps, eps, 161)] * 2), -1).reshape(-1, 2) + x0
    grid = np.clip(grid, -1, 1).astype(np.float32)
    ref = wrapper.activations(torch.from_numpy(x0[None]))
    refb = {k: v.expand(len(grid), *v.shape[1:]) for k, v in ref.items()}
    grid_acts = wrapper.activations(torch.from_numpy(grid))
    engine = LPEngine()
    first = 0
    for cond in crit.conditions():
        # a condition met by at least 5 grid points is met off its boundary too (not only with equality)
        robust = cond.cond_layer == "0" and crit.satisfied(cond, grid_acts, refb).sum() >= 5
        res = engine.search(wrapper, crit, cond, x0, norm="linf", epsilon=eps)
        if res.candidate is not None:
            assert crit.satisfied(cond, wrapper.activations(torch.from_numpy(res.candidate)[None]), ref)[0]
            assert res.distance <= eps + 1e-6
        elif robust:
            raise AssertionError(f"{cond.id}: sampling covers it but the LP says {res.reason}")
        first += robust
    assert first > 0


@pytest.mark.slow
def test_gradient_engine_matches_art_pgd_on_ndr():
    art_pgd = pytest.importorskip("art.attacks.evasion").ProjectedGradientDescent
    from _toy_task import blob_task, train_classifier
    from art.estimators.classification import PyTorchClassifier

    from wamival.detect.cnn import DetectionRefinementNet

    x, y = blob_task(300, seed=11)
    model = train_classifier(DetectionRefinementNet(), x[:260], y[:260], steps=40, seed=11)
    test = x[260:]
    eps, steps = 0.02, 10
    step = 2.5 * eps / steps
    clf = PyTorchClassifier(
        model=model, loss=nn.CrossEntropyLoss(), input_shape=(4, 21, 21), nb_classes=2, clip_values=(0.0, 1.0)
    )
    clean = clf.predict(test).argmax(axis=1)
    attack = art_pgd(
        clf,
        norm=np.inf,
        eps=eps,
        eps_step=step,
        max_iter=steps,
        num_random_init=0,
        batch_size=64,
        verbose=False,
    )
    adv = attack.generate(test)
    art_rate = float((clf.predict(adv).argmax(axis=1) != clean).mean())
    wrapper = ModelWrapper(model, input_shape=(4, 21, 21))
    crit = Misclassification(wrapper)
    engine = GradientEngine(steps=steps, step_size=step)
    ours = [engine.search(wrapper, crit, crit.conditions()[0], t, norm="linf", epsilon=eps) for t in test]
    our_rate = float(np.mean([r.candidate is not None for r in ours]))
    for r, t in zip(ours, test, strict=True):
        if r.candidate is not None:
            assert r.distance <= eps + 1e-6
            assert (
                wrapper.predict(torch.from_numpy(np.stack([t, r.candidate]))).argmax(1).unique().numel() == 2
            )
    assert 0.0 < art_rate < 1.0, art_rate
    assert our_rate >= art_rate, (our_rate, art_rate)


def _two_map_net() -> nn.Sequential:
    """(1, 2, 2) -> 1x1 conv to maps a0 = x - 0.5, a1 = 0.3 - x -> ReLU -> 1x1 conv d = relu(a0) - 0.01."""
    net = nn.Sequential(nn.Conv2d(1, 2, 1), nn.ReLU(), nn.Conv2d(2, 1, 1))
    with torch.no_grad():
        net[0].weight.copy_(torch.tensor([1.0, -1.0]).reshape(2, 1, 1, 1))
        net[0].bias.copy_(torch.tensor([-0.5, 0.3]))
        net[2].weight.copy_(torch.tensor([1.0, 0.0]).reshape(1, 2, 1, 1))
        net[2].bias.fill_(-0.01)
    return net.eval()


def test_lp_per_map_sign_sign_known_answer():
    """Per-map sign-sign goes to the sequential-LP phase. From x = 0.45 everywhere, map 0 (mean -0.05)
    must turn positive, map 1 stay negative and d = mean(relu(a0)) - 0.01 turn positive: every element
    to at least 0.51. No neuron of map 0 is active at the seed, so the first linearisation needs the
    flipped ReLU states; the answer is confirmed concretely, just above 0.06 and well under the bound."""
    wrapper = ModelWrapper(_two_map_net(), input_shape=(1, 2, 2))
    crit = make_criterion("ss", wrapper, granularity="feature")
    (cond,) = crit.conditions()
    assert cond.cond_units == (0,)
    x0 = np.full((1, 2, 2), 0.45, np.float32)
    ref = wrapper.activations(torch.from_numpy(x0)[None])
    engine = LPEngine()
    assert engine._map_level(crit, crit.alternatives(cond, ref)[0])
    res = engine.search(wrapper, crit, cond, x0, norm="linf", epsilon=0.2)
    assert res.reason == "ok"
    assert crit.satisfied(cond, wrapper.activations(torch.from_numpy(res.candidate)[None]), ref)[0]
    assert 0.06 < res.distance < 0.062
    assert max(engine.solve_times) < 1.0
    # epsilon below 0.06: no input meets it, and the engine says so
    res = engine.search(wrapper, crit, cond, x0, norm="linf", epsilon=0.05)
    assert res.candidate is None and res.reason.startswith("not covered (")


def test_lp_exact_only_and_bad_phase_options(tiny_mlp):
    with pytest.raises(ValueError, match="exact_share"):
        LPEngine(exact_share=1.5)
    with pytest.raises(ValueError, match="margin_growth"):
        LPEngine(margin_growth=0.5)
    # exact_share=1: the exact phase alone; on the first layer its pattern is exact, so its answer is
    # the minimal one, and an LP with the sequential phase gives no smaller distance
    wrapper = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1, 1))
    crit = make_criterion("nc", wrapper)
    x0 = np.array([0.1, 0.2], np.float32)
    acts = wrapper.activations(torch.from_numpy(x0[None]))
    open_conds = [c for c in crit.conditions() if c.layer == "0" and c.id not in crit.covered_by(acts)]
    assert open_conds
    for cond in open_conds:
        exact = LPEngine(exact_share=1.0).search(wrapper, crit, cond, x0, norm="linf", epsilon=0.9)
        both = LPEngine().search(wrapper, crit, cond, x0, norm="linf", epsilon=0.9)
        assert exact.reason == "ok" and both.reason == "ok"
        assert exact.distance <= both.distance + 1e-9


def test_torch_threads_restores_the_count():
    from wamival.dnntest.engines.base import torch_threads

    before = torch.get_num_threads()
    with torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    with pytest.raises(RuntimeError), torch_threads(1):
        raise RuntimeError("inside")
    assert torch.get_num_threads() == before
