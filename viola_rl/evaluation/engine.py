"""The episode loop of every closed-loop evaluation, and the paper's warm-up.

Protocol (TASKS.md): after each reset, :data:`WARMUP_STEPS` zero-motion steps with the gripper open; then the
policy acts (sampled from its GMM unless ``deterministic``) until success, a simulation failure, the env's own
truncation or ``horizon`` policy steps. An episode's length counts its policy steps only.

:func:`play` steps ``n`` workers in lock step and queries the policy once per step for all of them
(``predict`` is batched over environments and keeps one history per worker). A worker still warming up, or
with no episode left, stays in the batch (its action is discarded), so the batch keeps its size and every
worker keeps its history slot; the first policy step of an episode restarts that worker's history
(``episode_start``). Each worker plays the episodes of its queue; workers given the same list object share it,
each taking the next episode as it becomes free.

Given several batches (``play(policy, [batch_a, batch_b], ...)``, each with its ``n`` workers and the queues of
``queues`` in order), the loop is pipelined: each batch steps in a thread of this process while the policy acts
for the other, so worker processes and the policy overlap instead of waiting for each other. Each batch is
its own lock-step group with its own policy state; the policy is called from this thread only, for the
batches in a fixed order, so a run draws its actions in the same order however long each step takes.

Where the environments live is the business of an :class:`EnvBatch`: TorchRL worker processes for
:func:`viola_rl.evaluation.parallel.evaluate_parallel`, environments of this process for
:func:`viola_rl.evaluation.rollout.evaluate_policy`. The loop, and so the protocol, is the same for both.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

__all__ = ["WARMUP_STEPS", "EnvBatch", "RandomPolicy", "play", "warmup", "warmup_action"]

#: zero-motion steps with the gripper open after every reset (paper protocol).
WARMUP_STEPS = 5


def warmup_action(action_dim: int) -> np.ndarray:
    """The warm-up action: zero motion, gripper open (-1)."""
    action = np.zeros(action_dim, dtype=np.float64)
    action[-1] = -1.0
    return action


def warmup(task: Any, obs: dict, steps: int) -> tuple[dict, bool]:
    """The warm-up of one env outside :func:`play` (e.g. while recording attention): :func:`warmup_action` for
    ``steps`` steps; returns the last obs and whether the task succeeded meanwhile."""
    action = warmup_action(task.action_dim)
    for _ in range(steps):
        obs, _, terminated, _, info = task.step(action)
        if terminated or info.get("success", False):
            return obs, True
    return obs, False


class EnvBatch(Protocol):
    """``n`` environments that :func:`play` steps together."""

    action_dim: int
    n: int

    def reset(self, episodes: Sequence[Any | None]) -> None:
        """Reset worker ``i`` to start ``episodes[i]`` (an item of its queue) where that is not None."""

    def observation(self) -> Any:
        """Every worker's current observation, batched as the policy's ``predict`` reads it."""

    def step(self, action: np.ndarray, active: np.ndarray) -> dict[int, tuple]:
        """Step the workers where ``active`` with their rows of ``action`` (n, action_dim); returns
        ``(success, sim_failure, truncated)`` per stepped worker, optionally followed by the sub-goals its
        episode has reached so far (a list of bools in the task's ``SUBGOALS`` order, or None)."""


class RandomPolicy:
    """Uniform actions in [-1, 1]: the env-only reference for throughput (no inference)."""

    def __init__(self, action_dim: int, seed: int = 0) -> None:
        self.action_dim, self.rng = action_dim, np.random.default_rng(seed)

    def predict(self, observation, state=None, episode_start=None, deterministic=False):  # noqa: ANN001
        n = observation.batch_size[0] if hasattr(observation, "batch_size") else len(episode_start)
        return self.rng.uniform(-1, 1, (n, self.action_dim)).astype(np.float32), state


@dataclass
class _Worker:
    queue: list
    horizon: int
    episode: Any = None
    warm: int = 0
    steps: int = 0
    frames: list[np.ndarray] | None = None


def play(
    policy: Any,
    batch: EnvBatch | Sequence[EnvBatch],
    queues: Sequence[list],
    *,
    horizon: int | Sequence[int],
    on_episode: Callable[[Any, dict], None],
    deterministic: bool = False,
    warmup_steps: int = WARMUP_STEPS,
    video_episodes: Callable[[Any], bool] | None = None,
    on_video: Callable[[Any, list[np.ndarray]], None] | None = None,
    progress: Any = None,
    started: float | None = None,
    on_begin: Callable[[Any], None] | None = None,
) -> dict[str, float]:
    """Play every worker's queue of episodes on ``batch`` with ``policy``.

    ``on_episode(episode, record)`` is called as each episode ends, with ``record`` = ``success``, ``length``
    (policy steps), ``sim_failure`` and, where the batch reports them, ``subgoals`` (list of bools, the
    task's order). ``horizon``: policy steps, one for all workers or one per worker.
    ``video_episodes(episode)`` says which episodes keep the agentview frames the policy saw; they go to
    ``on_video(episode, frames)``. ``progress``: anything with ``update(1)`` (a tqdm bar). ``on_begin(episode)``
    is called as each episode is taken from its queue, before its first step (e.g. to seed its action draws).

    Returns timing: env steps (warm-up included), loop seconds, steps/s, and ``build_s``, the seconds from
    ``started`` (a ``time.perf_counter()`` taken before the batch was built; default: now) to the end of the
    first reset, which the loop seconds leave out."""
    t_build = time.perf_counter() if started is None else started
    groups = list(batch) if isinstance(batch, (list, tuple)) else [batch]
    n = len(queues)
    if len(groups) > 1 and sum(g.n for g in groups) != n:
        raise ValueError(f"the batches hold {[g.n for g in groups]} workers, but {n} queues were given")
    horizons = [int(horizon)] * n if isinstance(horizon, (int, np.integer)) else [int(h) for h in horizon]
    own: dict[int, list] = {}  # one copy per distinct queue, so workers given the same list share its copy
    workers = [_Worker(own.setdefault(id(q), list(q)), h) for q, h in zip(queues, horizons)]
    zero = np.tile(warmup_action(groups[0].action_dim), (n, 1))
    ends = dict(on_episode=on_episode, on_video=on_video, progress=progress, video_episodes=video_episodes,
                on_begin=on_begin, warmup_steps=warmup_steps)  # fmt: skip
    if len(groups) == 1:
        groups[0].reset([_begin(w, video_episodes, on_begin) for w in workers])
        build_s = time.perf_counter() - t_build
        t0 = time.perf_counter()
        total = _lock_step(policy, groups[0], workers, zero, deterministic, ends)
    else:
        bounds = np.cumsum([0, *(g.n for g in groups)]).tolist()
        parts = [workers[a:b] for a, b in zip(bounds, bounds[1:])]
        for g, ws in zip(groups, parts):
            g.reset([_begin(w, video_episodes, on_begin) for w in ws])
        build_s = time.perf_counter() - t_build
        t0 = time.perf_counter()
        total = _pipelined(policy, groups, parts, zero, deterministic, ends)
    seconds = time.perf_counter() - t0
    return {
        "env_steps": total,
        "seconds": seconds,
        "steps_per_s": total / max(seconds, 1e-9),
        "build_s": build_s,
    }


def _lock_step(policy, batch, workers, zero, deterministic, ends) -> int:  # noqa: ANN001
    """Every worker in one batch, the policy and the step taking turns; returns the env steps taken."""
    state, total = None, 0
    while any(w.episode is not None for w in workers):
        active = np.array([w.episode is not None for w in workers])
        action, state = _actions(
            policy, batch.observation(), workers, state, zero, ends["warmup_steps"], deterministic
        )
        outcomes = batch.step(action, active)
        total += int(active.sum())
        starting = _settle(workers, active, outcomes, **ends)
        if any(e is not None for e in starting):
            batch.reset(starting)
    return total


def _pipelined(policy, groups, parts, zero, deterministic, ends) -> int:  # noqa: ANN001
    """Each batch steps in a thread while the policy acts for the next one; returns the env steps taken."""
    from concurrent.futures import ThreadPoolExecutor

    states: list[Any] = [None] * len(groups)
    total = 0

    def launch(k: int):  # noqa: ANN202
        ws = parts[k]
        active = np.array([w.episode is not None for w in ws])
        if not active.any():
            return None
        action, states[k] = _actions(
            policy,
            groups[k].observation(),
            ws,
            states[k],
            zero[: len(ws)],
            ends["warmup_steps"],
            deterministic,
        )
        return pool.submit(groups[k].step, action, active), active

    with ThreadPoolExecutor(max_workers=len(groups), thread_name_prefix="env-batch") as pool:
        pending = [launch(k) for k in range(len(groups))]
        while any(p is not None for p in pending):
            for k, p in enumerate(pending):
                if p is None:
                    continue
                future, active = p
                outcomes = future.result()
                total += int(active.sum())
                starting = _settle(parts[k], active, outcomes, **ends)
                if any(e is not None for e in starting):
                    groups[k].reset(starting)
                pending[k] = launch(k)
    return total


def _settle(  # noqa: ANN201
    workers,
    active,
    outcomes,
    *,
    on_episode,
    on_video,
    progress,
    video_episodes,
    on_begin,
    warmup_steps,  # noqa: ANN001
):
    """Count a step of the ``active`` workers; report the episodes that ended and take each one's next
    episode. Returns the episodes to reset to, per worker (None: no reset)."""
    starting: list[Any] = [None] * len(workers)
    for i in np.flatnonzero(active).tolist():
        w = workers[i]
        record = _advance(w, outcomes[i], warmup_steps)
        if record is None:
            continue
        on_episode(w.episode, record)
        if w.frames and on_video is not None:
            on_video(w.episode, w.frames)
        if progress is not None:
            progress.update(1)
        w.episode = None
        starting[i] = _begin(w, video_episodes, on_begin)
    return starting


def _actions(policy, obs, workers, state, zero, warmup_steps, deterministic):  # noqa: ANN001, ANN202
    """One batched policy call for all workers; warm-up workers get the zero-motion, gripper-open action."""
    acting = np.array([w.episode is not None and w.warm >= warmup_steps for w in workers])
    action = zero.copy()
    if acting.any():
        starts = np.array(
            [w.episode is not None and w.warm == warmup_steps and w.steps == 0 for w in workers]
        )
        act, state = policy.predict(obs, state=state, episode_start=starts, deterministic=deterministic)
        action[acting] = np.asarray(act, dtype=np.float64)[acting]
        if any(w.frames is not None for w in workers) and "agentview_image" in obs.keys():
            images = obs["agentview_image"]
            for i in np.flatnonzero(acting).tolist():
                if workers[i].frames is not None:
                    # copy: a batch overwritten in place every step would leave views of its last frame only
                    workers[i].frames.append(np.asarray(images[i]).copy())
    return action, state


def _begin(
    w: _Worker, video_episodes: Callable[[Any], bool] | None, on_begin: Callable[[Any], None] | None = None
) -> Any:
    """Take the next episode of the worker's queue (None when it is empty)."""
    if not w.queue:
        return None
    w.episode, w.warm, w.steps = w.queue.pop(0), 0, 0
    w.frames = [] if video_episodes is not None and video_episodes(w.episode) else None
    if on_begin is not None:
        on_begin(w.episode)
    return w.episode


def _advance(w: _Worker, outcome: tuple, warmup_steps: int) -> dict | None:
    """Count the step; the episode's record when it ended, else None."""
    success, failure, truncated = outcome[:3]
    if w.warm < warmup_steps:
        w.warm += 1
    else:
        w.steps += 1
    if success or failure or truncated or w.steps >= w.horizon:
        record = {"success": bool(success), "length": w.steps, "sim_failure": bool(failure)}
        if len(outcome) > 3 and outcome[3] is not None:
            record["subgoals"] = [bool(v) for v in outcome[3]]
        return record
    return None
