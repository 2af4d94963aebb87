"""Fast CNN inference: folded batch norm, channels-last, bf16, device choice and its errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wamival.config import CNNConfig, Config
from wamival.detect import inference
from wamival.detect.cnn import (
    DetectionRefinementNet,
    LocationPredictionNet,
    heatmap,
    normalise_windows,
    vehicle_probability,
)
from wamival.detect.inference import InferenceNets, fold_batch_norm, inference_nets
from wamival.detect.models import DetectorModels
from wamival.detect.pipeline import Detector, run_dr, run_lp

NO_CUDA = "no CUDA device here (this test needs a GPU machine; it runs there)"


def _models(seed: int = 0) -> DetectorModels:
    """A pair with non-trivial batch-norm statistics (fresh layers have mean 0, var 1: folding them
    would test nothing)."""
    torch.manual_seed(seed)
    dr, lp = DetectionRefinementNet(), LocationPredictionNet()
    for net in (dr, lp):
        for m in net.modules():
            if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.2, 3.0)
                m.weight.data.uniform_(0.5, 1.5)
                m.bias.data.uniform_(-0.3, 0.3)
        net.eval()
    return DetectorModels(dr, lp, {})


def _windows(n: int, size: int, seed: int = 1) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, 4, size, size), dtype=np.uint8)


def _eager(models: DetectorModels, dr_x: np.ndarray, lp_x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    with torch.inference_mode():
        return (vehicle_probability(models.dr(normalise_windows(dr_x))).numpy(),
                heatmap(models.lp(normalise_windows(lp_x))).numpy())


def test_fp32_is_the_trained_networks_bit_for_bit() -> None:
    models = _models()
    dr_x, lp_x = _windows(64, 21), _windows(16, 45)
    want_dr, want_lp = _eager(models, dr_x, lp_x)
    nets = InferenceNets(models, precision="fp32", device="cpu")
    np.testing.assert_array_equal(nets.dr_prob(dr_x), want_dr)
    np.testing.assert_array_equal(nets.lp_heatmaps(lp_x), want_lp)


def test_folded_batch_norm_computes_the_same_function() -> None:
    models = _models()
    x = torch.from_numpy(_windows(64, 21)).float() / 255.0
    folded = fold_batch_norm(models.dr.layers)
    with torch.inference_mode():
        np.testing.assert_allclose(folded(x).numpy(), models.dr(x).numpy(), atol=1e-4, rtol=1e-5)
    bn = (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)
    assert not any(isinstance(m, bn) for m in folded.modules())
    assert sum(isinstance(m, bn) for m in models.dr.modules()) == 4


def test_batch_size_does_not_change_the_answer_beyond_rounding() -> None:
    models = _models()
    x = _windows(50, 21)
    nets = InferenceNets(models, precision="fp32", device="cpu")
    np.testing.assert_allclose(nets.dr_prob(x, batch_size=7), nets.dr_prob(x, batch_size=1024), atol=1e-6)


def test_fold_leaves_the_trained_network_untouched_and_needs_eval_mode() -> None:
    models = _models()
    before = {k: v.clone() for k, v in models.dr.state_dict().items()}
    fold_batch_norm(models.dr.layers)
    assert all(torch.equal(before[k], v) for k, v in models.dr.state_dict().items())
    models.dr.train()
    with pytest.raises(ValueError, match="eval mode"):
        fold_batch_norm(models.dr.layers)


def test_bf16_is_close_to_fp32_or_refused_where_the_cpu_lacks_it() -> None:
    models = _models()
    if not inference.cpu_has_bf16():  # the error path; the numbers are checked where the CPU has it
        with pytest.raises(ValueError, match="neither AVX-512 BF16 nor AMX"):
            InferenceNets(models, precision="bf16", device="cpu")
        return
    dr_x, lp_x = _windows(200, 21), _windows(20, 45)
    fp32 = InferenceNets(models, precision="fp32", device="cpu")
    bf16 = InferenceNets(models, precision="bf16", device="cpu")
    p32, p16 = fp32.dr_prob(dr_x), bf16.dr_prob(dr_x)
    # bf16 keeps 8 significant bits: a probability moves by a few 1e-3 at most
    assert np.abs(p32 - p16).max() < 0.05
    assert np.abs(fp32.lp_heatmaps(lp_x) - bf16.lp_heatmaps(lp_x)).max() < 0.05
    assert p16.dtype == np.float32


def test_inference_nets_are_built_once_per_pair_precision_and_device() -> None:
    models = _models()
    a = inference_nets(models, precision="fp32", device="cpu")
    assert inference_nets(models, precision="fp32", device="cpu") is a
    x = _windows(3, 21)
    np.testing.assert_array_equal(run_dr(models, x, CNNConfig(device="cpu")), a.dr_prob(x))
    assert run_lp(models, _windows(2, 45), CNNConfig(device="cpu")).shape == (2, 15, 15)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_a_detector_prepares_both_networks_before_the_first_frame(precision: str,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """Folding and reordering happen at construction, not inside the first frame that has windows."""
    if precision == "bf16" and not inference.cpu_has_bf16():
        # the error path (no skip, which CI=true would fail): the refusal comes at construction too
        with pytest.raises(ValueError, match="neither AVX-512 BF16 nor AMX"):
            Detector(Config().with_overrides(["cnn.precision=bf16", "cnn.device=cpu"]), _models())
        return
    made = []
    prepare = InferenceNets._net
    monkeypatch.setattr(InferenceNets, "_net", lambda self, name: made.append(name) or prepare(self, name))
    models = _models()
    Detector(Config().with_overrides([f"cnn.precision={precision}", "cnn.device=cpu"]), models)
    assert sorted(set(made)) == ["dr", "lp"]
    nets = inference_nets(models, precision=precision, device="cpu")
    assert sorted(nets._prepared) == ["dr", "lp"]


def test_config_rejects_unknown_precision_and_device() -> None:
    with pytest.raises(ValueError, match="cnn.precision must be fp32 or bf16"):
        Config().with_overrides(["cnn.precision=fp16"])
    with pytest.raises(ValueError, match="cnn.device must be auto, cpu or cuda"):
        Config().with_overrides(["cnn.device=tpu"])


def test_cuda_without_cuda_is_a_clear_error_before_the_first_frame(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    config = Config().with_overrides(["cnn.device=cuda"])
    with pytest.raises(ValueError, match=r"cnn.device = 'cuda' but this PyTorch .* set cnn.device = 'auto'"):
        Detector(config, _models())
    assert inference.resolve_device("auto").type == "cpu"


def test_bf16_without_cpu_support_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(inference, "cpu_has_bf16", lambda: False)
    with pytest.raises(ValueError, match="neither AVX-512 BF16 nor AMX.*set cnn.precision = 'fp32'"):
        InferenceNets(_models(), precision="bf16", device="cpu")


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason=NO_CUDA)
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_cuda_agrees_with_the_cpu(precision: str) -> None:
    models = _models()
    dr_x, lp_x = _windows(300, 21), _windows(30, 45)
    cpu = InferenceNets(models, precision="fp32", device="cpu")
    gpu = InferenceNets(models, precision=precision, device="cuda")
    tol = 1e-4 if precision == "fp32" else 0.05
    np.testing.assert_allclose(gpu.dr_prob(dr_x), cpu.dr_prob(dr_x), atol=tol)
    np.testing.assert_allclose(gpu.lp_heatmaps(lp_x), cpu.lp_heatmaps(lp_x), atol=tol)
