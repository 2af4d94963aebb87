"""Running the two CNNs fast: batch norm folded, channels-last memory, fp32 or bf16, CPU or CUDA.

The trained networks (:mod:`wamival.detect.cnn`) stay as they are, for training, the DNN test
generator and the adversary (which need gradients and batch-norm layers).

- ``precision="fp32"`` (the reference) runs the trained networks themselves, unchanged: the
  detections are bit for bit those the adversary and the DNN test generator reason about, and those
  of the code before this module (the golden campaign fixture).
- ``precision="bf16"`` runs a prepared copy: every batch norm that follows a convolution or a linear
  layer is folded into that layer's weight and bias (computed in float64), tensors are channels-last
  (NHWC, the layout oneDNN's convolutions are fastest on), and the convolutions and linear layers run
  under bfloat16 autocast (AVX-512 BF16 or AMX tiles on a CPU, tensor cores on a GPU); softmax and
  sigmoid are taken in float32.
- ``device="cuda"`` moves the networks to the GPU; windows go there as uint8 and are scaled there.

The choice is by measurement (``bench/detect_throughput.py --backends``, BENCHMARKS.md "CNN
inference"): eager PyTorch with these changes against TorchScript freezing and ``torch.compile``.
``torch.compile`` was not kept: it compiles for each new batch size (the number of candidates changes
every frame; BENCHMARKS.md "CNN inference" has the compile times), needs a C++ compiler at run time,
and every worker process would pay that again.

>>> import numpy as np
>>> from wamival.detect.cnn import DetectionRefinementNet, LocationPredictionNet
>>> from wamival.detect.cnn import normalise_windows
>>> from wamival.detect.models import DetectorModels
>>> models = DetectorModels(DetectionRefinementNet().eval(), LocationPredictionNet().eval(), {})
>>> nets = InferenceNets(models, precision="fp32", device="cpu")
>>> nets.dr_prob(np.zeros((2, 4, 21, 21), np.uint8)).shape
(2,)
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from wamival.detect.cnn import normalise_windows
from wamival.detect.models import DetectorModels

__all__ = [
    "DEVICES",
    "PRECISIONS",
    "check_precision",
    "cpu_has_bf16",
    "fold_batch_norm",
    "inference_nets",
    "InferenceNets",
    "resolve_device",
]

PRECISIONS: tuple[str, ...] = ("fp32", "bf16")
DEVICES: tuple[str, ...] = ("auto", "cpu", "cuda")


def resolve_device(device: str) -> torch.device:
    """The torch device for ``cnn.device``.

    Raises
    ------
    ValueError
        For ``"cuda"`` when PyTorch sees no CUDA device, or an unknown name.
    """
    if device not in DEVICES:
        raise ValueError(f"config: cnn.device must be one of {', '.join(DEVICES)}, got {device!r}")
    has_cuda = torch.cuda.is_available()
    if device == "cuda" and not has_cuda:
        build = "built without CUDA" if torch.version.cuda is None else "sees no CUDA device"
        raise ValueError(f"config: cnn.device = 'cuda' but this PyTorch ({torch.__version__}) {build}; "
                         "set cnn.device = 'auto' or 'cpu'")
    return torch.device("cuda" if device == "cuda" or (device == "auto" and has_cuda) else "cpu")


def cpu_has_bf16() -> bool:
    """Whether this CPU runs bfloat16 convolutions natively (AVX-512 BF16 or AMX, through oneDNN)."""
    return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())


def check_precision(precision: str, device: torch.device) -> None:
    """Raise ``ValueError`` when ``precision`` is unknown or the device cannot run it natively.

    bf16 on a CPU without AVX-512 BF16 / AMX would be emulated (slower than fp32), so it is refused
    rather than silently slow; bf16 on a GPU needs compute capability 8.0 or more.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"config: cnn.precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision != "bf16":
        return
    if device.type == "cuda":
        if not torch.cuda.is_bf16_supported():
            raise ValueError(f"config: cnn.precision = 'bf16' but GPU {torch.cuda.get_device_name(device)} "
                             "has no native bfloat16; set cnn.precision = 'fp32'")
    elif not cpu_has_bf16():
        raise ValueError("config: cnn.precision = 'bf16' but this CPU has neither AVX-512 BF16 nor AMX "
                         "(bfloat16 would be emulated, slower than fp32); set cnn.precision = 'fp32'")


def fold_batch_norm(layers: nn.Sequential) -> nn.Sequential:
    """A copy of ``layers`` with each BatchNorm after a Conv2d / Linear folded into that layer.

    Parameters
    ----------
    layers : nn.Sequential
        In eval mode (running statistics are folded; training-mode batch statistics cannot be).

    Returns
    -------
    nn.Sequential
        The same function (to float32 rounding) without the folded batch-norm layers.
    """
    if layers.training:
        raise ValueError("fold_batch_norm needs a network in eval mode (call .eval() first)")
    out: list[nn.Module] = []
    for module in layers:
        prev = out[-1] if out else None
        if isinstance(module, (nn.BatchNorm1d, nn.BatchNorm2d)) and isinstance(prev, (nn.Conv2d, nn.Linear)):
            out[-1] = _folded(prev, module)
        else:
            out.append(copy.deepcopy(module))
    return nn.Sequential(*out).eval()


def _folded(layer: nn.Conv2d | nn.Linear, bn: nn.BatchNorm1d | nn.BatchNorm2d) -> nn.Module:
    fused = copy.deepcopy(layer)
    w = layer.weight.detach().double()
    b = (layer.bias.detach().double() if layer.bias is not None
         else torch.zeros(w.shape[0], dtype=torch.float64))
    scale = bn.weight.detach().double() / torch.sqrt(bn.running_var.double() + bn.eps)
    shift = bn.bias.detach().double() - bn.running_mean.double() * scale
    fused.weight = nn.Parameter((w * scale.reshape(-1, *([1] * (w.dim() - 1)))).float(), requires_grad=False)
    fused.bias = nn.Parameter((b * scale + shift).float(), requires_grad=False)
    return fused


class InferenceNets:
    """N_dr and N_lp prepared for inference (see the module notes).

    Parameters
    ----------
    models : DetectorModels
        The trained pair (left untouched).
    precision : {"fp32", "bf16"}
    device : {"auto", "cpu", "cuda"}

    Raises
    ------
    ValueError
        When the device or the precision is not available here (see :func:`resolve_device`,
        :func:`check_precision`).
    """

    def __init__(self, models: DetectorModels, *, precision: str = "fp32", device: str = "auto") -> None:
        self.device = resolve_device(device)
        check_precision(precision, self.device)
        self.precision = precision
        self.lp_output = models.lp.output
        self._models = models
        self._prepared: dict[str, nn.Module] = {}

    def _net(self, name: str) -> nn.Module:
        """The network that runs ``models.dr`` / ``models.lp`` here, made on first use.

        fp32 on the CPU is the trained network itself (the reference: bit for bit what the DNN test
        generator and the adversary see); fp32 on a GPU is a copy of it there; bf16 is the folded,
        channels-last copy.
        """
        if name not in self._prepared:
            module = getattr(self._models, name)
            # the shipped networks are a chain in ``.layers``; a user's pair runs as it is (bf16: unfolded)
            chain = getattr(module, "layers", None)
            net = chain if isinstance(chain, nn.Sequential) else module
            if self.precision == "fp32":
                if net.training:
                    raise ValueError(f"models.{name} is in training mode; call .eval() before inference")
                prepared = net if self.device.type == "cpu" else copy.deepcopy(net).to(self.device)
            else:
                copied = fold_batch_norm(net) if net is chain else copy.deepcopy(net).eval()
                prepared = copied.to(self.device, memory_format=torch.channels_last)
            self._prepared[name] = prepared
        return self._prepared[name]

    def _forward(self, net: nn.Module, windows: np.ndarray) -> torch.Tensor:
        if self.precision == "fp32":
            # the reference scaling of :func:`wamival.detect.cnn.normalise_windows`, on the device
            return net(normalise_windows(windows).to(self.device))
        x = torch.from_numpy(np.ascontiguousarray(windows, dtype=np.uint8)).to(self.device)
        x = (x.float() / 255.0).contiguous(memory_format=torch.channels_last)
        with torch.autocast(self.device.type, dtype=torch.bfloat16):
            return net(x).float()

    def dr_prob(self, windows: np.ndarray, batch_size: int = 1024) -> np.ndarray:
        """N_dr vehicle probabilities, shape (K,) float32, for uint8 windows (K, N + 1, S, S)."""
        out = np.zeros(len(windows), np.float32)
        with torch.inference_mode():
            for i in range(0, len(windows), batch_size):
                logits = self._forward(self._net("dr"), windows[i:i + batch_size])
                out[i:i + batch_size] = torch.softmax(logits, dim=1)[:, 1].cpu().numpy()
        return out

    def lp_heatmaps(self, windows: np.ndarray, batch_size: int = 1024) -> np.ndarray:
        """N_lp heat maps, shape (M, G, G) float32 in [0, 1], for uint8 windows (M, N + 1, S, S)."""
        g = self.lp_output
        out = np.zeros((len(windows), g, g), np.float32)
        with torch.inference_mode():
            for i in range(0, len(windows), batch_size):
                logits = self._forward(self._net("lp"), windows[i:i + batch_size])
                out[i:i + batch_size] = torch.sigmoid(logits).reshape(-1, g, g).cpu().numpy()
        return out


def inference_nets(models: DetectorModels, *, precision: str = "fp32", device: str = "auto") -> InferenceNets:
    """The :class:`InferenceNets` of ``models`` for this precision and device, built once per pair.

    The prepared copy is kept on the ``models`` object (its ``inference`` slot), so a detector, a
    replay and a worker that share one loaded pair prepare it once.
    """
    key = (precision, device)
    cache = models.inference
    if key not in cache:
        cache[key] = InferenceNets(models, precision=precision, device=device)
    return cache[key]

