"""Evaluation in the env a dataset names: any robosuite env from its ``env_args``, parallel and resumable.

::

    from viola_rl import VIOLA
    from viola_rl.evaluation.dataset_env import evaluate_in_dataset_env, seed_scenes
    agent = VIOLA.load("lift_viola.pt")                # trained on a robomimic-layout Lift file
    scenes = seed_scenes(agent.env_args, range(50))    # or dataset_scenes("lift.hdf5")
    summary = evaluate_in_dataset_env(agent, agent.env_args, scenes, results_path="lift.jsonl")

    viola-rl eval-env lift_viola.pt --seeds 0-49 --workers 2

The episodes run through the same pieces as :func:`viola_rl.evaluation.parallel.evaluate_parallel`: the
TorchRL env (:func:`viola_rl.envs.make_env_from_args`, the file's keys mapped onto the policy's inputs and
resized, the proposals made in the workers on the env's own frames as the training demos' were), TorchRL
worker processes, the one episode loop with its warm-up
(:func:`~viola_rl.evaluation.parallel.run_episodes`), and a :class:`~viola_rl.evaluation.results.ResultsFile`
(one line per finished episode; a rerun skips what is there).

Scenes are flat MuJoCo states: the first state of each demo of a file (``states``, robomimic's way to replay a
demo's scene), or the scene a seed draws (:func:`seed_scenes`: robosuite's own sampler, re-seeded per scene).
"""

from __future__ import annotations

import functools
import logging
import os
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import torch

from viola_rl.atomic import atomic_write_json
from viola_rl.evaluation.engine import WARMUP_STEPS
from viola_rl.evaluation.parallel import EpisodeSpec, deal_scenes, run_episodes, worker_proposals
from viola_rl.evaluation.results import ResultsFile, results_header, summarize
from viola_rl.keys import ObsKeys

__all__ = ["dataset_scenes", "evaluate_in_dataset_env", "seed_scenes"]

log = logging.getLogger(__name__)

#: policy steps per episode when neither the caller nor the agent's preset says
DEFAULT_HORIZON = 200


def seed_scenes(env_args: Mapping[str, Any], seeds: Iterable[int]) -> list[EpisodeSpec]:
    """The scenes robosuite's sampler draws for ``seeds`` (episode id = seed), as flat states."""
    from viola_envs.foreign import make_robosuite_task

    task = make_robosuite_task(env_args, camera_obs=False, use_camera_obs=False, has_offscreen_renderer=False)
    try:
        specs = []
        for s in seeds:
            task.reset(seed=int(s))
            specs.append(EpisodeSpec(0, int(s), task.get_state(), int(s)))
        return specs
    finally:
        task.close()


def dataset_scenes(path: str | os.PathLike, names: Sequence[str] | None = None) -> list[EpisodeSpec]:
    """The first state of each demo ``names`` (default: all) of a robomimic-layout file; episode id = demo
    number."""
    from viola_rl.data.hdf5 import DatasetError, _demo_sort_key, demo_names, open_dataset

    with open_dataset(path) as f:
        names = demo_names(f) if names is None else list(names)
        specs = []
        for name in names:
            grp = f["data"][name]
            if "states" not in grp:
                raise DatasetError(
                    f"{path}: data/{name} has no 'states'; evaluate on --seeds instead of the file's scenes"
                )
            i = _demo_sort_key(name)
            specs.append(EpisodeSpec(0, i, np.asarray(grp["states"][0], dtype=np.float64), i))
        return specs


def _worker_env(env_args, obs_keys, image_size, horizon, states, props=None, proposal_size=None):  # noqa: ANN001, ANN202
    from viola_rl.envs import make_env_from_args

    module, k = props or (None, None)
    return make_env_from_args(
        env_args, obs_keys=ObsKeys.from_dict(obs_keys), image_size=image_size, horizon=horizon,
        initial_states=states, proposal_module=module, proposal_image_size=proposal_size, num_proposals=k,
    )  # fmt: skip


def evaluate_in_dataset_env(
    agent: Any,
    env_args: Mapping[str, Any],
    scenes: Sequence[EpisodeSpec],
    *,
    results_path: str | os.PathLike,
    scene_kind: str = "seeds",
    num_workers: int = 2,
    horizon: int | None = None,
    deterministic: bool = False,
    seed: int = 0,
    model_path: str | os.PathLike | None = None,
    method: str | None = None,
    inference_threads: int | None = None,
    progress_bar: bool = False,
) -> dict[str, Any]:
    """Play ``agent`` (anything with ``predict``, ``policy_config`` and ``obs_keys``, e.g. a
    :class:`viola_rl.VIOLA`) from each of ``scenes`` in the env ``env_args`` name; resumable.

    ``scene_kind`` labels the scenes in the results (the ``variant`` column: ``"seeds"`` or
    ``"dataset_states"``); ``horizon``: policy steps (default: the agent preset's ``eval_horizon``, else
    :data:`DEFAULT_HORIZON`). Returns :func:`~viola_rl.evaluation.results.summarize` of the results file plus
    this call's ``timing``."""
    from tqdm.auto import tqdm

    if env_args.get("type", 1) != 1 or "env_name" not in env_args:
        raise ValueError(
            f"env_args {dict(env_args)!r} name no robosuite env (robomimic env_meta with type 1)"
        )
    name = str(env_args["env_name"])
    results = ResultsFile(results_path)
    header = results_header(agent, name, deterministic, model_path, method)
    results.start(header)
    done = results.done()
    todo = [s for s in scenes if (scene_kind, s.run, s.episode) not in done]
    config = getattr(agent, "config", None)
    h = int(horizon or getattr(config, "eval_horizon", None) or DEFAULT_HORIZON)
    timing: dict[str, Any] = {}
    if todo:
        queues = deal_scenes(todo, num_workers)
        keys = getattr(agent, "obs_keys", None) or ObsKeys()
        size = int(agent.policy_config.image_size)
        # a policy that reads proposals gets them from its env workers, made on the env's own frames before
        # they are resized, as the training demos' were (ViolaEnv(proposal_module=...))
        props = worker_proposals(agent)
        fns = [
            functools.partial(
                _worker_env,
                dict(env_args),
                keys.to_dict(),
                size,
                h + WARMUP_STEPS,
                np.stack([s.state for s in q]),
                props,
                getattr(agent, "proposal_image_size", None),
            )
            for q in queues
        ]
        torch.manual_seed(seed + len(done))

        def on_episode(spec: EpisodeSpec, rec: dict) -> None:
            results.add(
                {"task": name, "variant": scene_kind, "run": spec.run, "split": scene_kind,
                 "episode": spec.episode, "episode_index": spec.episode_index, "horizon": h,
                 "method": header["method"], "model_sha256": header["model_sha256"],
                 "ablation": header["ablation"], **rec}
            )  # fmt: skip

        with tqdm(total=len(todo), disable=not progress_bar, desc=name, unit="ep") as bar:
            timing = run_episodes(
                agent, fns, queues, horizon=h, on_episode=on_episode, deterministic=deterministic,
                progress=bar, inference_threads=inference_threads,
            )  # fmt: skip
        log.info("%s: %.1f env steps/s with %d workers", name, timing["steps_per_s"], len(fns))
    else:
        log.info("%s: all %d episodes already in %s", name, len(scenes), results.path)
    summary = summarize(results.episodes, results.header)
    atomic_write_json(results.path.with_suffix(".summary.json"), summary, indent=2, sort_keys=True)
    return {**summary, "timing": timing}
