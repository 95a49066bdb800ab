"""Pieces every online method shares: collector envs and collectors, n-step transitions of whole episodes, and the modules that
read stored features (the encoder over token windows, the BC head as a TorchRL actor).

The replay buffers hold what :func:`episode_transitions` writes: per step the embedding (frozen encoder) or the
window of per-frame tokens (``finetune_encoder=True``), the action, the n-step reward and the features of the
observation n steps on, so an update never runs the CNNs.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.modules import ProbabilisticActor

from viola_rl.agents.online.config import OnlineConfig
from viola_rl.keys import PROPRIO_KEYS
from viola_rl.modules.encoder import EMBEDDING_KEY, ObjectCentricEncoder
from viola_rl.modules.gmm import GMM, GMMHead
from viola_rl.processes import require_main_guard

__all__ = ["WINDOW_KEY", "WINDOW_MASK_KEY", "episode_transitions", "make_collector", "make_collector_env"]

WINDOW_KEY, WINDOW_MASK_KEY = ("viola", "window"), ("viola", "window_mask")


def make_collector_env(
    task: str,
    variant: str,
    image_size: int,
    horizon: int | None,
    seed: int,
    proprio_keys: Sequence[str],
    render_quality: str = "fast",
    proposal_module: nn.Module | None = None,
    num_proposals: int | None = None,
):
    """``make_env`` + ``InitTracker`` (writes ``is_init``, which resets the policy's token history), with the
    evaluation protocol's warm-up after every reset (5 zero-motion steps, gripper open, as the demos and the
    evaluation start). With ``proposal_module`` (and ``num_proposals``, its K) a
    :class:`~viola_rl.proposals.transform.ProposalTransform` adds ``proposals`` to every observation, so a
    VIOLA policy reads them like any other key (in a worker process: proposed there, next to the simulator).
    Module-level so ``functools.partial`` of it (module included) pickles into collector workers, as
    :func:`viola_rl.evaluation.parallel.worker_env_fn` does for the evaluation's workers."""
    from torchrl.envs import Compose, InitTracker, TransformedEnv

    from viola_rl.envs import ProposalTransform, make_env
    from viola_rl.evaluation.engine import WARMUP_STEPS

    kwargs = {} if horizon is None else {"horizon": horizon}
    env = make_env(task, variant, image_size=image_size, proprio_keys=proprio_keys, seed=seed,
                   warmup_steps=WARMUP_STEPS, render_quality=render_quality, **kwargs)  # fmt: skip
    if proposal_module is None:
        return TransformedEnv(env, InitTracker())
    if num_proposals is None:
        raise ValueError("make_collector_env: proposal_module needs num_proposals (K)")
    proposals = ProposalTransform(proposal_module, int(num_proposals))
    return TransformedEnv(env, Compose(proposals, InitTracker()))


def make_collector(
    policy: TensorDictModuleBase,
    total_frames: int,
    task: str,
    config: OnlineConfig,
    image_size: int,
    *,
    seed: int,
    render_quality: str = "fast",
    proposals: tuple[nn.Module, int] | None = None,
):
    """A TorchRL collector of ``config.num_workers`` envs of :func:`make_collector_env` (worker ``w`` seeded
    ``seed + w``): the in-process :class:`~viola_rl.agents.online.resume.ResumableCollector` (a TorchRL
    ``Collector``) for one worker, else a ``MultiSyncCollector`` running one in each worker process; with
    ``config.collector == "ray"`` TorchRL's ``RayCollector`` (:mod:`.ray_collector`). ``proposals``
    (the policy's proposal module, K): every env proposes the boxes of its frames (the policy reads
    ``proposals``); None for a policy that reads none."""
    from torchrl.collectors import MultiSyncCollector

    from viola_rl.agents.online.resume import ResumableCollector

    cfg = config
    module, k = proposals if proposals is not None else (None, None)
    fns = [
        functools.partial(make_collector_env, task, cfg.variant, image_size, cfg.horizon, seed + w,
                          PROPRIO_KEYS, render_quality, module, k)
        for w in range(cfg.num_workers)
    ]  # fmt: skip
    if cfg.collector == "ray":
        from viola_rl.agents.online.ray_collector import make_ray_collector

        return make_ray_collector(fns, policy, cfg.frames_per_batch, total_frames, cfg.ray_address, seed=seed)
    if cfg.num_workers == 1:
        return ResumableCollector(
            fns[0], policy, frames_per_batch=cfg.frames_per_batch, total_frames=total_frames
        )
    from torchrl.weight_update import SharedMemWeightSyncScheme

    require_main_guard(f"an online collector with num_workers={cfg.num_workers}")

    # atomic: each worker acts with a private copy of the weights that changes only when learn() calls
    # update_policy_weights_() after its updates; the default (non-atomic, torchrl 0.15) lets workers read
    # the weights in place while the optimiser writes them, so one action could mix two versions.
    # collector_class: each worker runs a ResumableCollector (seeded RNGs; its episode in flight goes into the
    # checkpoint and comes back on resume: resume.py)
    return MultiSyncCollector(
        fns, policy, frames_per_batch=cfg.frames_per_batch, total_frames=total_frames, num_threads=1,
        weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
        collector_class=functools.partial(ResumableCollector, rng_seed=seed),
    )  # fmt: skip


# ------------------------------------------------------------------------------------------ transitions
def _windows(tokens: torch.Tensor, history: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(L, T, N, D) windows ending at each frame and their (L, T) masks (False before the first frame)."""
    idx = torch.arange(tokens.shape[0])[:, None] - (history - 1) + torch.arange(history)[None]
    mask = idx >= 0
    return tokens[idx.clamp_min(0)] * mask[..., None, None], mask


@torch.no_grad()
def _embed(encoder: ObjectCentricEncoder, windows: torch.Tensor, mask: torch.Tensor, chunk: int = 256):
    return torch.cat(
        [
            encoder.aggregate(windows[i : i + chunk], mask[i : i + chunk])
            for i in range(0, len(windows), chunk)
        ]
    )


def episode_transitions(
    tokens: torch.Tensor,
    actions: torch.Tensor,
    rewards: torch.Tensor,
    terminated: bool,
    *,
    encoder: ObjectCentricEncoder,
    history: int,
    n_step: int = 3,
    gamma: float = 0.99,
    store: Literal["embedding", "tokens"] = "embedding",
    mc_return: bool = False,
) -> TensorDict:
    """n-step transitions (L,) of one complete episode.

    Args:
        tokens: (L + 1, N_tok, D) per-frame tokens of the L observations and the final next observation.
        actions: (L, A); rewards: (L,) (sparse 1 on success).
        terminated: the episode ended in success (no bootstrap past its end); else it was cut by the
            horizon and the last transitions bootstrap from the final next observation.

    Step t gets ``("next", "reward")`` = sum_{j<k} gamma^j r_{t+j} with k = min(n, L - t), the features of
    observation t + k under ``"next"``, ``steps_to_next_obs`` = k (the loss discounts by gamma^k) and
    ``("next", "terminated")`` = terminated and t + k == L. (Own code rather than ``MultiStepTransform``:
    the episode is complete here, and its features need the whole episode anyway.) With ``mc_return`` step t
    also gets ``mc_return`` = sum_{j>=t} gamma^(j-t) r_j, the discounted return that followed it (Cal-QL).
    """
    length = actions.shape[0]
    if tokens.shape[0] != length + 1 or rewards.reshape(-1).shape[0] != length:
        raise ValueError(
            f"need tokens (L+1, ...), actions (L, A), rewards (L,); got {tokens.shape[0]}, {length}"
        )
    t = torch.arange(length)
    k = (length - t).clamp_max(n_step)
    r = torch.cat([rewards.reshape(-1).float(), torch.zeros(n_step)])
    ret = sum(gamma**j * r[t + j] * (j < k) for j in range(n_step))
    nxt = t + k
    end = nxt == length
    windows, mask = _windows(tokens, history)
    if store == "embedding":
        emb = _embed(encoder, windows, mask)
        obs, next_obs = {EMBEDDING_KEY: emb[:length]}, {EMBEDDING_KEY: emb[nxt]}
    else:
        w = windows.to(torch.bfloat16)
        obs = {WINDOW_KEY: w[:length], WINDOW_MASK_KEY: mask[:length]}
        next_obs = {WINDOW_KEY: w[nxt], WINDOW_MASK_KEY: mask[nxt]}
    td = TensorDict({**obs, "action": actions.float(), "steps_to_next_obs": k[:, None]}, [length])
    if mc_return:
        disc = gamma ** torch.arange(length, dtype=torch.float64)
        togo = (rewards.reshape(-1).double() * disc).flip(0).cumsum(0).flip(0) / disc
        td.set("mc_return", togo.float()[:, None])
    td["next"] = TensorDict(
        {
            **next_obs,
            "reward": ret[:, None].float(),
            "done": end[:, None],
            "terminated": (end & bool(terminated))[:, None],
        },
        [length],
    )
    return td


# ------------------------------------------------------------------------------------------ feature modules
class _WindowEmbedding(TensorDictModuleBase):
    """The encoder's temporal transformer over stored token windows -> ``("viola", "embedding")``."""

    def __init__(self, encoder: ObjectCentricEncoder) -> None:
        super().__init__()
        self.encoder = encoder
        self.in_keys, self.out_keys = [WINDOW_KEY, WINDOW_MASK_KEY], [EMBEDDING_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        window = tensordict.get(WINDOW_KEY).float()
        tensordict.set(EMBEDDING_KEY, self.encoder.aggregate(window, tensordict.get(WINDOW_MASK_KEY)))
        return tensordict


def _head_actor(head: GMMHead, action_dim: int, feature: TensorDictModuleBase | None) -> ProbabilisticActor:
    """The BC head as a ProbabilisticActor on stored features (for the filtered-BC and AWR losses); ``feature``
    (a :class:`_WindowEmbedding`) first turns stored token windows into the embedding."""
    from tensordict.nn import InteractionType, TensorDictSequential
    from torchrl.data import Bounded

    mods: list[TensorDictModuleBase] = [] if feature is None else [feature]
    mods.append(TensorDictModule(head, in_keys=[EMBEDDING_KEY], out_keys=["loc", "scale", "logits"]))
    return ProbabilisticActor(
        TensorDictSequential(*mods), in_keys=["loc", "scale", "logits"], out_keys=["action"],
        spec=Bounded(-torch.ones(action_dim), torch.ones(action_dim), (action_dim,)),
        distribution_class=GMM, default_interaction_type=InteractionType.RANDOM,
    )  # fmt: skip
