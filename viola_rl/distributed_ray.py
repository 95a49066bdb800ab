"""Ray as a dispatcher: a pool of actors that re-deals the work of an actor that died.

Ray is an optional extra (``pip install -e ".[distributed]"``). The evaluation
(:func:`viola_rl.evaluation.parallel.evaluate_parallel` with ``ray=``) and the demo collection
(:func:`viola_rl.data.collect.collect_demos` with ``ray=``) deal their units of work (one scene, one attempt)
to an :class:`ActorPool`; the driver alone writes the results, once per unit, as each result comes back.

Why not ``ray.util.ActorPool``: it stops at the first actor that dies (the caller gets ``RayActorError`` and
the call is lost). Nor Ray's own actor restarts (``max_restarts``/``max_task_retries``): they re-run a call on
the restarted actor, but the driver would not know which calls were re-run, and a call whose actor keeps
dying (a bad scene, a full disk) would be retried without end. Here a dead actor is replaced by a new one,
its call goes back to the front of the queue (so it runs next, on any actor), and a call that killed
``max_deaths`` actors is given up with an error naming it.

::

    from viola_rl.distributed_ray import ActorPool, connect
    connect()                                   # or connect("auto"), connect("ray://head:10001")
    pool = ActorPool(lambda: MyActor.options(num_cpus=1).remote(), size=2)
    for key in keys:
        pool.submit(key, "work", key)
    while pool.pending:
        key, result = pool.next_result()
"""

from __future__ import annotations

import argparse
import logging
import time
from collections import deque
from collections.abc import Callable, Hashable
from typing import Any

__all__ = ["INSTALL_HINT", "ActorPool", "add_ray_argument", "check_ray", "connect", "require_ray"]

log = logging.getLogger(__name__)

#: what to run where Ray is missing
INSTALL_HINT = "pip install -e \".[distributed]\" (or pip install 'ray>=2.40,<3')"


def require_ray(what: str = "--ray") -> Any:
    """The ``ray`` module, or a one-line :class:`ModuleNotFoundError` saying how to install it."""
    try:
        import ray
    except ImportError:
        raise ModuleNotFoundError(f"{what} needs Ray, which is not installed: {INSTALL_HINT}") from None
    return ray


def add_ray_argument(parser: argparse.ArgumentParser, help: str) -> None:
    """The commands' ``--ray [ADDRESS]``: absent None, alone True (a local cluster, or ``RAY_ADDRESS``'s),
    else the cluster's address."""
    parser.add_argument("--ray", nargs="?", const=True, default=None, metavar="ADDRESS", help=help)


def check_ray(value: str | bool | None, prog: str) -> None:
    """Exit with one line naming the install command when ``--ray`` was given and Ray is missing (before
    anything slow starts)."""
    if value not in (None, False):
        try:
            require_ray()
        except ModuleNotFoundError as e:
            raise SystemExit(f"{prog}: {e}") from None


def connect(address: str | None = None, *, num_cpus: int | None = None) -> Any:
    """Join the Ray cluster at ``address`` ("auto", "ray://head:10001", "10.0.0.1:6379"), or, without one, the
    cluster ``RAY_ADDRESS`` names or a new local one (``num_cpus``: its size; default all cores). A session
    already started in this process (``ray.init`` by the caller) is used as it is. Returns ``ray``."""
    ray = require_ray()
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True}
        if not address and num_cpus is not None:
            kwargs["num_cpus"] = int(num_cpus)
        ray.init(address=address or None, **kwargs)
    return ray


class ActorPool:
    """``size`` actors made by ``make_actor()``; calls are queued with :meth:`submit` and dealt to free actors,
    results come back with :meth:`next_result` in the order they finish.

    An actor that dies (``RayActorError``: killed, its node lost, out of memory) is replaced and its call
    re-queued first; an exception raised *inside* a call is the caller's and is raised by :meth:`next_result`.
    ``stats``: ``replaced`` actors, ``calls`` finished, ``wait_s`` (driver blocked on results) and
    ``roundtrip_s`` (submit to result, summed over calls)."""

    def __init__(self, make_actor: Callable[[], Any], size: int, *, max_deaths: int = 3) -> None:
        if size < 1:
            raise ValueError(f"an ActorPool needs at least one actor, got size={size}")
        self.ray = require_ray()
        self.make_actor, self.max_deaths = make_actor, int(max_deaths)
        self.idle: list[Any] = [make_actor() for _ in range(size)]
        self.queue: deque[tuple[Hashable, str, tuple]] = deque()
        self.running: dict[Any, tuple[Any, tuple[Hashable, str, tuple], float]] = {}
        self.deaths: dict[Hashable, int] = {}
        self.stats = {"replaced": 0, "calls": 0, "wait_s": 0.0, "roundtrip_s": 0.0}

    @property
    def pending(self) -> int:
        """Calls queued or running."""
        return len(self.queue) + len(self.running)

    @property
    def free(self) -> int:
        """Actors with nothing to do (a call submitted now starts at once)."""
        return max(0, len(self.idle) - len(self.queue))

    def actors(self) -> list[Any]:
        """Every live actor of the pool (idle or busy)."""
        return [*self.idle, *(a for a, _, _ in self.running.values())]

    def submit(self, key: Hashable, method: str, *args: Any) -> None:
        """Queue ``actor.method(*args)``; its result comes back from :meth:`next_result` as ``(key, result)``."""
        self.queue.append((key, method, args))
        self._dispatch()

    def _dispatch(self) -> None:
        while self.idle and self.queue:
            actor, call = self.idle.pop(), self.queue.popleft()
            ref = getattr(actor, call[1]).remote(*call[2])
            self.running[ref] = (actor, call, time.perf_counter())

    def next_result(self) -> tuple[Hashable, Any]:
        """Block until a call finishes; ``(key, result)``. Calls of dead actors are re-dealt meanwhile."""
        ray = self.ray
        while True:
            self._dispatch()
            if not self.running:
                raise RuntimeError("ActorPool.next_result: nothing submitted")
            t0 = time.perf_counter()
            (ref,), _ = ray.wait(list(self.running), num_returns=1)
            self.stats["wait_s"] += time.perf_counter() - t0
            actor, call, started = self.running.pop(ref)
            try:
                result = ray.get(ref)
            except ray.exceptions.RayActorError as e:
                self._replace(actor, call, e)
                continue
            except BaseException:
                self.idle.append(actor)  # the call failed, the actor lives: the caller decides what next
                raise
            self.idle.append(actor)
            self.stats["calls"] += 1
            self.stats["roundtrip_s"] += time.perf_counter() - started
            return call[0], result

    def _replace(self, actor: Any, call: tuple[Hashable, str, tuple], error: Exception) -> None:
        key = call[0]
        self.deaths[key] = self.deaths.get(key, 0) + 1
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        if self.deaths[key] >= self.max_deaths:
            raise RuntimeError(
                f"{key!r}: its actor died {self.deaths[key]} times (last: {first}); given up. Results so far "
                "are kept: re-running resumes"
            ) from error
        log.warning("actor died during %r (%s); a new actor takes the call", key, first)
        try:
            self.ray.kill(actor, no_restart=True)
        except Exception:  # noqa: BLE001  (already gone)
            pass
        self.idle.append(self.make_actor())
        self.queue.appendleft(call)
        self.stats["replaced"] += 1

    def close(self) -> None:
        """Kill every actor (queued calls are dropped)."""
        for actor in self.actors():
            try:
                self.ray.kill(actor, no_restart=True)
            except Exception:  # noqa: BLE001
                pass
        self.idle, self.running, self.queue = [], {}, deque()
