"""Networks of the online (IBRL) path: the RL actor, the twin critics and the IBRL action selection.

All of them read VIOLA's per-step embedding ``("viola", "embedding")`` (..., D) written by
:class:`viola_rl.modules.ObjectCentricEncoder` (the same encoder object as the BC policy's), so the online
modules are small MLPs on top of the shared encoder:

- :class:`RLActorNet`: MLP with LayerNorm + dropout (0.5, IBRL) after every hidden layer and a tanh output.
- :class:`ResidualActorNet`: the same MLP over ``[embedding, a_IL]``, adding a bounded correction to the BC
  proposal (residual RL), zero at initialisation so the fine-tuned policy starts as the BC policy.
- :class:`SteeredGMMActorNet`: steers the frozen BC mixture from the inside: bounded shifts of its component
  weights and of the latent noise of each component's draw, zero at initialisation (the BC policy itself).
- :class:`QNet`: one critic head, MLP over ``[embedding, action]`` with LayerNorm in every hidden layer.
  TD3/IBRL's two heads are two parameter sets of this one module (TorchRL's ``TD3Loss`` stacks them).
- :class:`GMMProposal`: the BC policy's proposal from its GMM head: a sample of the mixture, or the most
  probable component's mean.
- :class:`IBRLSelector` / :func:`ibrl_select`: argmax over the proposals of ``min`` over the critic heads.
- :class:`WindowPolicy`: acting for TorchRL collectors over per-env token histories; :class:`BCPolicy` acts
  with the BC GMM head (AWR, filtered BC), :class:`IBRLPolicy` with both proposals, exploration noise and
  selection by the target critic.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn

from viola_rl.modules.encoder import EMBEDDING_KEY, ObjectCentricEncoder, missing_proposals
from viola_rl.modules.gmm import GMM, GMMHead

__all__ = [
    "BCPolicy",
    "FRAME_TOKENS_KEY",
    "GMMProposal",
    "IBRLPolicy",
    "IBRLSelector",
    "QNet",
    "RLActorNet",
    "VNet",
    "ResidualActorNet",
    "SteeredGMMActorNet",
    "WindowPolicy",
    "clamp_straight_through",
    "critic_heads_like",
    "ibrl_select",
    "is_residual",
    "is_steering",
    "make_bc_proposal",
    "make_critic",
    "make_rl_actor",
    "make_value_net",
]

#: the tokens of the newest frame only (N_tok, D), written by every :class:`WindowPolicy` for the replay buffer.
FRAME_TOKENS_KEY = ("viola", "frame_tokens")
ActMode = Literal["ibrl", "rl"]


def clamp_straight_through(
    x: torch.Tensor, low: float | torch.Tensor, high: float | torch.Tensor
) -> torch.Tensor:
    """``x`` clamped to ``[low, high]`` in the forward pass, with the identity's gradient (as DrQ-v2's and
    IBRL's truncated-normal samples pass it): a hard clamp gives zero gradient to every action it cut, so an
    actor whose action (plus target-policy noise, or plus its residual) lands past a bound gets no signal,
    not even one pulling it back."""
    return x + (x.clamp(low, high) - x).detach()


def _mlp(in_dim: int, hidden: Sequence[int], dropout: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    prev = in_dim
    for h in hidden:
        layers += [nn.Linear(prev, h), nn.LayerNorm(h)]
        if dropout > 0:
            layers.append(nn.Dropout(dropout))
        layers.append(nn.ReLU())
        prev = h
    return nn.Sequential(*layers)


class RLActorNet(nn.Module):
    """Deterministic RL actor: ``[Linear, LayerNorm, Dropout, ReLU] x len(hidden)`` -> Linear -> tanh.

    ``forward(embedding (..., D))`` -> action mean (..., A) in (-1, 1).
    """

    def __init__(
        self, in_dim: int, action_dim: int, hidden: Sequence[int] = (1024, 1024), dropout: float = 0.5
    ) -> None:
        super().__init__()
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"RLActorNet dropout must be in [0, 1), got {dropout!r}")
        self.body = _mlp(in_dim, hidden, dropout)
        self.out = nn.Linear(hidden[-1] if hidden else in_dim, action_dim)

    def forward(self, embedding: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.out(self.body(embedding.float())))


class ResidualActorNet(nn.Module):
    """Residual RL actor: a correction of at most ``scale`` per action dimension added to the BC proposal.

    ``forward(embedding (..., D), base (..., A))`` -> ``clamp(base + scale * tanh(MLP([embedding, base])), -1, 1)``
    (the clamp passes the gradient straight through: :func:`clamp_straight_through`)
    with the MLP of :class:`RLActorNet`. The output layer starts at zero, so the actor starts as the BC policy
    itself and the critic only ever ranks small corrections of the BC policy's own (sampled, multi-modal)
    actions; a deterministic actor fitted to the demos acts like the GMM's mode, which acts much worse than
    the GMM's samples.
    """

    residual = True

    def __init__(
        self,
        in_dim: int,
        action_dim: int,
        hidden: Sequence[int] = (1024, 1024),
        dropout: float = 0.5,
        scale: float = 0.2,
    ) -> None:
        super().__init__()
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"ResidualActorNet dropout must be in [0, 1), got {dropout!r}")
        if not 0.0 < scale <= 2.0:
            raise ValueError(
                f"ResidualActorNet scale must be in (0, 2] (actions lie in [-1, 1]), got {scale!r}"
            )
        self.scale = float(scale)
        self.body = _mlp(in_dim + action_dim, hidden, dropout)
        self.out = nn.Linear(hidden[-1] if hidden else in_dim + action_dim, action_dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, embedding: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
        base = base.float()
        delta = torch.tanh(self.out(self.body(torch.cat([embedding.float(), base], dim=-1))))
        return clamp_straight_through(base + self.scale * delta, -1.0, 1.0)


class SteeredGMMActorNet(nn.Module):
    """An RL actor that steers the frozen BC mixture instead of proposing an action of its own.

    The idea is DSRL's (Wagenmaker et al. 2025, "Steering Your Diffusion Policy with Latent Space RL"; PLAS,
    Zhou et al. 2020, before it): act in the latent space of the pretrained policy, so every action stays one
    that policy could take. For the BC policy's GMM the latent of a draw is the component ``k`` and the noise
    ``eps ~ N(0, I)`` of ``a = loc_k + scale_k * eps``. From ``(u, v) = MLP(embedding)`` (the MLP of
    :class:`RLActorNet`) this actor draws

        ``k ~ Cat(logits + logit_shift * tanh(u))``,  ``a = loc_k + scale_k * (shift * tanh(v_k) + eps)``,

    clamped to [-1, 1] with the gradient passed straight through. The output layer starts at zero, so the actor
    starts as the BC policy itself, sampling included. It can only re-weight the mixture's components by at most
    ``logit_shift`` (in logits) and move each component's draw by at most ``shift`` of that component's own
    standard deviation, per action dimension.

    The BC head (``head``) is read without gradient and held outside this module's parameters, so the actor's
    optimiser and TorchRL's functional copies never touch it (a filtered-BC step on it, ``self_imitation``,
    is seen at the next call).

    - ``forward(embedding (..., D), sample=True)`` -> action (..., A): a draw (``sample``) or, without, the
      shifted mean of the most probable shifted component.
    - :meth:`candidates`: one draw from every component and the component probabilities, for an actor loss that
      takes the exact expectation over the component choice (so the logit shift gets a gradient).
    """

    steering = True

    def __init__(
        self,
        in_dim: int,
        head: GMMHead,
        hidden: Sequence[int] = (1024, 1024),
        dropout: float = 0.5,
        shift: float = 1.0,
        logit_shift: float = 2.0,
    ) -> None:
        super().__init__()
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"SteeredGMMActorNet dropout must be in [0, 1), got {dropout!r}")
        if not 0.0 < shift <= 3.0 or not 0.0 <= logit_shift <= 10.0:
            raise ValueError(
                "SteeredGMMActorNet needs shift in (0, 3] (component standard deviations) and logit_shift in "
                f"[0, 10]; got shift={shift!r}, logit_shift={logit_shift!r}"
            )
        if not isinstance(head, GMMHead):
            raise TypeError(f"SteeredGMMActorNet steers a GMMHead, got {type(head).__name__}")
        self.num_modes, self.action_dim = head.num_modes, head.action_dim
        self.shift, self.logit_shift = float(shift), float(logit_shift)
        self.body = _mlp(in_dim, hidden, dropout)
        self.out = nn.Linear(hidden[-1] if hidden else in_dim, self.num_modes * (self.action_dim + 1))
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        object.__setattr__(self, "_bc_head", head)  # not a submodule: no parameters, no state-dict entries

    @property
    def bc_head(self) -> GMMHead:
        return self._bc_head

    def steered_mixture(self, embedding: torch.Tensor):  # noqa: ANN201
        """``(loc (..., M, A), scale (..., M, A), logits (..., M), latent_shift (..., M, A))``: the BC head's
        mixture (no gradient) with this actor's logit shift added, and its latent shift per component."""
        with torch.no_grad():
            loc, scale, logits = self._bc_head(embedding)
        m, a = self.num_modes, self.action_dim
        v, u = self.out(self.body(embedding.float())).split([m * a, m], dim=-1)
        latent = self.shift * torch.tanh(v.unflatten(-1, (m, a)))
        return loc, scale, logits + self.logit_shift * torch.tanh(u), latent

    def forward(self, embedding: torch.Tensor, sample: bool = True) -> torch.Tensor:
        loc, scale, logits, latent = self.steered_mixture(embedding)
        if sample:
            k = torch.distributions.Categorical(logits=logits).sample()
            eps = torch.randn_like(loc[..., 0, :])
        else:
            k, eps = logits.argmax(-1), torch.zeros_like(loc[..., 0, :])
        index = k[..., None, None].expand(*k.shape, 1, loc.shape[-1])
        loc, scale, latent = (t.gather(-2, index).squeeze(-2) for t in (loc, scale, latent))
        return clamp_straight_through(loc + scale * (latent + eps), -1.0, 1.0)

    def candidates(self, embedding: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(actions (M, ..., A), probs (..., M))``: one steered draw from each component (its own noise) and the
        steered component probabilities."""
        loc, scale, logits, latent = self.steered_mixture(embedding)
        actions = clamp_straight_through(loc + scale * (latent + torch.randn_like(loc)), -1.0, 1.0)
        return actions.movedim(-2, 0), torch.softmax(logits, dim=-1)


def is_steering(actor: nn.Module) -> bool:
    """Whether ``actor`` (a net or a TensorDictModule around one) steers the BC mixture
    (:class:`SteeredGMMActorNet`)."""
    return bool(getattr(getattr(actor, "module", actor), "steering", False))


def is_residual(actor: nn.Module) -> bool:
    """Whether ``actor`` (a net or a TensorDictModule around one) corrects the BC proposal."""
    return bool(getattr(getattr(actor, "module", actor), "residual", False))


class QNet(nn.Module):
    """One critic head: ``[embedding, action]`` -> ``[Linear, LayerNorm, ReLU] x len(hidden)`` -> Q (..., 1)."""

    def __init__(self, in_dim: int, action_dim: int, hidden: Sequence[int] = (1024, 1024)) -> None:
        super().__init__()
        self.body = _mlp(in_dim + action_dim, hidden, 0.0)
        self.out = nn.Linear(hidden[-1] if hidden else in_dim + action_dim, 1)

    def forward(self, embedding: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.out(self.body(torch.cat([embedding.float(), action.float()], dim=-1)))


class VNet(nn.Module):
    """A state-value head: ``embedding`` -> ``[Linear, LayerNorm, ReLU] x len(hidden)`` -> V (..., 1)."""

    def __init__(self, in_dim: int, hidden: Sequence[int] = (1024, 1024)) -> None:
        super().__init__()
        self.body = _mlp(in_dim, hidden, 0.0)
        self.out = nn.Linear(hidden[-1] if hidden else in_dim, 1)

    def forward(self, embedding: torch.Tensor) -> torch.Tensor:
        return self.out(self.body(embedding.float()))


def make_value_net(embed_dim: int, hidden: Sequence[int] = (1024, 1024)) -> TensorDictModule:
    """A state-value head as a TensorDictModule: ``("viola", "embedding")`` -> ``state_value`` (..., 1)."""
    return TensorDictModule(VNet(embed_dim, hidden), in_keys=[EMBEDDING_KEY], out_keys=["state_value"])


class GMMProposal(nn.Module):
    """The BC proposal from a :class:`GMMHead` on the embedding, clamped to [-1, 1].

    ``sample=True``: a draw from the mixture, the way the BC policy acts (the paper's evaluation protocol);
    ``sample=False``: the most probable component's mean (IBRL's deterministic IL policy). For a GMM policy the
    two can act very differently, the mode much worse than samples (see ``OnlineConfig.il_proposal``).
    """

    def __init__(self, head: GMMHead, sample: bool = False) -> None:
        super().__init__()
        self.head = head
        self.sample = sample

    def forward(self, embedding: torch.Tensor) -> torch.Tensor:
        return gmm_action(self.head, embedding, self.sample)


def gmm_action(head: GMMHead, embedding: torch.Tensor, sample: bool) -> torch.Tensor:
    """A BC action from ``head`` on ``embedding``: a mixture sample, or the most probable component's mean;
    clamped to the action bounds [-1, 1]."""
    dist = GMM(*head(embedding))
    return (dist.sample() if sample else dist.deterministic_sample).clamp(-1, 1)


def make_rl_actor(
    embed_dim: int,
    action_dim: int,
    hidden: Sequence[int] = (1024, 1024),
    dropout: float = 0.5,
    residual_scale: float | None = None,
    bc_action_key: str = "bc_action",
    steer: GMMHead | None = None,
    steer_shift: float = 1.0,
    steer_logit_shift: float = 2.0,
) -> TensorDictModule:
    """The RL actor as a TensorDictModule: ``("viola", "embedding")`` -> ``action`` (as ``TD3Loss`` expects);
    with ``residual_scale``, a :class:`ResidualActorNet` that also reads the BC proposal at ``bc_action_key``;
    with ``steer`` (the BC policy's GMM head), a :class:`SteeredGMMActorNet` of that head."""
    if steer is not None:
        if residual_scale is not None:
            raise ValueError("an RL actor either steers the BC mixture or corrects its draw: pass steer or "
                             f"residual_scale, not both (residual_scale={residual_scale!r})")  # fmt: skip
        return TensorDictModule(
            SteeredGMMActorNet(embed_dim, steer, hidden, dropout, steer_shift, steer_logit_shift),
            in_keys=[EMBEDDING_KEY], out_keys=["action"],
        )  # fmt: skip
    if residual_scale is None:
        return TensorDictModule(
            RLActorNet(embed_dim, action_dim, hidden, dropout), in_keys=[EMBEDDING_KEY], out_keys=["action"]
        )
    return TensorDictModule(
        ResidualActorNet(embed_dim, action_dim, hidden, dropout, residual_scale),
        in_keys=[EMBEDDING_KEY, bc_action_key],
        out_keys=["action"],
    )


def make_critic(embed_dim: int, action_dim: int, hidden: Sequence[int] = (1024, 1024)) -> TensorDictModule:
    """One critic head: ``(("viola", "embedding"), action)`` -> ``state_action_value`` (..., 1)."""
    return TensorDictModule(
        QNet(embed_dim, action_dim, hidden),
        in_keys=[EMBEDDING_KEY, "action"],
        out_keys=["state_action_value"],
    )


def make_bc_proposal(
    bc_actor: nn.Module, out_key: str = "bc_action", sample: bool = False
) -> TensorDictModule:
    """The BC actor's GMM head (the same module object, not a copy) as ``("viola", "embedding")`` -> ``out_key``
    (a mixture sample with ``sample=True``, else the most probable component's mean: :class:`GMMProposal`)."""
    from viola_rl.modules.policies import find_module

    return TensorDictModule(
        GMMProposal(find_module(bc_actor, GMMHead), sample), in_keys=[EMBEDDING_KEY], out_keys=[out_key]
    )


def ibrl_select(scores: torch.Tensor, beta: float | None = None) -> torch.Tensor:
    """Index (B,) of the chosen proposal from ``scores`` (C, B): argmax (``beta=None``, IBRL pixel) or a draw
    from ``softmax(beta * scores)`` over the C proposals (IBRL "soft", beta = 10 in its state configs)."""
    if beta is None:
        return scores.argmax(0)
    probs = torch.softmax(beta * scores.float(), dim=0)  # (C, B)
    return torch.multinomial(probs.transpose(0, 1), 1).squeeze(-1)


class IBRLSelector(nn.Module):
    """Scores the proposals with the critic heads (min over heads) and picks one per sample.

    Args:
        critics: the critic heads (:class:`QNet`); for acting these hold the TARGET critic's weights
            (the agent copies them in after every update, as IBRL scores with ``critic_target``).
        beta: ``None`` for the greedy argmax, else the soft-IBRL temperature.

    ``forward(embedding (B, D), proposals (C, B, A))`` -> ``(action (B, A), index (B,), scores (C, B))``.
    """

    def __init__(self, critics: Sequence[nn.Module], beta: float | None = None) -> None:
        super().__init__()
        if len(critics) == 0:
            raise ValueError("IBRLSelector needs at least one critic head")
        self.critics = nn.ModuleList(critics)
        self.beta = beta

    def scores(self, embedding: torch.Tensor, proposals: torch.Tensor) -> torch.Tensor:
        c = proposals.shape[0]
        emb = embedding.expand(c, *embedding.shape)
        q = torch.stack([head(emb, proposals).squeeze(-1) for head in self.critics])  # (heads, C, B)
        return q.min(0).values

    def forward(self, embedding: torch.Tensor, proposals: torch.Tensor):  # noqa: ANN201
        scores = self.scores(embedding, proposals)
        idx = ibrl_select(scores, self.beta)
        action = proposals.gather(0, idx[None, :, None].expand(1, *proposals.shape[1:])).squeeze(0)
        return action, idx, scores


class WindowPolicy(TensorDictModuleBase):
    """Acting policy for TorchRL collectors (one or more envs, batch ``[]`` or ``[B]``) over the encoder's
    per-env token windows; a subclass's :meth:`act` maps the embedding to the action.

    Per step: the encoder's CNNs run on the new frame only (``encode_frames``), the tokens join a per-env
    queue of the last ``history`` steps (cleared where ``is_init`` is True, from TorchRL's ``InitTracker``),
    and ``aggregate`` gives the embedding. A VIOLA encoder reads ``proposals`` from the observations (the
    collector envs carry a :class:`~viola_rl.proposals.transform.ProposalTransform`); without them the policy
    raises ``KeyError``. Writes ``action``, ``("viola", "embedding")``, ``("viola", "frame_tokens")`` and
    ``chose_bc`` (bool (1,): whether the action is the BC policy's). The modules are the SAME objects as the
    agent's (not copies).
    """

    def __init__(self, encoder: ObjectCentricEncoder, *, history: int) -> None:
        super().__init__()
        self.encoder, self.history = encoder, history
        self.in_keys = list(encoder.in_keys) + ["is_init"]
        self.out_keys = ["action", EMBEDDING_KEY, FRAME_TOKENS_KEY, "chose_bc"]
        self._window: torch.Tensor | None = None
        self._mask: torch.Tensor | None = None

    def reset(self) -> None:
        """Forget every env's token history."""
        self._window = self._mask = None

    def history_state(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Every env's token history (window (B, T, N, D), mask (B, T)), copies; None before the first step."""
        return None if self._window is None else (self._window.clone(), self._mask.clone())

    def load_history_state(self, state: tuple[torch.Tensor, torch.Tensor] | None) -> None:
        """Take back a :meth:`history_state` (None: forget it, as :meth:`reset`)."""
        self._window, self._mask = (None, None) if state is None else (state[0].clone(), state[1].clone())

    def _push(self, tokens: torch.Tensor, is_init: torch.Tensor) -> None:
        b = tokens.shape[0]
        if self._window is None or self._window.shape[0] != b or self._window.shape[2:] != tokens.shape[1:]:
            self._window = tokens.new_zeros(b, self.history, *tokens.shape[1:])
            self._mask = torch.zeros(b, self.history, dtype=torch.bool, device=tokens.device)
        keep = ~is_init.reshape(b, 1)
        self._window = torch.cat([self._window[:, 1:] * keep[..., None, None], tokens[:, None]], dim=1)
        self._mask = torch.cat([self._mask[:, 1:] & keep, torch.ones_like(keep)], dim=1)

    def act(self, embedding: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(action (B, A), chose_bc (B,)) for embeddings (B, D)."""
        raise NotImplementedError

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        name = type(self).__name__
        unbatched = tensordict.batch_dims == 0
        td = tensordict.unsqueeze(0) if unbatched else tensordict
        if td.batch_dims != 1:
            raise ValueError(f"{name} expects batch [] or [B], got {tuple(td.batch_size)}")
        if self.encoder.uses_proposals and "proposals" not in td.keys():
            raise KeyError(missing_proposals(name, td))
        tokens = self.encoder.encode_frames(td)  # (B, N, D)
        is_init = td.get("is_init", None)
        if is_init is None:
            is_init = torch.zeros(td.shape[0], dtype=torch.bool, device=tokens.device)
        self._push(tokens, is_init)
        embedding = self.encoder.aggregate(self._window, self._mask)
        action, chose_bc = self.act(embedding)
        out = {
            "action": action,
            EMBEDDING_KEY: embedding,
            FRAME_TOKENS_KEY: tokens,
            "chose_bc": chose_bc[:, None],
        }
        for key, value in out.items():
            tensordict.set(key, value[0] if unbatched else value)
        return tensordict


class BCPolicy(WindowPolicy):
    """The BC policy's GMM head acting (sampled while ``explore`` is on, else its most probable component's
    mean): what AWR and filtered BC collect and act with."""

    def __init__(
        self, encoder: ObjectCentricEncoder, bc_head: GMMHead, *, history: int, explore: bool = True
    ):
        super().__init__(encoder, history=history)
        self.bc_head, self.explore = bc_head, explore

    @torch.no_grad()
    def act(self, embedding: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        action = gmm_action(self.bc_head, embedding, self.explore)
        return action, torch.ones(action.shape[0], dtype=torch.bool, device=action.device)


class IBRLPolicy(WindowPolicy):
    """IBRL's acting policy over the shared encoder's windows (:class:`WindowPolicy`):

    - ``mode="ibrl"``: proposals a_IL (a sample of the BC GMM with ``il_sample``, else its most probable
      component's mean) and a_RL (actor mean, plus ``N(0, sigma)`` noise without clipping when ``explore`` is
      on, then clamped to [-1, 1]); the selector picks one. A residual actor (:class:`ResidualActorNet`)
      computes a_RL as a correction of this same a_IL. With ``il_samples = N > 1`` a_IL is N draws (with
      ``il_sample``; the mode is one proposal however many are asked for), and with ``rl_proposal=False``
      the selector picks among those draws only (EMaQ's policy: the best of N BC samples).
    - ``mode="rl"``: the RL actor alone (plain TD3 acting; for a residual actor, the corrected BC proposal;
      for a steering actor, :class:`SteeredGMMActorNet`, its draw from the steered mixture).

    ``rl_sample``: whether a steering actor draws (True) or takes its steered mixture's most probable mean. A
    steering actor gets no ``sigma`` noise: its draws are its exploration.
    """

    def __init__(
        self,
        encoder: ObjectCentricEncoder,
        bc_head: GMMHead,
        rl_actor: nn.Module,
        selector: IBRLSelector,
        *,
        history: int,
        sigma: float = 0.1,
        mode: ActMode = "ibrl",
        explore: bool = True,
        il_sample: bool = False,
        il_samples: int = 1,
        rl_proposal: bool = True,
        rl_sample: bool = True,
    ) -> None:
        super().__init__(encoder, history=history)
        if mode not in ("ibrl", "rl"):
            raise ValueError(f"IBRLPolicy mode must be 'ibrl' or 'rl' (BC acting: BCPolicy), got {mode!r}")
        if int(il_samples) < 1 or (mode == "rl" and not rl_proposal):
            raise ValueError(
                f"IBRLPolicy needs il_samples >= 1 and, in mode 'rl', the RL proposal; got {il_samples!r}, "
                f"mode={mode!r}, rl_proposal={rl_proposal!r}"
            )
        self.il_samples, self.rl_proposal = int(il_samples), bool(rl_proposal)
        self.bc_head, self.rl_actor, self.selector = bc_head, rl_actor, selector
        self.sigma, self.mode, self.explore, self.il_sample = sigma, mode, explore, il_sample
        self.rl_sample = rl_sample

    @torch.no_grad()
    def act(self, embedding: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        residual = is_residual(self.rl_actor)
        n = self.il_samples if self.il_sample else 1
        a_il = (  # (n, B, A)
            gmm_action(self.bc_head, embedding.expand(n, *embedding.shape), self.il_sample)
            if residual or self.mode == "ibrl"
            else None
        )
        if self.mode == "ibrl" and not self.rl_proposal:
            action, idx, _ = self.selector(embedding, a_il)
            return action, torch.ones_like(idx, dtype=torch.bool)
        if residual:
            a_rl = self.rl_actor(embedding, a_il[0])
        elif is_steering(self.rl_actor):
            a_rl = self.rl_actor(embedding, sample=self.rl_sample)
        else:
            a_rl = self.rl_actor(embedding)
        if self.explore and self.sigma > 0 and not is_steering(self.rl_actor):
            # (a steering actor explores with the mixture's own sampling: noise on top would leave its support)
            a_rl = a_rl + self.sigma * torch.randn_like(a_rl)
        a_rl = a_rl.clamp(-1, 1)
        if self.mode == "rl":
            return a_rl, torch.zeros(a_rl.shape[0], dtype=torch.bool, device=a_rl.device)
        action, idx, _ = self.selector(embedding, torch.cat([a_il, a_rl[None]]))
        return action, idx < n


def critic_heads_like(critic: TensorDictModule, n: int = 2) -> list[nn.Module]:
    """``n`` independent deep copies of a critic's :class:`QNet` (for :class:`IBRLSelector`)."""
    return [copy.deepcopy(critic.module) for _ in range(n)]
