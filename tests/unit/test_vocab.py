"""The vocabulary: one list per kind of name, and the engines' norms read from the engine classes."""

import pytest

from wamival import vocab
from wamival.dnntest.engines import ENGINE_CLASSES, GradientEngine, L0Engine, LPEngine


def test_engines_are_the_engine_classes_and_their_norms_are_declared_there():
    assert set(vocab.ENGINES) == set(ENGINE_CLASSES)
    assert vocab.engine_norms("gradient") == GradientEngine.norms == ("linf", "l2")
    assert vocab.engine_norms("lp") == LPEngine.norms == ("linf",)
    assert vocab.engine_norms("l0") == L0Engine.norms == ("l0",)
    every = {n for e in vocab.ENGINES for n in vocab.engine_norms(e)}
    assert every == set(vocab.NORMS)  # every norm has an engine


def test_auto_picks_the_paper_engines():
    assert [vocab.auto_engine(n) for n in vocab.NORMS] == ["gradient", "gradient", "l0"]
    with pytest.raises(ValueError, match="unknown norm 'l1'; choose linf, l2 or l0"):
        vocab.auto_engine("l1")
    with pytest.raises(ValueError, match="unknown engine 'pgd'"):
        vocab.engine_norms("pgd")


def test_every_criterion_is_one_the_test_generator_builds():
    import numpy as np
    import torch

    from wamival.dnntest.coverage import make_criterion, profile
    from wamival.dnntest.model import ModelWrapper

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Conv2d(1, 2, 3), torch.nn.ReLU(), torch.nn.Flatten(),
                              torch.nn.Linear(2 * 4 * 4, 3), torch.nn.ReLU(), torch.nn.Linear(3, 2))
    wrapper = ModelWrapper(net, input_shape=(1, 6, 6))
    prof = profile(wrapper, np.random.default_rng(0).random((4, 1, 6, 6), dtype=np.float32))
    for name in vocab.CRITERIA:
        criterion = make_criterion(name, wrapper, prof=prof if name in vocab.DEEPGAUGE_KINDS else None)
        assert criterion is not None
    assert set(vocab.ADVERSARY_CRITERIA) < set(vocab.CRITERIA)
    assert not set(vocab.ADVERSARY_CRITERIA) & set(vocab.DEEPGAUGE_KINDS)  # no profile in a campaign
    with pytest.raises(ValueError, match="unknown criterion 'nope'; choose nc, ss, ds"):
        make_criterion("nope", wrapper)


def test_one_of():
    assert vocab.one_of(("a",)) == "a"
    assert vocab.one_of(("a", "b", "c")) == "a, b or c"


def test_importing_the_vocabulary_loads_no_torch():
    import subprocess
    import sys

    code = "import sys, wamival.vocab, wamival.config; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
