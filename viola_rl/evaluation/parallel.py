"""Parallel, resumable evaluation on the fixed initial states (the paper's protocol).

::

    from viola_rl import VIOLA
    from viola_rl.evaluation.parallel import evaluate_parallel
    agent = VIOLA.load("sorting_viola.pt")
    summary = evaluate_parallel(agent, "sorting", variants=["canonical", "placement"], runs=[0, 1, 2],
                                episodes=100, results_path="results/eval/sorting_viola.jsonl", num_workers=2)

    viola-rl eval sorting_viola.pt --variants canonical,placement --runs 0,1,2 --episodes 100 --workers 2

Protocol (TASKS.md): episode ``e`` of run ``r`` starts from the stored scene ``(r, e)`` of
:mod:`viola_envs.initial_states`; after the reset, :data:`~viola_rl.evaluation.rollout.WARMUP_STEPS` zero-motion
steps with the gripper open; then the policy acts (sampled from its GMM unless ``deterministic``) until success or
``horizon`` policy steps (default: the task's evaluation horizon for the variant; the simulator's own horizon is
set to ``horizon + warm-up`` so it never cuts an episode first).

Parallelism: the environments of one variant run in a TorchRL :class:`~torchrl.envs.ParallelEnv` (a
:class:`~torchrl.envs.SerialEnv` for one worker). The policy is queried once per step for all workers
(``agent.predict`` is batched over environments and keeps one history per worker). Workers that finished their
episodes are left out of the step (``"_step"`` mask) and single workers are reset through ``"_reset"``.
A collector is not used because it owns the policy call and the reset, and the protocol needs both per worker
(warm-up phase, episode bookkeeping, a per-worker list of scenes).

Scenes reach the workers through ``make_env(initial_states=...)``: ParallelEnv does not forward extra reset
entries, so each worker gets, at construction, the ordered list of the scenes it will play (the remaining
``(run, episode)`` pairs dealt round-robin) and every reset takes the next one.

Results file (JSONL): a ``{"type": "header", ...}`` line (model, its policy and training configuration, the
ablation switches), then one ``{"type": "episode", ...}`` line per finished episode, each written with flush +
fsync. On restart, finished ``(variant, run, episode)`` triples are skipped, so an interrupted evaluation resumes
where it stopped (a torn last line is cut off first). The summary (success mean +- std over runs, per variant)
is computed from the file, so it covers resumed episodes too; it is also written next to it as
``<name>.summary.json``.

What repeats and what does not: the scenes do, the sampled actions do not. The GMM samples come from torch's
global generator, seeded once per call from ``seed``, the variant and the number of episodes already done, and
the draws are shared by the workers that step together; a re-run or a resumed run therefore plays the same
scenes with other draws. Measured on Sorting Canonical (checkpoint 5cf5ad35…, scenes 0-49, horizon 600): two
evaluations of the same checkpoint agreed on 41 of 50 episode outcomes (34 and 35 successes). Compare models
on the same scenes with paired statistics (:mod:`viola_rl.evaluation.stats`), not episode by episode.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from viola_rl.atomic import atomic_path, atomic_write_json
from viola_rl.envs import check_render_quality
from viola_rl.evaluation.rollout import WARMUP_STEPS, write_video
from viola_rl.evaluation.splits import split_of

__all__ = [
    "ABLATION_FLAGS",
    "EpisodeSpec",
    "RandomPolicy",
    "ResultsFile",
    "evaluate_parallel",
    "results_header",
    "restore_results",
    "method_label",
    "model_record",
    "run_episodes",
    "summarize",
]

log = logging.getLogger(__name__)

OBS_KEYS = ("agentview_image", "robot0_eye_in_hand_image", "robot0_joint_pos", "robot0_gripper_qpos")
#: PolicyConfig switches of the ablation ladder (MODEL.md), recorded with every result.
ABLATION_FLAGS = ("temporal_window", "temporal_code", "region_visual", "region_position", "random_erasing")
METHOD_NAMES = {"viola": "VIOLA", "patch": "VIOLA-Patch", "bc": "BC", "bc_rnn": "BC-RNN"}
#: policies the trainer applies random erasing to (viola_rl.agents.viola.VIOLA._make_trainer).
ERASING_POLICIES = ("viola", "patch")


# ---------------------------------------------------------------------------- model description
def method_label(policy: str, ablation: dict[str, bool]) -> str:
    """Paper name of a method: ``VIOLA``, ``VIOLA-Patch``, ``BC``, ``BC-RNN``; a VIOLA with ablation switches
    off is named after them, e.g. ``VIOLA -random_erasing -region_position``."""
    name = METHOD_NAMES.get(policy, policy)
    if policy not in ERASING_POLICIES:
        return name
    off = [f"-{k}" for k in ABLATION_FLAGS if not ablation.get(k, True)]
    return " ".join([name, *off])


def _file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def model_record(agent: Any, model_path: str | os.PathLike | None = None, method: str | None = None) -> dict:
    """What the results file records about the policy: policy kind, method label, ablation switches (from the
    policy configuration the checkpoint stores), both configurations and the checkpoint's sha256 (the key that
    keeps two models out of one results file)."""
    # an OnlineFinetuner acts with its BC agent's policy (plus its RL actor and critics): the policy kind and
    # the training configuration are the BC agent's, the online configuration is recorded beside them
    base = getattr(agent, "bc", agent)
    policy_config = dataclasses.asdict(base.policy_config)
    train_config = base.config.to_dict()
    policy = train_config["policy"]
    ablation = {k: bool(policy_config[k]) for k in ABLATION_FLAGS}
    # the trainer erases only for VIOLA and VIOLA-Patch, whatever the (recorded-only) config flag says
    ablation["random_erasing"] = bool(train_config.get("random_erasing", True)) and policy in ERASING_POLICIES
    if model_path is not None:
        model_id = _file_sha256(model_path)
    else:  # an unsaved agent, or a fine-tuner (its checkpoint is a folder): hash the weights it acts with
        weights = agent.weights() if base is not agent else agent.policy.state_dict()
        h = hashlib.sha256()
        for k, v in sorted(weights.items()):
            h.update(k.encode())
            h.update(v.detach().cpu().contiguous().numpy().tobytes())
        model_id = h.hexdigest()
    online = {} if base is agent else {"online_config": agent.config.to_dict()}
    if base is not agent and method is None:
        method = f"{method_label(policy, ablation)} + {agent.config.method}"
    return {
        **online,
        "model": None if model_path is None else str(model_path),
        "model_sha256": model_id,
        "policy": policy,
        "method": method or method_label(policy, ablation),
        "ablation": ablation,
        "policy_config": json.loads(json.dumps(policy_config, default=list)),
        "train_config": json.loads(json.dumps(train_config, default=list)),
    }


# ---------------------------------------------------------------------------- results file
class ResultsFile:
    """Append-only JSONL results of one model: a header line, then one line per episode (flush + fsync)."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.header: dict | None = None
        self.episodes: list[dict] = []
        self._read()

    def _read(self) -> None:
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        good = 0
        foreign: dict[str, int] = {}
        for line in data.splitlines(keepends=True):
            if not line.endswith(b"\n"):
                break
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                break
            good += len(line)
            if rec.get("type") == "header" and self.header is None:
                self.header = rec
            elif rec.get("type") == "episode":
                # another process appending to this path with another model (a folder moved under a running
                # evaluation): its episodes are not this model's, so they neither count nor mark scenes done
                sha, own = rec.get("model_sha256"), (self.header or {}).get("model_sha256")
                if sha is not None and own is not None and sha != own:
                    foreign[sha] = foreign.get(sha, 0) + 1
                    continue
                self.episodes.append(rec)
        for sha, n in foreign.items():
            log.warning(
                "%s: %d episode(s) of another model (model_sha256 %s…) ignored; the header's model is %s…",
                self.path, n, sha[:12], self.header["model_sha256"][:12],
            )  # fmt: skip
        if good < len(data):
            log.warning(
                "%s: cutting a torn last line (%d bytes) left by an interrupted run",
                self.path,
                len(data) - good,
            )
            with open(self.path, "r+b") as f:
                f.truncate(good)
                f.flush()
                os.fsync(f.fileno())

    def done(self) -> set[tuple[str, int, int]]:
        return {(r["variant"], int(r["run"]), int(r["episode"])) for r in self.episodes}

    def start(self, header: dict) -> None:
        """Write the header, or check that the file belongs to the same model and task."""
        if self.header is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.header = {"type": "header", **header}
            self._append(self.header)
            return
        # files written before the header recorded the action mode lack "deterministic": not checked there
        keys = (
            ("model_sha256", "task", "deterministic")
            if "deterministic" in self.header
            else ("model_sha256", "task")
        )
        for key in keys:
            if self.header.get(key) != header.get(key):
                raise ValueError(
                    f"{self.path} holds results of {key}={self.header.get(key)!r}, not {header.get(key)!r}; "
                    f"give another --results file (or delete this one to start over)"
                )

    def add(self, record: dict) -> None:
        rec = {"type": "episode", **record}
        self._append(rec)
        self.episodes.append(rec)

    def _append(self, record: dict) -> None:
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(json.dumps(record, sort_keys=True) + "\n")
            f.flush()
            os.fsync(f.fileno())


def results_header(
    agent: Any,
    task: str,
    deterministic: bool = False,
    model_path: str | os.PathLike | None = None,
    method: str | None = None,
) -> dict:
    """The header :func:`evaluate_parallel` writes (and checks) at the top of a results file."""
    return {"task": task, "deterministic": bool(deterministic), **model_record(agent, model_path, method)}


def restore_results(
    path: str | os.PathLike,
    agent: Any,
    episodes: Iterable[dict],
    *,
    task: str,
    deterministic: bool = False,
    model_path: str | os.PathLike | None = None,
    method: str | None = None,
) -> int:
    """Put episode records kept elsewhere (a committed results JSON, another machine's file) back into the
    results file of ``agent``, so that :func:`evaluate_parallel` resumes after them instead of replaying them.

    Every record must come from this very model (same ``model_sha256`` as ``agent`` / ``model_path``) and
    task; otherwise nothing is written and a ValueError says whose results they are. Records already in the
    file are kept once; the file is rewritten atomically (a kill leaves the old file or the new one). Returns
    how many episodes were added.
    """
    header = results_header(agent, task, deterministic, model_path, method)
    records = [dict(r) for r in episodes]
    for r in records:
        for key in ("model_sha256", "task"):
            if r.get(key) != header[key]:
                raise ValueError(
                    f"episode {r.get('variant')}/run {r.get('run')}/{r.get('episode')} is from {key}="
                    f"{r.get(key)!r}, not {header[key]!r} ({model_path or 'the given agent'}): those results "
                    "belong to another model; evaluate this one afresh (or rebuild the model they came from)"
                )
    results = ResultsFile(path)
    results.start(header)  # a file of another model raises here
    done = results.done()
    added = []
    for r in records:
        key = (r["variant"], int(r["run"]), int(r["episode"]))
        if key not in done:
            done.add(key)
            added.append({**r, "type": "episode"})
    if not added:
        return 0
    lines = [results.header, *results.episodes, *added]
    with atomic_path(results.path) as tmp, open(tmp, "w", encoding="utf-8") as f:
        f.write("".join(json.dumps(rec, sort_keys=True) + "\n" for rec in lines))
        f.flush()
        os.fsync(f.fileno())
    return len(added)


def summarize(episodes: Iterable[dict], header: dict | None = None) -> dict[str, Any]:
    """Per variant: success rate per run, then mean +- std (population std, ``ddof=0``) over runs."""
    by_variant: dict[str, dict[int, list[bool]]] = {}
    lengths: dict[str, list[int]] = {}
    for r in episodes:
        by_variant.setdefault(r["variant"], {}).setdefault(int(r["run"]), []).append(bool(r["success"]))
        lengths.setdefault(r["variant"], []).append(int(r["length"]))
    variants = {}
    for variant, runs in sorted(by_variant.items()):
        rates = {run: float(np.mean(s)) for run, s in sorted(runs.items())}
        values = np.array(list(rates.values()))
        variants[variant] = {
            "success_mean": float(values.mean()),
            "success_std": float(values.std()),
            "runs": {str(k): v for k, v in rates.items()},
            "episodes_per_run": {str(k): len(s) for k, s in sorted(runs.items())},
            "mean_length": float(np.mean(lengths[variant])),
        }
    head = {k: header[k] for k in ("task", "method", "policy", "ablation", "model") if header and k in header}
    return {**head, "variants": variants}


# ---------------------------------------------------------------------------- the rollout loop
@dataclass(frozen=True)
class EpisodeSpec:
    """One episode to play: stored scene ``(run, episode)`` with its flat state and camera-pose index."""

    run: int
    episode: int
    state: np.ndarray = field(repr=False)
    episode_index: int


class RandomPolicy:
    """Uniform actions in [-1, 1]: the env-only reference for throughput (no inference)."""

    def __init__(self, action_dim: int, seed: int = 0) -> None:
        self.action_dim, self.rng = action_dim, np.random.default_rng(seed)

    def predict(self, observation, state=None, episode_start=None, deterministic=False):  # noqa: ANN001
        n = observation.batch_size[0]
        return self.rng.uniform(-1, 1, (n, self.action_dim)).astype(np.float32), state


def summary_line(s: dict) -> str:
    """A variant's summary (:func:`summarize`) in words: ``mean +- std`` over runs, or the one run's rate (one
    run has no spread to show)."""
    n, runs = sum(s["episodes_per_run"].values()), len(s["runs"])
    episodes = f"{n} episode{'' if n == 1 else 's'}"
    if runs == 1:
        return f"success {100 * s['success_mean']:.1f} % (1 run, {episodes})"
    return f"success {100 * s['success_mean']:.1f} +- {100 * s['success_std']:.1f} % over {runs} runs, {episodes}"


def _deal(specs: Sequence[EpisodeSpec], n: int) -> list[list[EpisodeSpec]]:
    return [list(specs[i::n]) for i in range(min(n, len(specs)))]


def spin_wait_default(num_workers: int) -> bool:
    """Whether ``ParallelEnv`` should use its shared-memory buffers, whose parent process busy-polls the
    workers' done flags while they step (torchrl >= 0.12; cheaper than a syscall when the parent has a core
    of its own). With no core to spare the poll competes with the workers it waits for: on the 2-core
    machine with 2 workers it cut env-only throughput from 45.9 to 34.5 env steps/s
    (``results/eval_throughput.md``). So: only when there are more CPUs than workers."""
    return (os.cpu_count() or 1) > num_workers


def _make_batched_env(env_fns: list[Callable], threads: int, spin_wait: bool | None = None):
    from torchrl.envs import ParallelEnv, SerialEnv

    # metadata_from_workers: the workers' envs report their specs, so the main process builds no extra env
    # (each worker's create_env_fn differs by its scene list, which would otherwise mean one build per worker)
    if len(env_fns) == 1:
        return SerialEnv(1, env_fns)  # (SerialEnv has no metadata_from_workers: one extra build)
    # use_buffers=False: results come back through the pipes and the parent blocks on them (select) instead of
    # spinning; the observations are small (two 64-128 px frames), so the copies cost little
    use_buffers = spin_wait_default(len(env_fns)) if spin_wait is None else spin_wait
    return ParallelEnv(
        len(env_fns), env_fns, num_threads=threads, num_sub_threads=1, mp_start_method="spawn",
        metadata_from_workers=True, use_buffers=use_buffers,
    )  # fmt: skip


@dataclass
class _Worker:
    queue: list[EpisodeSpec]
    spec: EpisodeSpec | None = None
    warm: int = 0
    steps: int = 0
    frames: list[np.ndarray] | None = None


def _obs(td: TensorDictBase) -> TensorDictBase:
    return td.select(*OBS_KEYS, "proposals", strict=False).clone()


def run_episodes(
    policy: Any,
    env_fns: list[Callable],
    queues: list[list[EpisodeSpec]],
    *,
    horizon: int,
    on_episode: Callable[[EpisodeSpec, dict], None],
    deterministic: bool = False,
    warmup_steps: int = WARMUP_STEPS,
    video_episodes: Callable[[EpisodeSpec], bool] | None = None,
    on_video: Callable[[EpisodeSpec, list[np.ndarray]], None] | None = None,
    progress: Any = None,
    inference_threads: int | None = None,
    spin_wait: bool | None = None,
) -> dict[str, float]:
    """Play every worker's queue of scenes in lock step; ``env_fns[i]`` must build an env whose successive
    resets walk ``queues[i]`` in order. ``on_episode(spec, record)`` is called as each episode ends. Returns
    timing: env steps (warm-up included), loop seconds (env construction excluded) and steps/s.

    ``inference_threads``: torch threads of this process (default: its current count, i.e. every core). The
    workers wait while the policy runs, so the policy can use every core: 22.6 ms per batched VIOLA step with 2
    threads against 29.2 ms with 1 on the 2-core machine on 2026-12-14, 30.8 against 36.2 on a slower host on
    2026-12-16 (``results/eval_throughput.md``). Lower it when other
    jobs share the machine: OpenMP threads that must share a core with other busy processes slow down by an
    order of magnitude or more.
    ``spin_wait``: see :func:`spin_wait_default`."""
    t_build = time.perf_counter()
    threads = torch.get_num_threads() if inference_threads is None else int(inference_threads)
    env = _make_batched_env(env_fns, threads, spin_wait)
    torch.set_num_threads(threads)
    n = len(env_fns)
    workers = [_Worker(list(q)) for q in queues]
    zero = torch.zeros(n, env.action_spec.shape[-1])
    zero[:, -1] = -1.0  # gripper open
    state, total = None, 0
    try:
        cur = _obs(env.reset())
        build_s = time.perf_counter() - t_build
        t0 = time.perf_counter()
        for w in workers:
            _begin(w, video_episodes)
        while any(w.spec is not None for w in workers):
            active = torch.tensor([w.spec is not None for w in workers])
            action, state = _actions(policy, cur, workers, state, zero, warmup_steps, deterministic)
            td = cur.clone().set("action", action).set("_step", active)
            nxt = env.step(td).get("next")
            total += int(active.sum())
            reset = torch.zeros(n, dtype=torch.bool)
            for i in active.nonzero().flatten().tolist():
                record = _advance(workers[i], nxt[i], warmup_steps, horizon)
                if record is not None:
                    on_episode(workers[i].spec, record)
                    if workers[i].frames and on_video is not None:
                        on_video(workers[i].spec, workers[i].frames)
                    if progress is not None:
                        progress.update(1)
                    reset[i] = bool(workers[i].queue)
                    workers[i].spec = None
            cur[active] = _obs(nxt[active])
            if reset.any():
                out = env.reset(TensorDict({"_reset": reset[:, None]}, batch_size=[n]))
                cur[reset] = _obs(out[reset])
                for i in reset.nonzero().flatten().tolist():
                    _begin(workers[i], video_episodes)
        seconds = time.perf_counter() - t0
    finally:
        if not env.is_closed:
            env.close(raise_if_closed=False)
    return {
        "env_steps": total,
        "seconds": seconds,
        "steps_per_s": total / max(seconds, 1e-9),
        "build_s": build_s,
    }


def _actions(policy, cur, workers, state, zero, warmup_steps, deterministic):  # noqa: ANN001, ANN202
    """One batched policy call for all workers; warm-up workers get the zero-motion, gripper-open action.

    Workers still warming up (or idle) are in the batch too (their actions are discarded), so the batch keeps
    its size and every worker keeps its history slot; the first policy step of an episode restarts it."""
    acting = torch.tensor([w.spec is not None and w.warm >= warmup_steps for w in workers])
    action = zero.clone()
    if acting.any():
        starts = np.array([w.spec is not None and w.warm == warmup_steps and w.steps == 0 for w in workers])
        act, state = policy.predict(cur, state=state, episode_start=starts, deterministic=deterministic)
        action[acting] = torch.as_tensor(np.asarray(act), dtype=torch.float32)[acting]
    for i, w in enumerate(workers):
        if w.frames is not None and acting[i]:
            # copy: `cur` is overwritten in place every step, a view would end up holding the last frame only
            w.frames.append(cur["agentview_image"][i].numpy().copy())
    return action, state


def _begin(w: _Worker, video_episodes: Callable[[EpisodeSpec], bool] | None) -> None:
    if not w.queue:
        return
    w.spec, w.warm, w.steps = w.queue.pop(0), 0, 0
    w.frames = [] if video_episodes is not None and video_episodes(w.spec) else None


def _advance(w: _Worker, nxt: TensorDictBase, warmup_steps: int, horizon: int) -> dict | None:
    """Count the step; the episode's record when it ended, else None."""
    success = bool(nxt["success"].item() or nxt["terminated"].item())
    failure = bool(nxt["sim_failure"].item())
    if w.warm < warmup_steps:
        w.warm += 1
    else:
        w.steps += 1
    if success or failure or bool(nxt["truncated"].item()) or w.steps >= horizon:
        return {"success": success, "length": w.steps, "sim_failure": failure}
    return None


# ---------------------------------------------------------------------------- the evaluation
def _scenes(task: str, variant: str, runs: Sequence[int], episodes: int | Sequence[int]) -> list[EpisodeSpec]:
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


def _env_with_proposals(make: Callable, proposal_module: torch.nn.Module, k: int) -> Any:
    """``make()`` with :class:`viola_rl.envs.ProposalTransform` running ``proposal_module`` on every frame."""
    from torchrl.envs import TransformedEnv

    from viola_rl.envs import ProposalTransform

    return TransformedEnv(make(), ProposalTransform(proposal_module, k))


def _env_fn(
    task: str,
    variant: str,
    image_size: int,
    horizon: int,
    queue: list[EpisodeSpec],
    proposal_module: torch.nn.Module | None = None,
    num_proposals: int | None = None,
    render_quality: str = "fast",
    **env_kwargs: Any,
) -> Callable:
    """The worker's env factory; with ``proposal_module`` the worker also proposes the boxes of every frame (so
    the proposal network runs in the env workers, one frame each, instead of in the policy's process).
    ``env_kwargs`` go to :func:`viola_rl.envs.make_env` (e.g. ``fast_controller``)."""
    from viola_envs.initial_states import InitialStates
    from viola_rl.envs import make_env

    scenes = InitialStates(
        task,
        variant,
        np.stack([s.state for s in queue])[None],
        np.array([[s.episode_index for s in queue]], dtype=np.int64),
        np.zeros((1, len(queue)), dtype=np.int64),
    )
    make = functools.partial(
        make_env, task, variant, image_size=image_size, proprio_keys=OBS_KEYS[2:], initial_states=scenes,
        horizon=horizon, render_quality=render_quality, **env_kwargs,
    )  # fmt: skip
    if proposal_module is None:
        return make
    if num_proposals is None:
        raise ValueError("_env_fn: proposal_module needs num_proposals (K)")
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
    render_quality: str | None = None,
    allow_render_mismatch: bool = False,
) -> dict[str, Any]:
    """Evaluate ``agent`` (a :class:`viola_rl.VIOLA`) on the stored scenes; resumable (see the module doc).

    ``render_quality``: of the envs (default: the one the agent's demos were rendered with, ``"fast"`` if it
    does not say); another one than the agent's is refused unless ``allow_render_mismatch``.

    ``episodes``: the first N scenes of each run, or explicit scene ids. ``horizon``: policy steps (default:
    TASKS.md's per variant). ``video_episodes``: scene ids whose agentview frames go to
    ``video_dir/<task>_<variant>_run<r>_ep<e>.mp4``. ``proposals_in_workers``: a policy that reads object
    proposals gets them from its own proposal module run inside each env worker (see :func:`worker_proposals`)
    rather than in this process between env steps. Off by default: on the 2-core machine the measurements
    disagree (21.8 against 26.5 env steps/s in the first, 31.3 against 29.9 in a two-round one on 2026-12-14,
    24.1 against 22.2 in the committed one of 2026-12-16, ``results/eval_throughput.md``), and it moves the
    proposal network off the policy's device.
    ``inference_threads``: see :func:`run_episodes`. Returns :func:`summarize` of the whole results file, plus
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
    for variant in variants:
        todo = [s for s in _scenes(task, variant, runs, episodes) if (variant, s.run, s.episode) not in done]
        if not todo:
            log.info("%s/%s: all episodes already in %s", task, variant, results.path)
            continue
        h = task_horizon(task, variant) if horizon is None else int(horizon)
        queues = _deal(todo, num_workers)
        fns = [
            _env_fn(
                task,
                variant,
                agent.policy_config.image_size,
                h + WARMUP_STEPS,
                q,
                *(props or (None, None)),
                render_quality=quality,
            )
            for q in queues
        ]
        torch.manual_seed(seed + 1000 * list(variants).index(variant) + len(done))

        def on_episode(spec: EpisodeSpec, rec: dict, variant: str = variant, h: int = h) -> None:
            results.add(
                {"task": task, "variant": variant, "run": spec.run, "split": split_of(spec.run),
                 "episode": spec.episode,
                 "episode_index": spec.episode_index, "horizon": h, "method": header["method"],
                 "model_sha256": header["model_sha256"], "ablation": header["ablation"], **rec}
            )  # fmt: skip

        def on_video(spec: EpisodeSpec, frames: list[np.ndarray], variant: str = variant) -> None:
            write_video(frames, Path(video_dir) / f"{task}_{variant}_run{spec.run}_ep{spec.episode}.mp4")

        with tqdm(total=len(todo), disable=not progress_bar, desc=f"{task}/{variant}", unit="ep") as bar:
            timing[variant] = run_episodes(
                agent, fns, queues, horizon=h, on_episode=on_episode, deterministic=deterministic,
                video_episodes=(lambda s: s.episode in wanted) if video_dir and wanted else None,
                on_video=on_video, progress=bar, inference_threads=inference_threads,
            )  # fmt: skip
        log.info(
            "%s/%s: %.1f env steps/s with %d workers", task, variant, timing[variant]["steps_per_s"], len(fns)
        )
    summary = summarize(results.episodes, results.header)
    atomic_write_json(results.path.with_suffix(".summary.json"), summary, indent=2, sort_keys=True)
    return {**summary, "timing": timing}
