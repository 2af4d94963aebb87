"""A model wrapper: the only interface the coverage criteria, engines and oracles talk to.

Convention: inputs are float32 tensors of shape (B, C, H, W) (or (B, F) for a network that starts with a
linear layer), values in the declared ``input_range``. The wrapper traces any ``nn.Module`` with torch.fx
into a graph of operations (``graph``). A *neuron layer* is what a nonlinear operation decides on: the
output of every Conv2d or Linear (after its BatchNorm, if one follows), and every other node whose
output feeds a nonlinear operation (a residual addition before its ReLU, a batch norm before a
pre-activation ReLU); its value is the pre-activation whose sign a ReLU decides. The model's output is
the last layer. Layers are named as ``named_modules`` names the module that computes them
(``layers.0``, ``layer1.0.conv1``); a module called twice is ``name@1`` the second time, and an operation
that is not a module (``x + y``) is the enclosing module's name plus the operation (``layer1.0.add``).

The piecewise-linear view (:meth:`ModelWrapper.affine_graph`) is what the LP engine and the MC/DC
structure need; it covers affine layers, ReLU, max-pool, average-pool, adaptive average-pool to a fixed
size, residual addition, concatenation, flatten / reshape and batch norm (folded into the affine layer
before it, or a per-channel affine map on its own).
"""

from __future__ import annotations

import contextlib
import copy
import operator
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import torch
import torch.fx
import torch.nn.functional as F
from torch import nn
from torch.fx.passes.shape_prop import ShapeProp, TensorMetadata

__all__ = [
    "PIECEWISE_LINEAR",
    "AddOp",
    "Affine",
    "AvgPoolOp",
    "CatOp",
    "ChannelAffineOp",
    "ElementwiseOp",
    "GraphNode",
    "LayerInfo",
    "MaxPoolOp",
    "ModelWrapper",
    "PLGraph",
    "ReLUOp",
]

#: the operations of a piecewise-linear graph (what the LP engine and certification encode)
PIECEWISE_LINEAR = (
    "Conv2d, Linear, BatchNorm1d/2d, ReLU, MaxPool2d, AvgPool2d, AdaptiveAvgPool2d, addition, "
    "concatenation, flatten / reshape, Dropout and Identity"
)
#: engines that take any differentiable graph (named in the LP engine's refusal)
ANY_GRAPH_ENGINES = "the gradient and l0 engines"

_ELEMENTWISE_MODULES = (
    nn.GELU, nn.Sigmoid, nn.Tanh, nn.SiLU, nn.ELU, nn.LeakyReLU, nn.Softplus, nn.Hardtanh, nn.ReLU6,
    nn.Mish, nn.Hardswish, nn.Hardsigmoid, nn.PReLU, nn.SELU, nn.CELU,
)
_ELEMENTWISE_FUNCTIONS = {
    F.gelu, torch.sigmoid, torch.tanh, F.silu, F.elu, F.leaky_relu, F.softplus, F.hardtanh, F.relu6,
    F.mish, F.hardswish, torch.nn.functional.sigmoid, torch.nn.functional.tanh,
}
_RELU_FUNCTIONS = {F.relu, torch.relu, torch.relu_}
_ADD_FUNCTIONS = {operator.add, operator.iadd, torch.add}
_RESHAPE_METHODS = {"view", "reshape", "flatten", "contiguous"}
_PASS_MODULES = (nn.Dropout, nn.Identity, nn.Flatten, nn.Unflatten)


@dataclass(frozen=True)
class LayerInfo:
    """One neuron layer: ``shape`` excludes the batch axis ((C, H, W) for conv, (N,) for linear).
    ``relu``: its value feeds a nonlinear operation (a ReLU on a chain)."""

    name: str
    index: int
    kind: str
    shape: tuple[int, ...]
    relu: bool

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))


@dataclass(frozen=True)
class GraphNode:
    """One tensor operation of the traced graph: ``op`` is a kind (``conv``, ``linear``, ``bn``,
    ``relu``, ``maxpool``, ``avgpool``, ``adaptive_avgpool``, ``add``, ``cat``, ``reshape``, ``pass``,
    ``softmax``, ``elementwise``, ``other``), ``inputs`` the indices of the tensor nodes it reads
    (-1: the model input), ``shape`` its output without the batch axis, ``what`` the module type or
    function for messages."""

    name: str
    op: str
    inputs: tuple[int, ...]
    shape: tuple[int, ...]
    what: str
    module: nn.Module | None = field(default=None, repr=False, compare=False)
    args: tuple = ()
    kwargs: dict = field(default_factory=dict, compare=False)


def _flat_to(x: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
    return x.reshape(x.shape[0], *shape)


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

    def transpose(self, g: torch.Tensor, *, magnitude: bool = False) -> torch.Tensor:
        """The adjoint of the linear part on cotangents g (R, *out_shape) -> (R, *in_shape)
        (``magnitude``: of the absolute-weight map)."""
        r = g.shape[0]
        w = self.weight.abs() if magnitude else self.weight
        if self.kind == "conv":
            return torch.nn.grad.conv2d_input(
                (r, *self.in_shape), w, g.reshape(r, *self.out_shape), self.stride, self.padding,
                self.dilation,
            )
        return (g.reshape(r, -1) @ w).reshape(r, *self.in_shape)

    def magnitude(self, x: torch.Tensor) -> torch.Tensor:
        """The absolute-weight linear map (no bias) on one input (1, *in_shape)."""
        w = self.weight.abs()
        if self.kind == "conv":
            return F.conv2d(x.reshape(1, *self.in_shape), w, None, self.stride, self.padding, self.dilation)
        return x.reshape(1, -1) @ w.T

    def to(self, dtype: torch.dtype) -> Affine:
        return Affine(self.layer, self.kind, self.weight.to(dtype), self.bias.to(dtype), self.in_shape,
                      self.out_shape, self.stride, self.padding, self.dilation)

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
    """ReLU on a neuron layer's value; ``layer`` names that layer (its activation pattern's key)."""

    layer: str = ""


@dataclass(frozen=True)
class MaxPoolOp:
    """Max pooling (C, H, W) -> (C, H', W')."""

    kernel: tuple[int, int]
    stride: tuple[int, int]
    padding: tuple[int, int]
    in_shape: tuple[int, ...]
    out_shape: tuple[int, ...]

    def magnitude(self, x: torch.Tensor) -> torch.Tensor:
        """What the structure sees: every input of a window reaches its output (an average)."""
        return F.avg_pool2d(_flat_to(x, self.in_shape), self.kernel, self.stride, self.padding,
                            count_include_pad=True)

    def spread(self, g: torch.Tensor) -> torch.Tensor:
        """Cotangents (R, *out_shape) spread over every element of their windows (structure only)."""
        r, c = g.shape[0], self.in_shape[0]
        ones = torch.ones((c, 1, *self.kernel), dtype=g.dtype)
        return torch.nn.grad.conv2d_input(
            (r, *self.in_shape), ones, g.reshape(r, *self.out_shape), self.stride, self.padding, groups=c
        )


def _transpose_of(fn: Callable[..., torch.Tensor], in_shapes: list[tuple[int, ...]],
                  g: torch.Tensor) -> list[torch.Tensor]:
    """The adjoint of a linear (or affine) map ``fn`` on cotangents g (R, *out): one per input."""
    xs = [torch.zeros((g.shape[0], *s), dtype=g.dtype, requires_grad=True) for s in in_shapes]
    with torch.enable_grad():
        out = fn(*xs)
        grads = torch.autograd.grad(out, xs, g.reshape(out.shape), allow_unused=True)
    return [torch.zeros_like(x) if gr is None else gr for x, gr in zip(xs, grads, strict=True)]


@dataclass(frozen=True)
class AddOp:
    """Elementwise sum of its inputs (a residual connection)."""

    in_shapes: tuple[tuple[int, ...], ...]
    out_shape: tuple[int, ...]

    def __call__(self, *xs: torch.Tensor) -> torch.Tensor:
        total = _flat_to(xs[0], self.out_shape)
        for x in xs[1:]:
            total = total + _flat_to(x, self.out_shape)
        return total

    magnitude = __call__

    def transpose(self, g: torch.Tensor, *, magnitude: bool = False) -> list[torch.Tensor]:
        return [_flat_to(g, s) for s in self.in_shapes]


@dataclass(frozen=True)
class CatOp:
    """Concatenation along axis ``dim`` (1 = channels, counting the batch axis)."""

    dim: int
    in_shapes: tuple[tuple[int, ...], ...]
    out_shape: tuple[int, ...]

    def __call__(self, *xs: torch.Tensor) -> torch.Tensor:
        return torch.cat([_flat_to(x, s) for x, s in zip(xs, self.in_shapes, strict=True)], dim=self.dim)

    magnitude = __call__

    def transpose(self, g: torch.Tensor, *, magnitude: bool = False) -> list[torch.Tensor]:
        sizes = [s[self.dim - 1] for s in self.in_shapes]
        return list(torch.split(_flat_to(g, self.out_shape), sizes, dim=self.dim))


@dataclass(frozen=True)
class AvgPoolOp:
    """Average pooling (C, H, W) -> (C, H', W'): ``adaptive`` to ``out_shape``, else with kernel,
    stride, padding and ``count_include_pad``; a linear map."""

    in_shape: tuple[int, ...]
    out_shape: tuple[int, ...]
    adaptive: bool = False
    kernel: tuple[int, int] = (1, 1)
    stride: tuple[int, int] = (1, 1)
    padding: tuple[int, int] = (0, 0)
    count_include_pad: bool = True
    ceil_mode: bool = False

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        x = _flat_to(x, self.in_shape)
        if self.adaptive:
            return F.adaptive_avg_pool2d(x, self.out_shape[1:])
        return F.avg_pool2d(x, self.kernel, self.stride, self.padding, self.ceil_mode, self.count_include_pad)

    magnitude = __call__

    def transpose(self, g: torch.Tensor, *, magnitude: bool = False) -> list[torch.Tensor]:
        return _transpose_of(self, [self.in_shape], g)


@dataclass(frozen=True)
class ChannelAffineOp:
    """A batch norm that does not follow an affine layer: ``x * scale + shift`` per channel (axis 1)."""

    scale: torch.Tensor
    shift: torch.Tensor
    in_shape: tuple[int, ...]

    def _view(self, t: torch.Tensor) -> torch.Tensor:
        return t.view(1, -1, *([1] * (len(self.in_shape) - 1)))

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return _flat_to(x, self.in_shape) * self._view(self.scale) + self._view(self.shift)

    def magnitude(self, x: torch.Tensor) -> torch.Tensor:
        return _flat_to(x, self.in_shape) * self._view(self.scale.abs())

    def transpose(self, g: torch.Tensor, *, magnitude: bool = False) -> list[torch.Tensor]:
        s = self.scale.abs() if magnitude else self.scale
        return [_flat_to(g, self.in_shape) * self._view(s)]

    def to(self, dtype: torch.dtype) -> ChannelAffineOp:
        return ChannelAffineOp(self.scale.to(dtype), self.shift.to(dtype), self.in_shape)


@dataclass(frozen=True)
class ElementwiseOp:
    """A nonlinear elementwise operation (GELU, sigmoid...): only in the structural view, where every
    element reaches its own output."""

    what: str

    def magnitude(self, x: torch.Tensor) -> torch.Tensor:
        return x

    def transpose(self, g: torch.Tensor, *, magnitude: bool = False) -> list[torch.Tensor]:
        return [g]


Op = Affine | ReLUOp | MaxPoolOp | AddOp | CatOp | AvgPoolOp | ChannelAffineOp | ElementwiseOp


@dataclass(frozen=True)
class PLGraph:
    """The network as a graph of operations in topological order: ``ops[i]`` reads the outputs of
    ``inputs[i]`` (-1: the network input); ``layer_node[name]`` is the op whose output is that neuron
    layer's value; ``shapes[i]`` the output shape of op i (``shapes`` has the input's shape at key -1).
    On a chain, ``inputs[i] == (i - 1,)`` and applying the ops in order is the network."""

    ops: list[Op]
    inputs: list[tuple[int, ...]]
    layer_node: dict[str, int]
    shapes: dict[int, tuple[int, ...]]
    output: int

    def to(self, dtype: torch.dtype) -> PLGraph:
        """A copy whose affine tensors have ``dtype``."""
        ops = [op.to(dtype) if isinstance(op, (Affine, ChannelAffineOp)) else op for op in self.ops]
        return PLGraph(ops, self.inputs, self.layer_node, self.shapes, self.output)

    def transpose(
        self, start: int, g: torch.Tensor, *, stop: int = -1, magnitude: bool = False,
        masks: dict[str, torch.Tensor] | None = None, pool_idx: dict[int, torch.Tensor] | None = None,
        cut: frozenset[int] | set[int] = frozenset(),
    ) -> torch.Tensor:
        """Cotangents g (R, *shape of op ``start``) carried back to op ``stop`` (-1: the input):
        (R, *shape of ``stop``). With ``masks`` / ``pool_idx`` (an activation pattern) it is the adjoint of
        the network with that pattern fixed; with ``magnitude`` of the absolute-weight network in which
        every ReLU passes and every max-pool window spreads (the structure). Cotangents that reach an op
        of ``cut`` stop there (only the paths that avoid those ops are carried)."""
        r = g.shape[0]
        cot: dict[int, torch.Tensor] = {start: g}
        for i in range(start, stop, -1):
            if i not in cot:
                continue
            gi = cot.pop(i)
            if i in cut and i != start:
                continue
            op = self.ops[i]
            if isinstance(op, Affine):
                back = [op.transpose(gi, magnitude=magnitude)]
            elif isinstance(op, ReLUOp):
                back = [gi if masks is None else gi.reshape(r, *self.shapes[i]) * masks[op.layer]]
            elif isinstance(op, MaxPoolOp):
                if pool_idx is None:
                    back = [op.spread(gi)]
                else:
                    idx = pool_idx[i]
                    c = op.in_shape[0]
                    out = torch.zeros((r, c, int(np.prod(op.in_shape[1:]))), dtype=gi.dtype)
                    out.scatter_add_(2, idx[None].expand(r, -1, -1), gi.reshape(r, c, -1))
                    back = [out.reshape(r, *op.in_shape)]
            else:
                back = op.transpose(gi, magnitude=magnitude)
            for j, gj in zip(self.inputs[i], back, strict=True):
                if j <= stop and j != stop:
                    continue
                gj = gj.reshape(r, *self.shapes[j])
                cot[j] = cot[j] + gj if j in cot else gj
        return cot[stop] if stop in cot else torch.zeros((r, *self.shapes[stop]), dtype=g.dtype)

    def magnitude_forward(self, x: torch.Tensor, upto: int) -> dict[int, torch.Tensor]:
        """The structural network (absolute weights, no biases, ReLU passing, max-pool averaging) on one
        input (1, *input shape), ops 0..upto: outputs by op index."""
        vals: dict[int, torch.Tensor] = {-1: x}
        for i in range(upto + 1):
            op = self.ops[i]
            ins = [vals[j] for j in self.inputs[i]]
            vals[i] = ins[0] if isinstance(op, ReLUOp) else op.magnitude(*ins)
        return vals


def _pair(v: int | tuple[int, ...]) -> tuple[int, int]:
    return (v, v) if isinstance(v, int) else (int(v[0]), int(v[1]))


def _bn_stats(module: nn.Module) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(mean, scale, beta) of a batch norm in eval mode: y = (x - mean) * scale + beta (float64)."""
    mean = module.running_mean.detach().double()
    var = module.running_var.detach().double()
    gamma = module.weight.detach().double() if module.affine else torch.ones_like(mean)
    beta = module.bias.detach().double() if module.affine else torch.zeros_like(mean)
    return mean, gamma / torch.sqrt(var + module.eps), beta


def _affine_of(node: GraphNode, in_shape: tuple[int, ...], bn: nn.Module | None) -> Affine:
    module = node.module
    w = module.weight.detach().double().clone()
    b = (module.bias.detach().double().clone() if module.bias is not None
         else torch.zeros(w.shape[0], dtype=torch.float64))
    if bn is not None:
        mean, scale, beta = _bn_stats(bn)
        w = w * scale.view(-1, *([1] * (w.ndim - 1)))
        b = (b - mean) * scale + beta
    if isinstance(module, nn.Conv2d):
        return Affine(node.name, "conv", w, b, in_shape, node.shape, _pair(module.stride),
                      _pair(module.padding), _pair(module.dilation))
    return Affine(node.name, "linear", w, b, (int(np.prod(in_shape)),), node.shape)


class ModelWrapper:
    """Wrap any ``torch.nn.Module`` whose forward torch.fx can trace.

    Parameters
    ----------
    model : torch.nn.Module
        Any network; its forward is traced with ``torch.fx.symbolic_trace`` in eval mode (Python control
        flow that depends on the input's values cannot be traced). A Softmax on the output is dropped
        from the layers (it does not change the arg-max).
    input_shape : tuple of int
        One input without the batch axis, e.g. (4, 21, 21).
    input_range : (float, float)
        The valid range of every input element.

    Raises
    ------
    ValueError
        On a model torch.fx cannot trace, a model without a Conv2d or Linear layer, inputs of the wrong
        shape, or a bad ``input_range``.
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
        self._traced = self._trace()
        self.graph = self._graph_nodes()
        self.layers, self._value_node = self._neuron_layers()
        self.output_shape = self.layers[-1].shape
        self._probe = self._probe_module()
        self.feeds = self._feeds()
        self._graphs: dict[tuple[bool, torch.dtype], tuple[tuple[tuple[int, int], ...], PLGraph]] = {}

    # -- structure -------------------------------------------------------------------------------
    def _trace(self) -> torch.fx.GraphModule:
        with self.mode():
            try:
                traced = torch.fx.symbolic_trace(self.model)
            except Exception as exc:  # noqa: BLE001 - fx raises many kinds; all mean "not traceable"
                raise ValueError(
                    f"torch.fx cannot trace the model's forward ({type(exc).__name__}: {exc}); forward "
                    "must not branch on input values (move such logic out of forward, or wrap the part "
                    "that can be traced)"
                ) from None
            try:
                with torch.no_grad():
                    dtype = next((p.dtype for p in self.model.parameters()), torch.float32)
                    ShapeProp(traced).propagate(torch.zeros((2, *self.input_shape), dtype=dtype))
            except (RuntimeError, ValueError, IndexError, TypeError) as exc:
                raise ValueError(
                    f"the model does not accept inputs of shape (B, {self.input_shape}): {exc}; "
                    "pass the input_shape the model was built for"
                ) from None
        return traced

    def _graph_nodes(self) -> list[GraphNode]:
        """The traced graph's tensor operations (non-tensor nodes such as ``x.size(0)`` are left out)."""
        nodes: list[GraphNode] = []
        index: dict[str, int] = {}
        placeholders = [n for n in self._traced.graph.nodes if n.op == "placeholder"]
        if len(placeholders) != 1:
            raise ValueError(
                f"the model's forward takes {len(placeholders)} inputs; give a model of one input"
            )
        calls: dict[str, int] = {}
        modules = dict(self._traced.named_modules())
        for n in self._traced.graph.nodes:
            if n.op == "placeholder":
                index[n.name] = -1
                continue
            meta = n.meta.get("tensor_meta")
            if n.op == "output" or not isinstance(meta, TensorMetadata):
                continue
            flat: list[torch.fx.Node] = []
            torch.fx.node.map_arg((n.args, n.kwargs), flat.append)
            ins = tuple(index[a.name] for a in flat if a.name in index)
            module = modules.get(n.target) if n.op == "call_module" else None
            op, what = _classify(n, module)
            if n.op == "call_module":
                base = str(n.target)
            else:
                stack = n.meta.get("nn_module_stack") or {}
                scope = next(reversed(stack.values()))[0] if stack else ""
                fn = n.target if isinstance(n.target, str) else getattr(n.target, "__name__", str(n.target))
                base = f"{scope}.{fn}" if scope else str(fn)
            k = calls.get(base, 0)
            calls[base] = k + 1
            name = base if k == 0 else f"{base}@{k}"
            index[n.name] = len(nodes)
            nodes.append(GraphNode(name, op, ins, tuple(int(s) for s in meta.shape[1:]), what, module,
                                   tuple(n.args), dict(n.kwargs)))
        out_node = next(n for n in self._traced.graph.nodes if n.op == "output")
        out = out_node.args[0]
        if not isinstance(out, torch.fx.Node) or out.name not in index or index[out.name] < 0:
            raise ValueError("the model's forward must return one tensor computed from its input")
        self._output_node = index[out.name]
        self._fx_index = index
        if not any(nd.op in ("conv", "linear") for nd in nodes):
            raise ValueError("the model has no Conv2d or Linear layer to test")
        return nodes

    def _users(self) -> dict[int, list[int]]:
        users: dict[int, list[int]] = {i: [] for i in range(-1, len(self.graph))}
        for i, nd in enumerate(self.graph):
            for j in nd.inputs:
                users[j].append(i)
        return users

    def _resolve(self, i: int) -> int:
        """Follow pass-through nodes (dropout, identity, reshape) back to the node that computes."""
        while i >= 0 and self.graph[i].op in ("pass", "reshape"):
            i = self.graph[i].inputs[0]
        return i

    def _neuron_layers(self) -> tuple[list[LayerInfo], dict[str, int]]:
        users = self._users()

        def consumers(i: int) -> list[int]:
            out = []
            for u in users[i]:
                out += consumers(u) if self.graph[u].op in ("pass", "reshape") else [u]
            return out

        value_of: dict[int, tuple[str, int]] = {}  # value node -> (layer name, node that names it)
        folded: set[int] = set()
        for i, nd in enumerate(self.graph):
            if nd.op in ("conv", "linear"):
                nxt = [u for u in users[i]]
                if len(nxt) == 1 and self.graph[nxt[0]].op == "bn":
                    value_of[nxt[0]] = (nd.name, i)
                    folded.add(nxt[0])
                else:
                    value_of[i] = (nd.name, i)
        decides = {"relu", "elementwise", "other"}
        feeding: set[int] = set()
        for nd in self.graph:
            if nd.op in decides:
                for j in nd.inputs:
                    j = self._resolve(j)
                    if j >= 0:
                        feeding.add(j)
        out = self._resolve(self._output_node)
        if self.graph[out].op == "softmax":
            out = self._resolve(self.graph[out].inputs[0])
        for j in sorted(feeding | {out}):
            value_of.setdefault(j, (self.graph[j].name, j))
        layers: list[LayerInfo] = []
        nodes: dict[str, int] = {}
        self._decider: dict[str, int] = {}  # layer -> the first nonlinear operation that reads it
        order = sorted(value_of, key=lambda j: (j == out, j))
        for j in order:
            name, _ = value_of[j]
            shape = self.graph[j].shape
            namer = self.graph[value_of[j][1]]
            kind = ("conv" if namer.op == "conv" else "linear") if namer.op in ("conv", "linear") else (
                "conv" if len(shape) == 3 else "linear")
            deciders = [c for c in consumers(j) if self.graph[c].op in decides]
            if deciders:
                self._decider[name] = min(deciders)
            layers.append(LayerInfo(name, len(layers), kind, shape, bool(deciders)))
            nodes[name] = j
        self._folded = folded
        return layers, nodes

    def _feeds(self) -> list[tuple[str, str]]:
        """(condition layer, decision layer) pairs: the layers whose values reach a layer's value with no
        other layer in between, in the order of the decision layers (on a chain: layer k with k + 1)."""
        layer_at = {j: name for name, j in self._value_node.items()}
        pairs = []
        for info in self.layers:
            j = self._value_node[info.name]
            start = self.graph[j].inputs
            if j in self._folded:  # the folded batch norm's conv / linear is part of the same layer
                start = self.graph[self.graph[j].inputs[0]].inputs
            found: set[int] = set()
            stack, seen = list(start), set()
            while stack:
                i = stack.pop()
                if i < 0 or i in seen:
                    continue
                seen.add(i)
                if i in layer_at:
                    found.add(i)
                else:
                    stack.extend(self.graph[i].inputs)
            pairs += [(layer_at[i], info.name) for i in sorted(found)]
        return pairs

    def feeders(self, layer: str) -> list[str]:
        """The layers that feed ``layer`` directly (see :attr:`feeds`)."""
        return [c for c, d in self.feeds if d == layer]

    def activation(self, layer: str) -> tuple[str, Callable[[torch.Tensor], torch.Tensor]]:
        """The nonlinear operation that reads neuron layer ``layer``'s value (the first in graph order
        when several do) as ``(what, f)``: ``f`` maps values (B, *layer shape) to that operation's
        outputs, with the module's or call's own parameters (GELU's ``approximate``, LeakyReLU's slope,
        PReLU's weights). An operation the wrapper cannot call on its own (an unknown module or function,
        or one with a second tensor argument) gives the identity: the value itself decides, as for ReLU.
        A layer no nonlinear operation reads (the output) gives the identity too."""
        j = self._decider.get(layer)
        if j is None:
            return "identity", _identity
        nd = self.graph[j]
        if nd.op == "relu":
            return "ReLU", torch.relu
        if nd.op != "elementwise":
            return "identity", _identity
        extra = [a for a in nd.args[1:]] + list(nd.kwargs.values())
        if any(isinstance(a, torch.fx.Node) for a in extra):
            return "identity", _identity
        m = nd.module
        if m is not None:
            if getattr(m, "inplace", False):
                return nd.what, lambda v, m=m: m(v.clone())
            return nd.what, m
        target = self._fx_target(j)
        kwargs = {k: v for k, v in nd.kwargs.items() if k != "inplace"}
        if isinstance(target, str):
            return nd.what, lambda v, t=target: getattr(v, t)(*nd.args[1:], **kwargs)
        return nd.what, lambda v, t=target: t(v, *nd.args[1:], **kwargs)

    def _fx_target(self, i: int) -> object:
        """The fx target (function or method name) of graph node i."""
        name = next(k for k, v in self._fx_index.items() if v == i)
        return next(n.target for n in self._traced.graph.nodes if n.name == name)

    def layer(self, name: str) -> LayerInfo:
        """The neuron layer called ``name``."""
        for info in self.layers:
            if info.name == name:
                return info
        raise ValueError(f"no neuron layer {name!r}; the layers are {[li.name for li in self.layers]}")

    def _probe_module(self) -> torch.fx.GraphModule:
        """The traced graph returning (output, layer values...)."""
        graph = copy.deepcopy(self._traced.graph)
        by_name = {n.name: n for n in graph.nodes}
        fx_of = {i: name for name, i in self._fx_index.items() if i >= 0}
        out_node = next(n for n in graph.nodes if n.op == "output")
        values = [by_name[fx_of[self._value_node[li.name]]] for li in self.layers]
        modules = dict(self._traced.named_modules())
        for k, v in enumerate(values):
            # an in-place consumer (torchvision's ReLU(inplace=True)) would overwrite the returned value
            if any(_in_place(u, modules) for u in v.users):
                with graph.inserting_after(v):
                    copy_node = graph.call_method("clone", (v,))
                v.replace_all_uses_with(copy_node, delete_user_cb=lambda u, c=copy_node: u is not c)
                values[k] = v
        out_node.args = ((out_node.args[0], *values),)
        return torch.fx.GraphModule(self._traced, graph)

    # -- evaluation ------------------------------------------------------------------------------
    @contextlib.contextmanager
    def mode(self) -> Iterator[None]:
        """Put the model in eval mode and restore each module's train/eval flag afterwards (a model
        already in eval mode is left alone: the engines call this per forward pass, and writing the flag
        of every module twice took 4 % of an nc run on the residual N_dr)."""
        flags = [(m, m.training) for m in self.model.modules()]
        if not any(training for _, training in flags):
            yield
            return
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
        out, *values = self._probe(x)
        return out, {li.name: v for li, v in zip(self.layers, values, strict=True)}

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
    def affine_graph(self, *, structural: bool = False, engine: str = "the LP engine") -> PLGraph:
        """The network as a piecewise-linear graph (batch norm folded in, eval statistics; float64
        copies). Dropout, identity and reshapes vanish (C-order flattening is the identity on the
        vectors) and a final Softmax is dropped. ``structural`` also lets nonlinear elementwise
        operations through (as :class:`ElementwiseOp`, for MC/DC's connectivity only).

        Raises
        ------
        ValueError
            On an operation outside :data:`PIECEWISE_LINEAR`, naming it, its place and the engines that
            take any differentiable graph.
        """
        ops: list[Op] = []
        inputs: list[tuple[int, ...]] = []
        shapes: dict[int, tuple[int, ...]] = {-1: self.input_shape}
        op_of: dict[int, int] = {-1: -1}  # graph node -> op index
        layer_at = {j: name for name, j in self._value_node.items()}
        out = self._resolve(self._output_node)
        if self.graph[out].op == "softmax":
            out = self._resolve(self.graph[out].inputs[0])

        instead = (f"{ANY_GRAPH_ENGINES} take any differentiable network" if not structural else
                   "nc and the DeepGauge criteria take any network")

        def refuse(nd: GraphNode, why: str = "") -> ValueError:
            return ValueError(
                f"{engine} needs a piecewise-linear network, but {nd.what} at {nd.name!r} is not one{why}; "
                f"it encodes {PIECEWISE_LINEAR}{' and elementwise activations' if structural else ''}; "
                f"{instead}"
            )

        for i, nd in enumerate(self.graph):
            if nd.op in ("pass", "reshape"):
                op_of[i] = op_of[nd.inputs[0]]
                continue
            if i > out:
                break
            src = [op_of.get(j, -2) for j in nd.inputs]
            in_shapes = [self.graph[j].shape if j >= 0 else self.input_shape for j in nd.inputs]
            if nd.op in ("conv", "linear"):
                m = nd.module
                if isinstance(m, nn.Conv2d) and (m.groups != 1 or m.padding_mode != "zeros"
                                                 or isinstance(m.padding, str)):
                    raise refuse(nd, " (only groups=1 and zero padding given as numbers)")
                users = [k for k, u in enumerate(self.graph) if i in u.inputs]
                if len(users) == 1 and users[0] in self._folded:
                    continue  # emitted with its batch norm
                op: Op = _affine_of(nd, in_shapes[0], None)
            elif nd.op == "bn":
                if i in self._folded:
                    conv = self.graph[nd.inputs[0]]
                    src = [op_of[j] for j in conv.inputs]
                    cin = [self.graph[j].shape if j >= 0 else self.input_shape for j in conv.inputs]
                    op = _affine_of(conv, cin[0], nd.module)
                else:
                    mean, scale, beta = _bn_stats(nd.module)
                    op = ChannelAffineOp(scale, beta - mean * scale, in_shapes[0])
            elif nd.op == "relu":
                if self._resolve(nd.inputs[0]) < 0:
                    raise refuse(nd, " (a ReLU on the network input; clamp the input range instead)")
                op = ReLUOp(layer_at[self._resolve(nd.inputs[0])])
            elif nd.op == "maxpool":
                k, s, p, d, ceil = _pool_args(nd)
                if d != (1, 1) or ceil:
                    raise refuse(nd, " (only dilation 1 without ceil_mode)")
                op = MaxPoolOp(k, s, p, in_shapes[0], nd.shape)
            elif nd.op == "avgpool":
                k, s, p, ceil, include = _avgpool_args(nd)
                op = AvgPoolOp(in_shapes[0], nd.shape, False, k, s, p, include, ceil)
            elif nd.op == "adaptive_avgpool":
                op = AvgPoolOp(in_shapes[0], nd.shape, adaptive=True)
            elif nd.op == "add" and len(nd.inputs) == 2 == len(nd.args):
                op = AddOp(tuple(in_shapes), nd.shape)
            elif nd.op == "cat":
                op = CatOp(_cat_dim(nd), tuple(in_shapes), nd.shape)
            elif nd.op == "softmax" and i == self._resolve(self._output_node):
                continue
            elif structural and nd.op == "elementwise":
                op = ElementwiseOp(nd.what)
            else:
                raise refuse(nd)
            op_of[i] = len(ops)
            # ReLU and elementwise ops keep their input's layout (a reshape before them vanishes)
            passes = isinstance(op, (ReLUOp, ElementwiseOp))
            shapes[len(ops)] = shapes[src[0]] if passes else nd.shape
            ops.append(op)
            inputs.append(tuple(src))
        layer_node = {name: op_of[j] for name, j in self._value_node.items()}
        return PLGraph(ops, inputs, layer_node, shapes, op_of[out])

    def weights_version(self) -> tuple[tuple[int, int], ...]:
        """A key that changes whenever a parameter or buffer of the model is replaced or modified in place
        (a training step, ``load_state_dict``, running statistics in train mode)."""
        tensors = [*self.model.parameters(), *self.model.buffers()]
        return tuple((id(t), t._version) for t in tensors)

    def pl_graph(self, *, dtype: torch.dtype = torch.float32, structural: bool = False,
                 engine: str = "the LP engine") -> PLGraph:
        """:meth:`affine_graph` in ``dtype``, built once per wrapper and weights: the copy is kept and
        handed out again until :meth:`weights_version` changes (the engines and criteria only read it;
        do not modify it). Raises as :meth:`affine_graph` does."""
        key = (structural, dtype)
        version = self.weights_version()
        kept = self._graphs.get(key)
        if kept is None or kept[0] != version:
            kept = (version, self.affine_graph(structural=structural, engine=engine).to(dtype))
            self._graphs[key] = kept
        return kept[1]

    def affine_sequence(self) -> list[Op]:
        """The ops of :meth:`affine_graph` in topological order (on a chain: the network, applied in
        order: affine maps, ReLUs and max-pools)."""
        return self.affine_graph().ops


def _identity(v: torch.Tensor) -> torch.Tensor:
    return v


def _in_place(n: torch.fx.Node, modules: dict[str, nn.Module]) -> bool:
    """Whether an fx node may write into its input."""
    if n.op == "call_module":
        return bool(getattr(modules.get(n.target), "inplace", False))
    if n.op == "call_method":
        return str(n.target).endswith("_") and not str(n.target).startswith("__")
    if n.op == "call_function":
        return bool(n.kwargs.get("inplace", False)) or getattr(n.target, "__name__", "").endswith("_")
    return False


def _classify(n: torch.fx.Node, module: nn.Module | None) -> tuple[str, str]:
    """(kind, what) of an fx node (see :class:`GraphNode`)."""
    if module is not None:
        what = type(module).__name__
        kinds = (
            (nn.Conv2d, "conv"), (nn.Linear, "linear"), ((nn.BatchNorm1d, nn.BatchNorm2d), "bn"),
            (nn.ReLU, "relu"), (nn.MaxPool2d, "maxpool"), (nn.AvgPool2d, "avgpool"),
            (nn.AdaptiveAvgPool2d, "adaptive_avgpool"), (_PASS_MODULES, "pass"), (nn.Softmax, "softmax"),
            (_ELEMENTWISE_MODULES, "elementwise"),
        )
        for cls, kind in kinds:
            if isinstance(module, cls):
                if kind == "pass" and isinstance(module, (nn.Flatten, nn.Unflatten)):
                    return "reshape", what
                return kind, what
        return "other", what
    target = n.target
    if n.op == "call_method":
        what = f"Tensor.{target}"
        if target in _RESHAPE_METHODS:
            return "reshape", what
        if target in ("relu", "relu_"):
            return "relu", what
        if target in ("add", "add_", "__add__", "__iadd__"):
            return "add", what
        if target in ("sigmoid", "tanh"):
            return "elementwise", what
        return "other", what
    what = getattr(target, "__name__", str(target))
    if target in _RELU_FUNCTIONS:
        return "relu", what
    if target in _ADD_FUNCTIONS:
        return "add", what
    if target is torch.cat:
        return "cat", what
    if target in (torch.flatten, torch.reshape):
        return "reshape", what
    if target is F.dropout:
        return "pass", what
    if target is F.max_pool2d:
        return "maxpool", what
    if target is F.avg_pool2d:
        return "avgpool", what
    if target is F.adaptive_avg_pool2d:
        return "adaptive_avgpool", what
    if target in (F.softmax, torch.softmax):
        return "softmax", what
    if target in _ELEMENTWISE_FUNCTIONS:
        return "elementwise", what
    return "other", what


def _call_args(nd: GraphNode, names: tuple[str, ...], defaults: tuple) -> list:
    """The arguments of a functional call after the tensor, by position or keyword, with defaults."""
    pos = list(nd.args[1:])
    return [pos[k] if k < len(pos) else nd.kwargs.get(name, default)
            for k, (name, default) in enumerate(zip(names, defaults, strict=True))]


Pair = tuple[int, int]


def _pool_args(nd: GraphNode) -> tuple[Pair, Pair, Pair, Pair, bool]:
    """kernel, stride, padding, dilation, ceil_mode of a max-pool module or call."""
    m = nd.module
    if m is not None:
        k, s, p, d, ceil = m.kernel_size, m.stride, m.padding, m.dilation, m.ceil_mode
    else:
        k, s, p, d, ceil = _call_args(nd, ("kernel_size", "stride", "padding", "dilation", "ceil_mode"),
                                      (None, None, 0, 1, False))
    return _pair(k), _pair(s or k), _pair(p), _pair(d), bool(ceil)


def _avgpool_args(nd: GraphNode) -> tuple[Pair, Pair, Pair, bool, bool]:
    """kernel, stride, padding, ceil_mode, count_include_pad of an average-pool module or call."""
    m = nd.module
    if m is not None:
        k, s, p, ceil, include = m.kernel_size, m.stride, m.padding, m.ceil_mode, m.count_include_pad
        divisor = m.divisor_override
    else:
        k, s, p, ceil, include, divisor = _call_args(
            nd, ("kernel_size", "stride", "padding", "ceil_mode", "count_include_pad", "divisor_override"),
            (None, None, 0, False, True, None))
    if divisor is not None:
        raise ValueError(f"AvgPool2d at {nd.name!r}: divisor_override is not encoded; leave it unset")
    return _pair(k), _pair(s or k), _pair(p), bool(ceil), bool(include)


def _cat_dim(nd: GraphNode) -> int:
    dim = _call_args(nd, ("dim",), (0,))[0]
    dim = int(dim)
    return dim if dim >= 0 else dim + len(nd.shape) + 1
