"""Sound bounds on a piecewise-linear network's outputs over an input box: interval and CROWN.

The network is the piecewise-linear graph the model wrapper builds
(:meth:`wamival.dnntest.model.ModelWrapper.affine_graph`: affine layers with batch norm folded in,
ReLU, max-pool, average-pool, residual addition, concatenation, per-channel affine maps), so any user
network the LP engine takes is bounded the same way as the shipped N_dr and N_lp.

Two methods, both sound for every input of the box ``lower <= x <= upper``:

``interval`` (interval bound propagation)
    Each operation maps a box to a box: affine maps by centre and radius (``W c + b``, ``|W| r``),
    ReLU and max-pool by monotonicity.
``crown`` (linear relaxation, back-substituted to the input)
    The spec rows ``C f(x)`` are carried back through the network as linear functions of each layer's
    output, relaxing every unstable ReLU between two lines (upper: the chord ``u (x - l) / (u - l)``;
    lower: ``x`` or ``0``, whichever is tighter in area) and every max-pool window between its
    dominant input (lower) and, above, that input when it is decided or else the window's largest
    upper bound; at the input the linear function is minimised over the box exactly. The ReLU
    relaxations need bounds on their inputs: the interval ones, tightened by CROWN itself for the
    layers no larger than ``refine_limit`` neurons (the dense layers; a convolution layer's tens of
    thousands of neurons would cost as many backward rows).

Everything runs in float64 on float64 copies of the weights. The networks run in float32 in the
detector; the difference (relative ~1e-7 per operation) is covered by :data:`TOLERANCE`, the margin
in logits by which a certified property must hold.

Convention: one input at a time; ``lower`` / ``upper`` are tensors of the network's input shape
(without the batch axis); spec rows ``C`` of shape (R, output size) on the flattened output.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from wamival.dnntest.model import (
    AddOp,
    Affine,
    AvgPoolOp,
    CatOp,
    ChannelAffineOp,
    MaxPoolOp,
    ModelWrapper,
    PLGraph,
    ReLUOp,
)

__all__ = ["BOUND_METHODS", "BoundedNetwork", "TOLERANCE", "input_box"]

#: The bounding methods (``interval`` is looser and faster; ``crown`` contains no more than it).
BOUND_METHODS = ("interval", "crown")
#: Logit margin a certified property must clear, covering float32 evaluation of the deployed network.
TOLERANCE = 1e-4


def input_box(window: np.ndarray, levels: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The box of inputs an attacker of the 8-bit imagery can write within ``levels`` grey levels.

    Parameters
    ----------
    window : ndarray of shape (C, H, W), uint8
        The clean window.
    levels : int
        ``floor(255 * epsilon)``: the largest change per element, in grey levels (>= 0).

    Returns
    -------
    lower, upper : Tensor of shape (C, H, W), float64
        ``clip(window -+ levels, 0, 255) / 255``: every uint8 window of the L_inf ball of radius epsilon
        (in ``window / 255`` units) lies in it, and so does every real input between them.
    """
    w = np.asarray(window)
    if w.dtype != np.uint8:
        raise ValueError(f"window must be uint8 grey levels, got {w.dtype}")
    if levels < 0:
        raise ValueError(f"levels must be >= 0, got {levels}")
    base = w.astype(np.float64)
    lo = np.clip(base - levels, 0, 255) / 255.0
    hi = np.clip(base + levels, 0, 255) / 255.0
    return torch.from_numpy(lo), torch.from_numpy(hi)


def _pos_neg(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return t.clamp(min=0), t.clamp(max=0)


@dataclass(frozen=True)
class _PoolRelaxation:
    low_idx: torch.Tensor    # (C, H'W') flat input index of the lower line (argmax of lower bounds)
    up_idx: torch.Tensor     # (C, H'W') flat input index of the upper line where decided
    decided: torch.Tensor    # (C, H'W') bool: the upper line is that input (its lower bound dominates)
    up_const: torch.Tensor   # (C, H'W') constant upper bound where not decided


class BoundedNetwork:
    """A network prepared for bounding: its piecewise-linear graph in float64.

    Parameters
    ----------
    wrapper : ModelWrapper
        The wrapped network (any graph :meth:`ModelWrapper.affine_graph` takes).
    refine_limit : int
        ReLU layers with at most this many neurons get CROWN bounds on their inputs (``crown``).

    Raises
    ------
    ValueError
        When the network is not piecewise linear (from :meth:`ModelWrapper.affine_graph`), or a
        max-pool pads its input.
    """

    def __init__(self, wrapper: ModelWrapper, *, refine_limit: int = 512) -> None:
        self.graph: PLGraph = wrapper.affine_graph(engine="certification").to(torch.float64)
        self.input_shape = wrapper.input_shape
        self.refine_limit = int(refine_limit)
        self._abs: dict[int, torch.Tensor] = {}
        for i, op in enumerate(self.graph.ops):
            if isinstance(op, Affine):
                self._abs[i] = op.weight.abs()
            if isinstance(op, MaxPoolOp) and op.padding != (0, 0):
                raise ValueError("certification bounds max-pools without padding only; the network pads "
                                 f"its max-pool {i}")

    @property
    def output_size(self) -> int:
        return int(np.prod(self.graph.shapes[self.graph.output]))

    # -- interval ------------------------------------------------------------------------------
    def _forward_box(self, i: int, boxes: dict[int, tuple[torch.Tensor, torch.Tensor]]
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        op = self.graph.ops[i]
        ins = [boxes[j] for j in self.graph.inputs[i]]
        lo, hi = ins[0]
        if isinstance(op, Affine):
            c, r = (lo + hi) / 2, (hi - lo) / 2
            centre = op(c[None])[0]
            if op.kind == "linear":
                radius = r.reshape(-1) @ self._abs[i].T
            else:
                radius = F.conv2d(r.reshape(1, *op.in_shape), self._abs[i], None, op.stride, op.padding,
                                  op.dilation)[0]
            return centre - radius, centre + radius
        if isinstance(op, ReLUOp):
            return lo.clamp(min=0), hi.clamp(min=0)
        if isinstance(op, MaxPoolOp):
            pool = [F.max_pool2d(t.reshape(1, *op.in_shape), op.kernel, op.stride, op.padding)[0]
                    for t in (lo, hi)]
            return pool[0], pool[1]
        if isinstance(op, (AddOp, CatOp)):
            return op(*[b[0][None] for b in ins])[0], op(*[b[1][None] for b in ins])[0]
        if isinstance(op, AvgPoolOp):  # positive weights, no bias: monotone
            return op(lo[None])[0], op(hi[None])[0]
        if isinstance(op, ChannelAffineOp):
            c, r = (lo + hi) / 2, (hi - lo) / 2
            centre = op(c[None])[0]
            radius = op.magnitude(r[None])[0]
            return centre - radius, centre + radius
        raise ValueError(f"certification cannot bound operation {type(op).__name__}")

    def interval(self, lower: torch.Tensor, upper: torch.Tensor
                 ) -> dict[int, tuple[torch.Tensor, torch.Tensor]]:
        """Interval bounds of every operation's output: ``{op index: (lower, upper)}`` (-1: the input)."""
        lower, upper = self._check_box(lower, upper)
        boxes = {-1: (lower, upper)}
        for i in range(len(self.graph.ops)):
            boxes[i] = self._forward_box(i, boxes)
        return boxes

    def _check_box(self, lower: torch.Tensor, upper: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        lo = torch.as_tensor(lower, dtype=torch.float64).reshape(self.input_shape)
        hi = torch.as_tensor(upper, dtype=torch.float64).reshape(self.input_shape)
        if bool((lo > hi).any()):
            raise ValueError("the input box has lower > upper somewhere")
        return lo, hi

    # -- CROWN ---------------------------------------------------------------------------------
    def _pool_relaxation(self, op: MaxPoolOp, lo: torch.Tensor, hi: torch.Tensor) -> _PoolRelaxation:
        c = op.in_shape[0]
        unfold = [F.unfold(t.reshape(1, *op.in_shape), op.kernel, stride=op.stride).reshape(
            c, op.kernel[0] * op.kernel[1], -1) for t in (lo, hi)]
        l_win, u_win = unfold
        idx = torch.arange(int(np.prod(op.in_shape[1:])), dtype=torch.float64).reshape(1, 1, *op.in_shape[1:])
        pos = F.unfold(idx, op.kernel, stride=op.stride).reshape(1, op.kernel[0] * op.kernel[1], -1)
        pos = pos.expand(c, -1, -1).long()
        j_low = l_win.argmax(dim=1, keepdim=True)
        j_up = u_win.argmax(dim=1, keepdim=True)
        l_up = l_win.gather(1, j_up)
        others = u_win.scatter(1, j_up, -torch.inf).amax(dim=1, keepdim=True)
        decided = (l_up >= others)[:, 0]
        return _PoolRelaxation(pos.gather(1, j_low)[:, 0], pos.gather(1, j_up)[:, 0], decided,
                               u_win.amax(dim=1))

    def _backward(self, start: int, rows: torch.Tensor, boxes: dict[int, tuple[torch.Tensor, torch.Tensor]],
                  lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
        """Lower bounds (R,) of ``rows . output(op start)`` over the input box."""
        g = self.graph
        r = rows.shape[0]
        bias = torch.zeros(r, dtype=torch.float64)
        cot: dict[int, torch.Tensor] = {start: rows.reshape(r, *g.shapes[start])}
        for i in range(start, -1, -1):
            if i not in cot:
                continue
            lam = cot.pop(i)
            op = g.ops[i]
            if isinstance(op, Affine):
                b = op.bias
                per_channel = lam.reshape(r, b.shape[0], -1).sum(dim=2)
                bias = bias + per_channel @ b
                back = [op.transpose(lam)]
            elif isinstance(op, ReLUOp):
                lo, hi = boxes[g.inputs[i][0]]
                lo, hi = lo.reshape(g.shapes[i]), hi.reshape(g.shapes[i])
                active = lo >= 0
                unstable = (lo < 0) & (hi > 0)
                slope = torch.where(unstable, hi / (hi - lo).clamp(min=1e-300), active.double())
                intercept = torch.where(unstable, -slope * lo, torch.zeros_like(lo))
                low_slope = torch.where(unstable, (hi > -lo).double(), active.double())
                pos, neg = _pos_neg(lam)
                back = [pos * low_slope + neg * slope]
                bias = bias + (neg * intercept).reshape(r, -1).sum(dim=1)
            elif isinstance(op, MaxPoolOp):
                lo, hi = boxes[g.inputs[i][0]]
                relax = self._pool_relaxation(op, lo, hi)
                c = op.in_shape[0]
                pos, neg = _pos_neg(lam.reshape(r, c, -1))
                out = torch.zeros((r, c, int(np.prod(op.in_shape[1:]))), dtype=torch.float64)
                out.scatter_add_(2, relax.low_idx[None].expand(r, -1, -1), pos)
                out.scatter_add_(2, relax.up_idx[None].expand(r, -1, -1), neg * relax.decided)
                bias = bias + (neg * (~relax.decided) * relax.up_const).reshape(r, -1).sum(dim=1)
                back = [out.reshape(r, *op.in_shape)]
            elif isinstance(op, ChannelAffineOp):
                bias = bias + (lam.reshape(r, op.shift.shape[0], -1).sum(dim=2) @ op.shift)
                back = op.transpose(lam)
            else:
                back = op.transpose(lam)
            for j, gj in zip(g.inputs[i], back, strict=True):
                gj = gj.reshape(r, *g.shapes[j])
                cot[j] = cot[j] + gj if j in cot else gj
        lam = cot.get(-1)
        if lam is None:
            return bias
        lam = lam.reshape(r, -1)
        centre = ((lower + upper) / 2).reshape(-1)
        radius = ((upper - lower) / 2).reshape(-1)
        return bias + lam @ centre - lam.abs() @ radius

    def _crown_boxes(self, lower: torch.Tensor, upper: torch.Tensor, refine_limit: int
                     ) -> dict[int, tuple[torch.Tensor, torch.Tensor]]:
        """Interval bounds, with the inputs of the small ReLU layers tightened by CROWN (in order)."""
        boxes = {-1: (lower, upper)}
        g = self.graph
        relu_inputs = {g.inputs[i][0] for i, op in enumerate(g.ops) if isinstance(op, ReLUOp)}
        for i in range(len(g.ops)):
            lo, hi = self._forward_box(i, boxes)
            n = int(np.prod(g.shapes[i]))
            if i in relu_inputs and n <= refine_limit and i > 0:
                lo, hi = self._refine(i, lo, hi, boxes, lower, upper)
            boxes[i] = (lo, hi)
        return boxes

    def _refine(self, i: int, lo: torch.Tensor, hi: torch.Tensor,
                boxes: dict[int, tuple[torch.Tensor, torch.Tensor]], lower: torch.Tensor,
                upper: torch.Tensor, chunk: int = 256) -> tuple[torch.Tensor, torch.Tensor]:
        """CROWN bounds of op i's unstable outputs (only their relaxation depends on the bounds)."""
        flat_lo, flat_hi = lo.reshape(-1).clone(), hi.reshape(-1).clone()
        idx = torch.nonzero((flat_lo < 0) & (flat_hi > 0)).reshape(-1)
        n = flat_lo.numel()
        for start in range(0, idx.numel(), chunk):
            part = idx[start:start + chunk]
            rows = torch.zeros((part.numel(), n), dtype=torch.float64)
            rows[torch.arange(part.numel()), part] = 1.0
            low = self._backward(i, torch.cat([rows, -rows]), boxes, lower, upper)
            k = part.numel()
            flat_lo[part] = torch.maximum(flat_lo[part], low[:k])
            flat_hi[part] = torch.minimum(flat_hi[part], -low[k:])
        return flat_lo.reshape(lo.shape), flat_hi.reshape(hi.shape)

    def bounds(self, lower: torch.Tensor, upper: torch.Tensor, spec: torch.Tensor | None = None, *,
               method: str = "crown", refine_limit: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of ``spec @ f(x)`` (or of ``f(x)``) over the box.

        Parameters
        ----------
        lower, upper : Tensor of the input shape
            The box (e.g. from :func:`input_box`).
        spec : Tensor of shape (R, output size), optional
            Linear functions of the flattened output to bound (default: every output).
        method : {"interval", "crown"}
        refine_limit : int, optional
            This call's :attr:`refine_limit` (0: CROWN on the output only, the fastest).

        Returns
        -------
        low, high : ndarray of shape (R,), float64
            ``low <= spec @ f(x) <= high`` for every x in the box.
        """
        if method not in BOUND_METHODS:
            raise ValueError(f"bound method must be one of {', '.join(BOUND_METHODS)}, got {method!r}")
        lower, upper = self._check_box(lower, upper)
        n = self.output_size
        spec = (torch.eye(n, dtype=torch.float64) if spec is None
                else torch.as_tensor(spec, dtype=torch.float64))
        if spec.ndim != 2 or spec.shape[1] != n:
            raise ValueError(f"spec must have shape (R, {n}), got {tuple(spec.shape)}")
        out = self.graph.output
        if method == "interval":
            lo, hi = (t.reshape(-1) for t in self.interval(lower, upper)[out])
            pos, neg = _pos_neg(spec)
            return (pos @ lo + neg @ hi).numpy(), (pos @ hi + neg @ lo).numpy()
        with torch.no_grad():
            boxes = self._crown_boxes(lower, upper,
                                      self.refine_limit if refine_limit is None else refine_limit)
            low = self._backward(out, torch.cat([spec, -spec]), boxes, lower, upper)
        r = spec.shape[0]
        # CROWN is never looser than the interval bounds of the same layers: keep the better of the two
        lo, hi = (t.reshape(-1) for t in boxes[out])
        pos, neg = _pos_neg(spec)
        ilo, ihi = pos @ lo + neg @ hi, pos @ hi + neg @ lo
        return torch.maximum(low[:r], ilo).numpy(), torch.minimum(-low[r:], ihi).numpy()
