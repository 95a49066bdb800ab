"""Recording episodes of any task into robomimic's layout: scripted experts on robosuite envs, and humans.

:func:`record_episode` plays one episode of a task (a :class:`viola_envs.core.TaskEnv` or a
:class:`viola_envs.foreign.RobosuiteTask`) with any ``act(obs) -> action`` and returns it as the demo mapping
:class:`~viola_rl.data.writer.DemoWriter` stores (``obs``, ``next_obs``, ``actions``, ``rewards``, ``dones``,
``states``, ``model_file`` and the ``source`` attribute saying who made it), or None when it did not succeed.
:func:`collect_robosuite_demos` (``viola-rl collect-robosuite``) collects scripted demos of robosuite's own envs
(``Lift`` with :class:`~viola_envs.foreign.LiftExpert`) into a robomimic-layout file, resumably.
"""

from __future__ import annotations

import argparse
import logging
import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from viola_rl.data.writer import DemoWriter

log = logging.getLogger(__name__)

__all__ = ["collect_robosuite_demos", "main", "record_episode"]


def _stack(frames: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.stack([f[k] for f in frames]) for k in frames[0]}


def record_episode(
    task: Any,
    act: Callable[[Mapping[str, np.ndarray]], np.ndarray],
    *,
    source: str,
    seed: int | None = None,
    max_steps: int | None = None,
    obs: Mapping[str, np.ndarray] | None = None,
    stop: Callable[[], bool] | None = None,
) -> dict[str, Any] | None:
    """One episode of ``task`` driven by ``act``; the demo mapping on success, else None.

    ``obs``: the observation of an episode already reset (else ``task.reset(seed=seed)``). The episode ends at
    its first success (the last step has reward 1 and done 1), at ``max_steps`` (default: the task's horizon),
    at the task's own end, or when ``stop()`` says so (a human asked to discard it: None)."""
    obs = dict(task.reset(seed=seed) if obs is None else obs)
    frames, nexts, actions, rewards, states = [], [], [], [], []
    success = False
    limit = int(max_steps or task.horizon)
    for _ in range(limit):
        if stop is not None and stop():
            return None
        states.append(task.get_state())
        action = np.asarray(act(obs), dtype=np.float32)
        nxt, reward, terminated, truncated, info = task.step(action)
        frames.append(obs)
        nexts.append(nxt)
        actions.append(action)
        success = bool(info.get("success", terminated))
        rewards.append(float(success))
        obs = nxt
        if success or terminated or truncated:
            break
    if not success:
        return None
    dones = np.zeros(len(actions), dtype=np.int64)
    dones[-1] = 1
    return {
        "obs": _stack(frames),
        "next_obs": _stack(nexts),
        "actions": np.stack(actions),
        "rewards": np.asarray(rewards),
        "dones": dones,
        "states": np.stack(states),
        "model_file": task.model_xml(),
        "attrs": {"source": source},
    }


def collect_robosuite_demos(
    path: str | os.PathLike,
    n: int,
    *,
    env_name: str = "Lift",
    image_size: int = 84,
    seed: int = 0,
    noise: float = 0.1,
    max_attempts: int | None = None,
    horizon: int = 200,
) -> dict[str, Any]:
    """``n`` successful scripted demos of robosuite's ``env_name`` (OSC_POSE) into ``path`` (robomimic layout).

    Resumable: each demo is a shard in ``<path>.parts/`` as it finishes; a rerun continues from the shards and
    assembles the file when ``n`` exist. Attempt ``i`` plays scene seed ``seed + i``. Returns counts and
    seconds."""
    from viola_envs.foreign import LiftExpert, default_env_args, make_robosuite_task

    if env_name != "Lift":
        raise ValueError(f"no scripted expert for robosuite env {env_name!r}; valid: Lift")
    env_args = default_env_args(env_name, image_size=image_size)
    path = Path(path)
    if path.exists():
        log.info("%s exists; nothing to collect", path)
        return {"demos": n, "attempts": 0, "seconds": 0.0}
    writer = DemoWriter(path, env_args=env_args, compression="gzip")
    task = make_robosuite_task(env_args, horizon=horizon)
    expert = LiftExpert(task, noise=noise, seed=seed)
    t0, attempts = time.perf_counter(), 0
    done = len(writer)
    attempt = done  # resumed runs go on with fresh seeds after the ones that made shards
    max_attempts = max_attempts or 3 * n
    try:
        while len(writer) < n and attempts < max_attempts:
            expert.reset()
            demo = record_episode(task, expert.act, source="scripted:LiftExpert", seed=seed + attempt)
            attempt += 1
            attempts += 1
            if demo is not None:
                writer.add(demo, key=f"demo_{attempt:06d}")
                log.info("demo %d/%d (%d steps)", len(writer), n, len(demo["actions"]))
    finally:
        task.close()
    if len(writer) < n:
        raise RuntimeError(
            f"only {len(writer)} of {n} demos succeeded in {attempts} attempts; rerun to resume"
        )
    writer.finalize()
    return {"demos": n, "attempts": attempts, "seconds": time.perf_counter() - t0}


def main(argv: Sequence[str] | None = None) -> int:
    """``viola-rl collect-robosuite``: scripted demos of a robosuite env in robomimic's layout."""
    from viola_rl.args import add_common, command_parser

    p: argparse.ArgumentParser = command_parser(
        "viola-rl collect-robosuite",
        "Scripted demos of robosuite's own envs (OSC_POSE) in robomimic's layout.",
    )
    p.add_argument("--env", default="Lift", choices=["Lift"], help="robosuite environment")
    add_common(p, "dataset", "seed", dataset={"required": True, "help": "HDF5 file to write"})
    p.add_argument("--demos", type=int, default=50, help="successful demos to keep")
    p.add_argument("--image-size", type=int, default=84, help="camera height and width in pixels")
    p.add_argument("--noise", type=float, default=0.1, help="std of the expert's position-action noise")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    out = collect_robosuite_demos(
        args.dataset,
        args.demos,
        env_name=args.env,
        image_size=args.image_size,
        seed=args.seed,
        noise=args.noise,
    )
    print(f"{args.dataset}: {out['demos']} demos ({out['attempts']} attempts, {out['seconds']:.0f} s)")
    return 0
