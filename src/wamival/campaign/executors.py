"""Executors: run many independent tasks on local processes or on Ray, streaming each outcome here.

A campaign is many independent runs over one read-only cache. An :class:`Executor` is the role that
runs them, with one verb, :meth:`Executor.map`: call ``fn(task)`` for every task and hand each
:class:`TaskOutcome` to a callback in this process as soon as it completes, so the parent alone writes
the results store. A task that raises does not stop the others: it becomes a failed outcome carrying
the error text. The executors:

- :class:`LocalExecutor`: spawned local processes (``workers`` of them), or this process itself with
  ``workers=1`` (for debugging);
- :class:`RayExecutor`: Ray (the ``ray`` extra), on a running cluster (``address``) or a local instance
  of ``workers`` CPUs started and shut down again.

:func:`make_executor` builds one from the command line's words (``local`` / ``ray``, workers, address);
:func:`run_tasks` composes an executor with a progress bar (runs done, failures, time left) and
returns the outcomes.

Per-worker context
------------------
Tasks that need the same heavy read-only state (models, a cache) can have it built once per worker
instead of once per task: with ``setup=load`` and ``setup_arg=spec``, each worker calls
``context = load(spec)`` once and then ``fn(context, task)`` for every task it is given.

- in this process (``workers=1``): ``load`` is called once here, before the first task;
- local processes: ``load`` is the pool's ``initializer``; the context lives in this module's
  ``_worker_context`` slot, which only that initializer sets and only inside a spawned worker process
  (the parent's stays None), so nothing is shared between unrelated calls of :func:`run_tasks`;
- Ray: one actor per worker (``workers`` actors) builds the context in its constructor and runs the
  tasks it is handed, one at a time.

A context built this way must not change the results: ``fn(context, task)`` has to return what it
would return with a freshly built context (the equality tests compare the executors on that).

Infrastructure failures
-----------------------
A worker process that dies (killed, out of memory) breaks the whole local pool, and a Ray actor can be
lost with its node. Neither says anything about the runs in flight, so they are not failures of those
runs: the tasks without an outcome are run again on a fresh pool (at most :data:`MAX_RESTARTS` times),
and what still has no outcome is handed over as an outcome with ``infrastructure=True``, which the
runner leaves pending (not stored), so ``--resume`` runs it. Worker processes watch their parent and
exit when it dies (``PR_SET_PDEATHSIG`` on Linux, and a thread polling the parent's pid), so a killed
campaign leaves no workers behind.
"""

from __future__ import annotations

import concurrent.futures as cf
import functools
import multiprocessing
import os
import sys
import time
import traceback
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from wamival.progress import progress_bar

__all__ = [
    "EXECUTORS",
    "call_task",
    "Deliver",
    "Executor",
    "LocalExecutor",
    "make_executor",
    "RayExecutor",
    "run_tasks",
    "TaskOutcome",
]

T = TypeVar("T")
R = TypeVar("R")
S = TypeVar("S")

#: The per-worker context of a spawned worker process, set by :func:`_set_worker_context` (the pool's
#: initializer) in that process only; see "Per-worker context" in the module notes.
_worker_context: Any = None

EXECUTORS: tuple[str, ...] = ("local", "ray")


@dataclass(frozen=True)
class TaskOutcome(Generic[T, R]):
    """What became of one task.

    Attributes
    ----------
    task : object
        The task as given.
    value : object or None
        ``fn(task)`` when it returned; None when it raised.
    error : str or None
        ``"ExceptionType: message"`` when the task failed (or its worker died); None on success.
    traceback : str or None
        The formatted traceback of a failure, for logs.
    wall_s : float
        Wall time of the call in seconds (as measured where it ran).
    infrastructure : bool
        The task has no result because its worker died or was lost (not because it raised): it is to
        be run again, never stored as the run's result.
    peak_rss_mb : float or None
        Peak resident memory of the worker process that ran it, in MB (Linux and macOS).
    """

    task: T
    value: R | None
    error: str | None = None
    traceback: str | None = None
    wall_s: float = 0.0
    infrastructure: bool = False
    peak_rss_mb: float | None = None

    @property
    def ok(self) -> bool:
        return self.error is None


#: How many times the tasks left without an outcome by a broken pool or a lost actor are run again.
MAX_RESTARTS = 2


def _peak_rss_mb() -> float | None:
    try:
        import resource
    except ImportError:  # not on a POSIX system
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1 << 20) if sys.platform == "darwin" else peak / 1024  # bytes on macOS, KiB elsewhere


def call_task(fn: Callable[[T], R], task: T) -> TaskOutcome[T, R]:
    """Call ``fn(task)``, turning an exception into a failed outcome (runs inside the worker)."""
    start = time.perf_counter()
    try:
        value = fn(task)
    except Exception as exc:  # a failing run is a result, not a crash of the campaign
        return TaskOutcome(task, None, f"{type(exc).__name__}: {exc}", traceback.format_exc(),
                           time.perf_counter() - start, peak_rss_mb=_peak_rss_mb())
    return TaskOutcome(task, value, None, None, time.perf_counter() - start, peak_rss_mb=_peak_rss_mb())


def die_with_parent() -> None:
    """End this process when its parent dies: ``PR_SET_PDEATHSIG`` where Linux offers it, and a daemon
    thread that polls the parent's pid (which changes when the parent dies) everywhere."""
    import signal
    import threading

    parent = os.getppid()
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):  # no libc to call: the thread below still watches
            pass
    if os.getppid() != parent:  # the parent died before the signal was armed
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="wamival-parent-watch", daemon=True).start()


#: A spawned worker's setup error (the initializer keeps it, so the pool stays usable and every task
#: of that worker fails with it, as documented for ``setup``).
_worker_setup_error: BaseException | None = None


def _init_worker(setup: Callable[[S], Any] | None, setup_arg: S) -> None:
    """Pool initializer: watch the parent, then build this worker process's context once."""
    global _worker_context, _worker_setup_error
    die_with_parent()
    if setup is not None:
        try:
            _worker_context = setup(setup_arg)
        except Exception as exc:  # every task of this worker reports it
            _worker_setup_error = exc


def _call_with_worker_context(fn: Callable[[Any, T], R], task: T) -> TaskOutcome[T, R]:
    """``call_task`` of ``fn(context, task)`` with the context the initializer built in this process."""
    if _worker_setup_error is not None:
        exc = _worker_setup_error
        return TaskOutcome(task, None, f"{type(exc).__name__}: worker setup failed: {exc}")
    return call_task(functools.partial(fn, _worker_context), task)


class _ContextActor:
    """A Ray actor holding one worker's context (built once in its constructor)."""

    def __init__(self, setup: Callable[[S], Any], setup_arg: S) -> None:
        self.context = setup(setup_arg)

    def call(self, fn: Callable[[Any, T], R], task: T) -> TaskOutcome[T, R]:
        return call_task(functools.partial(fn, self.context), task)


Deliver = Callable[[TaskOutcome[T, R]], None]


class Executor(ABC):
    """Runs independent tasks and hands their outcomes over in this process (the one verb: :meth:`map`).

    Attributes
    ----------
    workers : int
        How many tasks run at once (processes, Ray actors or CPUs); 1 runs them one after another.
    """

    name: str = ""
    workers: int = 1

    @abstractmethod
    def map(self, fn: Callable[..., R], tasks: list[T], deliver: Deliver, *,
            setup: Callable[[S], Any] | None = None, setup_arg: S | None = None) -> None:
        """Call ``fn`` on every task; pass each :class:`TaskOutcome` to ``deliver`` as it completes.

        Parameters
        ----------
        fn : callable
            A picklable (module-level) function of one task, ``fn(task)``, or of the worker's context and
            one task, ``fn(context, task)``, when ``setup`` is given. It must not write shared state:
            return a result and let ``deliver`` (in this process) store it.
        tasks : list
            Picklable tasks (not empty).
        deliver : callable
            Called here with each outcome, in completion order. An exception from it stops the run
            (pending tasks are cancelled) and propagates.
        setup : callable, optional
            A picklable (module-level) function building a worker's context from ``setup_arg``, called
            once per worker (see "Per-worker context" in the module notes). An exception from it fails
            every task of that worker (in this process: it propagates).
        setup_arg : object, optional
            Its picklable argument.
        """


def _check_workers(workers: Any) -> int:
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    return workers


class LocalExecutor(Executor):
    """Spawned local processes; with ``workers=1``, this process (one task after another)."""

    name = "local"

    def __init__(self, workers: int = 1) -> None:
        self.workers = _check_workers(workers)

    def map(self, fn: Callable[..., R], tasks: list[T], deliver: Deliver, *,
            setup: Callable[[S], Any] | None = None, setup_arg: S | None = None) -> None:
        if self.workers == 1:
            bound = fn if setup is None else functools.partial(fn, setup(setup_arg))
            for task in tasks:
                deliver(call_task(bound, task))
        else:
            _run_processes(fn, tasks, self.workers, deliver, setup, setup_arg)


class RayExecutor(Executor):
    """Ray remote tasks (one actor per worker with ``setup``), on a cluster or a local instance.

    Parameters
    ----------
    workers : int
        The CPUs of a Ray instance started here, and the number of actors with ``setup``.
    address : str, optional
        Address of a running Ray cluster (``ray.init(address=...)``); without it a local Ray instance
        with ``workers`` CPUs is started and shut down again.
    """

    name = "ray"

    def __init__(self, workers: int = 1, address: str | None = None) -> None:
        self.workers = _check_workers(workers)
        self.address = address

    def map(self, fn: Callable[..., R], tasks: list[T], deliver: Deliver, *,
            setup: Callable[[S], Any] | None = None, setup_arg: S | None = None) -> None:
        _run_ray(fn, tasks, self.workers, self.address, deliver, setup, setup_arg)


def check_ray_address(address: str, timeout_s: float = 5.0) -> None:
    """Refuse, before any work, a Ray cluster address nothing answers at (``ray.init`` would retry for
    minutes): a TCP connection to ``host:port`` (``ray://`` prefix allowed; ``auto`` is not checked)."""
    import socket

    if address == "auto":
        return
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"--ray-address {address!r} must be HOST:PORT (or ray://HOST:PORT, or auto)")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise ValueError(f"--ray-address {address}: nothing answers there ({exc.strerror or exc}); start the "
                         "cluster (ray start --head) or give its address") from None


def make_executor(name: str = "local", *, workers: int = 1, ray_address: str | None = None) -> Executor:
    """The executor named ``local`` or ``ray`` (the command line's ``--executor``)."""
    if name not in EXECUTORS:
        raise ValueError(f"executor must be one of {', '.join(EXECUTORS)}, got {name!r}")
    if ray_address is not None and name != "ray":
        raise ValueError("ray_address is for executor='ray'; add --executor ray or drop the address")
    return RayExecutor(workers, ray_address) if name == "ray" else LocalExecutor(workers)


def run_tasks(
    fn: Callable[..., R],
    tasks: Iterable[T],
    *,
    executor: Executor | None = None,
    setup: Callable[[S], Any] | None = None,
    setup_arg: S | None = None,
    on_result: Callable[[TaskOutcome[T, R]], Any] | None = None,
    desc: str = "runs",
    show_progress: bool | None = None,
) -> list[TaskOutcome[T, R]]:
    """Run ``fn`` over ``tasks`` on ``executor``; hand each outcome to ``on_result`` as it completes.

    Parameters
    ----------
    fn, setup, setup_arg
        As for :meth:`Executor.map`.
    tasks : iterable
        Picklable tasks.
    executor : Executor, optional
        Where the tasks run (default: this process, ``LocalExecutor(1)``).
    on_result : callable, optional
        Called in the parent with each :class:`TaskOutcome`, in completion order. An exception from
        it stops the run (pending tasks are cancelled) and propagates.
    desc : str
        Label of the progress bar.
    show_progress : bool, optional
        Force the progress bar on or off (default: on when stderr is a terminal).

    Returns
    -------
    list of TaskOutcome
        In completion order.
    """
    executor = LocalExecutor(1) if executor is None else executor
    task_list = list(tasks)
    outcomes: list[TaskOutcome[T, R]] = []
    with progress_bar(total=len(task_list), desc=desc, unit="run", enabled=show_progress) as bar:
        failed = 0

        def deliver(outcome: TaskOutcome[T, R]) -> None:
            nonlocal failed
            outcomes.append(outcome)
            if on_result is not None:
                on_result(outcome)
            failed += 0 if outcome.ok else 1
            bar.update(1)
            bar.set_postfix(failed=failed, refresh=False)

        if task_list:
            executor.map(fn, task_list, deliver, setup=setup, setup_arg=setup_arg)
    return outcomes


def _run_processes(fn: Callable[..., R], tasks: list[T], workers: int,
                   deliver: Callable[[TaskOutcome[T, R]], None], setup: Callable[[S], Any] | None,
                   setup_arg: S | None) -> None:
    """Run the tasks on a spawned pool; after a broken pool, run the rest on a fresh one (see the
    module notes on infrastructure failures)."""
    remaining = list(range(len(tasks)))
    reason = ""
    for _ in range(MAX_RESTARTS + 1):
        remaining, reason = _run_pool(fn, tasks, remaining, workers, deliver, setup, setup_arg)
        if not remaining:
            return
    for i in remaining:
        deliver(TaskOutcome(tasks[i], None, f"worker processes died {MAX_RESTARTS + 1} times ({reason}); the "
                            "run is left pending", infrastructure=True))


def _run_pool(fn: Callable[..., R], tasks: list[T], indices: list[int], workers: int,
              deliver: Callable[[TaskOutcome[T, R]], None], setup: Callable[[S], Any] | None,
              setup_arg: S | None) -> tuple[list[int], str]:
    """One pool over ``tasks[indices]``; returns the indices left without an outcome by a broken pool
    (with the reason), or nothing."""
    pool = cf.ProcessPoolExecutor(max_workers=min(workers, len(indices)),
                                  mp_context=multiprocessing.get_context("spawn"),
                                  initializer=_init_worker, initargs=(setup, setup_arg))
    call: Callable[..., TaskOutcome[T, R]] = call_task if setup is None else _call_with_worker_context
    delivered: set[int] = set()
    try:
        futures = {pool.submit(call, fn, tasks[i]): i for i in indices}
        for future in cf.as_completed(futures):
            i = futures[future]
            try:
                outcome = future.result()
            except BrokenProcessPool as exc:  # a worker died: no outcome for this run, nor for the rest
                pool.shutdown(wait=True, cancel_futures=True)
                return [j for j in indices if j not in delivered], f"{type(exc).__name__}: {exc}"
            except Exception as exc:  # the result did not pickle: the run's own failure
                outcome = TaskOutcome(tasks[i], None, f"{type(exc).__name__}: worker failed: {exc}")
            delivered.add(i)
            deliver(outcome)
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    return [], ""


def _ray_lost_errors(ray: Any) -> tuple[type[BaseException], ...]:
    """The Ray exceptions that mean a worker, an actor or a node was lost (not that the task raised)."""
    names = ("RayActorError", "ActorDiedError", "ActorUnavailableError", "WorkerCrashedError",
             "NodeDiedError", "ObjectLostError", "OwnerDiedError", "LocalRayletDiedError")
    return tuple(getattr(ray.exceptions, n) for n in names if hasattr(ray.exceptions, n))


def _run_ray(fn: Callable[..., R], tasks: list[T], workers: int, address: str | None,
             deliver: Callable[[TaskOutcome[T, R]], None], setup: Callable[[S], Any] | None,
             setup_arg: S | None) -> None:
    try:
        import ray
    except ImportError:
        raise ValueError(
            "executor 'ray' needs Ray: pip install 'wamival[ray]' (or use --executor local)"
        ) from None
    started = False
    if not ray.is_initialized():
        try:
            if address is not None:
                ray.init(address=address, log_to_driver=False)
            else:
                # Like spawned processes, the workers of a local instance see the driver's import path.
                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False,
                         runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}})
        except Exception as exc:  # Ray raises ConnectionError, RuntimeError, ... for an absent cluster
            where = f"the Ray cluster at --ray-address {address}" if address else "a local Ray instance"
            raise ValueError(f"cannot start or reach {where} ({type(exc).__name__}: "
                             f"{' '.join(str(exc).split())[:300]}); check the address, or use --executor "
                             "local") from None
        started = True
    lost = _ray_lost_errors(ray)
    attempts = [0] * len(tasks)
    try:
        fn_ref = ray.put(fn)
        actor_class = None if setup is None else ray.remote(num_cpus=1)(_ContextActor)
        remote_call = ray.remote(call_task) if setup is None else None
        queue = list(reversed(range(len(tasks))))
        pending: dict[Any, int] = {}
        actor_of: dict[Any, Any] = {}

        def submit(i: int, actor: Any = None) -> None:
            if actor is None:
                ref = remote_call.remote(fn_ref, tasks[i])
            else:
                ref = actor.call.remote(fn_ref, tasks[i])
                actor_of[ref] = actor
            pending[ref] = i

        if actor_class is None:
            while queue:
                submit(queue.pop())
        else:
            for _ in range(min(workers, len(tasks))):
                submit(queue.pop(), actor_class.remote(setup, setup_arg))
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    i = pending.pop(ref)
                    actor = actor_of.pop(ref, None)
                    outcome: TaskOutcome[T, R] | None
                    actor_lost = False
                    try:
                        outcome = ray.get(ref)
                    except lost as exc:  # the actor or its node is gone: run the task again elsewhere
                        attempts[i] += 1
                        actor_lost = True
                        if attempts[i] <= MAX_RESTARTS:
                            queue.append(i)
                            outcome = None
                        else:
                            outcome = TaskOutcome(tasks[i], None, f"{type(exc).__name__}: Ray lost the "
                                                  f"worker {attempts[i]} times; the run is left pending",
                                                  infrastructure=True)
                    except Exception as exc:  # the task could not be run (e.g. its result did not pickle)
                        outcome = TaskOutcome(tasks[i], None, f"{type(exc).__name__}: worker failed: {exc}")
                    if actor_class is None:
                        while queue:
                            submit(queue.pop())
                    elif queue:  # the actor is free (or replaced, when it was lost): the next task
                        submit(queue.pop(), actor_class.remote(setup, setup_arg) if actor_lost else actor)
                    if outcome is not None:
                        deliver(outcome)
        except BaseException:
            for ref in pending:
                ray.cancel(ref)
            raise
    finally:
        if started:
            ray.shutdown()
