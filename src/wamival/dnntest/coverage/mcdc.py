"""The MC/DC family for DNNs (Sun, Huang, Kroening, Sharp, Hill, Ashmore, "Structural test coverage
criteria for deep neural networks", TECS 2019).

Pairs of neuron layers (k, l) where k feeds l (``ModelWrapper.feeds``: on a chain, adjacent layers; in
a residual block, both the block's last convolution and the skip connection's source feed the
addition); the condition feature psi is a group of ``max(1, round(cond_ratio * n_k))`` consecutive
units of layer k (one unit when ``cond_ratio`` is
None), the decision feature d one unit of layer l. A pair (psi, d) is covered by a pair of inputs
(x1, x2) = (reference, test) when, with sc(S) "every unit of S changes sign", nsc(S) "no unit of S
changes sign", vc(d) "d keeps its sign, v1(d) != 0 and |v2(d)| >= sigma |v1(d)| or
|v2(d)| <= |v1(d)| / sigma", and dc(psi) "max over psi of |v2 - v1| <= h":

* sign-sign (``ss``):  sc(psi) and nsc(P_k minus psi) and sc(d);
* distance-sign (``ds``): nsc(P_k) and dc(psi) and sc(d);
* sign-value (``sv``):  sc(psi) and nsc(P_k minus psi) and vc(d);
* distance-value (``dv``): nsc(P_k) and dc(psi) and vc(d).

Only connected pairs are conditions (d reads a unit of psi directly, through non-zero weights on
a path that crosses no other neuron layer, as adjacent layers do in the paper). When there are more
than ``max_pairs`` of them they are sampled with ``seed`` (uniformly among all connected pairs when at
most 8 * max_pairs pairs are possible, else by drawing decision
units uniformly and one connected condition feature each). The default granularity is per feature
map, which keeps N_dr at 11,520 pairs (per neuron it has millions).
"""

from __future__ import annotations

import numpy as np
import torch

from wamival.dnntest.coverage.base import (
    Acts,
    Condition,
    Criterion,
    Requirement,
    n_units,
    to_numpy,
    unit_values,
)
from wamival.dnntest.model import ModelWrapper, PLGraph
from wamival.vocab import MCDC_KINDS

__all__ = ["MCDC", "MCDC_KINDS"]



def _structural_links(
    wrapper: ModelWrapper,
    cond: str,
    dec: str,
    granularity: str,
    decisions: np.ndarray | None = None,
    batch: int = 256,
    graph: PLGraph | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Connected (decision unit of layer ``dec``, unit of layer ``cond``) pairs: the decision reads the
    unit directly, through non-zero weights on a path that crosses no other neuron layer (ReLU, max-pool
    and elementwise operations pass everything structurally; in ``s = conv2(relu(a)) + relu(a)`` unit
    ``a[i]`` is a condition of ``s[i]`` only, its effect through ``conv2`` is conv2's pair). Batched adjoint
    of the absolute-weight graph between the two layers, cut at the other layers."""
    if graph is None:
        graph = wrapper.pl_graph(structural=True, engine="MC/DC")
    dec_info, cond_info = wrapper.layer(dec), wrapper.layer(cond)
    start, stop = graph.layer_node[dec], graph.layer_node[cond]
    cut = frozenset(i for name, i in graph.layer_node.items() if name not in (cond, dec))
    wanted = np.arange(n_units(dec_info, granularity)) if decisions is None else np.asarray(decisions)
    decs, units = [], []
    for s in range(0, wanted.size, batch):
        idx = torch.as_tensor(wanted[s : s + batch], dtype=torch.long)
        r = idx.numel()
        g = torch.zeros((r, *dec_info.shape), dtype=torch.float32)
        if dec_info.kind == "conv" and granularity == "feature":
            g[torch.arange(r), idx] = 1.0
        else:
            g.reshape(r, -1)[torch.arange(r), idx] = 1.0
        g = graph.transpose(start, g, stop=stop, magnitude=True, cut=cut)
        reach = unit_values(g.reshape(r, *cond_info.shape), cond_info, granularity) > 0
        d, u = np.nonzero(reach.numpy())
        decs.append(wanted[s : s + batch][d])
        units.append(u)
    return np.concatenate(decs), np.concatenate(units)


class MCDC(Criterion):
    """The MC/DC family for DNNs (see the module docstring for the definitions)."""

    pairwise = True

    def __init__(
        self,
        wrapper: ModelWrapper,
        kind: str = "ss",
        *,
        granularity: str = "feature",
        cond_ratio: float | None = None,
        value_ratio: float = 2.0,
        distance: float = 0.1,
        max_pairs: int = 20000,
        seed: int = 0,
    ) -> None:
        super().__init__(wrapper, granularity)
        if kind not in MCDC_KINDS:
            raise ValueError(f"MC/DC kind must be one of {MCDC_KINDS}, got {kind!r}")
        if cond_ratio is not None and not 0 < cond_ratio <= 1:
            raise ValueError(f"cond_ratio must be in (0, 1], got {cond_ratio}")
        if value_ratio <= 1:
            raise ValueError(f"value_ratio (sigma) must be > 1, got {value_ratio}")
        if distance <= 0:
            raise ValueError(f"distance (h) must be > 0, got {distance}")
        if not wrapper.feeds:
            raise ValueError("MC/DC needs a neuron layer that feeds another (at least two neuron layers)")
        self.name = kind
        self.kind = kind
        self.value_ratio = float(value_ratio)
        self.distance = float(distance)
        rng = np.random.default_rng(seed)
        self.groups: dict[str, list[np.ndarray]] = {}
        group_of: dict[str, np.ndarray] = {}
        for lk, _ in wrapper.feeds:
            if lk in self.groups:
                continue
            nk = n_units(wrapper.layer(lk), granularity)
            size = 1 if cond_ratio is None else max(1, round(cond_ratio * nk))
            groups = [np.arange(s, min(s + size, nk)) for s in range(0, nk, size)]
            self.groups[lk] = groups
            group_of[lk] = np.repeat(np.arange(len(groups)), [g.size for g in groups])
        bound = [len(self.groups[lk]) * n_units(wrapper.layer(lk1), granularity) for lk, lk1 in wrapper.feeds]
        graph = wrapper.pl_graph(structural=True, engine="MC/DC")
        # Enumerate every connected pair when that is cheap; otherwise draw decision units uniformly and
        # one connected condition feature for each (close to uniform over the connected pairs).
        enumerate_all = sum(bound) <= 8 * max_pairs
        blocks = []
        for k, (lk, lk1) in enumerate(wrapper.feeds):
            n_dec = n_units(wrapper.layer(lk1), granularity)
            if enumerate_all:
                dec, unit = _structural_links(wrapper, lk, lk1, granularity, graph=graph)
                pairs = np.unique(group_of[lk][unit].astype(np.int64) * n_dec + dec)
            else:
                quota = max(1, round(max_pairs * bound[k] / sum(bound)))
                drawn = np.unique(rng.integers(0, n_dec, size=quota))
                dec, unit = _structural_links(wrapper, lk, lk1, granularity, drawn, graph=graph)
                starts = np.searchsorted(dec, drawn)
                ends = np.searchsorted(dec, drawn, side="right")
                pick = starts + (rng.random(drawn.size) * (ends - starts)).astype(np.int64)
                pairs = np.unique(group_of[lk][unit[pick]].astype(np.int64) * n_dec + dec[pick])
            blocks.append(((lk, lk1), pairs, n_dec))
        total = sum(p.size for _, p, _ in blocks)
        chosen = np.sort(rng.choice(total, size=max_pairs, replace=False)) if total > max_pairs else None
        self.sampled = chosen is not None or not enumerate_all
        #: per (condition layer, decision layer): the condition groups and decision units of each pair
        self.pairs: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
        conds: list[Condition] = []
        start = 0
        for (lk, lk1), pairs, n in blocks:
            sel = (
                pairs
                if chosen is None
                else pairs[chosen[(chosen >= start) & (chosen < start + pairs.size)] - start]
            )
            gi, dj = sel // n, sel % n
            self.pairs[(lk, lk1)] = (gi, dj)
            for a, b in zip(gi.tolist(), dj.tolist(), strict=True):
                units = tuple(int(u) for u in self.groups[lk][a])
                conds.append(Condition(f"{kind}:{lk}[{a}]->{lk1}[{b}]", kind, lk1, b, lk, units, a))
            start += pairs.size
        self._set_conditions(conds)

    def _layer_tests(self, lk: str, lk1: str, acts: Acts, reference: Acts) -> tuple[np.ndarray, np.ndarray]:
        """(B, groups) condition-side truth on layer lk and (B, n units) decision-side truth on lk1."""
        v1, v2 = to_numpy(self.values(reference, lk)), to_numpy(self.values(acts, lk))
        flip = (v1 > 0) != (v2 > 0)
        n_flip = flip.sum(axis=1, keepdims=True)
        groups = self.groups[lk]
        starts = np.array([g[0] for g in groups])
        sizes = np.array([g.size for g in groups])
        if self.kind in ("ss", "sv"):
            in_group = np.add.reduceat(flip.astype(np.int64), starts, axis=1)
            cond = (in_group == sizes) & (n_flip - in_group == 0)
        else:
            change = np.maximum.reduceat(np.abs(v2 - v1), starts, axis=1)
            cond = (n_flip == 0) & (change <= self.distance)
        d1, d2 = to_numpy(self.values(reference, lk1)), to_numpy(self.values(acts, lk1))
        return cond, self._decision(d1, d2)

    def _decision(self, d1: np.ndarray, d2: np.ndarray) -> np.ndarray:
        if self.kind in ("ss", "ds"):
            return (d1 > 0) != (d2 > 0)
        r, a1 = np.abs(d2), np.abs(d1)
        return (
            ((d1 > 0) == (d2 > 0)) & (d1 != 0) & ((r >= self.value_ratio * a1) | (r * self.value_ratio <= a1))
        )

    def covered_by(self, acts: Acts, reference: Acts | None = None) -> set[str]:
        if reference is None:
            raise ValueError("MC/DC conditions are met by pairs of inputs: pass the reference activations")
        out: set[str] = set()
        for (lk, lk1), (gi, dj) in self.pairs.items():
            if gi.size == 0:
                continue
            cond, dec = self._layer_tests(lk, lk1, acts, reference)
            hit = (cond[:, gi] & dec[:, dj]).any(axis=0)
            out.update(
                f"{self.kind}:{lk}[{a}]->{lk1}[{b}]"
                for a, b in zip(gi[hit].tolist(), dj[hit].tolist(), strict=False)
            )
        return out

    def satisfied(self, cond: Condition, acts: Acts, reference: Acts | None = None) -> np.ndarray:
        if reference is None:
            raise ValueError("MC/DC conditions are met by pairs of inputs: pass the reference activations")
        lk = cond.cond_layer or ""
        v1, v2 = to_numpy(self.values(reference, lk)), to_numpy(self.values(acts, lk))
        flip = (v1 > 0) != (v2 > 0)
        psi = np.array(cond.cond_units)
        if self.kind in ("ss", "sv"):
            ok = flip[:, psi].all(axis=1) & (flip.sum(axis=1) == psi.size)
        else:
            ok = ~flip.any(axis=1) & (np.abs(v2[:, psi] - v1[:, psi]).max(axis=1) <= self.distance)
        d1 = to_numpy(self.values(reference, cond.layer))[:, cond.unit]
        d2 = to_numpy(self.values(acts, cond.layer))[:, cond.unit]
        return ok & self._decision(d1, d2)

    def requirements(
        self, cond: Condition, reference: Acts | None = None, *, shrink: bool = False
    ) -> list[Requirement] | str:
        """Sign-value / distance-value target the growing branch unless ``shrink``."""
        if reference is None:
            raise ValueError("MC/DC requirements need the reference activations")
        lk = cond.cond_layer or ""
        v = to_numpy(self.values(reference, lk))[0]
        pos = v > 0
        inf = np.full(v.shape, np.inf)
        keep_low, keep_high = np.where(pos, 0.0, -inf), np.where(pos, inf, 0.0)
        psi = np.array(cond.cond_units)
        reqs: list[Requirement] = []
        if self.kind in ("ss", "sv"):
            reqs.append(
                Requirement(lk, psi, np.where(pos[psi], -np.inf, 0.0), np.where(pos[psi], 0.0, np.inf))
            )
            others = np.setdiff1d(np.arange(v.size), psi)
            reqs.append(Requirement(lk, others, keep_low[others], keep_high[others], lazy=True))
        else:
            low = np.maximum(keep_low[psi], v[psi] - self.distance)
            high = np.minimum(keep_high[psi], v[psi] + self.distance)
            reqs.append(Requirement(lk, psi, low, high))
            others = np.setdiff1d(np.arange(v.size), psi)
            reqs.append(Requirement(lk, others, keep_low[others], keep_high[others], lazy=True))
        d = float(to_numpy(self.values(reference, cond.layer))[0, cond.unit])
        if self.kind in ("ss", "ds"):
            lo, hi = (-np.inf, 0.0) if d > 0 else (0.0, np.inf)
        elif d == 0:
            return "value change undefined: the decision unit is exactly 0 at the reference"
        elif shrink:
            lo, hi = (0.0, d / self.value_ratio) if d > 0 else (d / self.value_ratio, 0.0)
        else:
            lo, hi = (self.value_ratio * d, np.inf) if d > 0 else (-np.inf, self.value_ratio * d)
        reqs.append(Requirement(cond.layer, np.array([cond.unit]), np.array([lo]), np.array([hi])))
        return reqs

    def alternatives(self, cond: Condition, reference: Acts | None = None) -> list[list[Requirement]] | str:
        """Value change is |v2| >= sigma |v1| or |v2| <= |v1| / sigma: one requirement set each."""
        grow = self.requirements(cond, reference)
        if isinstance(grow, str) or self.kind in ("ss", "ds"):
            return grow if isinstance(grow, str) else [grow]
        shrink = self.requirements(cond, reference, shrink=True)
        return [grow] if isinstance(shrink, str) else [grow, shrink]
