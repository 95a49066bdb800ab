"""Closed-loop evaluation with the paper's protocol.

``evaluate_policy(model, env, n_eval_episodes)`` resets each episode (to the next fixed initial state when
given), sends 5 zero-motion actions with the gripper open, then lets the policy act until success
(``terminated``) or the horizon (``truncated``). Several environments (a list) run in lock step and the
policy is queried once per step for all of them (``model.predict`` is batched over environments).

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

__all__ = [
    "EvalResult",
    "evaluate_policy",
    "as_initial_states",
    "write_video",
    "WARMUP_STEPS",
]

log = logging.getLogger(__name__)

#: zero-motion steps with the gripper open after every reset (paper protocol).
WARMUP_STEPS = 5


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


def _reset(task: Any, episode: int, fixed: tuple[np.ndarray, np.ndarray | None] | None, seed: int | None):
    if fixed is None:
        return task.reset(seed=None if seed is None else seed + episode), None
    states, indices = fixed
    i = episode % len(states)
    kwargs = {} if indices is None else {"episode_index": int(indices[i])}
    if indices is None and getattr(task, "variant", "canonical") == "camera_jitter":
        kwargs["episode_index"] = episode
    return task.reset(initial_state=states[i], **kwargs), i


def warmup(task: Any, obs: dict, steps: int) -> tuple[dict, bool]:
    """Zero motion with the gripper open (-1) for ``steps`` steps; returns the last obs and success."""
    action = np.zeros(task.action_dim, dtype=np.float64)
    action[-1] = -1.0
    for _ in range(steps):
        obs, _, terminated, _, info = task.step(action)
        if terminated or info.get("success", False):
            return obs, True
    return obs, False


def _stack(observations: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    keys = set(observations[0])
    for obs in observations[1:]:
        keys &= set(obs)
    return {k: np.stack([np.asarray(o[k]) for o in observations]) for k in sorted(keys)}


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
        n_eval_episodes: episodes in total (spread over the environments).
        deterministic: use the most probable mixture component's mean instead of sampling.
        initial_states: fixed scenes (see :func:`as_initial_states`); episode ``i`` uses scene ``i`` (mod N).
        horizon: policy steps before an episode is cut (default: each env's ``horizon``).
        warmup_steps: zero-motion steps after reset (paper: 5).
        seed: seeds random scenes when ``initial_states`` is None.
        video_path: write the agentview frames of the first ``video_episodes`` episodes (MP4 or GIF).
        callback: called as ``callback(episode, success, length)`` when an episode ends.
        allow_render_mismatch: act in envs of another render quality than the model's demos (refused
            otherwise, :func:`viola_rl.envs.check_render_quality`).
    """
    from tqdm.auto import tqdm

    from viola_rl.envs import check_render_quality

    envs = [_task_env(e) for e in (env if isinstance(env, (list, tuple)) else [env])]
    for e in envs:
        quality = getattr(e, "render_quality", None)
        if quality is not None:
            check_render_quality(getattr(model, "render_quality", None), quality, allow=allow_render_mismatch)
    fixed = as_initial_states(initial_states)
    n = len(envs)
    limit = [int(horizon if horizon is not None else e.horizon) for e in envs]
    successes: dict[int, bool] = {}
    lengths: dict[int, int] = {}
    scene_of: dict[int, int | None] = {}
    frames: list[np.ndarray] = []
    next_episode = 0
    slot_episode: list[int | None] = [None] * n
    slot_obs: list[dict | None] = [None] * n
    slot_steps = [0] * n
    starts = np.ones(n, dtype=bool)
    bar = tqdm(total=n_eval_episodes, disable=not progress_bar, desc="eval", unit="ep")

    def finish(slot: int, success: bool) -> None:
        ep = slot_episode[slot]
        successes[ep], lengths[ep] = bool(success), slot_steps[slot]
        bar.update(1)
        bar.set_postfix(success=f"{np.mean(list(successes.values())):.2f}")
        if callback is not None:
            callback(ep, bool(success), slot_steps[slot])
        slot_episode[slot] = None

    def start(slot: int) -> None:
        nonlocal next_episode
        while next_episode < n_eval_episodes:
            ep = next_episode
            next_episode += 1
            obs, scene_of[ep] = _reset(envs[slot], ep, fixed, seed)
            obs, done = warmup(envs[slot], obs, warmup_steps)
            slot_episode[slot], slot_obs[slot], slot_steps[slot] = ep, obs, 0
            starts[slot] = True
            if not done:
                return
            finish(slot, True)

    state = None
    try:
        for slot in range(n):
            start(slot)
        while any(e is not None for e in slot_episode):
            active = [i for i in range(n) if slot_episode[i] is not None]
            # idle slots repeat an active slot's observation so the batch keeps its size
            obs_batch = _stack(
                [slot_obs[i] if slot_episode[i] is not None else slot_obs[active[0]] for i in range(n)]
            )
            actions, state = model.predict(
                obs_batch, state=state, episode_start=starts.copy(), deterministic=deterministic
            )
            starts[:] = False
            for i in active:
                if (
                    video_path is not None
                    and slot_episode[i] < video_episodes
                    and "agentview_image" in slot_obs[i]
                ):
                    frames.append(np.asarray(slot_obs[i]["agentview_image"]))
                obs, _, terminated, truncated, info = envs[i].step(np.asarray(actions[i], dtype=np.float64))
                slot_obs[i] = obs
                slot_steps[i] += 1
                success = bool(terminated or info.get("success", False))
                if success or truncated or slot_steps[i] >= limit[i]:
                    finish(i, success)
                    start(i)
    finally:
        bar.close()
    if video_path is not None and frames:
        write_video(frames, video_path)
    order = sorted(successes)
    result = EvalResult(
        success_rate=float(np.mean([successes[e] for e in order])) if order else 0.0,
        successes=[successes[e] for e in order],
        episode_lengths=[lengths[e] for e in order],
        initial_state_indices=[scene_of.get(e) for e in order],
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
