"""A model wrapper: the only interface the coverage criteria, engines and oracles talk to.

Convention: inputs are float32 tensors of shape (B, C, H, W) (or (B, F) for a network that starts with a
linear layer), values in the declared ``input_range``. A *neuron layer* is the output of a Conv2d or
Linear module after its BatchNorm, if one follows: the pre-activation value whose sign the following
ReLU decides. The last Linear (or Conv2d) is the output layer. Layers are named by the qualified name
of their Conv2d / Linear module (``layers.0``).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch
from torch import nn

__all__ = ["SUPPORTED", "Affine", "LayerInfo", "MaxPoolOp", "ModelWrapper", "ReLUOp"]

SUPPORTED = (
    nn.Conv2d,
    nn.Linear,
    nn.BatchNorm1d,
    nn.BatchNorm2d,
    nn.ReLU,
    nn.MaxPool2d,
    nn.Flatten,
    nn.Dropout,
    nn.Softmax,
)
_CONTAINERS = (nn.Sequential,)


@dataclass(frozen=True)
class LayerInfo:
    """One neuron layer: ``shape`` excludes the batch axis ((C, H, W) for conv, (N,) for linear)."""

    name: str
    index: int
    kind: str
    shape: tuple[int, ...]
    relu: bool

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))


@dataclass(frozen=True)
class Affine:
    """An affine map with batch norm folded in: conv (``weight`` (O, I, kh, kw)) or linear (``weight``
    (O, I)), ``bias`` (O,), ``in_shape`` / ``out_shape`` without the batch axis. ``layer`` names the
    neuron layer it produces."""

    layer: str
    kind: str
    weight: torch.Tensor
    bias: torch.Tensor
    in_shape: tuple[int, ...]
    out_shape: tuple[int, ...]
    stride: tuple[int, int] = (1, 1)
    padding: tuple[int, int] = (0, 0)
    dilation: tuple[int, int] = (1, 1)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """Apply to a batch (B, *in_shape) -> (B, *out_shape)."""
        if self.kind == "linear":
            return x.reshape(x.shape[0], -1) @ self.weight.T + self.bias
        return torch.nn.functional.conv2d(
            x.reshape(x.shape[0], *self.in_shape),
            self.weight,
            self.bias,
            self.stride,
            self.padding,
            self.dilation,
        )

    def as_sparse(self) -> tuple[sp.csr_matrix, np.ndarray]:
        """The map as ``(matrix, bias)`` on C-order flattened vectors: matrix (out_size, in_size)."""
        if self.kind == "linear":
            return sp.csr_matrix(self.weight.detach().double().numpy()), self.bias.detach().double().numpy()
        n_in = int(np.prod(self.in_shape))
        cols = []
        rows = []
        vals = []
        eye_in = torch.zeros((1, *self.in_shape), dtype=torch.float64)
        w = self.weight.detach().double()
        # One conv per input element gives its column; fine for the small maps this is used on.
        for j in range(n_in):
            eye_in.view(-1)[j] = 1.0
            col = torch.nn.functional.conv2d(eye_in, w, None, self.stride, self.padding, self.dilation)
            eye_in.view(-1)[j] = 0.0
            nz = torch.nonzero(col.view(-1)).view(-1)
            rows.append(nz.numpy())
            cols.append(np.full(nz.numel(), j))
            vals.append(col.view(-1)[nz].numpy())
        mat = sp.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
            shape=(int(np.prod(self.out_shape)), n_in),
        )
        bias = np.repeat(self.bias.detach().double().numpy(), int(np.prod(self.out_shape[1:])))
        return mat, bias


@dataclass(frozen=True)
class ReLUOp:
    """ReLU on the preceding affine map's output."""


@dataclass(frozen=True)
class MaxPoolOp:
    """Max pooling (C, H, W) -> (C, H', W')."""

    kernel: tuple[int, int]
    stride: tuple[int, int]
    padding: tuple[int, int]
    in_shape: tuple[int, ...]
    out_shape: tuple[int, ...]


def _pair(v: int | tuple[int, ...]) -> tuple[int, int]:
    return (v, v) if isinstance(v, int) else (int(v[0]), int(v[1]))


class ModelWrapper:
    """Wrap a ``torch.nn.Module`` built as a chain of supported layers.

    Parameters
    ----------
    model : torch.nn.Module
        Conv2d, Linear, BatchNorm1d/2d, ReLU, MaxPool2d, Flatten, Dropout and a final Softmax, called
        in a chain (nested ``nn.Sequential`` is fine; the forward may be any function that calls them
        one after the other).
    input_shape : tuple of int
        One input without the batch axis, e.g. (4, 21, 21).
    input_range : (float, float)
        The valid range of every input element.

    Raises
    ------
    ValueError
        On an unsupported layer (named with its place in the model), a forward that is not a chain, a
        Softmax that is not last, or a bad ``input_range``.
    """

    def __init__(
        self, model: nn.Module, *, input_shape: tuple[int, ...], input_range: tuple[float, float] = (0.0, 1.0)
    ) -> None:
        if not isinstance(model, nn.Module):
            raise ValueError(f"model must be a torch.nn.Module, got {type(model).__name__}")
        lo, hi = (float(v) for v in input_range)
        if not lo < hi:
            raise ValueError(f"input_range must be (LO, HI) with LO < HI, got {input_range}")
        self.model = model
        self.input_shape = tuple(int(s) for s in input_shape)
        self.input_range = (lo, hi)
        for name, module in model.named_modules():
            if len(list(module.children())) == 0 and not isinstance(module, SUPPORTED):
                where = name or "the model itself"
                raise ValueError(
                    f"unsupported layer {type(module).__name__} at {where!r}; supported layers are "
                    + ", ".join(c.__name__ for c in SUPPORTED)
                    + " (replace it or wrap a supported sub-model)"
                )
        self._chain = self._trace_chain()
        self.layers = self._neuron_layers()
        self.output_shape = self.layers[-1].shape

    # -- structure -------------------------------------------------------------------------------
    def _trace_chain(self) -> list[tuple[str, nn.Module, tuple[int, ...]]]:
        calls: list[tuple[str, nn.Module, torch.Tensor, torch.Tensor]] = []
        names = {id(m): n for n, m in self.model.named_modules()}
        leaves = [m for m in self.model.modules() if len(list(m.children())) == 0]

        def hook(module: nn.Module, inputs: tuple[torch.Tensor, ...], output: torch.Tensor) -> None:
            calls.append((names[id(module)], module, inputs[0], output))

        handles = [m.register_forward_hook(hook) for m in leaves]
        try:
            with self.mode(), torch.no_grad():
                x = torch.zeros((2, *self.input_shape))
                out = self.model(x)
        except RuntimeError as exc:
            raise ValueError(
                f"the model does not accept inputs of shape (B, {self.input_shape}): {exc}; "
                "pass the input_shape the model was built for"
            ) from None
        finally:
            for h in handles:
                h.remove()
        if not calls:
            raise ValueError("the model calls no layers; give a model built of supported layers")
        prev = x
        for name, module, inp, output in calls:
            if inp is not prev:
                raise ValueError(
                    f"the model's forward is not a chain of layers: {name!r} "
                    f"({type(module).__name__}) does not take the previous layer's output; "
                    "write the model as an nn.Sequential of supported layers"
                )
            prev = output
        if out is not calls[-1][3]:
            raise ValueError("the model's output is not its last layer's output; write it as a chain")
        for i, (name, module, _, _) in enumerate(calls):
            if isinstance(module, nn.Softmax) and i != len(calls) - 1:
                raise ValueError(f"Softmax at {name!r} is only supported as the last layer")
        return [(name, module, tuple(o.shape[1:])) for name, module, _, o in calls]

    def _neuron_layers(self) -> list[LayerInfo]:
        layers: list[LayerInfo] = []
        chain = self._chain
        for i, (name, module, shape) in enumerate(chain):
            if not isinstance(module, (nn.Conv2d, nn.Linear)):
                continue
            j = i + 1
            if j < len(chain) and isinstance(chain[j][1], (nn.BatchNorm1d, nn.BatchNorm2d)):
                j += 1
            k = j
            while k < len(chain) and isinstance(chain[k][1], nn.Dropout):
                k += 1
            relu = k < len(chain) and isinstance(chain[k][1], nn.ReLU)
            kind = "conv" if isinstance(module, nn.Conv2d) else "linear"
            layers.append(LayerInfo(name, len(layers), kind, shape, relu))
        if not layers:
            raise ValueError("the model has no Conv2d or Linear layer to test")
        return layers

    def layer(self, name: str) -> LayerInfo:
        """The neuron layer called ``name``."""
        for info in self.layers:
            if info.name == name:
                return info
        raise ValueError(f"no neuron layer {name!r}; the layers are {[li.name for li in self.layers]}")

    def _value_modules(self) -> dict[str, nn.Module]:
        """For each neuron layer the module whose output is its value (the BN when one follows)."""
        out: dict[str, nn.Module] = {}
        for i, (name, module, _) in enumerate(self._chain):
            if isinstance(module, (nn.Conv2d, nn.Linear)):
                nxt = self._chain[i + 1][1] if i + 1 < len(self._chain) else None
                out[name] = nxt if isinstance(nxt, (nn.BatchNorm1d, nn.BatchNorm2d)) else module
        return out

    # -- evaluation ------------------------------------------------------------------------------
    @contextlib.contextmanager
    def mode(self) -> Iterator[None]:
        """Put the model in eval mode and restore each module's train/eval flag afterwards."""
        flags = [(m, m.training) for m in self.model.modules()]
        self.model.eval()
        try:
            yield
        finally:
            for m, flag in flags:
                m.training = flag

    def check_inputs(self, x: object, name: str = "inputs") -> torch.Tensor:
        """Check a batch (B, *input_shape) inside the input range; return it as a float32 tensor."""
        arr = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
        if arr.ndim != len(self.input_shape) + 1 or tuple(arr.shape[1:]) != self.input_shape:
            raise ValueError(
                f"{name} must have shape (N, {', '.join(map(str, self.input_shape))}), got "
                f"{arr.shape}; reshape them to the model's input shape"
            )
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be finite, got NaN or infinity")
        lo, hi = self.input_range
        if arr.size and (arr.min() < lo - 1e-6 or arr.max() > hi + 1e-6):
            raise ValueError(
                f"{name} must lie in the input range [{lo}, {hi}], got [{arr.min()}, {arr.max()}];"
                " rescale them or declare the right --input-range"
            )
        return torch.as_tensor(arr, dtype=torch.float32)

    def _forward(self, x: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        acts: dict[str, torch.Tensor] = {}
        handles = []
        for name, module in self._value_modules().items():

            def hook(_m: nn.Module, _i: object, out: torch.Tensor, name: str = name) -> None:
                acts.setdefault(name, out)

            handles.append(module.register_forward_hook(hook))
        try:
            out = self.model(x)
        finally:
            for h in handles:
                h.remove()
        return out, {li.name: acts[li.name] for li in self.layers}

    def activations(self, x: torch.Tensor, *, grad: bool = False) -> dict[str, torch.Tensor]:
        """Neuron-layer values for a batch x (B, *input_shape): dict layer name -> (B, *layer shape).

        With ``grad`` the graph is kept, so a loss on the values can be differentiated.
        """
        with self.mode(), torch.set_grad_enabled(grad):
            return self._forward(x)[1]

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        """The model's output for a batch (eval mode, no gradient)."""
        with self.mode(), torch.no_grad():
            return self.model(x)

    def gradient(
        self, x: torch.Tensor, fn: Callable[[dict[str, torch.Tensor]], torch.Tensor]
    ) -> torch.Tensor:
        """d sum(fn(activations(x))) / d x, shape of x. ``fn`` maps the activations dict (plus
        ``"output"``, the model output) to a tensor; its sum is differentiated."""
        x = x.detach().clone().requires_grad_(True)
        with self.mode(), torch.enable_grad():
            out, acts = self._forward(x)
            acts = {**acts, "output": out}
            (g,) = torch.autograd.grad(fn(acts).sum(), x)
        return g

    # -- affine view -----------------------------------------------------------------------------
    def affine_sequence(self) -> list[Affine | ReLUOp | MaxPoolOp]:
        """The network as affine maps (batch norm folded in, eval statistics), ReLUs and max-pools.

        Flatten and Dropout vanish (C-order flattening is the identity on the vectors), and a final
        Softmax is dropped (it does not change the arg-max). Tensors are float64 copies.
        """
        ops: list[Affine | ReLUOp | MaxPoolOp] = []
        names = {li.name for li in self.layers}
        shape_before = self.input_shape
        for name, module, shape in self._chain:
            if isinstance(module, nn.Conv2d):
                if module.groups != 1 or module.padding_mode != "zeros" or isinstance(module.padding, str):
                    raise ValueError(f"Conv2d at {name!r}: only groups=1, zero padding given as numbers")
                w = module.weight.detach().double().clone()
                b = (
                    module.bias.detach().double().clone()
                    if module.bias is not None
                    else torch.zeros(w.shape[0], dtype=torch.float64)
                )
                ops.append(
                    Affine(
                        name,
                        "conv",
                        w,
                        b,
                        shape_before,
                        shape,
                        _pair(module.stride),
                        _pair(module.padding),
                        _pair(module.dilation),
                    )
                )
            elif isinstance(module, nn.Linear):
                w = module.weight.detach().double().clone()
                b = (
                    module.bias.detach().double().clone()
                    if module.bias is not None
                    else torch.zeros(w.shape[0], dtype=torch.float64)
                )
                ops.append(Affine(name, "linear", w, b, (int(np.prod(shape_before)),), shape))
            elif isinstance(module, (nn.BatchNorm1d, nn.BatchNorm2d)):
                prev = ops[-1] if ops else None
                if not isinstance(prev, Affine) or prev.layer not in names:
                    raise ValueError(f"BatchNorm at {name!r} must follow a Conv2d or Linear layer")
                mean = module.running_mean.detach().double()
                var = module.running_var.detach().double()
                gamma = module.weight.detach().double() if module.affine else torch.ones_like(mean)
                beta = module.bias.detach().double() if module.affine else torch.zeros_like(mean)
                scale = gamma / torch.sqrt(var + module.eps)
                w = prev.weight * scale.view(-1, *([1] * (prev.weight.ndim - 1)))
                b = (prev.bias - mean) * scale + beta
                ops[-1] = Affine(
                    prev.layer,
                    prev.kind,
                    w,
                    b,
                    prev.in_shape,
                    prev.out_shape,
                    prev.stride,
                    prev.padding,
                    prev.dilation,
                )
            elif isinstance(module, nn.ReLU):
                ops.append(ReLUOp())
            elif isinstance(module, nn.MaxPool2d):
                if module.dilation not in (1, (1, 1)) or module.ceil_mode:
                    raise ValueError(f"MaxPool2d at {name!r}: only dilation 1 without ceil_mode")
                ops.append(
                    MaxPoolOp(
                        _pair(module.kernel_size),
                        _pair(module.stride or module.kernel_size),
                        _pair(module.padding),
                        shape_before,
                        shape,
                    )
                )
            shape_before = shape
        return ops
