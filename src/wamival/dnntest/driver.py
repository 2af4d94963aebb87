"""The test-generation loop and its result files: :func:`generate_tests` picks an uncovered condition,
picks a seed, runs the engine, verifies and judges, and returns a :class:`TestSuite` (it writes nothing);
:func:`write_results` writes one to a directory; :func:`run_dnntest` does both."""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from wamival.dnntest.coverage import Acts, Condition, Criterion
from wamival.dnntest.engines.base import Engine, surrogate_loss, torch_threads
from wamival.dnntest.model import ModelWrapper
from wamival.dnntest.oracle import Oracle
from wamival.io import atomic_directory, write_json_atomic, write_text_atomic
from wamival.progress import progress_bar

__all__ = ["GeneratedTest", "TestSuite", "generate_tests", "run_dnntest", "write_results"]


@dataclass
class TestSuite:
    """What a run produced. ``inputs`` (T, *input_shape) float32; ``seed_index``, ``distance``,
    ``condition`` (ids), ``adversarial`` have length T. ``history``: coverage after each iteration;
    ``not_covered``: condition id -> reason for the conditions the engine tried and failed on;
    ``settings``: criterion, engine, norm, epsilon, budget, seed and input range of the run."""

    inputs: np.ndarray
    seed_index: np.ndarray
    distance: np.ndarray
    condition: np.ndarray
    adversarial: np.ndarray
    coverage: dict[str, object]
    history: list[dict[str, float]]
    not_covered: dict[str, str]
    seconds: float
    iterations: int
    engine_seconds: list[float] = field(default_factory=list)
    settings: dict[str, object] = field(default_factory=dict)


def _acts_rows(acts: Acts, idx: np.ndarray | list[int]) -> Acts:
    return {k: v[idx] for k, v in acts.items()}


def _choose_seed(
    criterion: Criterion, cond: Condition, acts: Acts, rng: np.random.Generator, candidates: int = 16
) -> int:
    """The input closest to meeting the condition by the surrogate loss (pairwise criteria: the best of
    ``candidates`` random inputs, each its own reference)."""
    n = next(iter(acts.values())).shape[0]
    if criterion.pairwise:
        pool = rng.choice(n, size=min(n, candidates), replace=False)
        losses = []
        for i in pool:
            row = _acts_rows(acts, [int(i)])
            loss = surrogate_loss(criterion, cond, row, row)
            losses.append(np.inf if isinstance(loss, str) else float(loss[0]))
        return int(pool[int(np.argmin(losses))])
    loss = surrogate_loss(criterion, cond, acts, _acts_rows(acts, [0]))
    if isinstance(loss, str):
        return int(rng.integers(n))
    v = loss.detach().numpy()
    best = np.nonzero(v <= v.min() + 1e-12)[0]
    return int(rng.choice(best))


@dataclass(frozen=True)
class GeneratedTest:
    """One kept test: ``input`` (*input_shape) float32, the index of the seed input it came from, its
    distance to that seed, the id of the condition it was generated for, and the oracle's verdict."""

    input: np.ndarray
    seed_index: int
    distance: float
    condition: str
    adversarial: bool


class KeptTests:
    """The tests a run keeps. In memory by default; with ``spool`` (a file path) each test's input is
    appended to that file as it is kept (raw float32) and only its small record stays in memory, so a
    long run's memory does not grow with its tests, and :meth:`arrays` maps the file back."""

    def __init__(self, input_shape: tuple[int, ...], spool: Path | None = None) -> None:
        self.input_shape = tuple(input_shape)
        self.spool = spool
        self._inputs: list[np.ndarray] = []
        self._records: list[tuple[int, float, str, bool]] = []
        self._file = spool.open("wb") if spool is not None else None

    def append(self, test: GeneratedTest) -> None:
        if self._file is not None:
            self._file.write(np.ascontiguousarray(test.input, np.float32).tobytes())
            self._file.flush()
        else:
            self._inputs.append(test.input)
        self._records.append((test.seed_index, test.distance, test.condition, test.adversarial))

    def __len__(self) -> int:
        return len(self._records)

    @property
    def n_adversarial(self) -> int:
        return sum(r[3] for r in self._records)

    def arrays(self) -> dict[str, np.ndarray]:
        """The suite's arrays; ``inputs`` maps the spool file when there is one."""
        n = len(self._records)
        if self._file is not None:
            self._file.close()
            # copy-on-write: callers may modify (or hand to torch) the array without touching the file
            inputs = (np.memmap(self.spool, np.float32, mode="c", shape=(n, *self.input_shape)) if n
                      else np.zeros((0, *self.input_shape), np.float32))
        else:
            inputs = np.stack(self._inputs) if n else np.zeros((0, *self.input_shape), np.float32)
        return {
            "inputs": inputs,
            "seed_index": np.array([r[0] for r in self._records], dtype=np.int64),
            "distance": np.array([r[1] for r in self._records], dtype=np.float64),
            "condition": np.array([r[2] for r in self._records], dtype=str),
            "adversarial": np.array([r[3] for r in self._records], dtype=bool),
        }


def generate_tests(
    wrapper: ModelWrapper,
    inputs: np.ndarray,
    *,
    criterion: Criterion,
    engine: Engine,
    norm: str,
    epsilon: float,
    budget: int,
    seed: int = 0,
    oracle: Oracle | None = None,
    progress: bool | None = None,
    spool: Path | None = None,
) -> TestSuite:
    """Generate tests for ``criterion`` with ``engine`` from ``inputs`` (N, *input_shape), in range;
    writes nothing but ``spool``, the file the kept inputs stream to when it is given (see
    :class:`KeptTests`; :func:`run_dnntest` also writes the result files).

    An interrupt (``KeyboardInterrupt``: Ctrl-C, or SIGTERM as the command turns it) ends the loop
    after the tests kept so far; the suite is returned with ``settings["interrupted"]`` true.

    Each of ``budget`` iterations picks an uncovered condition not tried yet (uniformly, seeded), the
    input closest to meeting it, and asks the engine for a test within ``epsilon``; a candidate is kept
    only if a concrete forward pass confirms the condition and the distance bound; the oracle marks it
    adversarial or not; coverage is updated with everything the kept test covers. Single-input criteria
    start from the coverage of ``inputs``; pairwise ones (MC/DC) from nothing.
    """
    if not epsilon > 0:
        raise ValueError(f"epsilon must be > 0, got {epsilon}")
    if budget < 1:
        raise ValueError(f"budget must be >= 1, got {budget}")
    if norm not in engine.norms:
        raise ValueError(f"engine {engine.name} supports norms {engine.norms}, got {norm!r}")
    x = wrapper.check_inputs(inputs)
    if x.shape[0] == 0:
        raise ValueError("inputs must hold at least one input")
    rng = np.random.default_rng(seed)
    start = time.perf_counter()
    acts = {}
    # one thread for the seeds' batches too: on a shared machine a second thread made a batch of 20
    # residual-CNN windows 20x slower (BENCHMARKS.md, "DNN test generation on general graphs")
    with torch_threads(1):
        for s in range(0, x.shape[0], 256):
            part = wrapper.activations(x[s : s + 256])
            acts = part if not acts else {k: torch.cat([acts[k], part[k]]) for k in acts}
    covered: set[str] = set() if criterion.pairwise else criterion.covered_by(acts)
    kept = KeptTests(wrapper.input_shape, spool)
    interrupted = False
    history: list[dict[str, float]] = []
    not_covered: dict[str, str] = {}
    engine_seconds: list[float] = []
    all_ids = [c.id for c in criterion.conditions()]
    total = len(all_ids)
    # open conditions (neither covered nor tried) as a mask in the conditions' order: filtering the id
    # list per iteration cost 7 ms an iteration on N_dr's 34,752 nc conditions, more on larger nets
    position = {cid: i for i, cid in enumerate(all_ids)}
    is_open = np.ones(total, dtype=bool)

    def close(ids: set[str]) -> None:
        is_open[[position[c] for c in ids if c in position]] = False

    close(covered)
    it = 0
    # one thread for the loop: its forward passes are of single inputs (see torch_threads)
    with (
        torch_threads(1),
        progress_bar(
            total=budget, desc=f"dnntest {criterion.name}/{engine.name}", unit="it", enabled=progress
        ) as bar,
        _interruptible() as stop,
    ):
        for it in range(1, budget + 1):
            if stop.requested:
                interrupted, it = True, it - 1
                break
            open_idx = np.flatnonzero(is_open)
            if not open_idx.size:
                it -= 1
                break
            cond = criterion.condition(all_ids[int(open_idx[int(rng.integers(open_idx.size))])])
            close({cond.id})
            idx = _choose_seed(criterion, cond, acts, rng)
            seed_x = x[idx].numpy()
            t0 = time.perf_counter()
            result = engine.search(wrapper, criterion, cond, seed_x, norm=norm, epsilon=epsilon)
            engine_seconds.append(time.perf_counter() - t0)
            if result.candidate is None:
                not_covered[cond.id] = result.reason
            else:
                cand = result.candidate.astype(np.float32)
                cacts = wrapper.activations(torch.from_numpy(cand)[None])
                ref = _acts_rows(acts, [idx])
                ok = bool(criterion.satisfied(cond, cacts, ref)[0])
                within = result.distance <= epsilon * (1 + 1e-5) + 1e-6
                lo, hi = wrapper.input_range
                if not ok or not within or cand.min() < lo - 1e-6 or cand.max() > hi + 1e-6:
                    not_covered[cond.id] = "not covered (candidate failed the concrete check)"
                else:
                    adv = bool(oracle.is_adversarial(wrapper, seed_x, cand)) if oracle is not None else False
                    kept.append(GeneratedTest(cand, idx, result.distance, cond.id, adv))
                    new = (
                        criterion.covered_by(cacts, ref)
                        if criterion.pairwise
                        else criterion.covered_by(cacts)
                    )
                    covered |= new
                    close(new)
                    not_covered.pop(cond.id, None)
            n_adv = kept.n_adversarial
            history.append(
                {
                    "iteration": it,
                    "covered": len(covered),
                    "ratio": len(covered) / total if total else 0.0,
                    "tests": len(kept),
                    "adversarial": n_adv,
                    "seconds": time.perf_counter() - start,
                }
            )
            bar.update(1)
            bar.set_postfix(coverage=f"{100 * len(covered) / max(total, 1):.2f}%", adversarial=n_adv)
    return TestSuite(
        **kept.arrays(),
        coverage=criterion.coverage(covered).to_dict(),
        history=history,
        not_covered=not_covered,
        seconds=time.perf_counter() - start,
        iterations=it,
        engine_seconds=engine_seconds,
        settings={
            "criterion": criterion.name,
            "engine": engine.name,
            "norm": norm,
            "epsilon": epsilon,
            "budget": budget,
            "seed": seed,
            "input_range": list(wrapper.input_range),
            "interrupted": interrupted,
        },
    )


class _StopFlag:
    requested = False


@contextlib.contextmanager
def _interruptible() -> Iterator[_StopFlag]:
    """Turn Ctrl-C (SIGINT) and SIGTERM into a request to stop after the current iteration, so the tests
    kept so far are written (in the main thread; elsewhere the signals are left alone)."""
    flag = _StopFlag()
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def request(signum: int, frame: object) -> None:
        if flag.requested:  # a second signal: stop at once
            raise KeyboardInterrupt
        flag.requested = True

    previous = {sig: signal.signal(sig, request) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield flag
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def run_dnntest(
    wrapper: ModelWrapper,
    inputs: np.ndarray,
    *,
    criterion: Criterion,
    engine: Engine,
    norm: str,
    epsilon: float,
    budget: int,
    seed: int = 0,
    oracle: Oracle | None = None,
    out_dir: str | Path | None = None,
    overwrite: bool = False,
    progress: bool | None = None,
) -> TestSuite:
    """:func:`generate_tests`, then, with ``out_dir``, :func:`write_results` there.

    With ``out_dir`` the kept tests stream to a hidden ``.<out_dir name>.tests.part`` file beside it as
    they are found (removed once the results are written), and an interrupted run still writes its
    partial result (``summary.json`` says ``"interrupted": true``).
    """
    spool = None
    if out_dir is not None:
        out = Path(out_dir)
        out.parent.mkdir(parents=True, exist_ok=True)
        spool = out.with_name(f".{out.name}.tests.part")
    try:
        suite = generate_tests(
            wrapper,
            inputs,
            criterion=criterion,
            engine=engine,
            norm=norm,
            epsilon=epsilon,
            budget=budget,
            seed=seed,
            oracle=oracle,
            progress=progress,
            spool=spool,
        )
        if out_dir is not None:
            write_results(suite, wrapper.check_inputs(inputs).numpy(), out_dir, overwrite=overwrite)
    finally:
        if spool is not None:
            spool.unlink(missing_ok=True)  # a mapped suite.inputs stays readable: the inode lives on
    return suite


def _png(img: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(C, H, W) -> uint8 image: 3 channels as colour, otherwise channel 0 (grey)."""
    a = img if img.shape[0] == 3 else img[:1]
    a = np.clip((a - lo) / (hi - lo), 0, 1)
    a = (np.transpose(a, (1, 2, 0))[..., ::-1] * 255).round().astype(np.uint8)
    return np.ascontiguousarray(a)


def write_results(
    suite: TestSuite,
    inputs: np.ndarray,
    out_dir: str | Path,
    *,
    overwrite: bool = False,
    meta: dict[str, object] | None = None,
) -> None:
    """Write DIR/coverage.json, DIR/tests.npz, DIR/adversarial/NNNN_{original,new,difference}.png and
    DIR/summary.json + DIR/summary.txt; the directory appears only when complete. ``inputs``: the
    seed inputs the suite's ``seed_index`` refers to; ``meta``: the run's settings for the summary
    (default: ``suite.settings``)."""
    import cv2

    meta = suite.settings if meta is None else meta
    with atomic_directory(out_dir, overwrite=overwrite) as tmp:
        write_json_atomic(
            tmp / "coverage.json",
            {**suite.coverage, "iterations": suite.history, "not_covered": suite.not_covered},
        )
        np.savez(
            tmp / "tests.npz",
            inputs=suite.inputs,
            seed_index=suite.seed_index,
            distance=suite.distance,
            condition=suite.condition,
            adversarial=suite.adversarial,
        )
        lo, hi = meta.get("input_range", [0.0, 1.0])
        if suite.inputs.ndim == 4:
            adv_dir = tmp / "adversarial"
            adv_dir.mkdir()
            for n, i in enumerate(np.nonzero(suite.adversarial)[0]):
                orig = inputs[suite.seed_index[i]]
                new = suite.inputs[i]
                diff = new - orig
                span = max(float(np.abs(diff).max()), 1e-12)
                cv2.imwrite(str(adv_dir / f"{n:04d}_original.png"), _png(orig, lo, hi))
                cv2.imwrite(str(adv_dir / f"{n:04d}_new.png"), _png(new, lo, hi))
                cv2.imwrite(str(adv_dir / f"{n:04d}_difference.png"), _png(diff, -span, span))
        overall = suite.coverage["overall"]
        summary = {
            **meta,
            "iterations": suite.iterations,
            "tests": int(len(suite.inputs)),
            "adversarial": int(suite.adversarial.sum()),
            "coverage": overall,
            "seconds": suite.seconds,
            "tests_per_second": len(suite.inputs) / suite.seconds if suite.seconds > 0 else 0.0,
        }
        write_json_atomic(tmp / "summary.json", summary)
        write_text_atomic(
            tmp / "summary.txt",
            f"criterion {meta.get('criterion')} engine {meta.get('engine')} norm {meta.get('norm')} "
            f"epsilon {meta.get('epsilon')}\n"
            f"{suite.iterations} iterations, {len(suite.inputs)} tests, "
            f"{int(suite.adversarial.sum())} adversarial, coverage {overall['covered']}/"
            f"{overall['total']} ({100 * overall['ratio']:.2f} %), {suite.seconds:.1f} s\n",
        )
