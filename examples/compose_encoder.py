"""SAC (TorchRL) on robosuite Sorting whose actor and critic read VIOLA's object-centric embedding.

Not VIOLA's own agent: a plain TorchRL SAC (``SACLoss``, a ``ProbabilisticActor`` with a ``TanhNormal``, a
``ValueOperator`` critic, a ``Collector`` and a replay buffer). The only VIOLA parts are the encoder and the
frame-history transform (:mod:`viola_rl.modules.compose`)::

    env (single step) -> history_transform (last T frames) -> EncoderEmbedding -> ("viola", "embedding")
                                                                                 -> SAC actor / twin critic

The reward of the task is sparse (1 on success), so a few minutes of SAC will not solve it: the point is a real
training loop on top of the encoder. With a frozen encoder (the default) the replay buffer stores embeddings;
``--finetune-encoder`` stores the observation windows and trains the encoder with the SAC losses.

    python examples/compose_encoder.py                                  # ~3 min on 2 CPU cores
    python examples/compose_encoder.py --encoder-checkpoint outputs/bc_sorting/cpu/model.pt
    python examples/compose_encoder.py --total-frames 40 --frames-per-batch 20 --horizon 10   # smoke run
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict.nn import InteractionType, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import TransformedEnv
from torchrl.modules import MLP, NormalParamExtractor, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from viola_rl.args import help_field, parse_dataclass
from viola_rl.envs import make_env
from viola_rl.modules import ObjectCentricEncoder, VIOLAConfig, grid_boxes
from viola_rl.modules.actor_critic import QNet
from viola_rl.modules.compose import (
    EncoderEmbedding,
    add_next_embedding,
    default_proposal_module,
    history_transform,
    load_encoder,
)
from viola_rl.modules.encoder import EMBEDDING_KEY, OBS_KEYS

log = logging.getLogger("compose_encoder")


@dataclass
class Args:
    task: Literal["sorting", "stacking", "kitchen"] = help_field(
        "sorting", "robosuite task (viola_envs name)"
    )
    image_size: int = help_field(64, "camera image side in pixels (divisible by 8)")
    horizon: int = help_field(100, "episode length in env steps")
    encoder_checkpoint: str = help_field(
        "", "a VIOLA.save() file to take the trained encoder from; empty: a freshly initialised small encoder"
    )
    history: int = help_field(
        4, "frames per encoder window (fresh encoder only; a checkpoint brings its own)"
    )
    num_proposals: int = help_field(10, "region proposals per frame (fresh encoder only)")
    finetune_encoder: bool = help_field(
        False, "train the encoder with the SAC losses (slow on CPU) instead of keeping it frozen"
    )
    total_frames: int = help_field(800, "env steps to collect")
    frames_per_batch: int = help_field(100, "env steps per collector batch; updates run after each batch")
    learning_starts: int = help_field(200, "env steps before the first update")
    utd: float = help_field(0.5, "gradient updates per collected env step")
    batch_size: int = help_field(128, "transitions per gradient step")
    buffer_size: int = help_field(100_000, "replay capacity (transitions)")
    hidden: int = help_field(256, "width of the two hidden layers of the actor and of each critic")
    lr: float = help_field(3e-4, "Adam learning rate of the actor, the critics and the entropy temperature")
    encoder_lr: float = help_field(1e-4, "Adam learning rate of the encoder (with --finetune-encoder)")
    gamma: float = help_field(0.99, "discount per env step")
    tau: float = help_field(0.005, "Polyak rate of the target critics")
    seed: int = help_field(0, "seed of the networks, the collector's env and the replay sampling")
    threads: int = help_field(2, "torch threads of this process")


def parse_args(argv: Sequence[str] | None = None) -> Args:
    """The command line of ``Args`` (each field's help is its ``--help`` text)."""
    return parse_dataclass(
        Args, argv, description=__doc__,
        example="python examples/compose_encoder.py --total-frames 40 --frames-per-batch 20 --horizon 10",
    )  # fmt: skip


# ------------------------------------------------------------------------------------ encoder
def make_encoder(args: Args) -> tuple[ObjectCentricEncoder, nn.Module | None]:
    """The encoder and its proposal source (None when it needs none)."""
    if args.encoder_checkpoint:
        encoder = load_encoder(args.encoder_checkpoint)
        cfg = encoder.net.config
        if cfg.image_size != args.image_size:
            raise SystemExit(
                f"the checkpoint's encoder takes {cfg.image_size} px images: --image-size {cfg.image_size}"
            )
    else:
        cfg = VIOLAConfig(
            image_size=args.image_size, history=args.history, num_proposals=args.num_proposals, embed_dim=64,
            num_layers=2, num_heads=4, head_dim=16, ff_dim=128, action_dim=4, cnn_autocast=False,
        )  # fmt: skip
        encoder = None
    if encoder is None or encoder.uses_proposals:
        try:  # prefer the shipped sim-pretrained RPN
            # with a checkpoint: the weights that proposed its training demos
            proposals = default_proposal_module(
                cfg.image_size, cfg.num_proposals, args.encoder_checkpoint or None
            )
        except FileNotFoundError:
            if encoder is not None:
                raise
            # no RPN weights installed: a fixed patch grid stands in for proposals (the VIOLA-Patch encoder)
            log.warning("no shipped RPN weights: using a 4x4 patch grid instead of object proposals")
            return ObjectCentricEncoder(cfg, fixed_boxes=grid_boxes(cfg.image_size, 4)), None
        return encoder if encoder is not None else ObjectCentricEncoder(cfg), proposals
    return encoder, None


# ------------------------------------------------------------------------------------ SAC networks
def make_sac(args: Args, embed_dim: int, action_spec) -> tuple[ProbabilisticActor, ValueOperator]:  # noqa: ANN001
    """Actor ``embedding -> TanhNormal(loc, scale)`` and one critic ``(embedding, action) -> Q``."""
    action_dim = action_spec.shape[-1]
    actor_net = nn.Sequential(
        MLP(in_features=embed_dim, out_features=2 * action_dim, num_cells=[args.hidden] * 2),
        NormalParamExtractor(),
    )
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=[EMBEDDING_KEY], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        default_interaction_type=InteractionType.RANDOM,
    )
    critic = ValueOperator(QNet(embed_dim, action_dim, (args.hidden,) * 2), in_keys=[EMBEDDING_KEY, "action"])
    return actor, critic


def main(argv: Sequence[str] | None = None) -> dict[str, list[float]]:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    # ---------------------------------------------------------------- env + encoder
    encoder, proposals = make_encoder(args)
    cfg = encoder.net.config
    env = TransformedEnv(  # proposals once per new frame, then windows of the last T steps of every key
        make_env(args.task, image_size=args.image_size, proprio_keys=OBS_KEYS[2:], seed=args.seed,
                 horizon=args.horizon),
        history_transform(cfg.history, proposal_module=proposals, num_proposals=cfg.num_proposals),
    )  # fmt: skip
    embed = EncoderEmbedding(encoder, frozen=not args.finetune_encoder)  # reads the env's `proposals`
    actor, critic = make_sac(args, embed.embed_dim, env.action_spec)
    policy = TensorDictSequential(embed, actor)  # the composed actor: observation windows -> action

    # ---------------------------------------------------------------- loss, optimisers, replay
    loss = SACLoss(actor, critic, num_qvalue_nets=2, loss_function="l2", action_spec=env.action_spec)
    loss.make_value_estimator(gamma=args.gamma)
    target_updater = SoftUpdate(loss, tau=args.tau)
    optim = torch.optim.Adam(
        [{"params": list(loss.actor_network_params.values(True, True))},
         {"params": list(loss.qvalue_network_params.values(True, True))},
         {"params": [loss.log_alpha]}], lr=args.lr,
    )  # fmt: skip
    encoder_optim = (
        torch.optim.Adam(encoder.parameters(), lr=args.encoder_lr) if args.finetune_encoder else None
    )
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(args.buffer_size), batch_size=args.batch_size)
    obs_keys = (
        [EMBEDDING_KEY] if embed.frozen else [k for k in embed.in_keys if k in env.observation_spec.keys()]
    )
    keep = ["action", *obs_keys, *[("next", k) for k in (*obs_keys, "reward", "done", "terminated")]]

    # ---------------------------------------------------------------- training loop
    # the env already has every transform the policy needs (no recurrent state): never add any
    collector = Collector(
        env, policy, frames_per_batch=args.frames_per_batch, total_frames=args.total_frames,
        auto_register_policy_transforms=False,
    )  # fmt: skip
    history_log: dict[str, list[float]] = {
        "frames": [],
        "loss_qvalue": [],
        "loss_actor": [],
        "loss_alpha": [],
    }
    frames, updates, debt, episodes, successes = 0, 0, 0.0, 0, 0
    start = time.time()
    for batch in collector:
        if embed.frozen:
            add_next_embedding(batch, embed)
        buffer.extend(batch.select(*keep).reshape(-1))
        frames += batch.numel()
        done = batch.get(("next", "done")).reshape(-1)
        episodes += int(done.sum())
        successes += int((done & batch.get(("next", "success")).reshape(-1)).sum())
        if frames < args.learning_starts:
            continue
        debt += args.utd * batch.numel()
        metrics: dict[str, float] = {}
        while debt >= 1:
            sample = buffer.sample()
            if not embed.frozen:  # the encoder runs inside the update, with gradients for the current step
                embed(sample)
                with torch.no_grad():
                    embed(sample.get("next"))
            out = loss(sample)
            total = out["loss_qvalue"] + out["loss_actor"] + out["loss_alpha"]
            optim.zero_grad(set_to_none=True)
            if encoder_optim is not None:
                encoder_optim.zero_grad(set_to_none=True)
            total.backward()
            optim.step()
            if encoder_optim is not None:
                encoder_optim.step()
            target_updater.step()
            updates, debt = updates + 1, debt - 1
            metrics = {
                k: float(out[k].detach()) for k in ("loss_qvalue", "loss_actor", "loss_alpha", "alpha")
            }
        collector.update_policy_weights_()
        if not metrics:
            continue
        history_log["frames"].append(float(frames))
        for k in ("loss_qvalue", "loss_actor", "loss_alpha"):
            history_log[k].append(metrics[k])
        sps = frames / (time.time() - start)
        print(
            f"frames {frames:6d}  updates {updates:5d}  train/loss_qvalue {metrics['loss_qvalue']:.4f}  "
            f"train/loss_actor {metrics['loss_actor']:.4f}  train/loss_alpha {metrics['loss_alpha']:.4f}  "
            f"train/alpha {metrics['alpha']:.4f}  rollout/episodes {episodes}  rollout/successes {successes}  "
            f"charts/SPS {sps:.1f}",
            flush=True,
        )
    collector.shutdown()
    print(f"done: {frames} frames, {updates} updates, {time.time() - start:.1f} s")
    return history_log


if __name__ == "__main__":
    main()
