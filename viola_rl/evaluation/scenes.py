"""The stored scenes an evaluation plays, and the envs that play them (one home for the local env workers of
:mod:`viola_rl.evaluation.parallel` and the Ray actors of :mod:`viola_rl.evaluation.ray_eval`)."""

from __future__ import annotations

import functools
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from viola_rl.keys import OBS_KEYS

__all__ = [
    "EpisodeSpec",
    "deal_scenes",
    "scene_seed",
    "stored_scenes",
    "task_horizon",
    "worker_env_fn",
    "worker_proposals",
]


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode to play: stored scene ``(run, episode)`` with its flat state and camera-pose index."""

    run: int
    episode: int
    state: np.ndarray = field(repr=False)
    episode_index: int


def stored_scenes(
    task: str, variant: str, runs: Sequence[int], episodes: int | Sequence[int]
) -> list[EpisodeSpec]:
    """The stored scenes of ``runs``: the first ``episodes`` of each run, or those scene ids."""
    from viola_envs import initial_states

    stored = initial_states.load(task, variant)
    ids = range(episodes) if isinstance(episodes, int) else episodes
    n_stored = stored.states.shape[1]
    bad = [e for e in ids if not 0 <= e < n_stored]
    if bad:
        raise ValueError(f"episodes {bad} out of range: {task}/{variant} stores {n_stored} scenes per run")
    return [
        EpisodeSpec(r, int(e), stored.states[r, e], int(stored.episode_index[r, e]))
        for r in runs
        for e in ids
    ]


def deal_scenes(specs: Sequence[EpisodeSpec], n: int) -> list[list[EpisodeSpec]]:
    """The scenes dealt round-robin to (at most) ``n`` workers, one queue each (no empty queue)."""
    return [list(specs[i::n]) for i in range(min(n, len(specs)))]


def _env_with_proposals(make: Callable, proposal_module: torch.nn.Module, k: int) -> Any:
    """``make()`` with :class:`viola_rl.envs.ProposalTransform` running ``proposal_module`` on every frame."""
    from torchrl.envs import TransformedEnv

    from viola_rl.envs import ProposalTransform

    return TransformedEnv(make(), ProposalTransform(proposal_module, k))


def worker_env_fn(
    task: str,
    variant: str,
    image_size: int,
    horizon: int,
    queue: list[EpisodeSpec] | None,
    proposal_module: torch.nn.Module | None = None,
    num_proposals: int | None = None,
    render_quality: str = "fast",
    **env_kwargs: Any,
) -> Callable:
    """The env factory of the worker that plays ``queue`` (each reset takes its next scene; with ``queue=None``
    each reset must name its scene, ``initial_state`` and ``episode_index``). With
    ``proposal_module`` the worker also proposes the boxes of every frame (so the proposal network runs in the
    env workers, one frame each, instead of in the policy's process). ``env_kwargs`` go to
    :func:`viola_rl.envs.make_env` (e.g. ``fast_controller``); ``subgoals`` is on unless they say otherwise."""
    from viola_envs.initial_states import InitialStates
    from viola_rl.envs import make_env

    scenes = None
    if queue is not None:
        scenes = InitialStates(
            task,
            variant,
            np.stack([s.state for s in queue])[None],
            np.array([[s.episode_index for s in queue]], dtype=np.int64),
            np.zeros((1, len(queue)), dtype=np.int64),
        )
    env_kwargs.setdefault("subgoals", True)  # the episode records say how far each episode got
    make = functools.partial(
        make_env, task, variant, image_size=image_size, proprio_keys=OBS_KEYS[2:], initial_states=scenes,
        horizon=horizon, render_quality=render_quality, **env_kwargs,
    )  # fmt: skip
    if proposal_module is None:
        return make
    if num_proposals is None:
        raise ValueError("worker_env_fn: proposal_module needs num_proposals (K)")
    return functools.partial(_env_with_proposals, make, proposal_module, int(num_proposals))


def worker_proposals(agent: Any) -> tuple[torch.nn.Module, int] | None:
    """(proposal module, K) for the env workers to run, or None when ``agent`` reads no proposals.

    The module is the agent's own (``get_proposal_module()``: the shipped RPN on upsampled frames unless the
    agent was given another), so the boxes are the ones the agent would propose itself."""
    base = getattr(agent, "bc", agent)
    if not getattr(base, "uses_proposals", False) or not hasattr(base, "get_proposal_module"):
        return None
    return base.get_proposal_module(), int(base.policy_config.num_proposals)


def task_horizon(task: str, variant: str) -> int:
    """The evaluation horizon of TASKS.md for ``task`` / ``variant`` (policy steps)."""
    from viola_envs.core import _task_class

    return int(_task_class(task).HORIZONS[variant])


def scene_seed(seed: int, variant: str, run: int, episode: int) -> int:
    """The seed of one scene's action draws: a function of the scene alone, so the scene plays the same
    wherever and whenever it is dealt (one local worker, any Ray actor, a resumed run)."""
    return int(np.random.SeedSequence([int(seed), zlib.crc32(variant.encode()), int(run), int(episode)])
               .generate_state(1)[0])  # fmt: skip


def observation(td: TensorDictBase) -> TensorDictBase:
    """What the policy reads of an env's output: the observation keys (and proposals), copied."""
    return td.select(*OBS_KEYS, "proposals", strict=False).clone()
