"""Parallel, resumable evaluation on the fixed initial states (the paper's protocol).

::

    from viola_rl import VIOLA
    from viola_rl.evaluation.parallel import evaluate_parallel
    agent = VIOLA.load("sorting_viola.pt")
    summary = evaluate_parallel(agent, "sorting", variants=["canonical", "placement"], runs=[0, 1, 2],
                                episodes=100, results_path="results/eval/sorting_viola.jsonl", num_workers=2)

    viola-rl eval sorting_viola.pt --variants canonical,placement --runs 0,1,2 --episodes 100 --workers 2

Protocol (TASKS.md): episode ``e`` of run ``r`` starts from the stored scene ``(r, e)`` of
:mod:`viola_envs.initial_states`, then plays the episode loop of :mod:`viola_rl.evaluation.engine` (warm-up,
then the policy until success or ``horizon`` policy steps; default: the task's evaluation horizon for the
variant; the simulator's own horizon is set to ``horizon + warm-up`` so it never cuts an episode first).

Parallelism: the environments of one variant run in a TorchRL :class:`~torchrl.envs.ParallelEnv` (a
:class:`~torchrl.envs.SerialEnv` for one worker). Workers that finished their episodes are left out of the step
(``"_step"`` mask) and single workers are reset through ``"_reset"``. A collector is not used because it owns
the policy call and the reset, and the protocol needs both per worker (warm-up phase, episode bookkeeping, a
per-worker list of scenes).

Scenes reach the workers through ``make_env(initial_states=...)``: ParallelEnv does not forward extra reset
entries, so each worker gets, at construction, the ordered list of the scenes it will play (the remaining
``(run, episode)`` pairs dealt round-robin, :func:`deal_scenes`) and every reset takes the next one.

Results go to a :class:`~viola_rl.evaluation.results.ResultsFile`, one line per finished episode; on restart,
finished ``(variant, run, episode)`` triples are skipped, so an interrupted evaluation resumes where it
stopped. The summary (:func:`~viola_rl.evaluation.results.summarize`) is computed from the file, so it covers
resumed episodes too; it is also written next to it as ``<name>.summary.json``.

What repeats and what does not: the scenes do; the sampled actions do with one worker. With one env worker
(and on Ray, :mod:`viola_rl.evaluation.ray_eval`, where each actor plays one scene at a time) torch's global
generator is seeded at each episode's start from the scene (:func:`~viola_rl.evaluation.scenes.scene_seed`),
so a scene plays the same actions wherever and whenever it is played, a resumed run included. Workers that
step together share one batched draw, so with several local workers the generator is seeded once per call
(from ``seed``, the variant and the number of episodes already done) and a re-run or a resumed run plays the
same scenes with other draws. Either way two checkpoints are compared on the same scenes with paired
statistics (:mod:`viola_rl.evaluation.stats`), not episode by episode.

With ``ray=`` the scenes go to Ray actors instead of local env workers (:mod:`viola_rl.evaluation.ray_eval`):
only the dispatch differs; the episode loop, the results file and the summary are the ones above.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from viola_envs.core import subgoal_names
from viola_rl.atomic import atomic_write_json
from viola_rl.envs import check_render_quality
from viola_rl.evaluation.engine import WARMUP_STEPS, play
from viola_rl.evaluation.results import ResultsFile, name_subgoals, results_header, summarize
from viola_rl.evaluation.rollout import write_video
from viola_rl.evaluation.scenes import (
    EpisodeSpec,
    deal_scenes,
    observation,
    scene_seed,
    stored_scenes,
    task_horizon,
    worker_env_fn,
    worker_proposals,
)
from viola_rl.evaluation.splits import split_of
from viola_rl.processes import require_main_guard

__all__ = [
    "EpisodeSpec",
    "deal_scenes",
    "evaluate_parallel",
    "run_episodes",
    "scene_seed",
    "spin_wait_default",
    "stored_scenes",
    "task_horizon",
    "worker_env_fn",
    "worker_proposals",
]

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------- the worker processes
def spin_wait_default(num_workers: int) -> bool:
    """Whether ``ParallelEnv`` should use its shared-memory buffers, whose parent process busy-polls the
    workers' done flags while they step (torchrl >= 0.12; cheaper than a syscall when the parent has a core
    of its own). With no core to spare the poll competes with the workers it waits for and slows them down.
    So: only when there are more CPUs than workers."""
    return (os.cpu_count() or 1) > num_workers


def _make_batched_env(
    env_fns: list[Callable], threads: int, spin_wait: bool | None = None, processes: bool = False
):
    """A TorchRL batched env of ``env_fns``: worker processes (``ParallelEnv``), except for a single env
    (``SerialEnv``, in this process) unless ``processes``."""
    from torchrl.envs import ParallelEnv, SerialEnv

    # metadata_from_workers: the workers' envs report their specs, so the main process builds no extra env
    # (each worker's create_env_fn differs by its scene list, which would otherwise mean one build per worker)
    if len(env_fns) == 1 and not processes:
        return SerialEnv(1, env_fns)  # (SerialEnv has no metadata_from_workers: one extra build)
    # use_buffers=False: results come back through the pipes and the parent blocks on them (select) instead of
    # spinning; the observations are small (two 64-128 px frames), so the copies cost little
    use_buffers = spin_wait_default(len(env_fns)) if spin_wait is None else spin_wait
    return ParallelEnv(
        len(env_fns), env_fns, num_threads=threads, num_sub_threads=1, mp_start_method="spawn",
        metadata_from_workers=True, use_buffers=use_buffers,
    )  # fmt: skip


class _WorkerEnvs:
    """The :class:`~viola_rl.evaluation.engine.EnvBatch` of a TorchRL batched env whose worker ``i`` walks its
    own scene list, one scene per reset (so :meth:`reset` only says which workers to reset)."""

    def __init__(self, env: Any, n: int) -> None:
        self.env, self.n = env, n
        self.action_dim = int(env.action_spec.shape[-1])
        self.cur: TensorDictBase | None = None

    def reset(self, episodes: Sequence[Any | None]) -> None:
        if self.cur is None:
            self.cur = observation(self.env.reset())
            return
        mask = torch.tensor([e is not None for e in episodes])
        out = self.env.reset(TensorDict({"_reset": mask[:, None]}, batch_size=[self.n]))
        self.cur[mask] = observation(out[mask])

    def observation(self) -> TensorDictBase:
        return self.cur

    def step(self, action: np.ndarray, active: np.ndarray) -> dict[int, tuple]:
        mask = torch.as_tensor(active)
        td = self.cur.clone().set("action", torch.as_tensor(action, dtype=torch.float32)).set("_step", mask)
        nxt = self.env.step(td).get("next")
        success = (nxt["success"] | nxt["terminated"]).reshape(self.n)
        failure, truncated = nxt["sim_failure"].reshape(self.n), nxt["truncated"].reshape(self.n)
        subgoals = nxt.get("subgoals", None)
        self.cur[mask] = observation(nxt[mask])
        return {
            i: (bool(success[i]), bool(failure[i]), bool(truncated[i]),
                None if subgoals is None else subgoals[i].tolist())
            for i in mask.nonzero().flatten().tolist()
        }  # fmt: skip


def run_episodes(
    policy: Any,
    env_fns: list[Callable],
    queues: list[list[EpisodeSpec]],
    *,
    inference_threads: int | None = None,
    spin_wait: bool | None = None,
    pipeline: bool = False,
    **play_kwargs: Any,
) -> dict[str, float]:
    """Play every worker's queue of scenes in worker processes with :func:`~viola_rl.evaluation.engine.play`;
    ``env_fns[i]`` must build an env whose successive resets walk ``queues[i]`` in order
    (:func:`worker_env_fn`). ``play_kwargs`` go to ``play``: ``horizon`` and ``on_episode(spec, record)`` (called
    as each episode ends) at least. Returns ``play``'s timing: env steps (warm-up included), loop seconds (env
    construction excluded), steps/s and ``build_s`` (construction and first reset), plus the
    ``inference_threads`` and ``pipelined`` it ran with.

    ``inference_threads``: torch threads of this process (default: its current count, i.e. every core). The
    workers wait while the policy runs, so the policy can use every core. Lower it when other jobs share the
    machine: OpenMP threads that must share a core with other busy processes slow down by an order of
    magnitude or more. ``spin_wait``: see :func:`spin_wait_default`.

    ``pipeline``: split the workers into two batched envs, the first ``ceil(n / 2)`` and the rest, and let each
    step while the policy acts for the other (see :mod:`~viola_rl.evaluation.engine`). The workers no longer
    wait for the policy, so the policy gets one thread by default (``inference_threads`` overrides) and the
    parents block on pipes (no spin-wait). For machines whose cores sit idle while a lock-step batch waits for
    the policy; off by default because on a 2-core machine, where the policy and the workers already use every
    core, it measured no faster than lock step (``benchmarks/eval_pipeline.py``)."""
    t_build = time.perf_counter()
    n = len(env_fns)
    if pipeline and n < 2:
        raise ValueError(f"pipeline=True needs at least 2 env workers (two groups), got {n}")
    if pipeline and inference_threads is None:
        inference_threads = 1
    threads = torch.get_num_threads() if inference_threads is None else int(inference_threads)
    require_main_guard(f"evaluation with {n} env worker process(es)")
    cut = (n + 1) // 2
    splits = [(0, cut), (cut, n)] if pipeline else [(0, n)]
    spin = False if pipeline else spin_wait
    envs = []
    try:
        for a, b in splits:
            envs.append(_make_batched_env(env_fns[a:b], threads, spin, processes=pipeline))
        torch.set_num_threads(threads)
        batches = [_WorkerEnvs(env, b - a) for env, (a, b) in zip(envs, splits)]
        timing = play(policy, batches if pipeline else batches[0], queues, started=t_build, **play_kwargs)
        return {**timing, "inference_threads": threads, "pipelined": pipeline}
    finally:
        for env in envs:
            if not env.is_closed:
                env.close(raise_if_closed=False)


# ---------------------------------------------------------------------------- the evaluation
def _play_local(
    agent: Any, task: str, variant: str, todo: list[EpisodeSpec], h: int, *, num_workers: int, seed: int,
    first_seed: int, props: tuple | None, quality: str, **play_kwargs: Any,
) -> dict[str, float]:  # fmt: skip
    """The local dispatcher: ``todo`` dealt round-robin to ``num_workers`` TorchRL env workers."""
    queues = deal_scenes(todo, num_workers)
    fns = [
        worker_env_fn(task, variant, agent.policy_config.image_size, h + WARMUP_STEPS, q,
                      *(props or (None, None)), render_quality=quality)
        for q in queues
    ]  # fmt: skip
    if len(queues) == 1:  # one env: each scene's draws seeded from the scene (as on Ray)
        play_kwargs["on_begin"] = lambda s: torch.manual_seed(scene_seed(seed, variant, s.run, s.episode))
        play_kwargs["pipeline"] = False  # one scene left (a resumed run) or one worker: nothing to overlap
    else:  # workers in lock step (or in two pipelined batches) share the draws of one generator
        torch.manual_seed(first_seed)
    return run_episodes(agent, fns, queues, horizon=h, **play_kwargs)


def evaluate_parallel(
    agent: Any,
    task: str,
    variants: Sequence[str] = ("canonical",),
    runs: Sequence[int] = (0,),
    episodes: int | Sequence[int] = 100,
    *,
    results_path: str | os.PathLike,
    num_workers: int = 2,
    horizon: int | None = None,
    deterministic: bool = False,
    seed: int = 0,
    model_path: str | os.PathLike | None = None,
    method: str | None = None,
    video_dir: str | os.PathLike | None = None,
    video_episodes: Sequence[int] = (),
    progress_bar: bool = False,
    proposals_in_workers: bool = False,
    inference_threads: int | None = None,
    pipeline: bool = False,
    render_quality: str | None = None,
    allow_render_mismatch: bool = False,
    ray: str | bool | None = None,
    ray_gpus: float = 0.0,
    ray_agent: Callable[[], Any] | None = None,
) -> dict[str, Any]:
    """Evaluate ``agent`` (a :class:`viola_rl.VIOLA`) on the stored scenes; resumable (see the module doc).

    ``render_quality``: of the envs (default: the one the agent's demos were rendered with, ``"fast"`` if it
    does not say); another one than the agent's is refused unless ``allow_render_mismatch``.

    ``episodes``: the first N scenes of each run, or explicit scene ids. ``horizon``: policy steps (default:
    TASKS.md's per variant). ``video_episodes``: scene ids whose agentview frames go to
    ``video_dir/<task>_<variant>_run<r>_ep<e>.mp4``. ``proposals_in_workers``: a policy that reads object
    proposals gets them from its own proposal module run inside each env worker (see :func:`worker_proposals`)
    rather than in this process between env steps. Off by default: it is not reliably faster when the
    workers have no core to spare (``benchmarks/eval_throughput.py`` compares both), and it moves the proposal
    network off the policy's device.
    ``inference_threads``, ``pipeline`` (local workers only): see :func:`run_episodes`.

    ``ray``: play on ``num_workers`` Ray actors instead of local env workers (True: a local Ray cluster or the
    one ``RAY_ADDRESS`` names; a string: the cluster's address), see :mod:`viola_rl.evaluation.ray_eval`;
    ``ray_gpus``: the GPU fraction each actor reserves; ``ray_agent``: a picklable zero-argument function that
    builds the policy inside each actor (e.g. loads the model onto the actor's GPU; default: a copy of
    ``agent``). Returns :func:`~viola_rl.evaluation.results.summarize` of the whole results file, plus
    ``timing`` per variant for what this call ran.
    """
    from tqdm.auto import tqdm

    results = ResultsFile(results_path)
    header = results_header(agent, task, deterministic, model_path, method)
    results.start(header)
    done = results.done()
    wanted = set(video_episodes)
    timing: dict[str, dict] = {}
    props = worker_proposals(agent) if proposals_in_workers else None
    trained_quality = getattr(agent, "render_quality", None)
    quality = render_quality or trained_quality or "fast"
    check_render_quality(trained_quality, quality, allow=allow_render_mismatch)
    pool = None  # the Ray actors, started with the first variant that has scenes left
    names = subgoal_names(task)
    try:
        for variant in variants:
            todo = [
                s
                for s in stored_scenes(task, variant, runs, episodes)
                if (variant, s.run, s.episode) not in done
            ]
            if not todo:
                log.info("%s/%s: all episodes already in %s", task, variant, results.path)
                continue
            h = task_horizon(task, variant) if horizon is None else int(horizon)

            def on_episode(spec: EpisodeSpec, rec: dict, variant: str = variant, h: int = h) -> None:
                rec = name_subgoals(rec, names)
                results.add(
                    {"task": task, "variant": variant, "run": spec.run, "split": split_of(spec.run),
                     "episode": spec.episode,
                     "episode_index": spec.episode_index, "horizon": h, "method": header["method"],
                     "model_sha256": header["model_sha256"], "ablation": header["ablation"], **rec}
                )  # fmt: skip

            def on_video(spec: EpisodeSpec, frames: list[np.ndarray], variant: str = variant) -> None:
                write_video(frames, Path(video_dir) / f"{task}_{variant}_run{spec.run}_ep{spec.episode}.mp4")

            with tqdm(total=len(todo), disable=not progress_bar, desc=f"{task}/{variant}", unit="ep") as bar:
                kw = dict(
                    on_episode=on_episode, on_video=on_video, progress=bar, deterministic=deterministic,
                    video_episodes=(lambda s: s.episode in wanted) if video_dir and wanted else None,
                )  # fmt: skip
                if ray not in (None, False):
                    if pool is None:
                        from viola_rl.evaluation.ray_eval import ScenePool

                        pool = ScenePool(
                            ray_agent or agent, task, agent.policy_config.image_size, num_workers,
                            address=ray, proposals=props, render_quality=quality, gpus=ray_gpus,
                        )  # fmt: skip
                    timing[variant] = pool.play(variant, todo, h, seed=seed, **kw)
                else:
                    first_seed = seed + 1000 * list(variants).index(variant) + len(done)
                    timing[variant] = _play_local(
                        agent, task, variant, todo, h, num_workers=num_workers, seed=seed,
                        first_seed=first_seed, props=props, quality=quality,
                        inference_threads=inference_threads, pipeline=pipeline, **kw,
                    )  # fmt: skip
            log.info(
                "%s/%s: %.1f env steps/s with %d %s", task, variant, timing[variant]["steps_per_s"],
                num_workers, "worker(s)" if pool is None else "Ray actor(s)",
            )  # fmt: skip
    finally:
        if pool is not None:
            pool.close()
    summary = summarize(results.episodes, results.header)
    atomic_write_json(results.path.with_suffix(".summary.json"), summary, indent=2, sort_keys=True)
    return {**summary, "timing": timing}
