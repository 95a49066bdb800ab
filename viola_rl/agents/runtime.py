"""What a run's config strings resolve to on this machine: its device, its autocast dtype, its metrics logger.

Configs say ``device="auto"``, ``precision="auto"``, ``logger="csv"`` so that one preset works anywhere; these
functions turn them into the objects the trainer and the agent use, and fail early, with the fix in the
message, when the machine lacks what was asked for (CUDA, TensorBoard, W&B).
"""

from __future__ import annotations

import importlib.util
import os
from typing import Any

import torch

from viola_rl import hardware
from viola_rl.distributed import env_context

__all__ = ["make_logger", "resolve_device", "resolve_precision"]


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """``device`` as a ``torch.device``; "auto" is CUDA when it is available, else the CPU. In a torchrun job
    "cuda" (or "auto" on a GPU machine) without an index is this rank's GPU, ``cuda:LOCAL_RANK``."""
    if str(device) == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"device {device} requested but CUDA is not available; use device='cpu'")
    ctx = env_context()
    if device.type == "cuda" and device.index is None and ctx is not None:
        if ctx.local_rank >= torch.cuda.device_count():
            raise RuntimeError(
                f"LOCAL_RANK={ctx.local_rank} but this machine has {torch.cuda.device_count()} GPU(s); "
                "start at most one process per GPU (torchrun --nproc_per_node <= the GPU count)"
            )
        device = torch.device("cuda", ctx.local_rank)
    return device


def resolve_precision(precision: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype around a training step for ``precision`` on ``device`` (None = full fp32):
    :func:`viola_rl.hardware.step_autocast_dtype`, where the hardware decision lives (on a CPU under "auto"
    none; the CNN trunks pick theirs from the hardware)."""
    return hardware.step_autocast_dtype(device, precision)


def make_logger(kind: str | None, log_dir: str | os.PathLike, exp_name: str, state: dict | None = None):
    """A ``torchrl.record.loggers`` logger: "csv" (default), "tensorboard", "wandb", or None for none."""
    from torchrl.record.loggers import get_logger

    if kind in (None, "", "none"):
        return None
    if kind == "tensorboard" and importlib.util.find_spec("tensorboard") is None:
        raise ImportError("logger='tensorboard' needs TensorBoard: pip install 'viola_rl[tensorboard]'")
    if kind == "wandb" and importlib.util.find_spec("wandb") is None:
        raise ImportError("logger='wandb' needs W&B: pip install 'viola_rl[wandb]'")
    return get_logger(kind, str(log_dir), exp_name, state_dict=state)


def default_eval_env(agent: Any, variant: str = "canonical") -> Any:
    """The env an agent evaluates in when given none: the robosuite env its foreign dataset names (proposing on
    that env's own frames, as the demos' proposals were made), else a fresh one of its task, in the render
    quality of its demos."""
    cfg = agent.policy_config
    if agent.task is None and agent.env_args:  # a foreign dataset's env (robosuite.make)
        from viola_rl.envs import make_env_from_args

        return make_env_from_args(
            agent.env_args, obs_keys=agent.obs_keys, image_size=cfg.image_size,
            proposal_module=agent.get_proposal_module() if agent.uses_proposals else None,
            proposal_image_size=agent.proposal_image_size, num_proposals=cfg.num_proposals,
        )  # fmt: skip
    import viola_envs

    return viola_envs.make_task(
        agent.task, variant=variant, image_size=cfg.image_size, render_quality=agent.render_quality or "fast"
    )
