"""`wamival dnntest` on non-chain networks built in the tests: a torchvision-style ResNet-18 on 32x32
inputs (gradient engine, nc and ss) and a residual CNN of N_dr's size (LP engine)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from wamival.cli import main


def _run(tmp_path, model: str, shape: tuple[int, ...], criterion: str, engine: str, budget: int) -> dict:
    inputs = tmp_path / f"{criterion}_{engine}.npy"
    np.save(inputs, np.random.default_rng(0).uniform(0.2, 0.8, (2, *shape)).astype(np.float32))
    out = tmp_path / f"out_{criterion}_{engine}"
    argv = ["dnntest", "--model", model, "--inputs", str(inputs), "--criterion", criterion,
            "--engine", engine, "--norm", "linf", "--epsilon", "0.05", "--budget", str(budget),
            "--time-limit", "5", "--out", str(out)]
    assert main(argv) == 0
    return json.loads((out / "summary.json").read_text()) | {
        "coverage_file": json.loads((out / "coverage.json").read_text())}


@pytest.mark.slow
@pytest.mark.parametrize("criterion", ["nc", "ss"])
def test_gradient_engine_on_resnet18(tmp_path, criterion) -> None:
    summary = _run(tmp_path, "graph_nets:resnet18", (3, 32, 32), criterion, "gradient", 1)
    per_layer = summary["coverage_file"]["per_layer"]
    assert summary["iterations"] == 1
    if criterion == "nc":  # every layer that feeds a ReLU, the residual additions included
        assert {"conv1", "layer1.0.conv1", "layer1.0.add", "layer4.1.add"} <= set(per_layer)
        assert len(per_layer) == 1 + 8 * 2
    else:  # sign-sign pairs: decisions on the additions fed by both branches
        assert any(k.endswith(".add") for k in per_layer) and "fc" in per_layer


def test_lp_engine_on_a_residual_cnn_of_ndr_size(tmp_path) -> None:
    summary = _run(tmp_path, "graph_nets:residual_cnn", (4, 21, 21), "nc", "lp", 3)
    assert summary["iterations"] == 3
    assert "block1.add" in summary["coverage_file"]["per_layer"]
