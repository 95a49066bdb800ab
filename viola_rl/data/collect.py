"""Collect scripted-expert demonstrations into a robomimic-layout HDF5 file (``viola-rl collect``).

How: worker processes (spawn, or Ray actors) each own one env built WITHOUT cameras; attempt ``k`` resets
with a seed from ``(seed, k)``, runs ``drop_first`` unstored zero-motion steps, gripper open (as evaluation
does after reset; the paper dropped the first 5, docs/tasks.md), then the expert until success or the
horizon, recording states, proprio and actions (each demo's ``source``: ``scripted:<expert class>``). Failures
are only counted. A success's images are rendered afterwards from its recorded states (``render="after"``).

Crash safety and resumption: each kept demo is an atomic shard in ``<path>.parts/`` (see
:mod:`viola_rl.data.writer`), each failure an empty ``.fail`` marker; the demos kept are the first
``n_demos`` successful attempts in attempt order, so the result does not depend on timing or on
interruptions. Re-running the same command continues where it stopped.
"""

from __future__ import annotations

import importlib
import json
import logging
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from viola_rl.args import add_common, command_parser
from viola_rl.data.hdf5 import DatasetError, open_dataset, write_shard
from viola_rl.data.validation import validate
from viola_rl.data.writer import DemoWriter
from viola_rl.distributed_ray import add_ray_argument, check_ray
from viola_rl.keys import IMAGE_KEYS, PROPRIO_KEYS
from viola_rl.processes import require_main_guard

log = logging.getLogger(__name__)

__all__ = ["CollectStats", "attempt_seed", "collect_demos", "main"]


@dataclass
class CollectStats:
    """What a collection run did (``attempts``/``failures`` count this run's new attempts only)."""

    path: str
    n_demos: int
    attempts: int = 0
    successes: int = 0
    failures: int = 0
    resumed_demos: int = 0
    steps: int = 0
    sim_s: float = 0.0
    render_s: float = 0.0
    elapsed_s: float = 0.0


def attempt_seed(seed: int, attempt: int) -> int:
    """Deterministic per-attempt env/expert seed, independent of worker timing."""
    return int(np.random.SeedSequence([int(seed), int(attempt)]).generate_state(1)[0])


def _resolve(obj: str | Callable | None, default: str) -> Callable:
    """A callable, or a ``"module:function"`` string (so it can be named on the command line)."""
    spec = obj if obj is not None else default
    if callable(spec):
        return spec
    module, _, name = spec.partition(":")
    if not name:
        raise ValueError(f"expected 'module:function', got {spec!r}")
    return getattr(importlib.import_module(module), name)


# --------------------------------------------------------------------------- worker side
_W: dict[str, Any] = {}


def _init_worker(cfg: dict[str, Any]) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    make_env = _resolve(cfg["env_factory"], "viola_envs:make_task")
    _W["env"] = make_env(
        cfg["task"],
        variant=cfg["variant"],
        image_size=cfg["image_size"],
        controller=cfg["controller"],
        camera_obs=cfg["render"] == "online",
        render_quality=cfg["render_quality"],
    )
    _W["make_expert"] = _resolve(cfg["expert_factory"], "viola_envs.experts:make_expert")
    _W["cfg"] = cfg


def _rollout(env: Any, expert: Any, seed: int, cfg: dict[str, Any]) -> tuple[bool, dict[str, list], int]:
    obs = env.reset(seed=seed)
    hold = np.zeros(env.action_dim)
    hold[-1] = -1.0  # gripper open
    done = False
    for _ in range(cfg["drop_first"]):
        obs, _, terminated, truncated, _ = env.step(hold)
        if terminated or truncated:
            return False, {}, 0
    expert.reset()
    rec: dict[str, list] = {"states": [], "actions": [], "rewards": [], "obs": []}
    success = False
    while not done:
        action = np.clip(np.asarray(expert.act(obs), dtype=np.float64), -1.0, 1.0)
        rec["states"].append(env.get_state())
        rec["obs"].append(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        rec["actions"].append(action)
        rec["rewards"].append(reward)
        done = terminated or truncated
        success = bool(info.get("success", terminated)) and not info.get("sim_failure", False)
    return success, rec, len(rec["actions"])


def _render_after(env: Any, states: list[np.ndarray]) -> dict[str, list[np.ndarray]]:
    frames: dict[str, list[np.ndarray]] = {k: [] for k in IMAGE_KEYS}
    env.set_camera_obs(False)
    for state in states:
        env.reset_to(state)
        images = env.render_obs()
        for k in IMAGE_KEYS:
            frames[k].append(images[k])
    return frames


def _attempt(k: int, store: bool = True) -> dict[str, Any]:
    """Play attempt ``k``; with ``store`` write its shard (or failure marker) here, else return the demo in
    the result (``"demo"``) for the caller to :func:`_store` (a Ray actor on another machine)."""
    env, cfg = _W["env"], _W["cfg"]
    seed = attempt_seed(cfg["seed"], k)
    expert = _W["make_expert"](env, noise=cfg["noise"], seed=seed)
    t0 = time.perf_counter()
    success, rec, steps = _rollout(env, expert, seed, cfg)
    sim_s = time.perf_counter() - t0
    env_args = env.env_args()
    env_args.setdefault("env_kwargs", {})["camera_obs"] = True
    result = {"k": k, "success": success, "steps": steps, "sim_s": sim_s, "render_s": 0.0, "env_args": env_args,
              "stored": store}  # fmt: skip
    if success:
        t1 = time.perf_counter()
        obs = {
            key_: np.stack([o[key_] for o in rec["obs"]]) for key_ in rec["obs"][0]
        }  # images too if online
        if cfg["render"] == "after":
            frames = _render_after(env, rec["states"])
            obs.update({key_: np.stack(v) for key_, v in frames.items()})
        result["render_s"] = time.perf_counter() - t1
        dones = np.zeros(steps, dtype=np.int64)
        dones[-1] = 1
        result["demo"] = {
            "obs": obs,
            "actions": np.asarray(rec["actions"], dtype=np.float32),
            "rewards": np.asarray(rec["rewards"], dtype=np.float64),
            "dones": dones,
            "states": np.stack(rec["states"]),
            "model_file": env.model_xml(),
            "attrs": {"source": f"scripted:{type(expert).__name__}"},
        }
    return _store(Path(cfg["parts_dir"]), result) if store else result


def _store(parts: Path, result: dict[str, Any]) -> dict[str, Any]:
    """Write an attempt's shard (a success) or its empty ``.fail`` marker; the result without its demo."""
    key = f"attempt_{result['k']:08d}"
    demo = result.pop("demo", None)
    if not result["success"]:
        tmp = parts / f"{key}.fail.tmp"
        tmp.write_text(json.dumps({"steps": result["steps"]}))
        os.replace(tmp, parts / f"{key}.fail")
    else:
        write_shard(parts, key, demo, env_args=result["env_args"])
    return result


class _CollectActor:
    """A Ray actor's state for :func:`collect_demos` (``ray=``): one env and expert factory, as a worker."""

    def __init__(self, cfg: dict[str, Any]) -> None:
        _init_worker(cfg)

    def attempt(self, k: int) -> dict[str, Any]:
        return _attempt(k, store=False)  # the driver stores it: the parts folder may be on another machine


class _ProcessPool:
    """The worker processes of :func:`collect_demos`, with :class:`viola_rl.distributed_ray.ActorPool`'s
    interface (``submit``, ``next_result``, ``free``, ``pending``, ``close``)."""

    def __init__(self, cfg: dict[str, Any], workers: int) -> None:
        require_main_guard(f"collect_demos(workers={workers})")
        self.workers, self.running = workers, {}
        spawn = get_context("spawn")
        self.pool = ProcessPoolExecutor(workers, mp_context=spawn, initializer=_init_worker, initargs=(cfg,))

    @property
    def free(self) -> int:
        return self.workers - len(self.running)

    @property
    def pending(self) -> int:
        return len(self.running)

    def submit(self, key: int, method: str, k: int) -> None:
        self.running[self.pool.submit(_attempt, k)] = key

    def next_result(self) -> tuple[int, dict[str, Any]]:
        done, _ = wait(self.running, return_when=FIRST_COMPLETED)
        fut = next(iter(done))
        return self.running.pop(fut), fut.result()

    def close(self) -> None:
        for fut in self.running:  # attempts beyond the first n successes are not needed
            fut.cancel()  # (one already running still finishes; its shard is ignored)
        self.pool.shutdown(wait=True)


def _make_pool(cfg: dict[str, Any], workers: int, ray: str | bool | None) -> Any:
    if ray in (None, False):
        return _ProcessPool(cfg, workers)
    from viola_rl.distributed_ray import ActorPool, connect

    remote = connect(None if ray is True else ray).remote(_CollectActor).options(num_cpus=1, max_restarts=0)
    return ActorPool(lambda: remote.remote(cfg), workers)


# --------------------------------------------------------------------------- main side
def _done_attempts(parts: Path) -> tuple[set[int], set[int]]:
    ok = {int(p.stem.split("_")[1]) for p in parts.glob("attempt_*.hdf5")}
    failed = {int(p.name.split(".")[0].split("_")[1]) for p in parts.glob("attempt_*.fail")}
    return ok, failed


def _finished(ok: set[int], failed: set[int], n: int) -> bool:
    """True when the first n successes in attempt order are known (no lower attempt still pending)."""
    if len(ok) < n:
        return False
    last = sorted(ok)[n - 1]
    return all(i in ok or i in failed for i in range(last))


def _next_needed(ok: set[int], failed: set[int], pending: set[int], n: int, max_attempts: int) -> int | None:
    """The lowest attempt not yet done or running, if it can still be among the first n successes."""
    limit = sorted(ok)[n - 1] if len(ok) >= n else max_attempts
    for k in range(min(limit, max_attempts)):
        if k not in ok and k not in failed and k not in pending:
            return k
    return None


def _check_config(parts: Path, cfg: dict[str, Any]) -> None:
    keys = ("task", "variant", "seed", "noise", "image_size", "controller", "drop_first", "color_aug",
            "render_quality")  # fmt: skip
    mine = {k: cfg[k] for k in keys}
    cfg_file = parts / "collect.json"
    if cfg_file.exists():
        old = json.loads(cfg_file.read_text())
        diff = {k: (old.get(k), v) for k, v in mine.items() if old.get(k) != v}
        if diff:
            raise ValueError(
                f"{parts} holds a collection with other settings {diff} (old, new); "
                "use the same settings to resume, or delete that folder to start over"
            )
    else:
        tmp = cfg_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(mine))
        os.replace(tmp, cfg_file)


def _existing(path: Path, n_demos: int) -> bool:
    if not path.exists():
        return False
    with open_dataset(path) as f:
        have = len([k for k in f["data"].keys() if k.startswith("demo_")])
    if have != n_demos:
        raise DatasetError(
            f"{path} already exists with {have} demos (asked for {n_demos}); delete it or pick another path"
        )
    return True


def _run_pool(
    cfg: dict[str, Any], stats: CollectStats, max_attempts: int, workers: int, ray: str | bool | None = None
) -> dict[str, Any] | None:
    """Deal the needed attempts to the workers (local processes, or Ray actors with ``ray``) until the first
    ``n_demos`` successes are known. An attempt's result is counted once, when it arrives (a Ray actor that
    dies mid-attempt has its attempt re-dealt; the attempt's seed, so its demo, stays the same)."""
    from tqdm import tqdm

    parts = Path(cfg["parts_dir"])
    ok, failed = _done_attempts(parts)
    stats.resumed_demos = len(ok)
    pending: set[int] = set()
    env_args = None
    pool = _make_pool(cfg, workers, ray)  # first: a script without a main guard is told before any output
    bar = tqdm(
        total=stats.n_demos, initial=min(len(ok), stats.n_demos), unit="demo", desc=f"collect {cfg['task']}"
    )
    try:
        while not _finished(ok, failed, stats.n_demos):
            while pool.free > 0:
                k = _next_needed(ok, failed, pending, stats.n_demos, max_attempts)
                if k is None:
                    break
                pool.submit(k, "attempt", k)
                pending.add(k)
            if not pending:
                raise RuntimeError(
                    f"only {len(ok)} of {stats.n_demos} demos succeeded within max_attempts={max_attempts} "
                    f"({len(failed)} failures); raise max_attempts or lower the expert noise. Re-running resumes."
                )
            k, r = pool.next_result()
            pending.discard(k)
            if not r.pop("stored"):
                r = _store(parts, r)  # a Ray actor's attempt: the driver writes it
            env_args = r["env_args"]
            stats.attempts += 1
            stats.steps += r["steps"]
            stats.sim_s += r["sim_s"]
            stats.render_s += r["render_s"]
            (ok if r["success"] else failed).add(r["k"])
            stats.successes += int(r["success"])
            stats.failures += int(not r["success"])
            bar.n = min(len(ok), stats.n_demos)
            bar.set_postfix(success=len(ok), failed=len(failed))
            bar.refresh()
    finally:
        pool.close()
        bar.close()
    return env_args


def collect_demos(
    task: str,
    n_demos: int,
    path: str | os.PathLike,
    *,
    variant: str = "canonical",
    workers: int = 2,
    image_size: int = 128,
    controller: str = "OSC_POSITION",
    noise: float = 0.0,
    seed: int = 0,
    drop_first: int = 5,
    color_aug: bool = True,
    render: str = "after",
    max_attempts: int | None = None,
    expert_factory: str | Callable | None = None,
    env_factory: str | Callable | None = None,
    render_quality: str = "fast",
    ray: str | bool | None = None,
) -> CollectStats:
    """Collect ``n_demos`` successful expert demonstrations into ``path`` (resumable, crash-safe).

    ``expert_factory(env, noise=, seed=)`` defaults to ``viola_envs.experts.make_expert`` and
    ``env_factory(task, variant=, image_size=, controller=, camera_obs=, render_quality=)`` to
    ``viola_envs.make_task``;
    both may be ``"module:function"`` strings (they must be importable by the spawned workers).
    ``max_attempts`` (default ``3 * n_demos + 10``) bounds the attempt indices tried overall.
    ``ray``: ``workers`` Ray actors instead of local processes (True: a local cluster or ``RAY_ADDRESS``'s; a
    string: the cluster's address); they send each demo back and this process writes it, so the demos are the
    ones a local run keeps for the same seed.
    """
    if n_demos < 1:
        raise ValueError(f"n_demos must be >= 1, got {n_demos}")
    if render not in ("after", "online"):
        raise ValueError(f"render must be 'after' or 'online', got {render!r}")
    path = Path(path)
    stats = CollectStats(path=str(path), n_demos=n_demos)
    t0 = time.perf_counter()
    if _existing(path, n_demos) and not Path(f"{path}.parts").exists():
        log.info("%s already holds %d demos; nothing to do", path, n_demos)
        stats.resumed_demos = n_demos
        return stats
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = DemoWriter(path)
    cfg = dict(
        task=task, variant=variant, image_size=image_size, controller=controller, noise=float(noise), seed=int(seed),
        drop_first=int(drop_first), color_aug=bool(color_aug), render=render, parts_dir=str(writer.parts_dir),
        expert_factory=expert_factory, env_factory=env_factory, render_quality=render_quality,
    )  # fmt: skip
    _check_config(writer.parts_dir, cfg)
    max_attempts = max_attempts if max_attempts is not None else 3 * n_demos + 10
    env_args = _run_pool(cfg, stats, max_attempts, max(1, workers), ray)
    ok, _ = _done_attempts(writer.parts_dir)
    keys = [f"attempt_{k:08d}" for k in sorted(ok)[:n_demos]]
    writer.env_args = env_args
    writer.finalize(keys=keys, color_aug=color_aug, seed=seed)
    validate(path, [*PROPRIO_KEYS, *IMAGE_KEYS])
    stats.elapsed_s = time.perf_counter() - t0
    log.info("collected %s", stats)
    return stats


def main(argv: Sequence[str] | None = None) -> int:
    """``viola-rl collect --task TASK --demos N --dataset PATH [options]``."""
    p = command_parser("viola-rl collect", __doc__.split("\n\n")[0])
    add_common(
        p, "task", "dataset", "variant", "workers", "seed",
        task={"required": True, "help": "task whose scripted expert is recorded"},
        dataset={"required": True, "help": "HDF5 file to write (robomimic layout); re-running resumes it"},
        variant={"help": "task variant the demonstrations are collected in"},
        workers={"help": "worker processes, one environment each"},
        seed={"help": "base seed: attempt k resets with a seed derived from (seed, k)"},
    )  # fmt: skip
    p.add_argument("--demos", type=int, default=50, help="successful demonstrations to keep")
    p.add_argument("--image-size", type=int, default=128, help="camera image side in pixels (square images)")
    p.add_argument("--controller", default="OSC_POSITION", choices=("OSC_POSITION", "OSC_POSE"),
                   help="robosuite controller the actions are recorded for")  # fmt: skip
    p.add_argument("--noise", type=float, default=0.0,
                   help="std of Gaussian noise on the expert's actions (action units, in [-1, 1])")  # fmt: skip
    p.add_argument("--drop-first", type=int, default=5,
                   help="zero-motion steps after each reset, run but not stored (the paper dropped 5)")  # fmt: skip
    p.add_argument(
        "--no-color-aug", action="store_true", help="skip the per-demo colour jitter of the images"
    )
    p.add_argument(
        "--render", choices=("after", "online"), default="after",
        help="after: render a success's images afterwards from its recorded states (no rendering wasted on "
        "failures); online: render during the episode",
    )  # fmt: skip
    p.add_argument(
        "--render-quality", choices=("fast", "full"), default="fast",
        help="fast: decimated visual meshes (physics unchanged); full: robosuite's meshes",
    )  # fmt: skip
    p.add_argument("--max-attempts", type=int, default=None,
                   help="bound on the attempts tried in all (default: 3 * demos + 10)")  # fmt: skip
    p.add_argument("--expert", default=None,
                   help="expert factory as module:function (default: viola_envs.experts.make_expert)")  # fmt: skip
    p.add_argument("--env-factory", default=None,
                   help="environment factory as module:function (default: viola_envs.make_task)")  # fmt: skip
    add_ray_argument(p, "run the --workers as Ray actors on the cluster at ADDRESS (alone: a local cluster)")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    check_ray(a.ray, "viola-rl collect")
    stats = collect_demos(
        a.task, a.demos, a.dataset, variant=a.variant, workers=a.workers, image_size=a.image_size,
        controller=a.controller, noise=a.noise, seed=a.seed, drop_first=a.drop_first,
        color_aug=not a.no_color_aug, render=a.render, max_attempts=a.max_attempts,
        expert_factory=a.expert, env_factory=a.env_factory, render_quality=a.render_quality, ray=a.ray,
    )  # fmt: skip
    log.info("stats: %s", json.dumps(asdict(stats)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
