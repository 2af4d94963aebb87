"""Running the two CNNs fast: batch norm folded, channels-last memory, fp32 or bf16, CPU or CUDA.

The trained networks (:mod:`wamival.detect.cnn`) stay as they are, for training, the DNN test
generator and the adversary (which need gradients and batch-norm layers).

- ``precision="fp32"`` (the reference) runs the trained networks themselves, unchanged: the
  detections are bit for bit those the adversary and the DNN test generator reason about, and those
  of the code before this module (the golden campaign fixture).
- ``precision="bf16"`` runs a prepared copy: every batch norm that follows a convolution or a linear
  layer is folded into that layer's weight and bias (computed in float64) and the layers run in
  bfloat16 (AVX-512 BF16 or AMX tiles on a CPU, tensor cores on a GPU); softmax and sigmoid are
  taken in float32. On a CPU the folded chain runs as oneDNN primitives (:class:`OneDNNChain`): the
  weights are reordered once into oneDNN's blocked layout, each ReLU is fused into the convolution or
  linear layer before it (a post-op, not a second pass over memory), activations stay channels-last
  (NHWC), the first linear layer's weight is permuted once so that flattening an NHWC map is a view,
  and the 1/255 grey-level scale is folded into the first convolution, so uint8 windows enter as
  bfloat16 integers (exact: bfloat16 holds 0..256). Elsewhere (a GPU; a user's network that is not a
  plain conv / ReLU / max-pool / linear chain) the folded copy runs channels-last under bfloat16
  autocast.
- ``device="cuda"`` moves the networks to the GPU; windows go there as uint8 and are scaled there.

The choice is by measurement (``bench/detect_throughput.py --backends``, BENCHMARKS.md "Detector:
throughput, session 3"): the oneDNN chain against eager autocast, TorchScript freezing and
``torch.compile`` (inductor with weight freezing, which emits the same fused oneDNN calls). It was
equal on N_dr and at most 1.3x faster on N_lp (overlapping spreads), compiles for 7-67 s per network
and batch shape (the number of candidates changes every frame), needs a C++ compiler at run time,
and every worker process would pay that again, so it was not kept. ONNX Runtime (fp32; its CPU
provider has no bfloat16 convolutions) and OpenVINO (fp32 and bf16) on the same folded networks,
measured in session 4 (BENCHMARKS.md): at the package's batch sizes OpenVINO bf16 was 1.07-1.31x
slower than the oneDNN chain; at its best batch (256) it ran N_lp 1.12-1.28x faster than the chain at
its default (16 windows), 1-2 % of a frame; ONNX Runtime fp32 at its best batch was 1.4-2.3x faster
than the trained fp32 network, but not bit-equal to it (6.6e-7), and fp32 is the unchanged reference.
Neither was kept (a second runtime and a model export for at most a few per cent of a frame).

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
    "OneDNNChain",
    "onednn_available",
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


def onednn_available() -> bool:
    """Whether this PyTorch has the oneDNN fused convolution / linear primitives :class:`OneDNNChain` uses."""
    return bool(torch.backends.mkldnn.is_available()
                and hasattr(torch.ops.mkldnn, "_convolution_pointwise")
                and hasattr(torch.ops.mkldnn, "_linear_pointwise")
                and hasattr(torch._C._nn, "mkldnn_reorder_conv2d_weight"))


class OneDNNChain(nn.Module):
    """A folded conv / ReLU / max-pool / flatten / linear chain as fused bfloat16 oneDNN primitives.

    Convention: the input is (B, C, S, S) **unscaled** grey levels (0..255) as bfloat16, channels-last;
    the output is the chain's logits as bfloat16, for ``chain(x * input_scale)``.

    Parameters
    ----------
    chain : nn.Sequential
        Batch norm already folded (:func:`fold_batch_norm`), in eval mode; only Conv2d (numeric
        padding), ReLU, MaxPool2d (square, stride = kernel, no padding), Flatten and Linear.
    input_shape : (C, S, S)
        One window's shape.
    input_scale : float
        Folded into the first weighted layer (1/255: windows enter as grey levels).
    batch_hint : int
        The batch size oneDNN reorders the weights for (any batch size runs).

    Raises
    ------
    TypeError
        For a layer outside that set (:func:`as_onednn_chain` returns None for those instead).
    """

    def __init__(self, chain: nn.Sequential, input_shape: tuple[int, int, int], *,
                 input_scale: float = 1.0 / 255.0, batch_hint: int = 256) -> None:
        super().__init__()
        mods = list(chain)
        self._ops: list[tuple] = []
        c, h, w = input_shape
        flat_chw: tuple[int, int, int] | None = None
        scale = float(input_scale)  # folded into the first weighted layer
        i = 0
        while i < len(mods):
            m = mods[i]
            fused_relu = (isinstance(m, (nn.Conv2d, nn.Linear)) and i + 1 < len(mods)
                          and isinstance(mods[i + 1], nn.ReLU))
            attr = "relu" if fused_relu else "none"
            if isinstance(m, nn.Conv2d) and not isinstance(m.padding, str) and m.padding_mode == "zeros":
                weight = (m.weight.detach().double() * scale).to(torch.bfloat16)
                scale = 1.0
                args = (list(m.padding), list(m.stride), list(m.dilation), m.groups)
                packed = torch._C._nn.mkldnn_reorder_conv2d_weight(
                    weight.contiguous().to_mkldnn(), *args, [batch_hint, c, h, w])
                self._ops.append(("conv", packed, _bias(m, m.out_channels), *args, attr))
                h = (h + 2 * m.padding[0] - m.dilation[0] * (m.kernel_size[0] - 1) - 1) // m.stride[0] + 1
                w = (w + 2 * m.padding[1] - m.dilation[1] * (m.kernel_size[1] - 1) - 1) // m.stride[1] + 1
                c = m.out_channels
            elif isinstance(m, nn.Linear):
                weight = m.weight.detach().double() * scale
                scale = 1.0
                if flat_chw is not None:
                    # flattening an NHWC map is a view; reorder the weight's columns to (h, w, c) to match
                    fc, fh, fw = flat_chw
                    weight = weight.reshape(-1, fc, fh, fw).permute(0, 2, 3, 1).reshape(weight.shape[0], -1)
                    flat_chw = None
                weight = weight.to(torch.bfloat16).contiguous()
                self._ops.append(("linear", torch.ops.mkldnn._reorder_linear_weight(weight, batch_hint),
                                  _bias(m, m.out_features), attr))
            elif isinstance(m, nn.ReLU):
                self._ops.append(("relu",))
            elif isinstance(m, nn.MaxPool2d) and _plain_pool(m):
                k = int(m.kernel_size)
                self._ops.append(("pool", k))
                h, w = h // k, w // k
            elif isinstance(m, nn.Flatten) and m.start_dim == 1 and m.end_dim == -1 and flat_chw is None:
                flat_chw = (c, h, w)
                self._ops.append(("flatten",))
            else:
                raise TypeError(f"OneDNNChain cannot run layer {i} ({type(m).__name__}) as a fused primitive")
            i += 2 if fused_relu else 1

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for op in self._ops:
            kind = op[0]
            if kind == "conv":
                x = torch.ops.mkldnn._convolution_pointwise(x, *op[1:8], [], "")
            elif kind == "pool":
                x = nn.functional.max_pool2d(x, op[1], op[1])
            elif kind == "relu":
                x = torch.relu(x)
            elif kind == "flatten":
                x = x.permute(0, 2, 3, 1).reshape(x.shape[0], -1)
            else:
                x = torch.ops.mkldnn._linear_pointwise(x, op[1], op[2], op[3], [], "")
        return x


def _bias(layer: nn.Conv2d | nn.Linear, n: int) -> torch.Tensor:
    return (layer.bias.detach() if layer.bias is not None else torch.zeros(n)).to(torch.bfloat16)


def _plain_pool(m: nn.MaxPool2d) -> bool:
    k, st = m.kernel_size, m.stride if m.stride is not None else m.kernel_size
    return (isinstance(k, int) and (st == k or st == (k, k)) and m.padding in (0, (0, 0))
            and m.dilation in (1, (1, 1)) and not m.ceil_mode and not m.return_indices)


def as_onednn_chain(chain: nn.Sequential, input_shape: tuple[int, int, int]) -> OneDNNChain | None:
    """:class:`OneDNNChain` of a folded chain, or None when oneDNN or one of its layers is not supported."""
    if not onednn_available():
        return None
    try:
        with torch.inference_mode():
            return OneDNNChain(chain, input_shape)
    except TypeError:
        return None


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
                fused = None
                if net is chain and self.device.type == "cpu":
                    shape = (self._models.n_previous + 1, module.window, module.window)
                    fused = as_onednn_chain(copied, shape)
                prepared = fused or copied.to(self.device, memory_format=torch.channels_last)
            self._prepared[name] = prepared
        return self._prepared[name]

    def prepare(self) -> InferenceNets:
        """Make both networks' inference copies now (folding, weight reordering, the move to the
        device) rather than on the first frame that has windows; returns ``self``."""
        self._net("dr")
        self._net("lp")
        return self

    def _forward(self, net: nn.Module, windows: np.ndarray) -> torch.Tensor:
        if self.precision == "fp32":
            # the reference scaling of :func:`wamival.detect.cnn.normalise_windows`, on the device
            return net(normalise_windows(windows).to(self.device))
        if isinstance(net, OneDNNChain):
            # NHWC in memory, seen as (B, C, S, S): channels-last; grey levels are exact in bfloat16
            nhwc = np.ascontiguousarray(np.asarray(windows, dtype=np.uint8).transpose(0, 2, 3, 1))
            return net(torch.from_numpy(nhwc).permute(0, 3, 1, 2).to(torch.bfloat16)).float()
        x = torch.from_numpy(np.ascontiguousarray(windows, dtype=np.uint8)).to(self.device)
        x = (x.float() / 255.0).contiguous(memory_format=torch.channels_last)
        with torch.autocast(self.device.type, dtype=torch.bfloat16):
            return net(x).float()

    def dr_prob(self, windows: np.ndarray, batch_size: int = 256) -> np.ndarray:
        """N_dr vehicle probabilities, shape (K,) float32, for uint8 windows (K, N + 1, S, S)."""
        out = np.zeros(len(windows), np.float32)
        with torch.inference_mode():
            for i in range(0, len(windows), batch_size):
                logits = self._forward(self._net("dr"), windows[i:i + batch_size])
                out[i:i + batch_size] = torch.softmax(logits, dim=1)[:, 1].cpu().numpy()
        return out

    def lp_heatmaps(self, windows: np.ndarray, batch_size: int = 16) -> np.ndarray:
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

