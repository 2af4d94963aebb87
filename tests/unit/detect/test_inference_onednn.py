"""The bf16 CPU path as fused oneDNN primitives (:class:`wamival.detect.inference.OneDNNChain`).

The judge is the trained network itself in float32 (batch norm unfolded, windows scaled by 1/255 the
reference way); bf16 keeps 8 significant bits, so outputs agree to a few 1e-3.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from wamival.detect import inference
from wamival.detect.cnn import DetectionRefinementNet, LocationPredictionNet, normalise_windows
from wamival.detect.inference import InferenceNets, OneDNNChain, as_onednn_chain, fold_batch_norm
from wamival.detect.models import DetectorModels

pytestmark = pytest.mark.skipif(not (inference.cpu_has_bf16() and inference.onednn_available()),
                                reason="this CPU or PyTorch build has no native bf16 oneDNN path "
                                       "(the autocast fallback is test_inference.py's)")


def _trained_like(net: nn.Module, seed: int) -> nn.Module:
    """Non-trivial batch-norm statistics, so that folding them is tested too."""
    torch.manual_seed(seed)
    for m in net.modules():
        if isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.2, 3.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.3, 0.3)
    return net.eval()


def _grey(n: int, c: int, size: int, seed: int = 3) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, c, size, size), dtype=np.uint8)


def _run(chain: OneDNNChain, x8: np.ndarray) -> np.ndarray:
    x = torch.from_numpy(x8).to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        return chain(x).float().numpy()


@pytest.mark.parametrize("net_cls", [DetectionRefinementNet, LocationPredictionNet])
def test_the_fused_chain_computes_the_trained_network(net_cls: type[nn.Module]) -> None:
    net = _trained_like(net_cls(), seed=0)
    x8 = _grey(40, 4, net.window)
    with torch.inference_mode():
        want = net(normalise_windows(x8)).numpy()
    chain = as_onednn_chain(fold_batch_norm(net.layers), (4, net.window, net.window))
    assert isinstance(chain, OneDNNChain)
    got = _run(chain, x8)
    scale = np.abs(want).max()
    assert np.abs(got - want).max() < 0.03 * scale, (np.abs(got - want).max(), scale)
    # the flatten permutation matters: a chain that skipped it would be far off, not 3 % off
    assert np.corrcoef(got.ravel(), want.ravel())[0, 1] > 0.999


def test_every_batch_size_gives_the_same_answer() -> None:
    net = _trained_like(DetectionRefinementNet(), seed=1)
    chain = as_onednn_chain(fold_batch_norm(net.layers), (4, 21, 21))
    x8 = _grey(37, 4, 21)
    whole = _run(chain, x8)
    parts = np.concatenate([_run(chain, x8[i:i + 5]) for i in range(0, 37, 5)])
    single = np.concatenate([_run(chain, x8[i:i + 1]) for i in range(3)])
    np.testing.assert_allclose(parts, whole, atol=2e-2)
    np.testing.assert_allclose(single, whole[:3], atol=2e-2)


def test_a_chain_that_starts_with_a_linear_layer_takes_the_grey_level_scale() -> None:
    torch.manual_seed(2)
    chain = nn.Sequential(nn.Flatten(), nn.Linear(2 * 5 * 5, 16), nn.ReLU(), nn.Linear(16, 3)).eval()
    x8 = _grey(9, 2, 5)
    with torch.inference_mode():
        want = chain(normalise_windows(x8)).numpy()
    got = _run(as_onednn_chain(chain, (2, 5, 5)), x8)
    np.testing.assert_allclose(got, want, atol=0.03 * np.abs(want).max())


@pytest.mark.parametrize("layer", [nn.Tanh(), nn.AvgPool2d(2), nn.MaxPool2d(3, stride=2), nn.Dropout2d(0.1)])
def test_layers_outside_the_fused_set_fall_back(layer: nn.Module) -> None:
    chain = nn.Sequential(nn.Conv2d(4, 8, 3, padding=1), layer, nn.Flatten()).eval()
    with pytest.raises(TypeError, match="cannot run layer 1"):
        OneDNNChain(chain, (4, 9, 9))
    assert as_onednn_chain(chain, (4, 9, 9)) is None


def test_the_shipped_pair_runs_fused_in_bf16_and_agrees_with_fp32() -> None:
    dr, lp = _trained_like(DetectionRefinementNet(), 4), _trained_like(LocationPredictionNet(), 5)
    models = DetectorModels(dr, lp, {})
    bf16 = InferenceNets(models, precision="bf16", device="cpu")
    fp32 = InferenceNets(models, precision="fp32", device="cpu")
    assert isinstance(bf16._net("dr"), OneDNNChain) and isinstance(bf16._net("lp"), OneDNNChain)
    dr_x, lp_x = _grey(300, 4, 21), _grey(20, 4, 45)
    assert np.abs(bf16.dr_prob(dr_x, batch_size=64) - fp32.dr_prob(dr_x)).max() < 0.02
    assert np.abs(bf16.lp_heatmaps(lp_x, batch_size=8) - fp32.lp_heatmaps(lp_x)).max() < 0.02
    # the trained networks are left as they were (the adversary and the DNN test generator use them)
    assert any(isinstance(m, nn.BatchNorm2d) for m in models.dr.modules())
