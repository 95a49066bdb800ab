"""VIOLA's object-centric encoder as a part of other agents (SAC, PPO, ... on TorchRL envs).

Three pieces, used together::

    from torchrl.envs import TransformedEnv
    from viola_rl.envs import make_env
    from viola_rl.modules.compose import EncoderEmbedding, history_transform, load_encoder

    encoder = load_encoder("sorting_viola.pt")                    # a VIOLA.save() file (or a fresh encoder)
    env = TransformedEnv(make_env("sorting", image_size=64), history_transform(encoder.net.config.history))
    embed = EncoderEmbedding(encoder, frozen=True)                # obs windows -> ("viola", "embedding")
    td = embed(env.reset())                                       # td["viola", "embedding"]: (D,)

Contract of :class:`EncoderEmbedding` (the module other agents put in front of their actor and critic):

- Reads, per env (any batch shape ``*B``, including none): ``agentview_image`` and
  ``robot0_eye_in_hand_image`` (*B, T, 3, H, W) uint8, ``robot0_joint_pos`` (*B, T, 7) and
  ``robot0_gripper_qpos`` (*B, T, 2) float: the last ``T`` steps, oldest first, as
  :func:`history_transform` stacks them (a key without the ``T`` dimension is taken as a window of one step).
  ``proposals`` (*B, T, K, 4) XYXY pixels for a VIOLA encoder (a Patch encoder reads none): the env computes
  them, e.g. ``history_transform(..., proposal_module=default_proposal_module(...), num_proposals=K)``;
  without them the embedding raises ``KeyError``.
  Optionally ``step_count`` (*B, 1) (TorchRL's ``StepCounter``): the window's first ``T - min(step_count + 1,
  T)`` steps are padding of a young episode (copies of its first frame) and are masked out, exactly as VIOLA
  trains and acts.
- Writes ``("viola", "embedding")`` (*B, D), D = ``embed_dim`` (VIOLAConfig): "the embedding" is the output of
  VIOLA's temporal transformer at the action token of the NEWEST step of the window (the same vector VIOLA's
  GMM head reads in :meth:`viola_rl.VIOLA.predict`).
- Frozen (``frozen=True``, the default): the encoder's parameters get ``requires_grad=False``, it runs in eval
  mode under ``torch.no_grad`` and ``.train()`` on a parent module does not switch it back to training mode.
  Unfrozen: gradients of whatever reads the embedding reach the encoder (its dropout / box noise follow
  ``train()`` / ``eval()``).

The encoder itself (:class:`viola_rl.modules.ObjectCentricEncoder`) is shared, not copied: the same object can
be inside a VIOLA agent, an :class:`viola_rl.agents.online.OnlineFinetuner` and an ``EncoderEmbedding``.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs import CatFrames, Compose, InitTracker, StepCounter, UnsqueezeTransform

from viola_rl.hardware import saved_policy_config
from viola_rl.keys import IMAGE_KEYS, OBS_KEYS, PROPOSALS, PROPRIO_KEYS
from viola_rl.modules.config import policy_config_from_dict
from viola_rl.modules.encoder import EMBEDDING_KEY, ObjectCentricEncoder, missing_proposals
from viola_rl.modules.policies import find_module, make_actor
from viola_rl.modules.saved import load_weights_only, read_model_file
from viola_rl.proposals.transform import ProposalTransform

__all__ = [
    "EncoderEmbedding",
    "STEP_COUNT_KEY",
    "add_next_embedding",
    "default_proposal_module",
    "history_transform",
    "load_encoder",
]

log = logging.getLogger(__name__)

VECTOR_KEYS = PROPRIO_KEYS
PROPOSALS_KEY = PROPOSALS
STEP_COUNT_KEY = "step_count"


# ------------------------------------------------------------------------------------------ loading
def load_encoder(
    checkpoint_path: str | os.PathLike,
    *,
    device: str | torch.device = "cpu",
) -> ObjectCentricEncoder:
    """The object-centric encoder of a saved VIOLA (or VIOLA-Patch) policy, with its trained weights.

    ``checkpoint_path``: a :meth:`viola_rl.VIOLA.save` file, or an ``OnlineFinetuner.save()`` directory (its
    ``bc.pt`` gives the architecture, its ``online.pt`` the possibly fine-tuned encoder weights).
    The encoder reads ``proposals`` from its input; :func:`default_proposal_module` with the same
    checkpoint gives the module that proposes them, for :func:`history_transform` on the env.
    Its config (a :class:`~viola_rl.modules.VIOLAConfig` or :class:`~viola_rl.modules.VIOLAPatchConfig`) is
    ``encoder.net.config``. The encoder comes back in eval mode
    and trainable; freeze it with :class:`EncoderEmbedding` (``frozen=True``) or
    ``encoder.requires_grad_(False).eval()``.
    """
    path = Path(checkpoint_path)
    online = None
    if path.is_dir():
        if not (path / "bc.pt").exists():
            raise FileNotFoundError(
                f"{path} is a directory without bc.pt; expected an OnlineFinetuner.save() dir"
            )
        online = path / "online.pt"
        path = path / "bc.pt"
    elif not path.exists():
        raise FileNotFoundError(f"no VIOLA checkpoint at {path}")
    data = read_model_file(path)
    kind = data.get("train_config", {}).get("policy", "viola")
    if kind not in ("viola", "patch"):
        raise ValueError(
            f"{path} holds a {kind!r} policy, which has no object-centric encoder; use a 'viola' or 'patch' one"
        )
    config = policy_config_from_dict(saved_policy_config(data), kind)
    actor = make_actor(config)
    actor.load_state_dict(data["policy"])
    encoder = find_module(actor, ObjectCentricEncoder)
    if online is not None and online.exists():
        state = load_weights_only(
            online, "OnlineFinetuner checkpoint", "pass an OnlineFinetuner.save() folder"
        )
        encoder.load_state_dict(state["encoder"])
    log.info("loaded the %s encoder of %s (D = %d, T = %d)", kind, path, config.embed_dim, config.history)
    return encoder.to(device).eval()


def default_proposal_module(
    image_size: int, num_proposals: int, checkpoint: str | os.PathLike | None = None
) -> nn.Module:
    """The shipped sim-pretrained RPN as a TensorDict module (``agentview_image`` -> ``proposals``, K boxes).

    With ``checkpoint`` (a :meth:`viola_rl.VIOLA.save` file or an ``OnlineFinetuner.save()`` directory), the
    shipped weights that proposed that policy's training demos (its ``proposal_source``), as
    :meth:`viola_rl.VIOLA.get_proposal_module` picks them; else the current default. Frames smaller than the
    RPN's 128 px are upsampled for it and the boxes scaled back (as :meth:`viola_rl.VIOLA.predict` does).
    Raises ``FileNotFoundError`` when the weights are not installed.
    """
    from viola_rl.proposals.rpn import proposal_module_for, saved_proposal_source

    source = None
    if checkpoint is not None:
        path = Path(checkpoint)
        source = saved_proposal_source(read_model_file(path / "bc.pt" if path.is_dir() else path))
    return proposal_module_for(source, image_size, num_proposals)


# ------------------------------------------------------------------------------------------ env side
def history_transform(
    history: int,
    *,
    image_keys: Sequence[str] = IMAGE_KEYS,
    vector_keys: Sequence[str] = VECTOR_KEYS,
    box_keys: Sequence[str] = (),
    proposal_module: nn.Module | None = None,
    num_proposals: int | None = None,
) -> Compose:
    """TorchRL transforms that make a single-step env deliver windows of its last ``history`` steps.

    ``StepCounter`` (writes ``step_count``, from which :class:`EncoderEmbedding` masks the padding), then per
    key ``UnsqueezeTransform`` + ``CatFrames(padding="same")``: images (3, H, W) -> (T, 3, H, W), vectors
    (F,) -> (T, F), boxes (K, 4) -> (T, K, 4) (e.g. ``box_keys=["proposals"]`` after a proposal transform).
    A fresh episode's window repeats its first frame (as VIOLA's training windows do).
    With ``proposal_module`` (and ``num_proposals``, its K), a :class:`ProposalTransform` first adds
    ``proposals`` per frame, stacked to (T, K, 4) as well.
    """
    if history < 1:
        raise ValueError(f"history must be >= 1, got {history}")
    # InitTracker: the collector looks for ``is_init`` before it runs a policy with a per-episode state
    parts: list = [StepCounter(), InitTracker()]
    if proposal_module is not None:
        if num_proposals is None:
            raise ValueError("history_transform(proposal_module=...) also needs num_proposals (its K)")
        parts.insert(0, ProposalTransform(proposal_module, num_proposals))
        box_keys = [*box_keys, PROPOSALS_KEY]
    for keys, dim in ((image_keys, -4), (vector_keys, -2), (box_keys, -3)):
        if keys:
            parts += [
                UnsqueezeTransform(dim, in_keys=list(keys)),
                CatFrames(history, dim, in_keys=list(keys)),
            ]
    return Compose(*parts)


# ------------------------------------------------------------------------------------------ module
class EncoderEmbedding(TensorDictModuleBase):
    """Observation windows -> the encoder's embedding of the newest step (the contract is in the module doc).

    Args:
        encoder: an :class:`ObjectCentricEncoder` (shared, not copied; e.g. from :func:`load_encoder`).
        frozen: freeze the encoder (no gradients, eval mode, no autograd graph); see the module docstring.
        out_key: where the embedding goes.
    """

    def __init__(
        self,
        encoder: ObjectCentricEncoder,
        *,
        frozen: bool = True,
        out_key: str | tuple[str, ...] = EMBEDDING_KEY,
    ) -> None:
        super().__init__()
        if not isinstance(encoder, ObjectCentricEncoder):
            raise TypeError(f"EncoderEmbedding needs an ObjectCentricEncoder, got {type(encoder).__name__}")
        self.encoder = encoder
        self.frozen = frozen
        self.in_keys = list(encoder.in_keys) + [STEP_COUNT_KEY]
        self.out_keys = [out_key]
        self.embed_dim = encoder.net.config.embed_dim
        if frozen:
            encoder.requires_grad_(False).eval()

    def train(self, mode: bool = True) -> EncoderEmbedding:
        super().train(mode)
        if self.frozen:
            self.encoder.eval()
        return self

    def _window(self, td: TensorDictBase) -> TensorDict:
        """The inputs as a (N, T) TensorDict (N = all batch elements), padding single steps to T = 1."""
        img = td.get(IMAGE_KEYS[0])
        stacked = img.ndim - td.batch_dims == 4
        if img.ndim - td.batch_dims not in (3, 4):
            raise ValueError(
                f"{IMAGE_KEYS[0]} must be (*batch, T, 3, H, W) or (*batch, 3, H, W); got {tuple(img.shape)} "
                f"with batch {tuple(td.batch_size)}"
            )
        keys = list(OBS_KEYS) + ([PROPOSALS_KEY] if self.encoder.uses_proposals else [])
        n = td.batch_size.numel()
        out = {}
        for key in keys:
            if key not in td.keys():
                if key == PROPOSALS_KEY:
                    how = "ProposalTransform (history_transform(..., proposal_module=..., num_proposals=K))"
                    raise KeyError(missing_proposals("EncoderEmbedding", td, how))
                raise KeyError(f"EncoderEmbedding needs {key!r}; the input has {sorted(map(str, td.keys()))}")
            x = td.get(key)
            x = x if stacked else x.unsqueeze(td.batch_dims)
            out[key] = x.reshape(n, *x.shape[td.batch_dims :])
        t = out[IMAGE_KEYS[0]].shape[1]
        return TensorDict(out, batch_size=[n, t], device=img.device)

    def _mask(self, td: TensorDictBase, n: int, t: int, device: torch.device) -> torch.Tensor | None:
        count = td.get(STEP_COUNT_KEY, None)
        if count is None:
            return None
        length = (count.reshape(n).to(device) + 1).clamp(1, t)
        return torch.arange(t, device=device)[None, :] >= (t - length[:, None])

    def embed(self, td: TensorDictBase) -> torch.Tensor:
        """The embedding (*batch, D) of the observation windows in ``td`` (does not write into ``td``)."""
        window = self._window(td)
        n, t = window.batch_size
        mask = self._mask(td, n, t, window.device)
        tokens = self.encoder.encode_frames(window)  # (N, T, N_tok, D)
        return self.encoder.aggregate(tokens, mask).reshape(*td.batch_size, -1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.frozen:
            with torch.no_grad():
                emb = self.embed(tensordict)
        else:
            emb = self.embed(tensordict)
        tensordict.set(self.out_keys[0], emb)
        return tensordict


@torch.no_grad()
def add_next_embedding(batch: TensorDictBase, embed: EncoderEmbedding) -> TensorDictBase:
    """Write ``("next", <embedding key>)`` into a collector batch whose root already holds the embedding.

    For a FROZEN encoder the next observation's embedding of step t is the embedding of step t + 1 whenever
    t + 1 continues the same trajectory (same ``("collector", "traj_ids")``, step t not done), so only the
    remaining steps (episode ends, the batch's last step) run the encoder. Time is the last batch dimension
    (as TorchRL collectors return it). Returns ``batch``.
    """
    if not embed.frozen:
        raise ValueError("add_next_embedding reuses embeddings, which is only exact for a frozen encoder")
    key = embed.out_keys[0]
    emb = batch.get(key, None)
    if emb is None:
        raise KeyError(
            f"the batch has no {key!r}: collect with a policy that starts with the EncoderEmbedding"
        )
    traj = batch.get(("collector", "traj_ids"))
    done = batch.get(("next", "done")).reshape(traj.shape)
    need = torch.ones_like(done)
    need[..., :-1] = (traj[..., 1:] != traj[..., :-1]) | done[..., :-1]
    nxt = torch.empty_like(emb)
    nxt[..., :-1, :] = emb[..., 1:, :]
    idx = need.nonzero(as_tuple=True)
    if idx[0].numel():
        nxt[idx] = embed.embed(batch.get("next")[idx])
    batch.set(("next", key), nxt)
    return batch
