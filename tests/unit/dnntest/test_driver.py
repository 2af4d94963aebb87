import json
import textwrap

import numpy as np
import pytest
import torch

from wamival.cli import main
from wamival.dnntest.coverage import make_criterion
from wamival.dnntest.driver import run_dnntest
from wamival.dnntest.engines import make_engine
from wamival.dnntest.model import ModelWrapper
from wamival.dnntest.oracle import ClassifierOracle


@pytest.mark.parametrize(
    ("net", "criterion", "engine", "norm", "eps"),
    [
        ("tiny_cnn", "nc", "lp", "linf", 0.3),
        ("tiny_cnn", "nc", "gradient", "l2", 1.0),
        ("tiny_mlp", "ss", "gradient", "linf", 0.3),
        ("tiny_mlp", "sv", "lp", "linf", 0.3),
        ("tiny_cnn", "nc", "l0", "l0", 5),
        ("tiny_mlp", "ds", "lp", "linf", 0.3),
    ],
)
def test_every_kept_test_meets_its_condition(request, tmp_path, net, criterion, engine, norm, eps):
    model = request.getfixturevalue(net)
    shape = (1, 6, 6) if net == "tiny_cnn" else (2,)
    w = ModelWrapper(model, input_shape=shape)
    x = torch.rand(6, *shape, generator=torch.Generator().manual_seed(9)).numpy()
    crit = make_criterion(criterion, w)
    out = tmp_path / "run"
    suite = run_dnntest(
        w,
        x,
        criterion=crit,
        engine=make_engine(engine),
        norm=norm,
        epsilon=eps,
        budget=15,
        seed=1,
        oracle=ClassifierOracle(),
        out_dir=out,
    )
    assert len(suite.inputs) > 0
    for cand, idx, dist, cid in zip(
        suite.inputs, suite.seed_index, suite.distance, suite.condition, strict=True
    ):
        ref = w.activations(torch.from_numpy(x[idx : idx + 1]))
        assert crit.satisfied(crit.condition(str(cid)), w.activations(torch.from_numpy(cand)[None]), ref)[0]
        d = cand.astype(np.float64) - x[idx]
        got = {"linf": np.abs(d).max(), "l2": np.linalg.norm(d), "l0": float((np.abs(d) > 1e-7).sum())}[norm]
        assert got == pytest.approx(dist, abs=1e-5) and dist <= eps + 1e-5
    # the coverage history, recomputed from what the suite holds: the seeds' coverage (one-input
    # criteria), then each kept test's (pairwise: with its seed) in the order they were kept
    assert [h["iteration"] for h in suite.history] == list(range(1, suite.iterations + 1))
    covered = set() if crit.pairwise else crit.covered_by(w.activations(torch.from_numpy(x)))
    after = [len(covered)]
    for cand, idx in zip(suite.inputs, suite.seed_index, strict=True):
        acts = w.activations(torch.from_numpy(cand)[None])
        ref = w.activations(torch.from_numpy(x[idx : idx + 1])) if crit.pairwise else None
        covered |= crit.covered_by(acts, ref) if crit.pairwise else crit.covered_by(acts)
        after.append(len(covered))
    total = len(crit.conditions())
    for h in suite.history:
        assert h["covered"] == after[h["tests"]], h
        assert h["ratio"] == pytest.approx(after[h["tests"]] / total)
    assert suite.coverage["overall"]["covered"] == len(covered) and after[-1] > after[0]
    data = np.load(out / "tests.npz")
    assert set(data.files) == {"inputs", "seed_index", "distance", "condition", "adversarial"}
    np.testing.assert_array_equal(data["inputs"], suite.inputs)
    cov = json.loads((out / "coverage.json").read_text())
    assert cov["overall"]["covered"] == round(cov["overall"]["ratio"] * cov["overall"]["total"])
    assert len(cov["iterations"]) == suite.iterations
    assert set(cov["not_covered"]) <= {c.id for c in crit.conditions()}
    assert all(r.startswith("not covered (") for r in cov["not_covered"].values())
    if net == "tiny_cnn":  # images: an (original, new, difference) triple per adversarial example
        pngs = sorted((out / "adversarial").glob("*.png"))
        assert len(pngs) == 3 * int(suite.adversarial.sum())
    assert (out / "summary.json").exists() and (out / "summary.txt").exists()


def test_driver_bad_arguments(tiny_cnn):
    w = ModelWrapper(tiny_cnn, input_shape=(1, 6, 6))
    crit = make_criterion("nc", w)
    x = np.zeros((2, 1, 6, 6), np.float32)
    with pytest.raises(ValueError, match="epsilon"):
        run_dnntest(w, x, criterion=crit, engine=make_engine("gradient"), norm="linf", epsilon=0, budget=1)
    with pytest.raises(ValueError, match="supports norms"):
        run_dnntest(w, x, criterion=crit, engine=make_engine("lp"), norm="l2", epsilon=0.1, budget=1)
    with pytest.raises(ValueError, match="shape"):
        run_dnntest(
            w, x[:, :, :5], criterion=crit, engine=make_engine("lp"), norm="linf", epsilon=0.1, budget=1
        )


def _write_model_module(tmp_path) -> None:
    (tmp_path / "dnntest_cli_model.py").write_text(
        textwrap.dedent("""
        import torch
        from torch import nn

        def build():
            torch.manual_seed(0)
            return nn.Sequential(nn.Conv2d(2, 3, 3, padding=1), nn.BatchNorm2d(3), nn.ReLU(), nn.MaxPool2d(2),
                                 nn.Flatten(), nn.Linear(3 * 4 * 4, 2), nn.Softmax(dim=1)).eval()

        def not_a_model():
            return 3
    """)
    )


def test_cli_end_to_end(tmp_path, monkeypatch, capsys):
    _write_model_module(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    inputs = tmp_path / "x.npy"
    np.save(inputs, np.random.default_rng(0).uniform(0, 1, (5, 2, 8, 8)).astype(np.float32))
    out = tmp_path / "out"
    rc = main(
        [
            "dnntest",
            "--model",
            "dnntest_cli_model:build",
            "--inputs",
            str(inputs),
            "--criterion",
            "nc",
            "--engine",
            "lp",
            "--norm",
            "linf",
            "--epsilon",
            "0.2",
            "--budget",
            "8",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    assert "iterations" in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["criterion"] == "nc" and summary["iterations"] == 8
    # bad inputs: one clear line, exit status 2
    bad = tmp_path / "bad.npy"
    np.save(bad, np.full((2, 2, 8, 8), 3.0, np.float32))
    cases = [
        (["--inputs", str(bad)], "input range"),
        (["--inputs", str(inputs), "--epsilon", "0"], "epsilon"),
        (["--inputs", str(inputs), "--model", "dnntest_cli_model:not_a_model"], "torch.nn.Module"),
        (["--inputs", str(inputs), "--model", "no_such_module_xyz:build"], "cannot import"),
        (["--inputs", str(tmp_path / "missing.npy")], "does not exist"),
        (["--inputs", str(inputs), "--input-range", "1,0"], "LO < HI"),
    ]
    for extra, message in cases:
        argv = [
            "dnntest",
            "--model",
            "dnntest_cli_model:build",
            "--criterion",
            "nc",
            "--engine",
            "gradient",
            "--out",
            str(tmp_path / "o2"),
        ]
        argv += extra
        assert main(argv) == 2
        assert message in capsys.readouterr().err


def test_cli_deepgauge_and_missing_trained_weights(tmp_path, monkeypatch, capsys):
    import sys

    _write_model_module(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    inputs = tmp_path / "x.npy"
    np.save(inputs, np.random.default_rng(1).uniform(0, 1, (6, 2, 8, 8)).astype(np.float32))
    train = tmp_path / "train.npy"
    np.save(train, np.random.default_rng(2).uniform(0.3, 0.7, (20, 2, 8, 8)).astype(np.float32))
    out = tmp_path / "kmnc"
    argv = [
        "dnntest",
        "--model",
        "dnntest_cli_model:build",
        "--inputs",
        str(inputs),
        "--criterion",
        "nbc",
        "--engine",
        "gradient",
        "--epsilon",
        "0.3",
        "--budget",
        "5",
        "--profile-inputs",
        str(train),
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    cov = json.loads((out / "coverage.json").read_text())
    assert cov["criterion"] == "nbc" and cov["overall"]["covered"] > 0
    monkeypatch.setitem(sys.modules, "wamival.detect.models", None)
    argv = ["dnntest", "--model", "ndr", "--inputs", str(inputs), "--out", str(tmp_path / "ndr")]
    assert main(argv) == 2
    assert "trained weights" in capsys.readouterr().err
