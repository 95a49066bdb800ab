"""Evaluation on Ray: the scenes of :func:`~viola_rl.evaluation.parallel.evaluate_parallel` dealt to actors.

::

    evaluate_parallel(agent, "sorting", runs=[1, 2], episodes=100, results_path="r.jsonl", num_workers=8,
                      ray="auto")
    viola-rl eval sorting_viola.pt --split test --workers 8 --ray auto      # --ray alone: a local cluster

Each actor (:class:`SceneActor`) owns a copy of the policy and one environment per variant, and plays one
scene per call with the episode loop of :mod:`viola_rl.evaluation.engine` (the loop the local evaluator
plays; only the dispatch differs). The driver deals the scenes one at a time to free actors
(:class:`viola_rl.distributed_ray.ActorPool`) and appends each episode to the results file as it comes back,
so an interrupted evaluation resumes as the local one does. A scene whose actor dies mid-episode goes to a
new actor and is played again from its start: it is recorded once, when it finishes.

Each scene's action draws are seeded from the scene (:func:`~viola_rl.evaluation.scenes.scene_seed`), as
with one local env worker: for the same seed, a scene gives the same outcome, actions and frames on any actor
and locally with ``num_workers=1`` (up to the run-to-run noise of software rendering).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from viola_rl.distributed_ray import ActorPool, connect
from viola_rl.evaluation.engine import WARMUP_STEPS, play
from viola_rl.evaluation.scenes import EpisodeSpec, observation, scene_seed, worker_env_fn

__all__ = ["SceneActor", "ScenePool"]


class _SceneEnv:
    """The :class:`~viola_rl.evaluation.engine.EnvBatch` of one env of this process, reset to the scene it is
    given (batch of one, as the policy reads it)."""

    def __init__(self, env: Any) -> None:
        self.env, self.n = env, 1
        self.action_dim = int(env.action_spec.shape[-1])
        self.cur: TensorDictBase | None = None

    def reset(self, episodes: list[EpisodeSpec | None]) -> None:
        spec = episodes[0]
        if spec is None:
            return
        request = TensorDict(
            {"initial_state": torch.tensor(np.asarray(spec.state), dtype=torch.float64),
             "episode_index": torch.tensor(spec.episode_index)}, batch_size=[],
        )  # fmt: skip
        self.cur = observation(self.env.reset(request)).unsqueeze(0)

    def observation(self) -> TensorDictBase:
        return self.cur

    def step(self, action: np.ndarray, active: np.ndarray) -> dict[int, tuple]:
        td = self.cur[0].clone().set("action", torch.as_tensor(action[0], dtype=torch.float32))
        nxt = self.env.step(td).get("next")
        self.cur = observation(nxt).unsqueeze(0)
        success = bool(nxt["success"].any() | nxt["terminated"].any())
        subgoals = nxt.get("subgoals", None)
        return {
            0: (success, bool(nxt["sim_failure"].any()), bool(nxt["truncated"].any()),
                None if subgoals is None else subgoals.reshape(-1).tolist())
        }  # fmt: skip


class SceneActor:
    """A Ray actor's state: the policy (``agent``, or ``agent()`` when it is a builder) and one env per
    (variant, horizon); :meth:`play` plays one scene. Plain class: :class:`ScenePool` makes it remote."""

    def __init__(
        self, agent: Any, task: str, image_size: int, proposals: tuple | None, render_quality: str,
        threads: int = 1,
    ) -> None:  # fmt: skip
        torch.set_num_threads(int(threads))
        self.policy = agent() if callable(agent) and not hasattr(agent, "predict") else agent
        self.task, self.image_size, self.proposals, self.quality = task, image_size, proposals, render_quality
        self.envs: dict[tuple[str, int], _SceneEnv] = {}

    def prepare(self, variant: str, horizon: int) -> float:
        """Build the env of ``variant`` / ``horizon`` policy steps unless built; the seconds it took."""
        t0 = time.perf_counter()
        if (variant, int(horizon)) not in self.envs:
            make = worker_env_fn(
                self.task, variant, self.image_size, horizon + WARMUP_STEPS, None,
                *(self.proposals or (None, None)), render_quality=self.quality,
            )  # fmt: skip
            self.envs[(variant, int(horizon))] = _SceneEnv(make())
        return time.perf_counter() - t0

    def play(
        self, variant: str, spec: EpisodeSpec, horizon: int, seed: int, deterministic: bool, video: bool
    ) -> dict[str, Any]:
        """Play ``spec`` for at most ``horizon`` policy steps, its draws seeded with ``seed``: the episode
        ``record``, its agentview ``frames`` (when ``video``), ``env_steps``, ``seconds`` (the episode) and
        ``build_s`` (the env's construction, when this call built it: an actor that replaced a dead one)."""
        t0 = time.perf_counter()
        key = (variant, int(horizon))
        build_s = self.prepare(variant, horizon)
        out: dict[str, Any] = {"frames": None}
        timing = play(
            self.policy, self.envs[key], [[spec]], horizon=horizon, deterministic=deterministic,
            on_episode=lambda s, rec: out.__setitem__("record", rec),
            video_episodes=(lambda s: True) if video else None,
            on_video=lambda s, frames: out.__setitem__("frames", frames),
            on_begin=lambda s: torch.manual_seed(seed),
        )  # fmt: skip
        return {**out, "env_steps": timing["env_steps"], "seconds": time.perf_counter() - t0 - build_s,
                "build_s": build_s}  # fmt: skip

    def pid(self) -> int:
        """The actor's process id (tests kill it mid-episode)."""
        import os

        return os.getpid()


class ScenePool:
    """``size`` :class:`SceneActor` s on the Ray cluster at ``address`` (see
    :func:`viola_rl.distributed_ray.connect`), each reserving one CPU and ``gpus`` of a GPU."""

    def __init__(
        self, agent: Any, task: str, image_size: int, size: int, *, address: str | bool | None = None,
        proposals: tuple | None = None, render_quality: str = "fast", gpus: float = 0.0, cpus: float = 1.0,
    ) -> None:  # fmt: skip
        self.ray = ray = connect(None if address is True else address)
        remote = ray.remote(SceneActor).options(num_cpus=cpus, num_gpus=gpus, max_restarts=0)
        agent_ref = ray.put(agent)  # sent once; new actors (replacements too) read it from the object store
        t0 = time.perf_counter()
        self.pool = ActorPool(
            lambda: remote.remote(agent_ref, task, image_size, proposals, render_quality), int(size)
        )
        actors = self.pool.actors()
        self.pids = dict(zip(ray.get([a.pid.remote() for a in actors]), actors))  # up, holding the policy
        self.start_s = time.perf_counter() - t0

    def play(
        self,
        variant: str,
        todo: list[EpisodeSpec],
        horizon: int,
        *,
        seed: int,
        deterministic: bool,
        on_episode: Callable[[EpisodeSpec, dict], None],
        on_video: Callable[[EpisodeSpec, list[np.ndarray]], None] | None = None,
        video_episodes: Callable[[EpisodeSpec], bool] | None = None,
        progress: Any = None,
    ) -> dict[str, float]:
        """Play every scene of ``todo`` on the actors; ``on_episode`` / ``on_video`` run here, in the driver,
        once per scene as its result arrives. Returns ``play``-like timing (``env_steps``, ``seconds``,
        ``steps_per_s``; the loop after every actor built its env in ``build_s``) plus what the dispatch cost: ``actor_s`` (episode seconds summed over actors),
        ``actor_build_s``, ``driver_s`` (driver time not spent waiting for a result), ``overhead_s`` (per
        call: sent to result back minus the actor's own time, summed) and ``replaced`` (actors that died)."""
        t_build = time.perf_counter()
        self.ray.get([a.prepare.remote(variant, horizon) for a in self.pool.actors()])
        stats0 = dict(self.pool.stats)
        t0 = time.perf_counter()
        scenes = {(s.run, s.episode): s for s in todo}
        for s in todo:
            video = bool(video_episodes is not None and video_episodes(s))
            self.pool.submit((s.run, s.episode), "play", variant, s, horizon,
                             scene_seed(seed, variant, s.run, s.episode), deterministic, video)  # fmt: skip
        steps, actor_s, build_s = 0, 0.0, 0.0
        while self.pool.pending:
            key, out = self.pool.next_result()
            spec = scenes[key]
            on_episode(spec, out["record"])
            if out["frames"] and on_video is not None:
                on_video(spec, out["frames"])
            if progress is not None:
                progress.update(1)
            steps, actor_s, build_s = (
                steps + out["env_steps"],
                actor_s + out["seconds"],
                build_s + out["build_s"],
            )
        seconds = time.perf_counter() - t0
        st = {k: self.pool.stats[k] - stats0[k] for k in stats0}
        return {
            "env_steps": steps, "seconds": seconds, "steps_per_s": steps / max(seconds, 1e-9),
            "episodes": len(todo), "actor_s": actor_s, "actor_build_s": build_s,
            "driver_s": seconds - st["wait_s"], "overhead_s": st["roundtrip_s"] - actor_s - build_s,
            "replaced": st["replaced"], "build_s": t0 - t_build, "actors_start_s": self.start_s,
        }  # fmt: skip

    def close(self) -> None:
        self.pool.close()
