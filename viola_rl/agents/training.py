"""What :meth:`viola_rl.VIOLA.learn` trains on: windows of the demo file, and the Trainer that fits them.

The training demos are the file's ``mask/train`` demos (all demos when it has no mask), the first ``num_demos``
of them when that is set; the held-out demos (``mask/valid`` minus the training ones) are measured, never
trained on. A window is ``seq_len`` consecutive steps of the image and proprio keys, plus ``proposals`` for
policies that read them, cut to the policy's top K. Proprio normalisation statistics come from the training
demos and are stored with the weights.

In a torchrun job (:mod:`viola_rl.distributed`) each rank's sampler holds the rank's share of the global
batch (``batch_size / WORLD_SIZE`` windows, refused when it does not divide) and draws from a private
generator seeded alike on every rank, so the ranks' windows are disjoint parts of one global batch.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from tensordict import TensorDictBase
from torch import nn

from viola_rl.agents.model_file import policy_config_dict
from viola_rl.agents.observations import IMAGE_KEYS, PROPRIO_KEYS
from viola_rl.agents.presets import TrainConfig
from viola_rl.agents.runtime import resolve_device
from viola_rl.agents.trainer import Trainer
from viola_rl.distributed import env_context, per_rank_batch
from viola_rl.keys import ObsKeys
from viola_rl.modules import PolicyConfig, ProprioNorm

__all__ = ["demo_windows", "fill_proprio_norms", "make_trainer", "training_names"]


def training_names(info: Mapping[str, Any], num_demos: int | None) -> list[str]:
    """The training demos of a dataset described by ``info`` (:func:`~viola_rl.agents.dataset_info.read_dataset_info`)."""
    names = info["names"]
    return names[:num_demos] if num_demos else names


def fill_proprio_norms(
    policy: nn.Module, dataset: str | os.PathLike, names: Sequence[str], obs_keys: ObsKeys | None = None
) -> None:
    """Fill every :class:`ProprioNorm` of ``policy`` with the proprio mean / std over the demos ``names``
    (the arm and gripper inputs ``obs_keys`` name; default: the project's keys)."""
    from viola_rl.data.inputs import proprio_stats

    values = proprio_stats(dataset, obs_keys or ObsKeys(), names)
    for module in policy.modules():
        if isinstance(module, ProprioNorm):
            module.set_stats(values)


def demo_windows(
    dataset: str | os.PathLike,
    names: Sequence[str],
    *,
    seq_len: int,
    batch_size: int,
    proposals: bool,
    obs_keys: ObsKeys | None = None,
    image_size: int | None = None,
    file_image_sizes: Mapping[str, Sequence[int]] | None = None,
):
    """A sampler of (batch_size, seq_len) windows of the demos ``names``, with ``proposals`` when asked; in a
    torchrun job, this rank's share of a global batch of ``batch_size`` windows.

    A file with other keys than the policy's (``obs_keys``) or other image sizes (``file_image_sizes`` per
    camera key vs ``image_size``) is loaded through :func:`viola_rl.data.inputs.load_policy_inputs`: renamed,
    concatenated, resized, boxes scaled."""
    from viola_rl.data.sampler import SequenceDataset

    keys = obs_keys or ObsKeys()
    sizes = {tuple(s) for s in (file_image_sizes or {}).values()}
    same = keys.is_default() and (image_size is None or sizes <= {(image_size, image_size)})
    if same:
        source: Any = dataset
        obs = [*IMAGE_KEYS, *PROPRIO_KEYS] + (["proposals"] if proposals else [])
    else:
        from viola_rl.data.inputs import load_policy_inputs

        source, obs = load_policy_inputs(dataset, names, keys, int(image_size), proposals=proposals), None
    ctx = env_context()
    if ctx is None:
        # seed=None: the sampler draws from torch's global RNG, which the trainer checkpoints and restores
        return SequenceDataset(source, obs, split=list(names), seq_len=seq_len, batch_size=batch_size)
    # every rank draws the global batch from its own generator, in the same state on every rank (seeded
    # from the config by make_trainer, checkpointed by the trainer), and keeps its rows
    return SequenceDataset(
        source,
        obs,
        split=list(names),
        seq_len=seq_len,
        batch_size=per_rank_batch(batch_size, ctx.world_size),
        seed=0,
        shard=(ctx.rank, ctx.world_size),
    )


def make_trainer(
    policy: nn.Module,
    policy_config: PolicyConfig,
    config: TrainConfig,
    data: Any,
    heldout: Any = None,
    *,
    logger: Any = None,
    checkpoint_dir: Path | None = None,
    task: str | None = None,
) -> Trainer:
    """The behaviour-cloning :class:`Trainer` of ``policy`` on the windows ``data`` (``heldout`` measured).

    Batches are augmented by the preset's shift (and random erasing where ``policy_config`` records it); the
    loss module is stored channels-last where ``policy_config`` says so;
    checkpoints carry the policy config and task, so a snapshot can be loaded into a matching agent."""
    from viola_rl.data.augment import make_augmentation
    from viola_rl.objectives import ViolaBCLoss

    k = policy_config.num_proposals

    def top_k(td: TensorDictBase) -> TensorDictBase:
        if "proposals" in td.keys():
            td.set("proposals", td.get("proposals")[..., :k, :].contiguous())  # top-K by score
        return td

    def sample() -> TensorDictBase:
        return top_k(data.sample())

    device = resolve_device(config.device)
    generators = []  # the samplers' private generators (torchrun jobs): checkpointed with the trainer
    for i, source in enumerate((data, heldout)):
        if source is not None and hasattr(source, "to"):
            source.to(device)  # CUDA: pinned host memory, non-blocking copies
        gen = getattr(source, "generator", None)
        if gen is not None:
            gen.manual_seed(config.seed + i)
            generators.append(gen)

    augment = make_augmentation(
        shift=config.crop_pad,
        random_erasing=policy_config.random_erasing,
        image_size=policy_config.image_size,
    )
    augment.train()
    return Trainer(
        policy,
        ViolaBCLoss(policy),
        sample,
        config,
        steps_per_epoch=max(1, len(data) // config.batch_size),
        augment=augment,
        channels_last=policy_config.channels_last,
        logger=logger,
        checkpoint_dir=checkpoint_dir,
        extra={"policy_config": policy_config_dict(policy_config), "task": task, "policy": config.policy},
        heldout_sample=None if heldout is None else (lambda: top_k(heldout.sample())),
        generators=generators,
        mask_key="mask",  # ViolaBCLoss is a mean over the real steps
    )
