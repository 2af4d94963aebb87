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

Both run in float64 or in float32 (``dtype``), on many boxes at once (:meth:`BoundedNetwork.
bounds_batch`: one pass of every operation for a batch of windows). Rounding is accounted for, not
assumed away: every interval and every back-substituted linear bound is widened by a **rounding
allowance** proportional to the magnitudes involved, from the standard error bound of a floating-point
sum of n products, ``|fl(sum a_i b_i) - sum a_i b_i| <= gamma_n sum |a_i b_i|`` with ``gamma_n = n u /
(1 - n u)``, u the unit roundoff (2^-24 in float32, 2^-53 in float64), which holds for any order of
summation (blocked, pairwise, multithreaded). Per operation of the backward pass the allowance is
``KAPPA * gamma_n * |Lambda| . M`` with ``M`` a bound on the magnitude of what that operation multiplies
(``|W| max(|l|, |u|) + |b|`` for an affine map, ``max(|l|, |u|)`` for a ReLU's relaxation, whose
float slopes may leave the upper line a few ulps below the ReLU) and n the longest sum it forms; at the
input, the concretisation's own sum. The interval bounds are widened the same way at each affine map and
pooling, and the input box is rounded outwards into the working precision. So the bounds hold for the
network evaluated in exact arithmetic over every input of the box; the networks run in float32 in the
detector, and :data:`TOLERANCE`, the margin in logits by which a certified property must hold, covers
the difference (relative ~1e-7 per operation). This relies on the convolutions being sums of products
(direct or GEMM kernels); a Winograd or FFT convolution would have a larger error than gamma_n, and
``torch.set_float32_matmul_precision`` below ``"highest"`` (bf16 or TF32 products) is refused in float32.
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

__all__ = ["BOUND_METHODS", "BoundedNetwork", "KAPPA", "TOLERANCE", "input_box", "rounding_allowance"]

#: The bounding methods (``interval`` is looser and faster; ``crown`` contains no more than it).
BOUND_METHODS = ("interval", "crown")
#: Logit margin a certified property must clear, covering float32 evaluation of the deployed network.
TOLERANCE = 1e-4
#: Factor on every rounding allowance: 2 covers the rounding of the allowance's own terms and of the
#: final additions (second-order terms, each a few u times the first-order one).
KAPPA = 2.0
#: Absolute allowance per operation (underflow, flushed subnormals), far below any logit that matters.
TINY = 1e-30


def rounding_allowance(dtype: torch.dtype, n: int) -> float:
    """``KAPPA * gamma_n`` of ``dtype`` (see the module notes): the relative error allowance of a sum of
    ``n`` products computed in that precision."""
    u = float(torch.finfo(dtype).eps) / 2
    if n * u >= 0.5:
        raise ValueError(f"a sum of {n} terms is too long to bound the rounding of in {dtype}")
    return KAPPA * n * u / (1 - n * u)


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


def _sum(t: torch.Tensor, b: int, r: int) -> torch.Tensor:
    """(B, R) float64 sums of ``t`` (B, R, C, ...) over all but its first two axes: per channel in the
    working precision (sums of at most H * W terms, the op's ``_sum_len``), then across channels in
    float64."""
    return t.reshape(b, r, t.shape[2] if t.ndim > 3 else 1, -1).sum(dim=3).double().sum(dim=2)


def _outward(t64: torch.Tensor, dtype: torch.dtype, direction: float) -> torch.Tensor:
    """``t64`` in ``dtype``, rounded towards ``direction`` (-inf or +inf) where the cast moved it."""
    t = t64.to(dtype)
    if dtype == torch.float64:
        return t
    moved = (t.double() > t64) if direction < 0 else (t.double() < t64)
    return torch.where(moved, torch.nextafter(t, torch.full_like(t, direction)), t)


@dataclass(frozen=True)
class _PoolRelaxation:
    low_idx: torch.Tensor    # (B, C, H'W') flat input index of the lower line (argmax of lower bounds)
    up_idx: torch.Tensor     # (B, C, H'W') flat input index of the upper line where decided
    decided: torch.Tensor    # (B, C, H'W') bool: the upper line is that input (its lower bound dominates)
    up_const: torch.Tensor   # (B, C, H'W') constant upper bound where not decided


Boxes = dict[int, tuple[torch.Tensor, torch.Tensor]]


class BoundedNetwork:
    """A network prepared for bounding: its piecewise-linear graph in ``dtype``.

    Parameters
    ----------
    wrapper : ModelWrapper
        The wrapped network (any graph :meth:`ModelWrapper.affine_graph` takes).
    refine_limit : int
        ReLU layers with at most this many neurons get CROWN bounds on their inputs (``crown``).
    dtype : torch.dtype
        ``torch.float64`` or ``torch.float32`` (several times faster on CPU); the rounding allowance of
        the module notes makes either sound.

    Raises
    ------
    ValueError
        When the network is not piecewise linear (from :meth:`ModelWrapper.affine_graph`), a max-pool
        pads its input, or ``dtype`` is neither.
    """

    def __init__(self, wrapper: ModelWrapper, *, refine_limit: int = 512,
                 dtype: torch.dtype = torch.float64) -> None:
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"certification bounds run in float32 or float64, got {dtype}")
        self.dtype = dtype
        self.graph: PLGraph = wrapper.affine_graph(engine="certification").to(dtype)
        self.input_shape = wrapper.input_shape
        self.refine_limit = int(refine_limit)
        self._abs: dict[int, torch.Tensor] = {}
        self._bias64: dict[int, torch.Tensor] = {}
        # the longest sum each operation forms in ``dtype`` (forward and adjoint); the sums over a whole
        # layer (the bias terms, the concretisation at the input) are formed in float64
        self._sum_len: dict[int, int] = {}
        sizes = [int(np.prod(self.graph.shapes[i])) for i in range(-1, len(self.graph.ops))]
        for i, op in enumerate(self.graph.ops):
            shape = self.graph.shapes[i]
            plane = int(np.prod(shape[1:])) if len(shape) > 1 else 1  # the per-channel sums' length
            if isinstance(op, Affine):
                self._abs[i] = op.weight.abs()
                self._bias64[i] = op.bias.double()
                fan_in = int(np.prod(op.weight.shape[1:]))
                fan_out = op.weight.shape[0] * (int(np.prod(op.weight.shape[2:])) if op.kind == "conv" else 1)
                self._sum_len[i] = max(fan_in, fan_out, plane) + 2
            elif isinstance(op, ChannelAffineOp):
                self._bias64[i] = op.shift.double()
                self._sum_len[i] = plane + 3
            elif isinstance(op, (MaxPoolOp, AvgPoolOp)):
                k = int(np.prod(getattr(op, "kernel", (1, 1))))
                if isinstance(op, AvgPoolOp) and op.adaptive:
                    k = int(np.prod(op.in_shape[1:]))
                self._sum_len[i] = max(k, plane) + 2
            elif isinstance(op, AddOp):
                self._sum_len[i] = len(op.in_shapes) + 2
            else:  # ReLU: a product, and a relaxation whose float slope may miss the chord by ~4 ulps
                self._sum_len[i] = plane + 10
            if isinstance(op, MaxPoolOp) and op.padding != (0, 0):
                raise ValueError("certification bounds max-pools without padding only; the network pads "
                                 f"its max-pool {i}")
        self._acc = rounding_allowance(torch.float64, max(sizes) + len(self.graph.ops) + 2)

    @property
    def output_size(self) -> int:
        return int(np.prod(self.graph.shapes[self.graph.output]))

    def _gamma(self, n: int) -> float:
        return rounding_allowance(self.dtype, n)

    def _op_allowance(self, i: int) -> float:
        """The relative allowance of op i's backward step: its own sums in ``dtype``, the float64
        accumulation of its bias terms."""
        return self._gamma(self._sum_len[i]) + self._acc

    # -- interval ------------------------------------------------------------------------------
    def _affine_box(self, i: int, op: Affine, lo: torch.Tensor, hi: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor]:
        b = lo.shape[0]
        c, r = (lo + hi) / 2, (hi - lo) / 2
        # the float centre and radius may miss the box by an ulp of its ends: widen the radius by it
        r = r + self._gamma(2) * (lo.abs() + hi.abs())
        centre = op(c)
        if op.kind == "linear":
            radius = r.reshape(b, -1) @ self._abs[i].T
            mag = (c.abs() + r).reshape(b, -1) @ self._abs[i].T
        else:
            shape = (b, *op.in_shape)
            radius = F.conv2d(r.reshape(shape), self._abs[i], None, op.stride, op.padding, op.dilation)
            mag = F.conv2d((c.abs() + r).reshape(shape), self._abs[i], None, op.stride, op.padding,
                           op.dilation)
        bias = op.bias.abs().reshape(1, -1, *([1] * (centre.ndim - 2)))
        slack = self._gamma(self._sum_len[i]) * (mag + bias + centre.abs() + radius) + TINY
        radius = radius + slack
        return centre - radius, centre + radius

    def _forward_box(self, i: int, boxes: Boxes) -> tuple[torch.Tensor, torch.Tensor]:
        op = self.graph.ops[i]
        ins = [boxes[j] for j in self.graph.inputs[i]]
        lo, hi = ins[0]
        b = lo.shape[0]
        if isinstance(op, Affine):
            return self._affine_box(i, op, lo, hi)
        if isinstance(op, ReLUOp):
            return lo.clamp(min=0), hi.clamp(min=0)
        if isinstance(op, MaxPoolOp):
            pool = [F.max_pool2d(t.reshape(b, *op.in_shape), op.kernel, op.stride, op.padding)
                    for t in (lo, hi)]
            return pool[0], pool[1]
        g = self._gamma(self._sum_len[i])
        if isinstance(op, (AddOp, CatOp)):
            low, high = op(*[x[0] for x in ins]), op(*[x[1] for x in ins])
            if isinstance(op, CatOp):
                return low, high
            slack = g * op(*[torch.maximum(x[0].abs(), x[1].abs()) for x in ins]) + TINY
            return low - slack, high + slack
        if isinstance(op, AvgPoolOp):  # positive weights, no bias: monotone
            slack = g * op(torch.maximum(lo.abs(), hi.abs())) + TINY
            return op(lo) - slack, op(hi) + slack
        if isinstance(op, ChannelAffineOp):
            c, r = (lo + hi) / 2, (hi - lo) / 2
            r = r + self._gamma(2) * (lo.abs() + hi.abs())
            centre = op(c)
            radius = op.magnitude(r)
            slack = g * (op.magnitude(c.abs() + r) + op._view(op.shift.abs()) + centre.abs() + radius) + TINY
            radius = radius + slack
            return centre - radius, centre + radius
        raise ValueError(f"certification cannot bound operation {type(op).__name__}")

    def interval(self, lower: torch.Tensor, upper: torch.Tensor) -> Boxes:
        """Interval bounds of every operation's output for a batch of boxes (B, *input shape):
        ``{op index: (lower, upper)}`` (-1: the input, rounded outwards into ``dtype``)."""
        boxes = {-1: self._check_box(lower, upper)}
        for i in range(len(self.graph.ops)):
            boxes[i] = self._forward_box(i, boxes)
        return boxes

    def _check_box(self, lower: torch.Tensor, upper: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A batch (B, *input shape) of boxes, float64 in, rounded outwards into ``dtype``."""
        lo = torch.as_tensor(lower, dtype=torch.float64)
        hi = torch.as_tensor(upper, dtype=torch.float64)
        lo, hi = lo.reshape(-1, *self.input_shape), hi.reshape(-1, *self.input_shape)
        if bool((lo > hi).any()):
            raise ValueError("the input box has lower > upper somewhere")
        return _outward(lo, self.dtype, -np.inf), _outward(hi, self.dtype, np.inf)

    # -- CROWN ---------------------------------------------------------------------------------
    def _pool_relaxation(self, op: MaxPoolOp, lo: torch.Tensor, hi: torch.Tensor) -> _PoolRelaxation:
        b, c = lo.shape[0], op.in_shape[0]
        k = op.kernel[0] * op.kernel[1]
        l_win, u_win = (F.unfold(t.reshape(b, *op.in_shape), op.kernel, stride=op.stride).reshape(b, c, k, -1)
                        for t in (lo, hi))
        idx = torch.arange(int(np.prod(op.in_shape[1:])), dtype=self.dtype).reshape(1, 1, *op.in_shape[1:])
        pos = F.unfold(idx, op.kernel, stride=op.stride).reshape(1, 1, k, -1).expand(b, c, -1, -1).long()
        j_low = l_win.argmax(dim=2, keepdim=True)
        j_up = u_win.argmax(dim=2, keepdim=True)
        l_up = l_win.gather(2, j_up)
        others = u_win.scatter(2, j_up, -torch.inf).amax(dim=2, keepdim=True)
        decided = (l_up >= others)[:, :, 0]
        return _PoolRelaxation(pos.gather(2, j_low)[:, :, 0], pos.gather(2, j_up)[:, :, 0], decided,
                               u_win.amax(dim=2))

    def _magnitude(self, i: int, boxes: Boxes, mags: dict[int, torch.Tensor]) -> torch.Tensor:
        """(B, *shape of op i): a bound on the magnitudes op i's backward step multiplies by its
        cotangent (see the module notes), memoised in ``mags``."""
        if i in mags:
            return mags[i]
        op = self.graph.ops[i]
        lo, hi = boxes[self.graph.inputs[i][0]]
        a_in = torch.maximum(lo.abs(), hi.abs())
        b = a_in.shape[0]
        if isinstance(op, Affine):
            if op.kind == "linear":
                m = a_in.reshape(b, -1) @ self._abs[i].T
            else:
                m = F.conv2d(a_in.reshape(b, *op.in_shape), self._abs[i], None, op.stride, op.padding,
                             op.dilation)
            m = m + op.bias.abs().reshape(1, -1, *([1] * (m.ndim - 2)))
        elif isinstance(op, MaxPoolOp):
            m = F.max_pool2d(a_in.reshape(b, *op.in_shape), op.kernel, op.stride, op.padding)
        elif isinstance(op, ChannelAffineOp):
            m = op.magnitude(a_in) + op._view(op.shift.abs())
        elif isinstance(op, AvgPoolOp):
            m = op(a_in)
        else:  # ReLU: the relaxation multiplies values bounded by max(|l|, |u|) of its input
            m = a_in
        mags[i] = m.reshape(b, *self.graph.shapes[i])
        return mags[i]

    def _backward(self, start: int, rows: torch.Tensor, boxes: Boxes, mags: dict[int, torch.Tensor]
                  ) -> torch.Tensor:
        """Lower bounds (B, R) of ``rows . output(op start)`` over each box of the batch; ``rows`` of
        shape (R, size) shared by the batch, or (B, R, size)."""
        g = self.graph
        lower, upper = boxes[-1]
        b = lower.shape[0]
        if rows.ndim == 2:
            rows = rows.unsqueeze(0).expand(b, -1, -1)
        r = rows.shape[1]
        bias = torch.zeros((b, r), dtype=torch.float64)
        slack = torch.zeros((b, r), dtype=torch.float64)
        cot: dict[int, torch.Tensor] = {start: rows.reshape(b, r, *g.shapes[start])}
        for i in range(start, -1, -1):
            if i not in cot:
                continue
            lam = cot.pop(i)
            op = g.ops[i]
            shape = g.shapes[i]
            if not isinstance(op, (AddOp, CatOp)):  # their adjoints only split and copy: exact
                mag = self._magnitude(i, boxes, mags).unsqueeze(1)
                term = _sum(lam.abs() * mag, b, r)
                slack = slack + self._op_allowance(i) * term + TINY
            if isinstance(op, Affine):
                per_channel = lam.reshape(b, r, op.bias.shape[0], -1).sum(dim=3).double()
                bias = bias + per_channel @ self._bias64[i]
                back = [op.transpose(lam.reshape(b * r, *shape)).reshape(b, r, *op.in_shape)]
            elif isinstance(op, ReLUOp):
                lo, hi = boxes[g.inputs[i][0]]
                lo, hi = lo.reshape(b, 1, *shape), hi.reshape(b, 1, *shape)
                active = lo >= 0
                unstable = (lo < 0) & (hi > 0)
                slope = torch.where(unstable, hi / (hi - lo).clamp(min=torch.finfo(self.dtype).tiny),
                                    active.to(self.dtype))
                intercept = torch.where(unstable, -slope * lo, torch.zeros_like(lo))
                low_slope = torch.where(unstable, (hi > -lo).to(self.dtype), active.to(self.dtype))
                pos, neg = _pos_neg(lam)
                back = [pos * low_slope + neg * slope]
                bias = bias + _sum(neg * intercept, b, r)
            elif isinstance(op, MaxPoolOp):
                lo, hi = boxes[g.inputs[i][0]]
                relax = self._pool_relaxation(op, lo, hi)
                c = op.in_shape[0]
                pos, neg = _pos_neg(lam.reshape(b, r, c, -1))
                out = torch.zeros((b, r, c, int(np.prod(op.in_shape[1:]))), dtype=self.dtype)
                out.scatter_add_(3, relax.low_idx[:, None].expand(-1, r, -1, -1), pos)
                out.scatter_add_(3, relax.up_idx[:, None].expand(-1, r, -1, -1),
                                 neg * relax.decided[:, None])
                free = neg * (~relax.decided[:, None]) * relax.up_const[:, None]
                bias = bias + _sum(free, b, r)
                back = [out.reshape(b, r, *op.in_shape)]
            else:
                if isinstance(op, ChannelAffineOp):
                    per_channel = lam.reshape(b, r, op.shift.shape[0], -1).sum(dim=3).double()
                    bias = bias + per_channel @ self._bias64[i]
                back = [t.reshape(b, r, *g.shapes[j]) for t, j in
                        zip(op.transpose(lam.reshape(b * r, *shape)), g.inputs[i], strict=True)]
            for j, gj in zip(g.inputs[i], back, strict=True):
                gj = gj.reshape(b, r, *g.shapes[j])
                cot[j] = cot[j] + gj if j in cot else gj
        lam = cot.get(-1)
        if lam is None:
            return bias - slack - self._acc * bias.abs()
        # the concretisation over the box, in float64 (the box's ends are float64 numbers)
        lam = lam.reshape(b, r, -1).double()
        lo64, hi64 = lower.reshape(b, -1, 1).double(), upper.reshape(b, -1, 1).double()
        centre, radius = (lo64 + hi64) / 2, (hi64 - lo64) / 2
        value = bias + (lam @ centre)[..., 0] - (lam.abs() @ radius)[..., 0]
        a_in = torch.maximum(lo64.abs(), hi64.abs())
        slack = slack + self._acc * ((lam.abs() @ (a_in + radius))[..., 0] + bias.abs() + value.abs()) + TINY
        return value - slack

    def _crown_boxes(self, lower: torch.Tensor, upper: torch.Tensor, refine_limit: int
                     ) -> tuple[Boxes, dict[int, torch.Tensor]]:
        """Interval bounds, with the inputs of the small ReLU layers tightened by CROWN (in order)."""
        boxes = {-1: (lower, upper)}
        mags: dict[int, torch.Tensor] = {}
        g = self.graph
        relu_inputs = {g.inputs[i][0] for i, op in enumerate(g.ops) if isinstance(op, ReLUOp)}
        for i in range(len(g.ops)):
            lo, hi = self._forward_box(i, boxes)
            n = int(np.prod(g.shapes[i]))
            if i in relu_inputs and n <= refine_limit and i > 0:
                lo, hi = self._refine(i, lo, hi, boxes, mags)
            boxes[i] = (lo, hi)
        return boxes, mags

    def _refine(self, i: int, lo: torch.Tensor, hi: torch.Tensor, boxes: Boxes, mags: dict[int, torch.Tensor],
                chunk: int = 256) -> tuple[torch.Tensor, torch.Tensor]:
        """CROWN bounds of op i's outputs that are unstable in some box of the batch (only their
        relaxation depends on the bounds)."""
        b = lo.shape[0]
        flat_lo, flat_hi = lo.reshape(b, -1).clone(), hi.reshape(b, -1).clone()
        idx = torch.nonzero(((flat_lo < 0) & (flat_hi > 0)).any(dim=0)).reshape(-1)
        n = flat_lo.shape[1]
        for start in range(0, idx.numel(), chunk):
            part = idx[start:start + chunk]
            rows = torch.zeros((part.numel(), n), dtype=self.dtype)
            rows[torch.arange(part.numel()), part] = 1.0
            low = self._backward(i, torch.cat([rows, -rows]), boxes, mags)
            k = part.numel()
            # outward into dtype: the float64 bound rounded to the working precision stays a bound
            new_lo = _outward(low[:, :k], self.dtype, -np.inf)
            new_hi = _outward(-low[:, k:], self.dtype, np.inf)
            flat_lo[:, part] = torch.maximum(flat_lo[:, part], new_lo)
            flat_hi[:, part] = torch.minimum(flat_hi[:, part], new_hi)
        return flat_lo.reshape(lo.shape), flat_hi.reshape(hi.shape)

    def _check_precision(self) -> None:
        if self.dtype == torch.float32 and torch.get_float32_matmul_precision() != "highest":
            raise ValueError("float32 certification needs torch.set_float32_matmul_precision('highest'): "
                             f"it is {torch.get_float32_matmul_precision()!r} (bf16 or TF32 products "
                             "break the rounding allowance); use dtype float64 or set it back")

    def bounds(self, lower: torch.Tensor, upper: torch.Tensor, spec: torch.Tensor | None = None, *,
               method: str = "crown", refine_limit: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of ``spec @ f(x)`` (or of ``f(x)``) over one box.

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
        low, high = self.bounds_batch(torch.as_tensor(lower)[None], torch.as_tensor(upper)[None], spec,
                                      method=method, refine_limit=refine_limit)
        return low[0], high[0]

    def bounds_batch(self, lower: torch.Tensor, upper: torch.Tensor, spec: torch.Tensor | None = None, *,
                     method: str = "crown", refine_limit: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`bounds` of a batch of boxes at once: ``lower``, ``upper`` of shape (B, *input shape);
        returns ``low``, ``high`` of shape (B, R), float64 (every box's bounds as :meth:`bounds` gives
        them, up to rounding)."""
        if method not in BOUND_METHODS:
            raise ValueError(f"bound method must be one of {', '.join(BOUND_METHODS)}, got {method!r}")
        self._check_precision()
        lower, upper = self._check_box(lower, upper)
        n = self.output_size
        spec = (torch.eye(n, dtype=torch.float64) if spec is None
                else torch.as_tensor(spec, dtype=torch.float64))
        if spec.ndim != 2 or spec.shape[1] != n:
            raise ValueError(f"spec must have shape (R, {n}), got {tuple(spec.shape)}")
        out = self.graph.output
        b = lower.shape[0]
        with torch.no_grad():
            if method == "interval":
                boxes = self.interval(lower, upper)
            else:
                boxes, mags = self._crown_boxes(lower, upper,
                                                self.refine_limit if refine_limit is None else refine_limit)
            lo, hi = (t.reshape(b, -1).double() for t in boxes[out])
            pos, neg = _pos_neg(spec)
            ilo, ihi = lo @ pos.T + hi @ neg.T, hi @ pos.T + lo @ neg.T
            # the spec's own sums, in float64 (u = 2^-53) on the float64 copy of the bounds
            s_slack = rounding_allowance(torch.float64, n + 2) * ((lo.abs() + hi.abs()) @ spec.abs().T) + TINY
            ilo, ihi = ilo - s_slack, ihi + s_slack
            if method == "interval":
                return ilo.numpy(), ihi.numpy()
            rows = torch.cat([spec, -spec]).to(self.dtype)
            low = self._backward(out, rows, boxes, mags)
            # a spec not exact in ``dtype`` bounds a neighbouring function: widen by the difference
            diff = (torch.cat([spec, -spec]) - rows.double()).abs()
            low = low - torch.maximum(lo.abs(), hi.abs()) @ diff.T
        r = spec.shape[0]
        # CROWN is never looser than the interval bounds of the same layers: keep the better of the two
        return torch.maximum(low[:, :r], ilo).numpy(), torch.minimum(-low[:, r:], ihi).numpy()
