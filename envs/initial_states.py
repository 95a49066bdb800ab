"""Fixed evaluation scenes: 3 runs x 100 initial configurations per task and variant.

Every method is evaluated on the same scenes. Scene ``(run, episode)`` of ``(task, variant)`` is the state
right after ``TaskEnv.reset(seed=episode_seed(task, variant, run, episode), episode_index=episode)``, so the
sets are reproducible from seeds alone; they are also shipped as compressed ``.npz`` files in
``viola_envs/initial_states/`` with a ``manifest.json`` (state size, library versions, sha256 of each file),
because scene sampling can change with robosuite/MuJoCo versions while stored states do not.

Python::

    from viola_envs import initial_states
    scenes = initial_states.load("sorting", "canonical")   # states (3, 100, S) float64, episode_index (3, 100)
    obs = env.reset(initial_state=scenes.states[0, 7], episode_index=int(scenes.episode_index[0, 7]))

Command line::

    viola-rl initial-states generate --tasks sorting --variants all
    viola-rl initial-states verify --tasks sorting --variants canonical --run 0
    viola-rl initial-states info

(``python -m viola_envs.initial_states ...`` is the same command without viola_rl installed.)
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import logging
import sys
import zipfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from viola_envs.core import TASKS, VARIANTS, TaskEnv, make_task

from .atomic import atomic_write_bytes

logger = logging.getLogger(__name__)

__all__ = [
    "DATA_DIR",
    "N_EPISODES",
    "N_RUNS",
    "InitialStates",
    "as_initial_states",
    "episode_seed",
    "generate",
    "load",
    "main",
    "save",
]

N_RUNS = 3
N_EPISODES = 100
DATA_DIR = Path(__file__).resolve().parent / "initial_states"
MANIFEST = "manifest.json"
FORMAT_VERSION = 1
_REGENERATE = "viola-rl initial-states generate --tasks {task} --variants {variant}"
_state_dims: dict[tuple[str, str], int] = {}


@dataclass(frozen=True)
class InitialStates:
    """Stored scenes of one task and variant.

    Attributes:
        task, variant: what the scenes are for.
        states: ``(runs, episodes, S)`` float64 flat MuJoCo states (``TaskEnv.get_state()``).
        episode_index: ``(runs, episodes)`` int64, the episode number passed to ``reset`` (camera pose).
        seeds: ``(runs, episodes)`` int64, the seeds the scenes were sampled with.
    """

    task: str
    variant: str
    states: np.ndarray
    episode_index: np.ndarray
    seeds: np.ndarray

    @property
    def state_dim(self) -> int:
        return int(self.states.shape[-1])

    def run(self, run: int) -> InitialStates:
        """The scenes of one run (shapes ``(1, episodes, ...)``)."""
        if not 0 <= run < self.states.shape[0]:
            raise IndexError(
                f"run {run} out of range: {self.task}/{self.variant} has {self.states.shape[0]} runs"
            )
        sl = slice(run, run + 1)
        return InitialStates(self.task, self.variant, self.states[sl], self.episode_index[sl], self.seeds[sl])


def episode_seed(task: str, variant: str, run: int, episode: int) -> int:
    """Stable seed of one scene: the first 4 bytes of sha256("task/variant/run/episode"), below 2**31."""
    digest = hashlib.sha256(f"viola/{task}/{variant}/{run}/{episode}".encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


def _check_names(task: str, variant: str) -> None:
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; valid: {', '.join(TASKS)}")
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; valid: {', '.join(VARIANTS)}")


def _file_name(task: str, variant: str) -> str:
    return f"{task}_{variant}.npz"


def _versions() -> dict[str, str]:
    import mujoco
    import robosuite

    return {"robosuite": robosuite.__version__, "mujoco": mujoco.__version__, "numpy": np.__version__}


def _make_env(task: str, variant: str) -> TaskEnv:
    return make_task(task, variant=variant, camera_obs=False, gt_boxes=False)


def generate(
    task: str,
    variant: str,
    *,
    runs: Iterable[int] = range(N_RUNS),
    n_episodes: int = N_EPISODES,
    env: TaskEnv | None = None,
) -> InitialStates:
    """Samples the scenes of ``runs`` from their seeds (no rendering). ``env`` may be given to reuse one
    (it must be a ``camera_obs=False`` env of this task and variant)."""
    _check_names(task, variant)
    runs = list(runs)
    own_env = env is None
    env = _make_env(task, variant) if env is None else env
    try:
        states, seeds = [], np.zeros((len(runs), n_episodes), dtype=np.int64)
        for i, run in enumerate(runs):
            for episode in range(n_episodes):
                seeds[i, episode] = episode_seed(task, variant, run, episode)
                env.reset(seed=int(seeds[i, episode]), episode_index=episode)
                states.append(np.asarray(env.get_state(), dtype=np.float64).copy())
        array = np.stack(states).reshape(len(runs), n_episodes, -1)
    finally:
        if own_env and hasattr(env, "close"):
            env.close()
    episode_index = np.broadcast_to(np.arange(n_episodes, dtype=np.int64), seeds.shape).copy()
    return InitialStates(task, variant, array, episode_index, seeds)


def _read_manifest(directory: Path) -> dict[str, Any]:
    path = directory / MANIFEST
    if not path.exists():
        return {"format": FORMAT_VERSION, "n_runs": N_RUNS, "n_episodes": N_EPISODES, "files": {}}
    return json.loads(path.read_text())


def save(scenes: InitialStates, directory: str | Path | None = None) -> Path:
    """Writes ``<task>_<variant>.npz`` (compressed) and updates the manifest; returns the file's path."""
    directory = Path(directory) if directory is not None else DATA_DIR
    buffer = io.BytesIO()
    np.savez_compressed(buffer, states=scenes.states, episode_index=scenes.episode_index, seeds=scenes.seeds)
    data = buffer.getvalue()
    path = directory / _file_name(scenes.task, scenes.variant)
    atomic_write_bytes(path, data)
    manifest = _read_manifest(directory)
    manifest["files"][path.name] = {
        "task": scenes.task,
        "variant": scenes.variant,
        "shape": list(scenes.states.shape),
        "state_dim": scenes.state_dim,
        "sha256": hashlib.sha256(data).hexdigest(),
        **_versions(),
    }
    manifest["files"] = dict(sorted(manifest["files"].items()))
    atomic_write_bytes(directory / MANIFEST, (json.dumps(manifest, indent=2) + "\n").encode())
    logger.info("wrote %s (%d bytes)", path, len(data))
    return path


def model_state_dim(task: str, variant: str) -> int:
    """Size of ``TaskEnv.get_state()`` for the installed simulator (cached per process)."""
    key = (task, variant)
    if key not in _state_dims:
        env = _make_env(task, variant)
        try:
            env.reset(seed=0)
            _state_dims[key] = int(np.asarray(env.get_state()).size)
        finally:
            if hasattr(env, "close"):
                env.close()
    return _state_dims[key]


def _read_npz(path: Path, data: bytes, task: str, variant: str, regen: str) -> InitialStates:
    """The scenes stored in ``data`` (the bytes of ``path``); ``ValueError`` for a file that is not one."""
    try:
        with np.load(io.BytesIO(data)) as npz:
            arrays = {k: npz[k] for k in ("states", "episode_index", "seeds") if k in npz.files}
    # not an .npz (BadZipFile, OSError), truncated (EOFError), object arrays refused (ValueError)
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as e:
        raise ValueError(f"{path} cannot be read as an .npz file ({e}); regenerate it with `{regen}`") from e
    missing = [k for k in ("states", "episode_index", "seeds") if k not in arrays]
    if missing:
        raise ValueError(
            f"{path} has no {missing} arrays, so it is not an initial-states file; regenerate it with `{regen}`"
        )
    scenes = InitialStates(
        task,
        variant,
        arrays["states"].astype(np.float64),
        arrays["episode_index"].astype(np.int64),
        arrays["seeds"].astype(np.int64),
    )
    if (
        scenes.states.ndim != 3
        or not scenes.seeds.shape == scenes.episode_index.shape == scenes.states.shape[:2]
    ):
        raise ValueError(
            f"{path} holds states {scenes.states.shape}, seeds {scenes.seeds.shape} and episode_index "
            f"{scenes.episode_index.shape}; expected (runs, episodes, S) and (runs, episodes): regenerate it "
            f"with `{regen}`"
        )
    return scenes


def _check_seeds(path: Path, scenes: InitialStates, regen: str) -> None:
    """Scene ``(run, episode)`` was sampled from :func:`episode_seed` of its task and variant, so the stored
    seeds say whose scenes a file holds (Sorting's and Stacking's states have the same size)."""
    runs, episodes = scenes.seeds.shape
    expected = [
        [episode_seed(scenes.task, scenes.variant, r, e) for e in range(episodes)] for r in range(runs)
    ]
    if np.array_equal(scenes.seeds, np.asarray(expected, dtype=np.int64).reshape(runs, episodes)):
        return
    first = int(scenes.seeds.reshape(-1)[0]) if scenes.seeds.size else None
    owner = next(
        (f"{t}/{v}" for t in TASKS for v in VARIANTS if first == episode_seed(t, v, 0, 0)),
        "another scene set",
    )
    raise ValueError(
        f"{path} holds the scenes of {owner}, not {scenes.task}/{scenes.variant} (its seeds are not that "
        f"task's); put the {scenes.task}/{scenes.variant} file there or regenerate it with `{regen}`"
    )


def load(
    task: str,
    variant: str = "canonical",
    *,
    directory: str | Path | None = None,
    check_model: bool = True,
    env: TaskEnv | None = None,
) -> InitialStates:
    """Loads the stored scenes of ``(task, variant)``.

    Raises ``FileNotFoundError`` if they were not generated, and ``ValueError`` if the file does not match
    its manifest entry or its state size differs from the simulator's (checked against ``env`` when given,
    else against a freshly built env when ``check_model``); both messages give the command to regenerate.
    """
    _check_names(task, variant)
    directory = Path(directory) if directory is not None else DATA_DIR
    path = directory / _file_name(task, variant)
    regen = _REGENERATE.format(task=task, variant=variant)
    if not path.exists():
        raise FileNotFoundError(
            f"no stored initial states for {task}/{variant} at {path}; generate them with `{regen}`"
        )
    data = path.read_bytes()
    entry = _read_manifest(directory)["files"].get(path.name)
    if entry is not None and entry["sha256"] != hashlib.sha256(data).hexdigest():
        raise ValueError(
            f"{path} does not match the sha256 in its manifest (modified or corrupt); regenerate with `{regen}`"
        )
    if entry is not None and (entry.get("task"), entry.get("variant")) != (task, variant):
        raise ValueError(
            f"{path} holds the scenes of {entry.get('task')}/{entry.get('variant')} (its manifest entry), not "
            f"{task}/{variant}; put the {task}/{variant} file there or regenerate it with `{regen}`"
        )
    scenes = _read_npz(path, data, task, variant, regen)
    _check_seeds(path, scenes, regen)
    if env is not None:
        expected = int(np.asarray(env.get_state()).size)
    elif check_model:
        expected = model_state_dim(task, variant)
    else:
        expected = scenes.state_dim
    if expected != scenes.state_dim:
        raise ValueError(
            f"stored initial states for {task}/{variant} have state size {scenes.state_dim} but the installed "
            f"simulator's model has {expected} (task definition or robosuite/mujoco version changed); "
            f"regenerate them with `{regen}`"
        )
    if entry is not None and entry.get("robosuite") != _versions()["robosuite"]:
        logger.warning(
            "%s was generated with robosuite %s (installed: %s)",
            path.name,
            entry.get("robosuite"),
            _versions()["robosuite"],
        )
    return scenes


# ---------------------------------------------------------------------- command line
def _expand(values: Sequence[str], valid: Sequence[str]) -> list[str]:
    return list(valid) if "all" in values else list(values)


def _cmd_generate(args: argparse.Namespace) -> int:
    for task in _expand(args.task, TASKS):
        for variant in _expand(args.variant, VARIANTS):
            _check_names(task, variant)
            logger.info("generating %s/%s: %d runs x %d episodes", task, variant, N_RUNS, args.episodes)
            save(generate(task, variant, n_episodes=args.episodes), args.out)
    return 0


def _cmd_verify(args: argparse.Namespace) -> int:
    failures = 0
    for task in _expand(args.task, TASKS):
        for variant in _expand(args.variant, VARIANTS):
            stored = load(task, variant, directory=args.out).run(args.run)
            fresh = generate(task, variant, runs=[args.run], n_episodes=stored.states.shape[1])
            same = np.array_equal(stored.states, fresh.states) and np.array_equal(stored.seeds, fresh.seeds)
            failures += not same
            logger.log(
                logging.INFO if same else logging.ERROR,
                "%s/%s run %d: %s",
                task,
                variant,
                args.run,
                "identical" if same else "DIFFERENT",
            )
    return 1 if failures else 0


def _cmd_info(args: argparse.Namespace) -> int:
    manifest = _read_manifest(Path(args.out))
    sys.stdout.write(json.dumps(manifest, indent=2) + "\n")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``generate`` / ``verify`` / ``info`` command line (see the module docstring)."""
    parser = argparse.ArgumentParser(
        prog="viola-rl initial-states",
        description=__doc__.split("\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", help="what to do")
    for name, helptext in (
        ("generate", f"sample and store the scenes ({N_RUNS} runs per task and variant)"),
        ("verify", "regenerate one run and compare it with the stored scenes"),
        ("info", "print the manifest (state size, library versions, sha256 of each file)"),
    ):
        p = sub.add_parser(
            name, help=helptext, description=helptext, formatter_class=argparse.ArgumentDefaultsHelpFormatter
        )
        p.add_argument("--out", default=str(DATA_DIR), help="folder of the scene files (the shipped ones)")
        if name == "info":
            continue
        p.add_argument("--tasks", dest="task", nargs="+", default=["all"], choices=(*TASKS, "all"), metavar="TASK",
                       help=f"tasks: {', '.join(TASKS)} or all")  # fmt: skip
        p.add_argument("--variants", dest="variant", nargs="+", default=["all"], choices=(*VARIANTS, "all"),
                       metavar="VARIANT",
                       help=f"variants: {', '.join(VARIANTS)} or all")  # fmt: skip
    sub.choices["generate"].add_argument("--episodes", type=int, default=N_EPISODES, help="episodes per run")
    sub.choices["verify"].add_argument(
        "--run", type=int, default=0, help="run to regenerate (0: val, 1-2: test)"
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    return {"generate": _cmd_generate, "verify": _cmd_verify, "info": _cmd_info}[args.command](args)


if __name__ == "__main__":
    raise SystemExit(main())


def as_initial_states(
    initial_states: Any,
) -> tuple[np.ndarray, np.ndarray | None] | None:
    """Normalises ``initial_states`` (array ``(N, S)``, sequence of states, or an object with
    ``states``/``episode_index`` such as :class:`viola_envs.initial_states.InitialStates`)."""
    if initial_states is None:
        return None
    episode_index = None
    if hasattr(initial_states, "states"):
        episode_index = getattr(initial_states, "episode_index", None)
        initial_states = initial_states.states
    states = np.asarray(initial_states, dtype=np.float64)
    if states.ndim == 1:
        states = states[None]
    if states.ndim == 3:  # (runs, episodes, S): runs one after the other
        states = states.reshape(-1, states.shape[-1])
    if states.ndim != 2 or states.shape[0] == 0:
        raise ValueError(
            f"initial_states must be a non-empty (N, state_dim) or (runs, N, state_dim) array of flat "
            f"MuJoCo states, got shape {states.shape}."
        )
    if episode_index is not None:
        episode_index = np.asarray(episode_index, dtype=np.int64).reshape(-1)
        if episode_index.shape[0] != states.shape[0]:
            raise ValueError(
                f"initial_states has {states.shape[0]} states but {episode_index.shape[0]} episode indices."
            )
    return states, episode_index
