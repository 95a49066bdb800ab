"""Human teleoperation into robomimic-layout files, and demo playback to MP4.

:func:`make_device` opens one of robosuite's input devices (``robosuite.devices.Keyboard``, pynput-based, or
``SpaceMouse``, hid-based) on a task's robosuite env; :class:`DeviceActor` turns the device's state
(``get_controller_state``: position delta, rotation delta, grasp, reset) into the task's action (OSC_POSE 7-D:
``dpos, drot, grip``; OSC_POSITION 4-D: ``dpos, grip``), with the device's own gains
(``_postprocess_device_outputs``) and the axis order robosuite's ``input2action`` uses.
:func:`teleoperate` plays episodes with it and keeps the successful ones.

Files: every kept episode is written at once as its own shard (``<path>.teleop/``, atomic), and
:func:`append_shards` adds the shards to ``path`` by writing a complete new file beside it and renaming it into
place (an existing file, e.g. scripted demos of the same env, keeps its demos and gains new ``demo_<i>``).
Each demo records who made it in its ``source`` attribute (``"human:keyboard"``, ``"scripted:..."``) and its
shard name, so an interrupted run resumes: shards left over are appended by the next run, never twice.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from viola_rl.data.hdf5 import DatasetError, demo_names, open_dataset, write_shard

log = logging.getLogger(__name__)

__all__ = [
    "DEVICES",
    "DeviceActor",
    "append_shards",
    "make_device",
    "make_task_for",
    "playback",
    "teleoperate",
]

DEVICES = ("keyboard", "spacemouse")


def make_device(kind: str, env: Any, *, pos_sensitivity: float = 1.0, rot_sensitivity: float = 1.0) -> Any:
    """robosuite's ``Keyboard`` or ``SpaceMouse`` on the robosuite env ``env``; a clear error when its
    driver cannot work here (no display for pynput, no hid package or device)."""
    if kind not in DEVICES:
        raise ValueError(f"unknown device {kind!r}; valid: {', '.join(DEVICES)}")
    if kind == "keyboard":
        try:
            from robosuite.devices.keyboard import Keyboard
        except ImportError as e:
            raise ValueError(
                f"the keyboard device needs pynput with a display ({' '.join(str(e).split())[:120]}); run "
                "teleop in a desktop session (DISPLAY set), or set PYNPUT_BACKEND=uinput as root"
            ) from None
        return Keyboard(env=env, pos_sensitivity=pos_sensitivity, rot_sensitivity=rot_sensitivity)
    try:
        from robosuite.devices.spacemouse import SpaceMouse
    except ImportError as e:
        raise ValueError(
            f"the SpaceMouse device needs the hid package and pynput ({e}); `pip install hidapi` and plug the "
            "device in, or use --device keyboard"
        ) from None
    try:
        return SpaceMouse(env=env, pos_sensitivity=pos_sensitivity, rot_sensitivity=rot_sensitivity)
    except OSError as e:  # hid.device().open: no device
        raise ValueError(f"no SpaceMouse found ({e}); plug it in or use --device keyboard") from None


class DeviceActor:
    """The task action from a robosuite device's state (see the module docstring)."""

    def __init__(self, device: Any, action_dim: int) -> None:
        if action_dim not in (4, 7):
            raise ValueError(f"teleoperation drives OSC_POSITION (4-D) or OSC_POSE (7-D), not {action_dim}-D")
        self.device, self.action_dim = device, int(action_dim)
        self.reset_requested = False

    def start(self) -> None:
        """A new episode: the device's internal state restarts (robosuite's ``start_control``)."""
        self.device.start_control()
        self.reset_requested = False

    def act(self, obs: Mapping[str, np.ndarray] | None = None) -> np.ndarray:
        state = self.device.get_controller_state()
        if state.get("reset"):
            self.reset_requested = True
        raw = np.asarray(state["raw_drotation"], dtype=np.float64)
        drot = raw[[1, 0, 2]]  # roll, pitch, yaw as robosuite's input2action orders them, z flipped
        drot[2] = -drot[2]
        dpos, drot = self.device._postprocess_device_outputs(
            np.asarray(state["dpos"], dtype=np.float64), drot
        )
        grip = 1.0 if state["grasp"] else -1.0
        parts = [dpos, drot, [grip]] if self.action_dim == 7 else [dpos, [grip]]
        return np.clip(np.concatenate(parts), -1.0, 1.0).astype(np.float32)


def make_task_for(task: str, path: str | os.PathLike, *, image_size: int = 84, controller: str = "OSC_POSE"):
    """The task to teleoperate: the env ``path`` records when it exists (so new demos match its demos; ``task``
    must name it), else ``task`` built fresh (a project task or a robosuite env) at ``image_size``."""
    from viola_envs.core import TASKS, make_task
    from viola_envs.foreign import default_env_args, make_robosuite_task

    env_args = None
    if Path(path).exists():
        with open_dataset(path) as f:
            env_args = json.loads(f["data"].attrs.get("env_args", "{}") or "{}")
    if env_args:
        kwargs = dict(env_args.get("env_kwargs") or {})
        recorded = kwargs.get("task") or env_args.get("env_name")
        if recorded != task:
            raise ValueError(
                f"{path} holds demos of {recorded!r}, not {task!r}; teleoperate {recorded} or give a new file"
            )
        if kwargs.get("task"):
            keep = ("variant", "controller", "image_size", "render_quality", "horizon", "control_freq")
            return make_task(task, **{k: kwargs[k] for k in keep if kwargs.get(k) is not None})
        return make_robosuite_task(env_args)
    if task in TASKS:
        return make_task(task, controller=controller, image_size=image_size)
    return make_robosuite_task(default_env_args(task, controller=controller, image_size=image_size))


def _present_shards(f: h5py.File) -> set[str]:
    data = f["data"] if "data" in f else {}
    return {str(data[n].attrs.get("shard", "")) for n in data if n.startswith("demo_")}


def append_shards(path: str | os.PathLike, shards: Sequence[Path], env_args: Mapping[str, Any]) -> int:
    """Append the demo shards to ``path`` (created when absent), atomically; returns how many were added.
    A shard whose name a demo of the file already records is skipped; new demos join ``mask/train``."""
    path = Path(path)
    tmp = Path(f"{path}.tmp")
    if path.exists():
        shutil.copyfile(path, tmp)
    added = 0
    with h5py.File(tmp, "a") as f:
        data = f.require_group("data")
        if "env_args" not in data.attrs:
            data.attrs["env_args"] = json.dumps(dict(env_args))
        present = _present_shards(f)
        names = demo_names(f)
        nxt = 1 + max([int(n.split("_")[1]) for n in names], default=-1)
        new = []
        for shard in shards:
            if shard.stem in present:
                continue
            with h5py.File(shard, "r") as src:
                src.copy(src["demo"], data, name=f"demo_{nxt}")
            data[f"demo_{nxt}"].attrs["shard"] = shard.stem
            new.append(f"demo_{nxt}")
            nxt += 1
            added += 1
        data.attrs["total"] = int(sum(int(data[n].attrs["num_samples"]) for n in demo_names(f)))
        mask = f.require_group("mask")
        train = [n.decode() for n in mask["train"][()]] if "train" in mask else []
        if "train" in mask:
            del mask["train"]
        mask.create_dataset("train", data=np.array(train + new, dtype="S"))
        if "valid" not in mask:
            mask.create_dataset("valid", data=np.array([], dtype="S"))
    os.replace(tmp, path)
    return added


def teleoperate(
    task: Any,
    path: str | os.PathLike,
    actor: DeviceActor,
    *,
    demos: int = 1,
    source: str = "human:keyboard",
    max_episodes: int | None = None,
    max_fps: float | None = 20.0,
    seed: int | None = None,
    on_frame: Callable[[Mapping[str, np.ndarray]], None] | None = None,
) -> dict[str, int]:
    """Play episodes of ``task`` driven by ``actor`` until ``demos`` succeed (or ``max_episodes`` are played);
    successful ones go into ``path`` (see the module docstring). A device reset (Keyboard: ``q``) discards
    the running episode. ``on_frame(obs)`` sees every observation (a viewer); ``max_fps`` paces the steps
    for a human. Returns counts of episodes, kept demos and demos added to the file."""
    from viola_rl.data.episodes import record_episode

    path = Path(path)
    parts = Path(f"{path}.teleop")
    parts.mkdir(parents=True, exist_ok=True)
    env_args = task.env_args()
    added = append_shards(path, sorted(parts.glob("*.hdf5")), env_args) if any(parts.glob("*.hdf5")) else 0
    kept = episodes = 0
    period = 1.0 / max_fps if max_fps else 0.0

    def act(obs: Mapping[str, np.ndarray]) -> np.ndarray:
        if on_frame is not None:
            on_frame(obs)
        if period:
            time.sleep(period)
        return actor.act(obs)

    try:
        while kept < demos and (max_episodes is None or episodes < max_episodes):
            obs = task.reset(seed=None if seed is None else seed + episodes)
            actor.start()
            demo = record_episode(task, act, source=source, obs=obs, stop=lambda: actor.reset_requested)
            episodes += 1
            if demo is None:
                log.info("episode %d: not kept (no success, or reset by the device)", episodes)
                continue
            key = f"{source.replace(':', '_')}_{time.strftime('%Y%m%d_%H%M%S')}_{os.getpid()}_{episodes}"
            write_shard(parts, key, demo, env_args=env_args, compression="gzip")
            kept += 1
            log.info("episode %d: kept (%d steps), %d/%d", episodes, len(demo["actions"]), kept, demos)
    finally:
        shards = sorted(parts.glob("*.hdf5"))
        if shards:
            added += append_shards(path, shards, env_args)
        shutil.rmtree(parts, ignore_errors=True)
    return {"episodes": episodes, "kept": kept, "added": added}


def playback(
    path: str | os.PathLike,
    demo: str,
    out: str | os.PathLike,
    *,
    cameras: Sequence[str] | None = None,
    fps: int = 20,
) -> Path:
    """Write demo ``demo`` of ``path`` as an MP4: its stored camera frames (``cameras``, default every uint8
    image key), side by side."""
    from viola_rl.evaluation.rollout import write_video

    with open_dataset(path) as f:
        if demo not in f["data"]:
            raise DatasetError(f"{path}: no data/{demo}; demos: {', '.join(demo_names(f)[:10])} ...")
        obs = f["data"][demo]["obs"]
        keys = list(cameras) if cameras else [k for k in obs if obs[k].dtype == np.uint8 and obs[k].ndim == 4]
        missing = [k for k in keys if k not in obs]
        if missing or not keys:
            raise DatasetError(
                f"{path}: data/{demo}/obs has no camera {missing or 'images'} (has {sorted(obs)})"
            )
        frames = [obs[k][()] for k in keys]
    h = max(x.shape[1] for x in frames)
    padded = [np.pad(x, ((0, 0), (0, h - x.shape[1]), (0, 0), (0, 0))) for x in frames]
    return write_video(list(np.concatenate(padded, axis=2)), out, fps=fps)
