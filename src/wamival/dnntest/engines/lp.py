"""Concolic LP engine (L_inf): the smallest perturbation that meets a condition, by linear programming.

At the concrete input the ReLU on/off pattern and the max-pool arg-maxes are fixed, which makes every
neuron an affine function of the input. The engine minimises ``t`` over perturbations ``delta`` with
``|x + delta - x0| <= t <= epsilon`` element-wise, the input range, and the condition's bounds on unit
values (``Criterion.requirements``), with HiGHS (highspy) on sparse matrices, each linearisation's LP kept
across its cutting-plane rounds and re-solved from its last basis.

What keeps the LP small (DeepConcolic encodes every neuron of every layer up to the condition; its LPs
on N_dr and how long they take are in BENCHMARKS.md, "DNN test generation"):

- only the layers up to the deepest layer the condition names are encoded;
- the free variables are the input elements in the receptive field of the condition's target units
  (the others stay at the seed's value);
- the pattern constraints (each neuron keeps its ReLU state, each pool keeps its arg-max) and the
  "no other unit changes sign" bounds are added lazily: solve, evaluate the fixed-pattern network at
  the solution, add the constraints it violates, solve again (a cutting-plane loop that ends at the
  full LP's optimum, usually after a few rounds with a few dozen rows);
- for a MC/DC sign flip, the flipped units' ReLU states are set to their new values in the encoding of
  the next layer (per feature map: the whole map on or off, an approximation); the concrete forward pass
  then decides, and on a mismatch the engine re-linearises at the solution (``relinearise`` times).

That exact phase gets ``exact_share`` of the time. When it finds nothing the concrete pass confirms, a
sequential-LP phase takes the rest: the pattern constraints are dropped (each LP keeps only the
condition's own rows: a few dense rows; with them alone the L_inf distance is a box for each t, so the
LP is solved as the root in t of those rows' least violation over that box, without the 2n distance
rows; ``_LinfRowsLP``), each unconfirmed solution becomes the next
linearisation point (its own activation pattern), the units of "keep the sign" bounds that the concrete
pass saw violated are enforced from then on, and the margin grows by ``margin_growth`` per step.
Conditions on whole feature maps (per-map MC/DC) go straight to this phase (see ``_map_level``). Its
solutions are not minimal, only within epsilon; the concrete forward pass has the last word in both
phases.

An infeasible LP, a time-out (``time_limit`` seconds per search) or a solution the concrete network does
not confirm give no candidate and a reason.
"""

from __future__ import annotations

import functools
import os
import sys
import time
from dataclasses import dataclass, field

import highspy
import numpy as np
import scipy.sparse as sp
import torch
import torch.nn.functional as F

from wamival.dnntest.coverage import Acts, Condition, Criterion, Requirement, unit_values
from wamival.dnntest.engines.base import Engine, EngineResult, distance
from wamival.dnntest.model import MaxPoolOp, ModelWrapper, PLGraph, ReLUOp

__all__ = ["LPEngine"]

_UNCONFIRMED = "the LP solution is not confirmed by the concrete forward pass (activation pattern changed)"


class _Pattern:
    """The fixed activation pattern at the linearisation point: ReLU masks by the layer they act on,
    max-pool arg-maxes by op index."""

    def __init__(self) -> None:
        self.masks: dict[str, torch.Tensor] = {}
        self.pool_idx: dict[int, torch.Tensor] = {}


def _forward(
    graph: PLGraph, x: torch.Tensor, pat: _Pattern | None, upto: int
) -> tuple[dict[int, torch.Tensor], _Pattern]:
    """Run ops 0..upto of the graph on x (B, ...): concretely when ``pat`` is None (and record the
    pattern), else with the pattern fixed. Returns every op's output (key -1: x) and the pattern."""
    record = pat is None
    pat = _Pattern() if pat is None else pat
    vals: dict[int, torch.Tensor] = {-1: x}
    for i in range(upto + 1):
        op = graph.ops[i]
        ins = [vals[j] for j in graph.inputs[i]]
        h = ins[0]
        if isinstance(op, ReLUOp):
            if record:
                pat.masks[op.layer] = (h[0] > 0).to(h.dtype)
            h = h * pat.masks[op.layer]
        elif isinstance(op, MaxPoolOp):
            h = h.reshape(h.shape[0], *op.in_shape)
            if record:
                _, idx = F.max_pool2d(h[:1], op.kernel, op.stride, op.padding, return_indices=True)
                pat.pool_idx[i] = idx[0].reshape(idx.shape[1], -1)
            idx = pat.pool_idx[i]
            flat = h.reshape(h.shape[0], h.shape[1], -1)
            h = flat.gather(2, idx[None].expand(h.shape[0], -1, -1)).reshape(h.shape[0], *op.out_shape)
        else:
            h = op(*ins)
        vals[i] = h
    return vals, pat


def _layer_values(graph: PLGraph, vals: dict[int, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {name: vals[i] for name, i in graph.layer_node.items() if i in vals}


def _unit_cotangents(
    info_shape: tuple[int, ...],
    kind: str,
    granularity: str,
    units: np.ndarray,
    weights: np.ndarray | None = None,
) -> torch.Tensor:
    """Cotangents (R, *shape) whose inner product with the layer gives each unit's value."""
    g = torch.zeros((len(units), *info_shape), dtype=torch.float32)
    if weights is not None:
        for r, u in enumerate(units):
            g[r, int(u)] = torch.as_tensor(weights[r]).reshape(info_shape[1:])
    elif kind == "conv" and granularity == "feature":
        hw = int(np.prod(info_shape[1:]))
        for r, u in enumerate(units):
            g[r, int(u)] = 1.0 / hw
    else:
        g.reshape(len(units), -1)[torch.arange(len(units)), torch.as_tensor(units, dtype=torch.long)] = 1.0
    return g


#: the ``method`` / ``slp_method`` names (as scipy's linprog spells them) -> HiGHS's ``solver`` option
_SOLVERS = {"highs": "choose", "highs-ds": "simplex", "highs-ipm": "ipm"}


def _new_highs() -> highspy.Highs:
    """A silent HiGHS instance. Its constructor writes a banner to the process's stdout (file descriptor
    1) the first time; that is sent to /dev/null so it never mixes with a command's output."""
    sys.stdout.flush()
    saved, null = os.dup(1), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        h = highspy.Highs()
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)
    h.setOptionValue("output_flag", False)
    return h


def _run(h: highspy.Highs, left: float) -> highspy.HighsModelStatus:
    """Solve with ``left`` seconds. HiGHS holds ``time_limit`` against the instance's run time summed over
    all its solves, so a model re-solved across cutting-plane rounds (or Newton steps) gets its run time
    so far plus what is left; ``left`` alone stopped later solves at once, before the search's deadline."""
    h.setOptionValue("time_limit", float(h.getRunTime() + left))
    h.run()
    return h.getModelStatus()


def _add_rows(h: highspy.Highs, a: sp.csr_matrix, b: np.ndarray) -> None:
    """Rows ``a z <= b`` (a: CSR over every column of the model)."""
    h.addRows(a.shape[0], np.full(a.shape[0], -highspy.kHighsInf), np.asarray(b, np.float64), a.nnz,
              a.indptr.astype(np.int32), a.indices.astype(np.int32), a.data.astype(np.float64))


class _WarmLP:
    """``min cost . z`` over ``lower <= z <= upper`` and rows ``A z <= b``, kept in one HiGHS model across
    the cutting-plane rounds of a linearisation: rows added to a solved model are solved again from its
    optimal basis (a dual-simplex warm start), where a fresh LP per round would start over (on the residual
    CNN's longest exact-phase sequences, 321-641 columns and up to 2,074 rows, 2.2x and 4.2x faster than
    scipy's linprog; BENCHMARKS.md, "DNN test generation on general graphs")."""

    def __init__(self, cost: np.ndarray, bounds: np.ndarray, a: sp.csr_matrix, b: np.ndarray,
                 solver: str) -> None:
        self.h = _new_highs()
        self.h.setOptionValue("solver", solver)
        empty = np.zeros(0, np.int32)
        self.h.addCols(len(cost), cost.astype(np.float64), bounds[:, 0].astype(np.float64),
                       bounds[:, 1].astype(np.float64), 0, empty, empty, np.zeros(0))
        self.n_rows = 0
        self.add_rows(a, b, with_t=True)

    def add_rows(self, a: sp.csr_matrix, b: np.ndarray, *, with_t: bool = False) -> None:
        """Rows ``a z <= b``; ``a`` has a column for every variable but the last (t, which the rows do
        not read) unless ``with_t``."""
        a = sp.csr_matrix(a)
        if not with_t:
            a = sp.hstack([a, sp.csr_matrix((a.shape[0], 1))], format="csr")
        _add_rows(self.h, a, b)
        self.n_rows += a.shape[0]

    def solve(self, time_limit: float) -> tuple[str, np.ndarray | None]:
        """("optimal", z), ("infeasible" | "time limit" | HiGHS's status text, None)."""
        status = _run(self.h, time_limit)
        if status == highspy.HighsModelStatus.kOptimal:
            return "optimal", np.asarray(self.h.getSolution().col_value, dtype=np.float64)
        if status in (highspy.HighsModelStatus.kInfeasible, highspy.HighsModelStatus.kUnboundedOrInfeasible):
            return "infeasible", None  # bounded variables: never unbounded
        if status == highspy.HighsModelStatus.kTimeLimit:
            return "time limit", None
        return self.h.modelStatusToString(status), None


class _LinfRowsLP:
    """``min t`` over ``y`` with ``l <= y <= u``, ``|y_i| <= t <= epsilon`` and a few rows ``A y <= b``,
    without the 2n rows of ``|y_i| <= t``: for a fixed t those are bounds of y, so

        phi(t) = min { s : A y - s <= b, max(l, -t) <= y <= min(u, t) }

    is an LP of the few rows alone, the LP is feasible at t exactly when phi(t) <= 0, and its optimum is
    the root of phi. phi is convex (the set of (y, t) is) and non-increasing, and the LP's reduced costs
    give its slope (an upper or lower bound of y that is +t or -t moves with t). Newton steps from below
    never pass the root (a tangent of a convex function lies under it), so the iteration climbs to the
    optimum, one warm-started dual-simplex solve per step (only the columns' bounds change); a step
    that leaves the bracket is replaced by a bisection, and t = epsilon is tried before anything above
    the last point below the root is accepted. It starts at t = 0 (the box is a point: a cheap first
    solve whose basis warm-starts the rest), or after rows are added to a solved LP at the last optimum
    (the feasible set only shrinks). The sequential-LP phase's LPs have 2 to a few dozen rows over up
    to 1,764 columns; BENCHMARKS.md ("DNN test generation on general graphs") compares this with the
    2n-row LP. ``y`` is ``x' - x0`` (the perturbation from the seed); rows and solutions are given and
    returned in the engine's variables ``delta = y + shift`` (``x' = x_lin + delta``)."""

    #: phi(t) <= tol counts as feasible (HiGHS's own feasibility tolerance is 1e-7)
    tol = 1e-9
    max_steps = 60

    def __init__(self, lower: np.ndarray, upper: np.ndarray, shift: np.ndarray, epsilon: float) -> None:
        # x0 lies in the input range to 1e-6: keep 0 inside every box, so that t = 0 is a box
        self.lower = np.minimum(np.asarray(lower, np.float64), 0.0)
        self.upper = np.maximum(np.asarray(upper, np.float64), 0.0)
        self.shift = np.asarray(shift, np.float64)
        self.epsilon = float(epsilon)
        self.n = self.lower.size
        self.n_rows = 0
        self.h = _new_highs()
        self.h.setOptionValue("solver", "simplex")
        empty = np.zeros(0, np.int32)
        cost = np.zeros(self.n + 1)
        cost[-1] = 1.0  # s, the largest row violation
        lo = np.append(self.lower, -highspy.kHighsInf)
        hi = np.append(self.upper, highspy.kHighsInf)
        self.h.addCols(self.n + 1, cost, lo, hi, 0, empty, empty, np.zeros(0))
        self._cols = np.arange(self.n, dtype=np.int32)
        #: HiGHS solves made (one per value of t tried)
        self.runs = 0
        self._start = 0.0  # where the next solve starts: 0, or the last optimum (a lower bound of the next)

    def add_rows(self, a: sp.csr_matrix, b: np.ndarray) -> None:
        """Rows ``a delta <= b`` (a: (R, n))."""
        a = sp.csr_matrix(a)
        rhs = np.asarray(b, np.float64) - a @ self.shift
        _add_rows(self.h, sp.hstack([a, sp.csr_matrix(-np.ones((a.shape[0], 1)))], format="csr"), rhs)
        self.n_rows += a.shape[0]

    def _phi(self, t: float, end: float) -> tuple[str, float, float, np.ndarray]:
        """(status, phi(t), its slope, y) at t."""
        left = end - time.perf_counter()
        if left <= 0:
            return "time limit", 0.0, 0.0, np.zeros(0)
        self.h.changeColsBounds(self.n, self._cols, np.maximum(self.lower, -t), np.minimum(self.upper, t))
        status = _run(self.h, left)
        self.runs += 1
        if status == highspy.HighsModelStatus.kTimeLimit:
            return "time limit", 0.0, 0.0, np.zeros(0)
        if status != highspy.HighsModelStatus.kOptimal:
            return self.h.modelStatusToString(status), 0.0, 0.0, np.zeros(0)
        sol = self.h.getSolution()
        reduced = np.asarray(sol.col_dual, np.float64)[: self.n]
        # a column held at +t (negative reduced cost) or at -t (positive) moves phi as t moves
        slope = (reduced[(reduced < 0) & (self.upper > t)].sum()
                 - reduced[(reduced > 0) & (-self.lower > t)].sum())
        return "optimal", float(self.h.getInfo().objective_function_value), float(slope), \
            np.asarray(sol.col_value, np.float64)[: self.n]

    def _optimal(self, t: float, y: np.ndarray) -> tuple[str, np.ndarray]:
        self._start = t  # rows added later only raise the optimum
        return "optimal", np.append(y + self.shift, t)

    def solve(self, time_limit: float) -> tuple[str, np.ndarray | None]:
        """("optimal", (delta, t)), ("infeasible" | "time limit" | HiGHS's status text, None)."""
        if self.n_rows == 0:
            return self._optimal(0.0, np.zeros(self.n))
        end = time.perf_counter() + time_limit
        start = self._start
        status, phi, slope, y = self._phi(start, end)
        if status != "optimal":
            return status, None
        if phi <= self.tol:
            return self._optimal(start, y)
        below = (start, phi, slope)  # the last t known to be below the root, phi and slope there
        above: tuple[float, np.ndarray] | None = None  # the best t known to be feasible, and its y
        for _ in range(self.max_steps):
            t_lo, phi_lo, slope_lo = below
            t_hi = self.epsilon if above is None else above[0]
            step = t_lo - phi_lo / slope_lo if slope_lo < 0 else np.inf
            newton = t_lo < step < t_hi
            t = step if newton else (self.epsilon if above is None else 0.5 * (t_lo + t_hi))
            status, phi, slope, y = self._phi(t, end)
            if status != "optimal":
                return status, None
            if phi <= self.tol:
                if newton:
                    return self._optimal(t, y)
                above = (t, y)
            elif above is None and t >= self.epsilon:
                return "infeasible", None
            else:
                below = (t, phi, slope)
            if above is not None and above[0] - below[0] <= 1e-12 + 1e-9 * above[0]:
                break
        if above is None:
            return f"no root of the parametric LP within epsilon after {self.max_steps} steps", None
        return self._optimal(*above)


@functools.lru_cache(maxsize=8)
def _distance_rows(n: int) -> sp.csr_matrix:
    """The rows ``+-delta_i - t`` of ``|x' - x0| <= t`` over n free elements and t (built once per n)."""
    eye = sp.identity(n, format="csr")
    ones = sp.csr_matrix(np.ones((n, 1)))
    return sp.vstack([sp.hstack([eye, -ones]), sp.hstack([-eye, -ones])], format="csr")


@dataclass
class _Solves:
    """LP solves left to one search (all requirement sets and phases together); None: no limit."""

    left: int | None

    def spent(self, floor: int) -> bool:
        return self.left is not None and self.left <= floor


@dataclass
class _SearchState:
    """What one search for one requirement set carries between LP solves: the sequential-LP phase's
    margin (it grows after each unconfirmed step), per lazy requirement (by index) the units the
    concrete pass saw leave their bounds, which are enforced from then on, the search's LP-solve
    budget with the count the current phase must leave to the next one (``floor``), and the free input
    elements (the requirements' receptive field: the same for every linearisation of the search)."""

    margin: float
    solves: _Solves = field(default_factory=lambda: _Solves(None))
    floor: int = 0
    sticky: dict[int, np.ndarray] = field(default_factory=dict)
    free: torch.Tensor | None = None


class LPEngine(Engine):
    """Concolic LP engine for L_inf (see the module docstring).

    Parameters
    ----------
    time_limit : float
        Seconds per search, all LP solves together (HiGHS's ``time_limit`` gets what is left).
    max_solves : int, optional
        LP solves per search, all phases together: a limit that does not depend on the machine's load,
        next to ``time_limit`` (whichever is reached first ends the search). The exact phase may use
        ``ceil(exact_share * max_solves)`` of them. Benchmarks set it with a generous ``time_limit`` so
        that coverage figures are reproducible; None (the default): only the clock limits a search.
    max_rounds : int
        Cutting-plane rounds per linearisation.
    relinearise : int
        Linearisation points tried (the seed, then each unconfirmed solution).
    margin : float
        Slack by which strict bounds are met, so the float32 network confirms them.
    max_rows_per_round : int
        Violated pattern rows added per layer and cutting-plane round.
    exact_share : float
        Share of ``time_limit`` for the exact (pattern-enforcing) phase, in [0, 1]; 1 disables the
        sequential-LP phase, 0 skips the exact one.
    slp_steps : int
        Linearisation points of the sequential-LP phase.
    margin_growth : float
        Factor (>= 1) on the margin after each unconfirmed sequential-LP step.
    method, slp_method : str
        Solvers of the exact and the sequential-LP phase, named as ``scipy.optimize.linprog`` names them:
        ``highs`` (HiGHS chooses), ``highs-ds`` (dual simplex) or ``highs-ipm`` (interior point), on the
        LP with the 2n distance rows of ``|x' - x0| <= t``; ``slp_method`` may also be ``parametric``
        (the default): the same LP without the distance rows, solved as a root of its few rows'
        violation in t (:class:`_LinfRowsLP`; same optimal t, a few times faster).
    """

    name = "lp"
    norms = ("linf",)
    # batch-1 work (one linearisation, one candidate): extra threads cost more than they gain
    threads = 1

    def __init__(
        self,
        *,
        time_limit: float = 1.0,
        max_solves: int | None = None,
        max_rounds: int = 40,
        relinearise: int = 3,
        margin: float = 1e-4,
        max_rows_per_round: int = 400,
        exact_share: float = 0.5,
        slp_steps: int = 8,
        margin_growth: float = 4.0,
        method: str = "highs",
        slp_method: str = "parametric",
    ) -> None:
        if time_limit <= 0 or max_rounds < 1 or relinearise < 1 or margin <= 0:
            raise ValueError("time_limit and margin must be > 0, max_rounds and relinearise >= 1")
        if max_solves is not None and max_solves < 1:
            raise ValueError(f"max_solves must be >= 1 (LP solves per search) or None, got {max_solves}")
        if not 0 <= exact_share <= 1 or slp_steps < 0 or margin_growth < 1:
            raise ValueError(
                f"exact_share must be in [0, 1], slp_steps >= 0 and margin_growth >= 1, got {exact_share}, "
                f"{slp_steps}, {margin_growth}"
            )
        for key, value, extra in (("method", method, ()), ("slp_method", slp_method, ("parametric",))):
            if value not in (*_SOLVERS, *extra):
                raise ValueError(f"{key} must be one of {', '.join((*_SOLVERS, *extra))}, got {value!r}")
        self.time_limit = float(time_limit)
        self.max_solves = None if max_solves is None else int(max_solves)
        self.max_rounds = int(max_rounds)
        self.relinearise = int(relinearise)
        self.margin = float(margin)
        self.max_rows = int(max_rows_per_round)
        self.exact_share = float(exact_share)
        self.slp_steps = int(slp_steps)
        self.margin_growth = float(margin_growth)
        self.method = method
        self.slp_method = slp_method
        #: seconds of each LP solve made so far (for benchmarks)
        self.solve_times: list[float] = []
        #: number of constraint rows of each LP solved so far
        self.lp_rows: list[int] = []

    def _search(
        self,
        wrapper: ModelWrapper,
        criterion: Criterion,
        condition: Condition,
        x0: torch.Tensor,
        reference: Acts,
        *,
        norm: str,
        epsilon: float,
    ) -> EngineResult:
        options = criterion.alternatives(condition, reference)
        if isinstance(options, str):
            return EngineResult(None, float("inf"), f"not covered ({options})")
        # float32 throughout the encoding: float64 convolutions are many times slower on CPUs, and the
        # margins (1e-4) are far above float32 rounding; the concrete forward pass has the last word.
        ops = wrapper.pl_graph()
        deadline = time.perf_counter() + self.time_limit
        solves = _Solves(self.max_solves)
        best: EngineResult | None = None
        reasons = []
        for reqs in options:
            res = self._search_one(
                wrapper, ops, criterion, condition, reqs, x0, reference, float(epsilon), deadline, solves
            )
            if res.candidate is not None and (best is None or res.distance < best.distance):
                best = res
            elif res.candidate is None:
                reasons.append(res.reason)
        return (
            best if best is not None else EngineResult(None, float("inf"), "; ".join(dict.fromkeys(reasons)))
        )

    def _search_one(
        self,
        wrapper: ModelWrapper,
        ops: PLGraph,
        criterion: Criterion,
        condition: Condition,
        reqs: list[Requirement],
        x0: torch.Tensor,
        ref: Acts,
        epsilon: float,
        deadline: float,
        solves: _Solves,
    ) -> EngineResult:
        reason = ""
        # Phase 1, exact: the seed's activation pattern enforced (cutting planes), the minimal perturbation
        # within that linear region; it gets ``exact_share`` of the time (all of it when it is 1).
        share = 0.0 if self._map_level(criterion, reqs) and self.exact_share < 1 else self.exact_share
        phase_end = time.perf_counter() + share * max(deadline - time.perf_counter(), 0.0)
        state = _SearchState(margin=self.margin, solves=solves)
        if solves.left is not None and share < 1:
            # the exact phase leaves the sequential-LP phase its share of the solves
            state.floor = solves.left - int(np.ceil(share * solves.left))
        x_lin = x0.float()
        if share > 0:
            for _ in range(self.relinearise):
                end = deadline if share >= 1 else phase_end
                out = self._solve(
                    wrapper,
                    ops,
                    criterion,
                    reqs,
                    x0.float(),
                    x_lin,
                    epsilon,
                    end,
                    state,
                    pattern=True,
                    override=True,
                )
                if isinstance(out, str):
                    reason = out
                    if share >= 1:
                        return EngineResult(None, float("inf"), f"not covered ({out})")
                    break
                cand = out.numpy().astype(np.float32)
                acts = wrapper.activations(torch.from_numpy(cand)[None])
                if criterion.satisfied(condition, acts, ref)[0]:
                    return EngineResult(cand, distance(cand, x0[0], "linf"), "ok")
                reason = _UNCONFIRMED
                x_lin = torch.from_numpy(cand)[None]
                if time.perf_counter() > phase_end or solves.spent(state.floor):
                    break
        # Phase 2, sequential LP: pattern constraints dropped (the LPs keep only the condition's own rows),
        # each unconfirmed solution becomes the next linearisation point, the units it concretely got
        # wrong are enforced from then on, and the margin grows by ``margin_growth`` per step.
        state.floor = 0
        x_lin = x0.float()
        override = False
        steps = 0
        args = (wrapper, ops, criterion, reqs, x0.float())
        while (steps < (self.slp_steps if share < 1 else 0) and time.perf_counter() <= deadline
               and not solves.spent(0)):
            steps += 1
            out = self._solve(*args, x_lin, epsilon, deadline, state, pattern=False, override=override)
            if isinstance(out, str) and out.startswith("infeasible") and not override:
                # the linear model at x_lin may not see a flip at all (a map with no active neuron):
                # set the flipped units' ReLU states as the exact phase does, and go on from there
                override = True
                out = self._solve(*args, x_lin, epsilon, deadline, state, pattern=False, override=True)
            if isinstance(out, str):
                reason = out
                break
            cand = out.numpy().astype(np.float32)
            acts = wrapper.activations(torch.from_numpy(cand)[None])
            if criterion.satisfied(condition, acts, ref)[0]:
                return EngineResult(cand, distance(cand, x0[0], "linf"), "ok")
            reason = _UNCONFIRMED
            x_lin = torch.from_numpy(cand)[None]
            for i, r in enumerate(reqs):
                if r.lazy:
                    v = r.values(acts, wrapper.layer(r.layer), criterion.granularity)[0].double().numpy()
                    bad = np.nonzero(~((v > r.low) & (v <= r.high)))[0]
                    if bad.size:
                        state.sticky[i] = np.union1d(state.sticky.get(i, np.zeros(0, np.int64)), bad)
            state.margin *= self.margin_growth
        return EngineResult(None, float("inf"), f"not covered ({reason})")

    def _solve(
        self,
        wrapper: ModelWrapper,
        graph: PLGraph,
        criterion: Criterion,
        reqs: list[Requirement],
        x0: torch.Tensor,
        x_lin: torch.Tensor,
        eps: float,
        deadline: float,
        state: _SearchState,
        *,
        pattern: bool,
        override: bool,
    ) -> torch.Tensor | str:
        """One linearisation's LP (cutting-plane rounds). ``pattern``: enforce the activation pattern at
        ``x_lin`` (the exact phase) rather than keep only the condition's rows (sequential LP);
        ``override``: set the ReLU states of the units a requirement flips."""
        layer_op = graph.layer_node
        deepest = max(reqs, key=lambda r: layer_op[r.layer]).layer
        upto = layer_op[deepest]
        gran = criterion.granularity
        info = {li.name: li for li in wrapper.layers}
        vals0, pat = _forward(graph, x_lin, None, upto)
        overridden = self._overrides(pat, reqs, deepest, info, gran) if override else {}
        if overridden:  # the recorded pattern reproduces the concrete pass; an overridden one does not
            vals0, _ = _forward(graph, x_lin, pat, upto)
        if state.free is None:
            state.free = self._receptive_field(graph, reqs, info, gran, x0.shape)
        free = state.free
        n = int(free.numel())
        xl = x_lin.reshape(-1)
        x0f = x0.reshape(-1)
        lo, hi = wrapper.input_range
        rows: list[np.ndarray] = []
        rhs: list[np.ndarray] = []

        def add(node: int, g: torch.Tensor, sense: np.ndarray, bound: np.ndarray) -> None:
            """Rows ``sense * f(x') <= bound`` for the functionals with cotangents g on op ``node``'s
            output."""
            r = g.shape[0]
            a = graph.transpose(node, g, masks=pat.masks, pool_idx=pat.pool_idx).reshape(r, -1)
            a = a[:, free].numpy()
            c = (g.reshape(r, -1) * vals0[node].reshape(1, -1)).sum(dim=1).numpy()
            rows.append(sense[:, None] * a)
            rhs.append(bound - sense * c)

        def add_bounds(
            r: Requirement, units: np.ndarray, low: np.ndarray, high: np.ndarray, m: float
        ) -> None:
            li = info[r.layer]
            for vals, sense, sign in ((low, -1.0, 1.0), (high, 1.0, -1.0)):
                ok = np.isfinite(vals)
                if ok.any():
                    wts = None if r.weights is None else r.weights[ok]
                    g = _unit_cotangents(li.shape, li.kind, gran, units[ok], wts)
                    add(layer_op[r.layer], g, np.full(int(ok.sum()), sense), sense * (vals[ok] + sign * m))

        margin = self.margin if pattern else state.margin
        for i, r in enumerate(reqs):
            if not r.lazy:
                add_bounds(r, r.units, r.low, r.high, margin)
            elif i in state.sticky:
                sel = state.sticky[i]
                add_bounds(r, r.units[sel], r.low[sel], r.high[sel], margin)
        diff = (x0f[free] - xl[free]).double().numpy()
        lp: _WarmLP | _LinfRowsLP
        if not pattern and self.slp_method == "parametric":
            x0_free = x0f[free].double().numpy()
            lp = _LinfRowsLP(lo - x0_free, hi - x0_free, diff, eps)
        else:
            xl_free = xl[free].double().numpy()
            bounds = np.stack([np.append(lo - xl_free, 0.0), np.append(hi - xl_free, eps)], axis=1)
            cost = np.zeros(n + 1)
            cost[-1] = 1.0
            lp = _WarmLP(cost, bounds, _distance_rows(n), np.concatenate([diff, -diff]),
                         _SOLVERS[self.method if pattern else self.slp_method])
        added_rows = 0
        for _ in range(self.max_rounds):
            left = deadline - time.perf_counter()
            if left <= 0:
                return f"time limit of {self.time_limit} s reached before the LP was solved"
            if state.solves.spent(state.floor):
                return f"LP-solve limit of {self.max_solves} per search reached"
            if len(rows) > added_rows:
                a_new = sp.csr_matrix(np.vstack(rows[added_rows:]))
                lp.add_rows(a_new, np.concatenate(rhs[added_rows:]))
                added_rows = len(rows)
            t0 = time.perf_counter()
            status, solution = lp.solve(max(left, 1e-3))
            self.solve_times.append(time.perf_counter() - t0)
            if state.solves.left is not None:
                state.solves.left -= 1
            self.lp_rows.append(lp.n_rows)
            if status == "infeasible":
                return f"infeasible: no perturbation with L_inf <= {eps} meets the condition under the " + (
                    "seed's activation pattern" if pattern else "linearised network (sequential LP)"
                )
            if status == "time limit":
                return f"time limit of {self.time_limit} s reached in the LP solver"
            if solution is None:
                return f"LP solver failed: {status}"
            x_new = xl.clone()
            x_new[free] = xl[free] + torch.from_numpy(solution[:n]).float()
            x_new = x_new.clamp(lo, hi).reshape(x0.shape)
            added = self._add_violated(
                graph, pat, x_new, upto, reqs, overridden, info, gran, add, add_bounds, pattern=pattern
            )
            if not added:
                return x_new[0]
        return f"no LP solution kept the activation pattern after {self.max_rounds} rounds"

    def _map_level(self, criterion: Criterion, reqs: list[Requirement]) -> bool:
        """Whether a requirement bounds whole feature maps (spatial means): the exact phase then has to
        guess the flipped maps' ReLU states (the whole map on or off) and its LPs are dense and
        degenerate; on N_dr it confirmed almost none of the per-map sign-sign conditions (BENCHMARKS.md),
        so it is skipped."""
        if criterion.granularity != "feature":
            return False
        kinds = {li.name: li.kind for li in criterion.wrapper.layers}
        return any(not r.lazy and r.weights is None and kinds[r.layer] == "conv" for r in reqs)

    @staticmethod
    def _overrides(
        pat: _Pattern, reqs: list[Requirement], deepest: str, info: dict, gran: str
    ) -> dict[str, torch.Tensor]:
        """Set the ReLU states of units a requirement flips (below the deepest layer); return, per
        layer, the neurons whose pattern is therefore not enforced."""
        out: dict[str, torch.Tensor] = {}
        for r in reqs:
            if r.lazy or r.layer == deepest or r.layer not in pat.masks:
                continue
            li = info[r.layer]
            mask = pat.masks[r.layer].clone()
            skip = out.get(r.layer, torch.zeros(li.shape, dtype=torch.bool))
            for u, low, high in zip(r.units.tolist(), r.low.tolist(), r.high.tolist(), strict=False):
                state = 1.0 if low >= 0 else (0.0 if high <= 0 else None)
                if state is None:
                    continue
                if li.kind == "conv" and gran == "feature":
                    mask[u] = state
                    skip[u] = True
                else:
                    mask.view(-1)[u] = state
                    skip.view(-1)[u] = True
            pat.masks[r.layer] = mask
            out[r.layer] = skip
        return out

    @staticmethod
    def _receptive_field(
        graph: PLGraph, reqs: list[Requirement], info: dict, gran: str, shape: torch.Size
    ) -> torch.Tensor:
        """Flat indices of the input elements the non-lazy requirement units depend on."""
        x = torch.ones(shape, dtype=torch.float32, requires_grad=True)
        strict = [r for r in reqs if not r.lazy]
        total = torch.zeros((), dtype=torch.float32)
        if strict:
            vals = graph.magnitude_forward(x, max(graph.layer_node[r.layer] for r in strict))
            for r in strict:
                li = info[r.layer]
                h = vals[graph.layer_node[r.layer]].reshape(1, *li.shape)
                total = total + unit_values(h, li, gran)[0, torch.as_tensor(r.units, dtype=torch.long)].sum()
        if not total.requires_grad:
            return torch.zeros(0, dtype=torch.long)
        (g,) = torch.autograd.grad(total, x)
        return torch.nonzero(g.reshape(-1) > 0).reshape(-1)

    def _add_violated(
        self,
        graph: PLGraph,
        pat: _Pattern,
        x_new: torch.Tensor,
        upto: int,
        reqs: list[Requirement],
        overridden: dict[str, torch.Tensor],
        info: dict,
        gran: str,
        add,
        add_bounds,
        *,
        pattern: bool,
    ) -> bool:
        """Add the rows of the pattern constraints and lazy bounds that x_new violates; True if any."""
        vals, _ = _forward(graph, x_new, pat, upto)
        added = False
        tol = 1e-6
        for layer, mask in pat.masks.items():
            node = graph.layer_node[layer]
            if not pattern or node >= upto:
                continue
            u = vals[node][0].reshape(mask.shape)
            bad = ((mask > 0) & (u < -tol)) | ((mask == 0) & (u > tol))
            if layer in overridden:
                bad &= ~overridden[layer]
            idx = torch.nonzero(bad.reshape(-1)).reshape(-1)
            if idx.numel():
                worst = torch.argsort(-u.reshape(-1)[idx].abs())[: self.max_rows]
                idx = idx[worst]
                g = torch.zeros((idx.numel(), *info[layer].shape), dtype=torch.float32)
                g.reshape(idx.numel(), -1)[torch.arange(idx.numel()), idx] = 1.0
                sense = np.where(mask.reshape(-1)[idx].numpy() > 0, -1.0, 1.0)
                add(node, g, sense, np.zeros(idx.numel()))
                added = True
        for i, op in enumerate(graph.ops[: upto + 1]):
            if not pattern or not isinstance(op, MaxPoolOp):
                continue
            src = graph.inputs[i][0]
            h = vals[src].reshape(1, *op.in_shape)
            best, arg = F.max_pool2d(h, op.kernel, op.stride, op.padding, return_indices=True)
            c = h.shape[1]
            sel = pat.pool_idx[i]
            flat = h.reshape(1, c, -1)
            chosen = flat.gather(2, sel[None])[0]
            gap = best.reshape(c, -1) - chosen
            bad = torch.nonzero(gap > tol)
            if bad.numel():
                bad = bad[torch.argsort(-gap[bad[:, 0], bad[:, 1]])[: self.max_rows]]
                g = torch.zeros((bad.shape[0], c, flat.shape[2]), dtype=torch.float32)
                for r, (ch, w) in enumerate(bad.tolist()):
                    g[r, ch, int(sel[ch, w])] += 1.0
                    g[r, ch, int(arg.reshape(c, -1)[ch, w])] -= 1.0
                add(src, g, np.full(bad.shape[0], -1.0), np.zeros(bad.shape[0]))
                added = True
        for r in reqs:
            if not r.lazy:
                continue
            li = info[r.layer]
            u = vals[graph.layer_node[r.layer]].reshape(1, *li.shape)
            v = unit_values(u, li, gran)[0, torch.as_tensor(r.units, dtype=torch.long)].numpy()
            bad = ~((v > r.low) & (v <= r.high))
            if bad.any():
                sel = np.nonzero(bad)[0][: self.max_rows]
                add_bounds(r, r.units[sel], r.low[sel], r.high[sel], 1e-5)
                added = True
        return added
