"""What a robomimic-layout file holds, in the terms a policy needs, and what is wrong with it for training.

:func:`describe` reads a file's own description: its camera keys (uint8 ``(T, H, W, 3)`` datasets), the
low-dimensional keys that fill the policy's arm and gripper tokens (:class:`viola_rl.keys.ObsKeys`, from the
caller or detected by name), the action size, the image sizes and the env it names in ``env_args``
(robomimic's ``env_meta``). It collects every problem that would stop training or evaluation, each saying what
is wrong and what to do: a missing key, a wrong dtype or shape, images of mixed sizes, actions of another size
than the env's, an env name robosuite does not have. :func:`require_trainable` raises them all at once, before
anything is built (``viola-rl train`` and :class:`viola_rl.VIOLA` call it; ``viola-rl dataset info`` prints
them).

Files written by this project (``env_args["env_kwargs"]["task"]`` set) need no simulator to train; files from
elsewhere must name a robosuite env, and their action size is checked against that env's.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import h5py
import numpy as np

from viola_rl.data.hdf5 import DatasetError, demo_names, obs_problem, open_dataset, read_env_args
from viola_rl.keys import AGENTVIEW, EYE_IN_HAND, GRIPPER_QPOS, JOINT_POS, ObsKeys

__all__ = [
    "DatasetDescription",
    "add_obs_key_flags",
    "describe",
    "detect_obs_keys",
    "env_action_dim",
    "obs_keys_from_args",
    "require_trainable",
]

#: names tried, in order, for each part when the caller does not say (robosuite / robomimic, then the
#: VIOLA authors' real-robot files)
_WORKSPACE = (AGENTVIEW, "agentview_rgb", "frontview_image", "birdview_image", "sideview_image")
_WRIST = (EYE_IN_HAND, "eye_in_hand_rgb", "wrist_image", "robot0_wrist_image")
_ARM = (JOINT_POS, "joint_states", "joint_pos", "robot0_joint_positions")
_GRIPPER = (GRIPPER_QPOS, "gripper_states", "gripper_qpos", "robot0_gripper_pos")
_FLAGS = "--camera-keys WORKSPACE WRIST, --arm-keys KEY [KEY ...], --gripper-keys KEY [KEY ...]"


@dataclass
class DatasetDescription:
    """A file's description (see the module docstring); ``problems`` is empty when it can be trained on."""

    path: str
    obs_keys: ObsKeys
    demos: list[str] = field(default_factory=list)
    image_sizes: dict[str, tuple[int, int]] = field(default_factory=dict)
    action_dim: int | None = None
    arm_dim: int | None = None
    gripper_dim: int | None = None
    env_args: dict[str, Any] = field(default_factory=dict)
    env_action_dim: int | None = None
    num_proposals: int | None = None
    problems: list[str] = field(default_factory=list)

    @property
    def env_name(self) -> str | None:
        return self.env_args.get("env_name")

    @property
    def project_task(self) -> str | None:
        """The project's task name when this project wrote the file (its env_kwargs carry ``task``)."""
        return (self.env_args.get("env_kwargs") or {}).get("task")

    @property
    def image_size(self) -> int | None:
        """The workspace camera's height in pixels."""
        size = self.image_sizes.get(self.obs_keys.workspace)
        return None if size is None else int(size[0])

    def lines(self) -> list[str]:
        """What ``viola-rl dataset info`` prints about the policy's inputs."""
        k = self.obs_keys
        return [
            f"policy inputs: workspace camera {k.workspace!r}, wrist camera {k.wrist!r}, "
            f"arm {list(k.arm)} ({self.arm_dim}-D), gripper {list(k.gripper)} ({self.gripper_dim}-D), "
            f"actions {self.action_dim}-D"
            + (f" (env {self.env_name}: {self.env_action_dim}-D)" if self.env_action_dim else "")
        ]


def _pick(have: Sequence[str], names: Sequence[str], fallback: str) -> str:
    return next((n for n in names if n in have), fallback)


def detect_obs_keys(obs: h5py.Group) -> ObsKeys:
    """The policy's inputs from a demo's ``obs`` group: known names first, else the uint8 image keys in
    file order (a key naming a hand or wrist is the wrist camera)."""
    have = list(obs.keys())
    images = [k for k in have if obs[k].dtype == np.uint8 and obs[k].ndim == 4]
    wrist_like = [k for k in images if "hand" in k or "wrist" in k]
    others = [k for k in images if k not in wrist_like]
    workspace = _pick(have, _WORKSPACE, others[0] if others else AGENTVIEW)
    wrist = _pick(have, _WRIST, wrist_like[0] if wrist_like else EYE_IN_HAND)
    return ObsKeys(workspace, wrist, _pick(have, _ARM, JOINT_POS), _pick(have, _GRIPPER, GRIPPER_QPOS))


def env_action_dim(env_args: dict[str, Any]) -> int:
    """The action size of the robosuite env ``env_args`` name (built without cameras)."""
    from viola_envs.foreign import make_robosuite_task

    task = make_robosuite_task(env_args, camera_obs=False, use_camera_obs=False, has_offscreen_renderer=False)
    try:
        return task.action_dim
    finally:
        task.close()


def _check_camera(ds: h5py.Dataset, where: str, d: DatasetDescription, key: str) -> None:
    problem = obs_problem(key, ds.shape, ds.dtype, image=True)  # the layout's one image check
    if problem is not None:
        d.problems.append(f"{where.rsplit('/obs/', 1)[0]}/{problem}" if "/obs/" in where else problem)
        return
    size = (int(ds.shape[1]), int(ds.shape[2]))
    first = d.image_sizes.setdefault(key, size)
    if size != first:
        d.problems.append(
            f"{where}: {size[0]}x{size[1]} images, but {d.demos[0]} has {first[0]}x{first[1]} (mixed sizes); "
            "resize every demo's frames of a camera to one size"
        )


def _check_low_dim(ds: h5py.Dataset, where: str) -> int | None:
    if ds.dtype.kind != "f" or ds.ndim != 2:
        raise DatasetError(
            f"{where}: low-dimensional inputs must be float (T, D), got {ds.dtype} {tuple(ds.shape)}; "
            "store them as float32/float64 (T, D)"
        )
    return int(ds.shape[1])


def _check_demo(grp: h5py.Group, name: str, d: DatasetDescription) -> None:
    acts = grp.get("actions")
    if acts is None:
        d.problems.append(
            f"data/{name}: no 'actions' dataset; robomimic's layout stores (T, A) float actions"
        )
        return
    if acts.dtype.kind != "f" or acts.ndim != 2:
        d.problems.append(f"data/{name}/actions: must be float (T, A), got {acts.dtype} {tuple(acts.shape)}")
        return
    if d.action_dim is None:
        d.action_dim = int(acts.shape[1])
    elif acts.shape[1] != d.action_dim:
        d.problems.append(
            f"data/{name}/actions: {acts.shape[1]}-D, but {d.demos[0]} has {d.action_dim}-D; "
            "every demo must use one controller"
        )
    obs = grp.get("obs")
    have = sorted(obs.keys()) if obs is not None else []
    keys = d.obs_keys
    missing = [k for k in keys.file_keys() if k not in have]
    if missing:
        d.problems.append(
            f"data/{name}/obs: missing {missing} (has {have}); name the file's keys with {_FLAGS}"
        )
    for key in keys.cameras:
        if key in have:
            _check_camera(obs[key], f"data/{name}/obs/{key}", d, key)
    for part, names in (("arm", keys.arm), ("gripper", keys.gripper)):
        dims = []
        for key in names:
            if key in have:
                try:
                    dims.append(_check_low_dim(obs[key], f"data/{name}/obs/{key}"))
                except DatasetError as e:
                    d.problems.append(str(e))
        if len(dims) == len(names) and None not in dims:
            setattr(d, f"{part}_dim", sum(dims))
    if "proposals" in have and d.num_proposals is None:
        d.num_proposals = int(obs["proposals"].shape[1])


def _check_env(d: DatasetDescription, check_env: bool) -> None:
    if d.project_task is not None or not d.env_args:
        return  # the project's own files: training needs no simulator
    if d.env_args.get("type", 1) != 1:
        d.problems.append(
            f"data attr env_args: type {d.env_args.get('type')} is not a robosuite env (type 1); "
            "only robosuite envs can be evaluated here"
        )
        return
    from viola_envs.foreign import check_env_name

    try:
        check_env_name(str(d.env_name), f"{d.path}: data attr env_args")
    except ValueError as e:
        d.problems.append(str(e))
        return
    if check_env and d.action_dim is not None and not d.problems:  # (building the env takes seconds)
        try:
            d.env_action_dim = env_action_dim(d.env_args)
        except ValueError as e:
            d.problems.append(str(e))
            return
        if d.env_action_dim != d.action_dim:
            d.problems.append(
                f"actions are {d.action_dim}-D but robosuite's {d.env_name} with the file's controller takes "
                f"{d.env_action_dim}-D; record the demos with that controller or fix env_args' controller_configs"
            )


def describe(
    path: str | os.PathLike,
    obs_keys: ObsKeys | None = None,
    *,
    names: Sequence[str] | None = None,
    check_env: bool = True,
) -> DatasetDescription:
    """Describe the demos ``names`` (default: all) of ``path`` (see the module docstring). ``check_env`` builds
    the robosuite env the file names (no cameras, a few seconds) to compare action sizes, when nothing else is
    wrong."""
    with open_dataset(path) as f:
        all_names = demo_names(f)
        names = list(names) if names is not None else all_names
        if not names:
            raise DatasetError(f"{path}: no demo_<i> groups in data/; not a robomimic-layout dataset")
        first = f["data"][names[0]]
        if obs_keys is None:
            obs_keys = detect_obs_keys(first["obs"]) if "obs" in first else ObsKeys()
        d = DatasetDescription(str(path), obs_keys, demos=list(names))
        try:  # robomimic's layout has it; evaluation builds the env it names
            d.env_args = read_env_args(f)
        except DatasetError as e:
            d.problems.append(str(e).removeprefix(f"{f.filename}: "))
        for name in names:
            _check_demo(f["data"][name], name, d)
    _check_env(d, check_env)
    return d


def require_trainable(d: DatasetDescription) -> DatasetDescription:
    """``d``, or a :class:`DatasetError` listing every problem of it."""
    if d.problems:
        shown = d.problems[:8] + ([f"... and {len(d.problems) - 8} more"] if len(d.problems) > 8 else [])
        raise DatasetError(
            f"{d.path} cannot be trained on: " + "; ".join(shown) + " (`viola-rl dataset info` lists all)"
        )
    return d


def add_obs_key_flags(parser: Any) -> None:
    """``--camera-keys``, ``--arm-keys``, ``--gripper-keys``: which of a file's keys are the policy's inputs."""
    parser.add_argument(
        "--camera-keys",
        nargs=2,
        default=None,
        metavar=("WORKSPACE", "WRIST"),
        help="the file's workspace and wrist camera keys (default: detected from the file)",
    )
    parser.add_argument(
        "--arm-keys",
        nargs="+",
        default=None,
        metavar="KEY",
        help="low-dim keys concatenated into the arm token (default: robot0_joint_pos)",
    )
    parser.add_argument("--gripper-keys", nargs="+", default=None, metavar="KEY",
                        help="low-dim keys concatenated into the gripper token (default: robot0_gripper_qpos)")  # fmt: skip


def obs_keys_from_args(args: Any, path: str | os.PathLike) -> ObsKeys | None:
    """The :class:`ObsKeys` the flags of :func:`add_obs_key_flags` give (the rest detected from ``path``), or
    None when no flag is given."""
    if args.camera_keys is None and args.arm_keys is None and args.gripper_keys is None:
        return None
    with open_dataset(path) as f:
        names = demo_names(f)
        found = detect_obs_keys(f["data"][names[0]]["obs"]) if names else ObsKeys()
    workspace, wrist = args.camera_keys or found.cameras
    return ObsKeys(workspace, wrist, args.arm_keys or found.arm, args.gripper_keys or found.gripper)
