"""Closed-loop evaluation in this process, with the paper's protocol.

``evaluate_policy(model, env, n_eval_episodes)`` resets each episode (to the next fixed initial state when
given), then plays the episode loop of :mod:`viola_rl.evaluation.engine` (the one :func:`evaluate_parallel
<viola_rl.evaluation.parallel.evaluate_parallel>` plays in worker processes): 5 zero-motion actions with the
gripper open, then the policy until success (``terminated``) or the horizon (``truncated``). Several
environments (a list) run in lock step and the policy is queried once per step for all of them
(``model.predict`` is batched over environments).

Environments: a :class:`viola_envs.core.TaskEnv` (numpy observations) or a :class:`viola_rl.envs.ViolaEnv`
(TorchRL); for the latter the wrapped ``task_env`` is driven directly, which skips the tensordict
conversions but is otherwise the same environment.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from viola_rl.atomic import atomic_path
from viola_rl.envs import as_initial_states
from viola_rl.evaluation.engine import WARMUP_STEPS, play
from viola_rl.evaluation.results import name_subgoals

__all__ = ["EvalResult", "as_initial_states", "evaluate_policy", "write_video"]

log = logging.getLogger(__name__)


class Policy(Protocol):
    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False
    ) -> tuple[np.ndarray, Any]: ...


@dataclass
class EvalResult:
    """Outcome of :func:`evaluate_policy`."""

    success_rate: float
    successes: list[bool]
    episode_lengths: list[int]
    """Policy steps per episode (the 5 warm-up steps not counted)."""
    initial_state_indices: list[int | None] = field(default_factory=list)
    subgoals: list[dict[str, bool]] = field(default_factory=list)
    """Per episode, {sub-goal: reached} of the task's ``SUBGOALS`` (empty for an env that names none)."""

    @property
    def n_episodes(self) -> int:
        return len(self.successes)

    def to_dict(self) -> dict[str, Any]:
        return {
            "success_rate": self.success_rate,
            "n_episodes": self.n_episodes,
            "successes": [bool(s) for s in self.successes],
            "episode_lengths": [int(n) for n in self.episode_lengths],
            "mean_episode_length": float(np.mean(self.episode_lengths)) if self.episode_lengths else 0.0,
            "initial_state_indices": self.initial_state_indices,
            "subgoals": self.subgoals,
        }


def _task_env(env: Any) -> Any:
    task = getattr(env, "task_env", env)
    for attr in ("reset", "step", "action_dim"):
        if not hasattr(task, attr):
            raise TypeError(
                f"evaluate_policy needs a viola_envs TaskEnv or a viola_rl ViolaEnv; {type(env).__name__} "
                f"has no {attr!r}"
            )
    return task


def _mapper(env: Any) -> Callable[[dict], dict] | None:
    """How a task observation becomes the policy's: a :class:`~viola_rl.envs.ViolaEnv` over a foreign
    robosuite env maps its own keys and sizes (and proposes on its frames) as its TorchRL output does; the
    project's tasks already use the policy's keys (None). A bare foreign task has no mapping: refused."""
    if getattr(env, "obs_keys", None) is not None:
        return env.map_observation
    from viola_envs.foreign import RobosuiteTask

    if isinstance(env, RobosuiteTask):
        raise TypeError(
            f"evaluate_policy got robosuite's {env.task!r} unwrapped, whose observations are not the policy's "
            "inputs; pass viola_rl.envs.make_env_from_args(agent.env_args, obs_keys=agent.obs_keys, "
            "image_size=agent.policy_config.image_size, proposal_module=agent.get_proposal_module(), "
            "proposal_image_size=agent.proposal_image_size), or use `viola-rl eval-env`"
        )
    return None


def _reset(task: Any, episode: int, fixed: tuple[np.ndarray, np.ndarray | None] | None, seed: int | None):
    if fixed is None:
        return task.reset(seed=None if seed is None else seed + episode), None
    states, indices = fixed
    i = episode % len(states)
    kwargs = {} if indices is None else {"episode_index": int(indices[i])}
    if indices is None and getattr(task, "variant", "canonical") == "camera_jitter":
        kwargs["episode_index"] = episode
    return task.reset(initial_state=states[i], **kwargs), i


def _stack(observations: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    keys = set(observations[0])
    for obs in observations[1:]:
        keys &= set(obs)
    return {k: np.stack([np.asarray(o[k]) for o in observations]) for k in sorted(keys)}


class _LocalEnvs:
    """The :class:`~viola_rl.evaluation.engine.EnvBatch` of task envs in this process: worker ``i`` resets to
    the episode it is given (its fixed scene ``episode mod N``, or a random one seeded ``seed + episode``)."""

    def __init__(
        self,
        envs: list[Any],
        fixed: tuple[np.ndarray, np.ndarray | None] | None,
        seed: int | None,
        mappers: Sequence[Callable[[dict], dict] | None] = (),
    ):
        self.envs, self.fixed, self.seed = envs, fixed, seed
        self.n = len(envs)
        self.mappers = list(mappers) or [None] * len(envs)
        self.action_dim = int(envs[0].action_dim)
        self.obs: list[dict | None] = [None] * len(envs)
        self.scene_of: dict[int, int | None] = {}

    def reset(self, episodes: Sequence[int | None]) -> None:
        for i, ep in enumerate(episodes):
            if ep is not None:
                obs, self.scene_of[ep] = _reset(self.envs[i], ep, self.fixed, self.seed)
                self.obs[i] = self._map(i, obs)

    def _map(self, i: int, obs: dict) -> dict:
        return obs if self.mappers[i] is None else self.mappers[i](obs)

    def observation(self) -> dict[str, np.ndarray]:
        # a worker that never started (fewer episodes than envs) repeats another's observation: same batch size
        first = next(o for o in self.obs if o is not None)
        return _stack([first if o is None else o for o in self.obs])

    def step(self, action: np.ndarray, active: np.ndarray) -> dict[int, tuple]:
        out = {}
        for i in np.flatnonzero(active).tolist():
            obs, _, terminated, truncated, info = self.envs[i].step(action[i])
            self.obs[i] = self._map(i, obs)
            success = bool(terminated or info.get("success", False))
            subgoals = info.get("subgoals")  # a TaskEnv's array or a Gymnasium env's {name: reached}
            if isinstance(subgoals, dict):
                subgoals = list(subgoals.values())
            out[i] = (success, bool(info.get("sim_failure", False)), bool(truncated),
                      None if subgoals is None else [bool(v) for v in subgoals])  # fmt: skip
        return out


def evaluate_policy(
    model: Policy,
    env: Any | Sequence[Any],
    n_eval_episodes: int = 10,
    deterministic: bool = False,
    initial_states: Any = None,
    *,
    horizon: int | None = None,
    warmup_steps: int = WARMUP_STEPS,
    seed: int | None = None,
    video_path: str | os.PathLike | None = None,
    video_episodes: int = 1,
    progress_bar: bool = False,
    callback: Callable[[int, bool, int], None] | None = None,
    allow_render_mismatch: bool = False,
) -> EvalResult:
    """Roll out ``model`` for ``n_eval_episodes`` episodes and report the success rate and lengths.

    Args:
        model: anything with ``predict(obs, state, episode_start, deterministic) -> (actions, state)``
            batched over environments (:class:`viola_rl.VIOLA`).
        env: one environment or a list of them (run in lock step, one batched ``predict`` per step).
        n_eval_episodes: episodes in total (spread over the environments: each takes the next as it is free).
        deterministic: use the most probable mixture component's mean instead of sampling.
        initial_states: fixed scenes (see :func:`as_initial_states`); episode ``i`` uses scene ``i`` (mod N).
        horizon: policy steps before an episode is cut (default: each env's ``horizon``).
        warmup_steps: zero-motion steps after reset (paper: 5).
        seed: seeds random scenes when ``initial_states`` is None.
        video_path: write the agentview frames of the first ``video_episodes`` episodes (MP4 or GIF), one
            episode after the other.
        callback: called as ``callback(episode, success, length)`` when an episode ends.
        allow_render_mismatch: act in envs of another render quality than the model's demos (refused
            otherwise, :func:`viola_rl.envs.check_render_quality`).
    """
    from tqdm.auto import tqdm

    from viola_rl.envs import check_render_quality

    given = list(env) if isinstance(env, (list, tuple)) else [env]
    mappers = [_mapper(e) for e in given]
    envs = [_task_env(e) for e in given]
    for e in envs:
        quality = getattr(e, "render_quality", None)
        if quality is not None:
            check_render_quality(getattr(model, "render_quality", None), quality, allow=allow_render_mismatch)
    batch = _LocalEnvs(envs, as_initial_states(initial_states), seed, mappers)
    successes: dict[int, bool] = {}
    lengths: dict[int, int] = {}
    reached: dict[int, dict[str, bool]] = {}
    names = tuple(getattr(envs[0], "subgoal_names", ()))
    videos: dict[int, list[np.ndarray]] = {}
    bar = tqdm(total=n_eval_episodes, disable=not progress_bar, desc="eval", unit="ep")

    def on_episode(ep: int, record: dict) -> None:
        successes[ep], lengths[ep] = record["success"], record["length"]
        if names and "subgoals" in record:
            reached[ep] = name_subgoals(record, names)["subgoals"]
        bar.set_postfix(success=f"{np.mean(list(successes.values())):.2f}")
        if callback is not None:
            callback(ep, record["success"], record["length"])

    shared = list(range(n_eval_episodes))  # one queue for every env: each takes the next episode when free
    try:
        play(
            model, batch, [shared] * len(envs), horizon=[int(e.horizon if horizon is None else horizon) for e in envs],
            on_episode=on_episode, deterministic=deterministic, warmup_steps=warmup_steps,
            video_episodes=(lambda ep: ep < video_episodes) if video_path is not None else None,
            on_video=videos.__setitem__, progress=bar,
        )  # fmt: skip
    finally:
        bar.close()
    if video_path is not None and videos:
        write_video([f for ep in sorted(videos) for f in videos[ep]], video_path)
    order = sorted(successes)
    result = EvalResult(
        success_rate=float(np.mean([successes[e] for e in order])) if order else 0.0,
        successes=[successes[e] for e in order],
        episode_lengths=[lengths[e] for e in order],
        initial_state_indices=[batch.scene_of.get(e) for e in order],
        subgoals=[reached[e] for e in order if e in reached],
    )
    log.info("evaluation: success %.3f over %d episodes", result.success_rate, result.n_episodes)
    return result


def write_video(frames: Sequence[np.ndarray], path: str | os.PathLike, fps: int = 20) -> Path:
    """Write RGB frames (H, W, 3) or (3, H, W) uint8 to an MP4 (cv2 ``mp4v``) or, for ``.gif``, a GIF
    (needs Pillow). Written to a temporary file first, then renamed."""
    import cv2

    path = Path(path)
    arr = [np.asarray(f) for f in frames]
    arr = [f.transpose(1, 2, 0) if f.ndim == 3 and f.shape[0] == 3 and f.shape[-1] != 3 else f for f in arr]
    h, w = arr[0].shape[:2]
    with atomic_path(path) as tmp:
        if path.suffix.lower() == ".gif":
            from PIL import Image

            images = [Image.fromarray(np.ascontiguousarray(f)) for f in arr]
            images[0].save(tmp, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
        else:
            writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
            if not writer.isOpened():
                raise RuntimeError(f"cv2.VideoWriter could not open {tmp} (no mp4v codec?); use a .gif path")
            for f in arr:
                writer.write(cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2BGR))
            writer.release()
    return path
