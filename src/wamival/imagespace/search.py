"""``wamival search --threat image``: attack schedules whose frames are written as pixels.

:class:`ImageScheduleEvaluator` is a :class:`wamival.search.schedule.ScheduleEvaluator` (``root``,
``extend``, ``evaluate``, ``consecutive``), so every search method of
:mod:`wamival.search.methods` (greedy, beam, exhaustive) runs over it unchanged. What differs is the
value of a schedule: its frames are attacked *together* in image space
(:func:`wamival.imagespace.attack.image_attack`, each frame with its action's strategy), since a pixel
of one attacked frame reaches the windows and the background of the frames after it; the schedule's
track is the plain detector's and tracker's on the written frames. An action whose frame the kept
attack left unchanged is no attack and is dropped, as the window model drops an action that perturbs
nothing.

In ``search.json`` (:func:`wamival.search.target.result_document`) a schedule lists one entry per
attacked frame: ``net`` is ``"image"``, ``window`` -1, ``goal`` the action's strategy, ``linf`` and
``l2`` the frame's change in grey levels divided by 255, ``l0`` the changed fraction of its patch;
``engine`` is ``"image-pgd"``, ``attack_budget`` the budget in grey levels (pixels under L_0),
``perturbation_searches`` the image attacks run, and ``threat``, ``image`` and ``attack_dir`` are added.

Cost: each schedule evaluated is one image attack (seconds to minutes on a 2048x2048 scene), where the
window model's costs a tracker replay; limit the attackable steps (``--first-step``, ``--last-step``),
K and the strategies, and prefer ``--method greedy``. :meth:`ImageScheduleEvaluator.write_attack`
writes the reported schedule as a scene directory that ``wamival detect`` + ``wamival track``
reproduce bit for bit (:mod:`wamival.imagespace.realise`).
"""

from __future__ import annotations

import weakref
from collections import OrderedDict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from wamival.config import Config
from wamival.detect.models import DetectorModels
from wamival.imagespace.threat import ImageThreat, check_image_budget, check_patch_fits
from wamival.search.schedule import Action, Node, ScheduledWindow, ScheduleEvaluator
from wamival.validate.adversary import Strategy
from wamival.validate.replay import ReplayCache

__all__ = [
    "IMAGE_ENGINE",
    "ImageScheduleEvaluator",
    "check_search_patch",
    "image_budget",
    "image_strategies",
    "search_image",
]

#: The patch side of ``wamival search --threat image`` without ``--patch-px``.
DEFAULT_PATCH_PX = ImageThreat().patch_px

#: The name search.json gives the image model's search in its ``engine`` field.
IMAGE_ENGINE = "image-pgd"


def image_strategies(
    names: Sequence[str], neighbour_xy: Mapping[int, np.ndarray] | None = None
) -> dict[str, Strategy | str]:
    """Name -> ``"miss"`` (the image model's own rule) or the window-model strategy (``hijack`` with
    the neighbour's path ``neighbour_xy``) for :class:`ImageScheduleEvaluator`."""
    from wamival.validate.adversary import make_strategy

    return {
        n: n if n == "miss" else make_strategy(n, neighbour_xy=neighbour_xy if n == "hijack" else None)
        for n in names
    }


@dataclass(frozen=True)
class _Budget:
    """What the inherited evaluator and ``search.json`` read of the attacker (the names of the window
    model's :class:`~wamival.validate.adversary.Adversary`)."""

    norm: str
    attack_budget: float
    config: Config
    engine_name: str = IMAGE_ENGINE


@dataclass
class _Attacks:
    """The image attacks run so far (``searches``) and the attacker's budget (``adversary``)."""

    adversary: _Budget
    searches: int = 0


@dataclass(kw_only=True)
class ImageScheduleEvaluator(ScheduleEvaluator):
    """Evaluate schedules of one target in image space (see the module notes); build it with
    :meth:`build`.

    Beyond :class:`~wamival.search.schedule.ScheduleEvaluator`'s (``strategies`` maps a name to
    ``"miss"``, the image model's own rule, or to a window-model strategy carried into image space;
    ``perturbations`` counts the image attacks and holds the budget):

    Parameters
    ----------
    scene : Scene
        The clean frames of the cache's scene.
    models : DetectorModels
    threat : ImageThreat
    """

    scene: Any
    models: DetectorModels
    threat: ImageThreat
    _changes: weakref.WeakKeyDictionary = field(
        default_factory=weakref.WeakKeyDictionary, init=False, repr=False
    )
    _warm: OrderedDict = field(default_factory=OrderedDict, init=False, repr=False)

    @classmethod
    def build(
        cls,
        cache: ReplayCache,
        scene: Any,
        target: int,
        strategies: Mapping[str, Strategy | str],
        *,
        models: DetectorModels,
        config: Config,
        threat: ImageThreat,
        norm: str,
        budget: float,
        distance: str,
        same_location_px: float,
    ) -> ImageScheduleEvaluator:
        """An evaluator of ``target``'s schedules under ``norm`` and ``budget`` (grey levels; pixels
        under L_0, per attacked frame)."""
        check_image_budget(norm, budget, key="--epsilon")
        return cls(
            cache,
            int(target),
            strategies,  # type: ignore[arg-type]
            _Attacks(_Budget(norm, float(budget), config)),  # type: ignore[arg-type]
            distance,
            same_location_px,
            scene=scene,
            models=models,
            threat=threat,
        )

    def _warm_start(self, frame: int):  # -> WarmStart
        from wamival.imagespace.attack import warm_start

        if frame not in self._warm:
            self._warm[frame] = warm_start(
                self.scene, frame, config=self.config, models=self.models, cache=self.cache
            )
            while len(self._warm) > 2:
                self._warm.popitem(last=False)
        return self._warm[frame]

    def _attack(self, actions: tuple[Action, ...]) -> Node:
        from wamival.imagespace.attack import image_attack

        for a in actions:
            if a.strategy not in self.strategies:
                raise ValueError(
                    f"unknown strategy {a.strategy!r} in the schedule; the search has "
                    f"{', '.join(self.strategies)}"
                )
        frames = {self.cache.frame_of_step(a.step): a for a in actions}
        first = min(frames)
        attack = image_attack(
            self.cache,
            self.scene,
            self.target,
            sorted(frames),
            models=self.models,
            config=self.config,
            threat=self.threat,
            norm=self.perturbations.adversary.norm,
            budget=self.perturbations.adversary.attack_budget,
            warm=self._warm_start(first),
            strategy={f: self.strategies[a.strategy] for f, a in frames.items()},
        )
        self.perturbations.searches += 1  # type: ignore[attr-defined]
        self.counters.replays += 1
        kept = tuple(a for f, a in sorted(frames.items()) if f in attack.frames)
        windows = []
        for f, a in sorted(frames.items()):
            if f not in attack.frames:
                continue
            change = attack.changes[f]
            windows.append(
                ScheduledWindow(
                    a.step,
                    f,
                    a.strategy,
                    "image",
                    -1,
                    a.strategy,
                    float(np.abs(change).max()) / 255.0,
                    float(np.linalg.norm(change)) / 255.0,
                    float(np.count_nonzero(change)) / change.size,
                )
            )
        node = self._node(kept, tuple(windows), {}, {}, attack.track)
        self._changes[node] = (
            {f: attack.changes[f] for f in attack.frames},
            {f: attack.boxes[f] for f in attack.frames},
        )
        return node

    def evaluate(self, actions: Iterable[Action]) -> Node:
        """The schedule of ``actions`` (distinct steps), its frames attacked together; actions whose
        frame the attack left unchanged are dropped from the result's ``actions``."""
        todo = tuple(sorted(actions))
        steps = [a.step for a in todo]
        if len(set(steps)) != len(steps):
            raise ValueError(f"a schedule attacks each step at most once, got steps {steps}")
        if not todo:
            return self.root()
        if todo in self._memo:
            self._memo.move_to_end(todo)
        else:
            self._remember(todo, self._attack(todo))
        return self._memo[todo]

    def extend(self, node: Node, action: Action) -> Node | None:
        """``node``'s schedule with ``action`` appended; None when the new frame is left unchanged."""
        if node.actions and action.step <= node.actions[-1].step:
            raise ValueError(
                f"extend: step {action.step} is not after the schedule's last step "
                f"{node.actions[-1].step}; use evaluate() for schedules in any order"
            )
        child = self.evaluate((*node.actions, action))
        return child if action in child.actions else None

    def write_attack(self, directory: str | Path, node: Node) -> Path:
        """Write ``node``'s attacked frames as a scene directory (:func:`~wamival.imagespace.realise.
        write_attack_scene`) whose plain detector and tracker give ``node.track``."""
        import dataclasses

        import torch

        from wamival.imagespace.realise import write_attack_scene

        changes, boxes = self._changes[node]
        frames = {}
        for f, change in changes.items():
            image = self.scene.frame(f).image.copy()
            x0, y0, w, h = boxes[f]
            image[y0 : y0 + h, x0 : x0 + w] = (image[y0 : y0 + h, x0 : x0 + w] + change).astype(np.uint8)
            frames[f] = image
        config = dataclasses.replace(
            self.config, cnn=dataclasses.replace(self.config.cnn, threads=torch.get_num_threads())
        )
        return write_attack_scene(
            self.scene,
            directory,
            frames,
            node.track,
            config=config,
            last_frame=self.cache.last_frame,
            start_frame=self.cache.start_frame,
            target=self.target,
            info={
                "schedule": [{"step": a.step, "strategy": a.strategy} for a in node.actions],
                "norm": self.perturbations.adversary.norm,
                "budget": self.perturbations.adversary.attack_budget,
                "region": self.threat.region,
            },
        )


def image_budget(norm: str, epsilon: float | None, window_budget: float) -> float:
    """The image-space budget of ``wamival search --threat image``: ``--epsilon`` in grey levels (pixels
    under L_0), by default ``255 x`` the window model's ``validate.attack_budget`` (L_inf, L_2: the
    same budget in the frames' units); a one-line ``ValueError`` when out of range."""
    if epsilon is None:
        if norm == "l0":
            raise ValueError(
                "--threat image --norm l0 needs --epsilon: the number of pixels each attacked frame "
                "may change (an integer from 1 to 255)"
            )
        epsilon = 255.0 * window_budget
    check_image_budget(norm, epsilon, key="--epsilon")
    return float(epsilon)


def check_search_patch(patch_px: int | None, shape: tuple[int, int]) -> None:
    """Refuse a ``--patch-px`` larger than the scene's frames (one line, before any work)."""
    threat = ImageThreat(patch_px=DEFAULT_PATCH_PX if patch_px is None else patch_px)
    check_patch_fits(threat, tuple(shape), where="search --threat image", key="--patch-px")


def search_image(
    cache: ReplayCache,
    scene: Any,
    spec: Any,
    *,
    config: Config,
    models: DetectorModels,
    epsilon: float | None,
    patch_px: int | None,
    neighbour_xy: Mapping[int, np.ndarray] | None,
    out: tuple[Path, Path],
) -> tuple[Any, ImageScheduleEvaluator, dict[str, Any]]:
    """``spec``'s search (:class:`wamival.search.target.SearchSpec`) in image space over ``cache``,
    under ``validate.norm`` with the budget of :func:`image_budget` (``epsilon``: ``--epsilon``).

    ``out`` is (the directory being written, the one it becomes): the reported schedule (the fewest
    frames above E, else the farthest) is written to ``out[0]/attack`` (:meth:`ImageScheduleEvaluator.
    write_attack`). Returns the search result, the evaluator and what ``search.json`` adds:
    ``threat``, ``image`` (the attacker's region and search) and ``attack_dir``.
    """
    import dataclasses

    from wamival.search.target import run_spec

    threat = ImageThreat(patch_px=DEFAULT_PATCH_PX if patch_px is None else patch_px)
    v = config.validate
    evaluator = ImageScheduleEvaluator.build(
        cache,
        scene,
        spec.target,
        image_strategies(spec.strategies, neighbour_xy),
        models=models,
        config=config,
        threat=threat,
        norm=v.norm,
        budget=image_budget(v.norm, epsilon, v.attack_budget),
        distance=spec.distance,
        same_location_px=v.same_location_px,
    )
    result = run_spec(evaluator, spec)
    shown = result.best or next(
        (result.best_by_frames[m] for m in range(result.max_frames, 0, -1) if result.best_by_frames.get(m)),
        None,
    )
    attack_dir = None
    if shown is not None:
        evaluator.write_attack(out[0] / "attack", shown)
        attack_dir = str(out[1] / "attack")
    extra = {"threat": "image", "image": dataclasses.asdict(threat), "attack_dir": attack_dir}
    return result, evaluator, extra
