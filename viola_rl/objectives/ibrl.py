"""IBRL (imitation-bootstrapped RL, Hu et al. 2024) as a TorchRL ``LossModule`` built on ``TD3Loss``.

TD3Loss supplies the functional actor / twin-critic parameters, their target copies (for ``SoftUpdate``),
the vmapped critic evaluation, ``set_keys`` and the TD(0) value estimator (which reads
``steps_to_next_obs`` for n-step returns: the bootstrap factor is ``gamma ** steps_to_next_obs`` and 0 where
``("next", "terminated")``). Two parts differ from TD3 and are overridden:

- ``value_loss``: the bootstrap action at s' is chosen between the target actor's proposal (with clipped
  smoothing noise) and the BC policy's proposal a_IL(s'), by the target critic (min over heads); the target
  is ``R_n + gamma^k * min_heads Q_target(s', a*)``. ``bootstrap="td3"`` gives TD3's target instead.
- ``actor_loss``: ``-mean min_heads Q(s, actor(s) + clipped noise)`` (IBRL/DrQ-v2 use the min over heads and
  the noisy action; TD3Loss uses head 0 and the mean action).

A residual actor (one whose ``in_keys`` include ``bc_action``, e.g. ``make_rl_actor(..., residual_scale=0.2)``)
corrects the BC proposal: the loss draws a_IL(s) (actor loss) and a_IL(s') (target) from ``bc_proposal`` and
the actor reads it, so at s' the two IBRL candidates are a_IL(s') and its correction.

A steering actor (:class:`~viola_rl.modules.actor_critic.SteeredGMMActorNet`) draws from the BC mixture with
its own shifts of the component weights and of each component's latent noise. Its actor loss is the exact
expectation over the component choice, ``-mean sum_k p_k min_heads Q(s, a_k)`` with one reparameterised draw
``a_k`` per component, so the weight shift gets a gradient as well as the noise shift. The TD target and the
conservative term use its draws as they are: each already carries its component's own noise, so no smoothing
noise is added (``policy_noise`` is not used).

With ``il_samples = N > 1`` the BC proposal at s' is N draws of the BC policy, and the target critic picks
the best of the N draws and the RL proposal: with ``rl_proposal=False`` (no RL actor candidate, no actor
loss) this is EMaQ's backup (Ghasemipour et al. 2021, "EMaQ: Expected-Max Q-Learning Operator"): the max over
N samples of the behaviour policy, so the target never scores an action the BC policy would not take.

Optionally (``cql_alpha > 0``) the critic loss adds a conservative term in the manner of CQL (Kumar et al. 2020)
and Cal-QL (Nakamoto et al. 2023): ``alpha * (logmeanexp_j Q(s, a_j) - Q(s, a_data))`` over ``cql_actions``
uniform actions and as many noisy RL-actor actions, per head, so that actions the data never took are not
scored above the ones it did; with ``("mc_return")`` in the batch (Cal-QL) the out-of-data values are first
raised to at least the state's Monte-Carlo return, so the penalty never pushes Q below what was achieved.

Optionally a ``feature_network`` (e.g. the encoder's temporal transformer over cached per-step tokens)
computes ``("viola", "embedding")`` first: the critic loss trains it, the actor loss sees it detached, and
the next state's features come from the same (online) network without gradient (IBRL has no target
encoder).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey
from torchrl.data.tensor_specs import TensorSpec
from torchrl.envs.utils import step_mdp
from torchrl.objectives import TD3Loss
from torchrl.objectives.utils import distance_loss

from viola_rl.modules.actor_critic import clamp_straight_through, ibrl_select, is_steering
from viola_rl.modules.encoder import EMBEDDING_KEY

__all__ = ["IBRLLoss"]

_PARAMS = (
    "actor_network_params",
    "qvalue_network_params",
    "target_actor_network_params",
    "target_qvalue_network_params",
)


class IBRLLoss(TD3Loss):
    """IBRL's critic and actor losses.

    Args:
        actor_network: the RL actor (``("viola", "embedding")`` -> ``action``), e.g.
            :func:`viola_rl.modules.actor_critic.make_rl_actor`.
        qvalue_network: one critic head (``(embedding, action)`` -> ``state_action_value``); it is duplicated
            into ``num_qvalue_nets`` independently initialised heads.
        bc_proposal: the frozen IL policy's proposal (``("viola", "embedding")`` -> ``bc_action``), e.g.
            :func:`viola_rl.modules.actor_critic.make_bc_proposal`. Run without gradient. Not needed for
            ``bootstrap="td3"``.

    Keyword Args:
        action_spec / bounds: the action bounds (exactly one), as in ``TD3Loss``.
        num_qvalue_nets: critic heads (2).
        policy_noise: std of the smoothing noise on the target and actor-loss actions (IBRL 0.1).
        noise_clip: clip of that noise (IBRL 0.3).
        loss_function: the critic regression loss (IBRL: ``"l2"``, summed over heads).
        bootstrap: ``"ibrl"`` (greedy), ``"ibrl_soft"`` (softmax(beta * Q) draw) or ``"td3"``.
        soft_beta: temperature of ``"ibrl_soft"`` (IBRL 10).
        feature_network: optional TensorDictModule writing ``("viola", "embedding")`` from stored features,
            applied to the root (with gradient) and to ``"next"`` (without).
        cql_alpha: weight of the conservative critic term (0: off, IBRL as published).
        cql_actions: uniform actions per state in that term (and as many RL-actor actions).
        il_samples: BC proposals drawn per next state (IBRL: 1); the target takes the best-scored one.
        rl_proposal: whether the RL actor's proposal is a candidate (IBRL: yes). ``False`` (with
            ``bootstrap="ibrl"`` or ``"ibrl_soft"``) backs up from the BC draws only and ``loss_actor`` is 0.
        cql_autocast: None (fp32), or the autocast dtype of the conservative term's out-of-data Q values
            (``2 * cql_actions`` per state and head, forward and backward: most of an update's critic work).
            The TD term, the targets, the actor loss and acting stay fp32, and the term's data-action values
            are the TD term's fp32 ones.

    Input keys (flat batch [B]): ``("viola", "embedding")`` (or the feature network's inputs), ``action``,
    ``("next", "viola", "embedding")``, ``("next", "reward")`` (the n-step return), ``("next", "done")``,
    ``("next", "terminated")``, optionally ``steps_to_next_obs`` (B, 1). Output: ``loss_actor``,
    ``loss_qvalue``, and detached ``pred_value``, ``target_value``, ``next_state_value``, ``bc_chosen_frac``
    (the share of targets bootstrapped from the BC proposal), ``state_action_value_actor``.
    """

    @dataclass
    class _AcceptedKeys(TD3Loss._AcceptedKeys):
        """TD3Loss's keys plus ``bc_action`` (where the BC proposal is written) and ``steps_to_next_obs``."""

        bc_action: NestedKey = "bc_action"
        steps_to_next_obs: NestedKey = "steps_to_next_obs"
        mc_return: NestedKey = "mc_return"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = [*TD3Loss.out_keys, "bc_chosen_frac", "cql_penalty"]

    def __init__(
        self,
        actor_network: TensorDictModuleBase,
        qvalue_network: TensorDictModuleBase,
        bc_proposal: TensorDictModuleBase | None = None,
        *,
        action_spec: TensorSpec | None = None,
        bounds: tuple[float, float] | None = None,
        num_qvalue_nets: int = 2,
        policy_noise: float = 0.1,
        noise_clip: float = 0.3,
        loss_function: Literal["l2", "l1", "smooth_l1"] = "l2",
        bootstrap: Literal["ibrl", "ibrl_soft", "td3"] = "ibrl",
        soft_beta: float = 10.0,
        feature_network: TensorDictModuleBase | None = None,
        cql_alpha: float = 0.0,
        cql_actions: int = 4,
        il_samples: int = 1,
        rl_proposal: bool = True,
        cql_autocast: torch.dtype | None = None,
    ) -> None:
        if cql_alpha < 0 or cql_actions < 1:
            raise ValueError(f"need cql_alpha >= 0 and cql_actions >= 1, got {cql_alpha!r}, {cql_actions!r}")
        if int(il_samples) < 1:
            raise ValueError(f"il_samples (BC proposals per state) must be >= 1, got {il_samples!r}")
        if not rl_proposal and bootstrap == "td3":
            raise ValueError("rl_proposal=False leaves bootstrap='td3' no action to back up from; use 'ibrl'")
        if bootstrap not in ("ibrl", "ibrl_soft", "td3"):
            raise ValueError(f"bootstrap must be 'ibrl', 'ibrl_soft' or 'td3', got {bootstrap!r}")
        if bootstrap != "td3" and bc_proposal is None:
            raise ValueError(f"bootstrap={bootstrap!r} needs a bc_proposal module (or use bootstrap='td3')")
        super().__init__(
            actor_network, qvalue_network, action_spec=action_spec, bounds=bounds,
            num_qvalue_nets=num_qvalue_nets, policy_noise=policy_noise, noise_clip=noise_clip,
            loss_function=loss_function, delay_actor=True, delay_qvalue=True,
        )  # fmt: skip
        # plain attributes, not functionalised: the BC head and the encoder are shared with the BC actor
        self.bc_proposal = bc_proposal
        self.feature_network = feature_network
        self.bootstrap, self.soft_beta = bootstrap, soft_beta
        self.residual = self.tensor_keys.bc_action in actor_network.in_keys
        self.steering = is_steering(actor_network)
        self.cql_alpha, self.cql_actions = float(cql_alpha), int(cql_actions)
        if cql_autocast not in (None, torch.bfloat16, torch.float16):
            raise ValueError(
                f"cql_autocast must be None, torch.bfloat16 or torch.float16, got {cql_autocast!r}"
            )
        self.cql_autocast = cql_autocast
        self.il_samples, self.rl_proposal = int(il_samples), bool(rl_proposal)
        if self.residual and bc_proposal is None:
            raise ValueError("a residual actor (it reads `bc_action`) needs the bc_proposal module")

    def _noisy(self, action: torch.Tensor) -> torch.Tensor:
        if self.steering:  # a steered draw carries its component's own noise: no smoothing on top
            return action
        noise = (torch.randn_like(action) * self.policy_noise).clamp(-self.noise_clip, self.noise_clip)
        # straight through: the actor loss keeps its gradient where the noise pushed an action past a bound
        return clamp_straight_through(action + noise, self.min_action, self.max_action)

    def _q_all(self, td: TensorDictBase, params: TensorDictBase) -> torch.Tensor:
        """(num_qvalue_nets, *batch) Q-values of ``td``'s embedding and action under ``params``."""
        expanded = td.select(*self.qvalue_network.in_keys, strict=False).expand(
            self.num_qvalue_nets, *td.batch_size
        )
        return (
            self._vmap_qvalue_network00(expanded, params).get(self.tensor_keys.state_action_value).squeeze(-1)
        )

    def features(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Adds ``("viola", "embedding")`` at the root (with gradient) and under ``"next"`` (without) when a
        feature network is set; returns a shallow copy."""
        td = tensordict.copy()
        if self.feature_network is None:
            return td
        td = self.feature_network(td)
        with torch.no_grad():
            td.set("next", self.feature_network(td.get("next").copy()))
        return td

    @torch.no_grad()
    def _with_bc_action(self, td: TensorDictBase) -> TensorDictBase:
        """``td`` with the BC proposal (a fresh draw, clamped to the bounds) at ``bc_action``."""
        td = self.bc_proposal(td)
        key = self.tensor_keys.bc_action
        td.set(key, td.get(key).clamp(self.min_action, self.max_action))
        return td

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        if not self.rl_proposal:  # no RL candidate: nothing for an actor to learn
            zero = torch.zeros((), device=tensordict.device)
            return zero, {"state_action_value_actor": zero}
        td = tensordict.select(*self.actor_network.in_keys, strict=False).detach()
        if self.steering:
            return self._steering_actor_loss(tensordict, td)
        if self.residual:
            td = self._with_bc_action(td)
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            td = self.actor_network(td)
        td.set(self.tensor_keys.action, self._noisy(td.get(self.tensor_keys.action)))
        q = self._q_all(td, self._cached_detach_qvalue_network_params)
        loss = self._reduce_loss(-q.min(0).values, tensordict=tensordict, weights=None)
        self._clear_weakrefs(tensordict, *_PARAMS)
        return loss, {"state_action_value_actor": q.detach()}

    def _steering_actor_loss(
        self, tensordict: TensorDictBase, td: TensorDictBase
    ) -> tuple[torch.Tensor, dict]:
        """``-mean_B sum_k p_k min_heads Q(s, a_k)``: one steered draw per mixture component, weighted by the
        steered component probabilities (the exact expectation over the discrete choice)."""
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            actions, probs = self.actor_network.module.candidates(td.get(self.actor_network.in_keys[0]))
        m = actions.shape[0]
        cand = td.select(*self.qvalue_network.in_keys, strict=False).expand(m, *td.batch_size).clone()
        cand.set(self.tensor_keys.action, actions)
        q = self._q_all(cand, self._cached_detach_qvalue_network_params).min(0).values  # (M, B)
        value = (q * probs.movedim(-1, 0)).sum(0)
        loss = self._reduce_loss(-value, tensordict=tensordict, weights=None)
        self._clear_weakrefs(tensordict, *_PARAMS)
        return loss, {"state_action_value_actor": value.detach()}

    @torch.no_grad()
    def next_state_value(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """(V(s') (B,), chose_bc (B,) bool): min-head target Q of the bootstrap action chosen at s'."""
        next_td = step_mdp(tensordict, keep_other=False).select(*self.actor_network.in_keys, strict=False)
        batch, n = next_td.batch_size, self.il_samples
        il_td = None
        if self.residual or self.bootstrap != "td3":
            # n draws of a_IL(s'): the IBRL candidates; the first is the base that a residual actor corrects
            il_td = self._with_bc_action(next_td.expand(n, *batch).clone())
            if self.residual:
                next_td.set(self.tensor_keys.bc_action, il_td.get(self.tensor_keys.bc_action)[0])
        scores = []
        if il_td is not None and self.bootstrap != "td3":
            il_td.set(self.tensor_keys.action, il_td.get(self.tensor_keys.bc_action))
            scores.append(self._q_all(il_td, self.target_qvalue_network_params).min(0).values)  # (n, B)
        if self.rl_proposal:
            with self.target_actor_network_params.to_module(self.actor_network, preserve_module_state=False):
                rl_td = self.actor_network(next_td.copy())
            rl_td.set(self.tensor_keys.action, self._noisy(rl_td.get(self.tensor_keys.action)))
            v_rl = self._q_all(rl_td, self.target_qvalue_network_params).min(0).values
            if self.bootstrap == "td3":
                return v_rl, torch.zeros_like(v_rl, dtype=torch.bool)
            scores.append(v_rl[None])
        scores = torch.cat(scores)  # (C, B): rows 0..n-1 = IL draws, then the RL proposal if any
        idx = ibrl_select(scores, None if self.bootstrap == "ibrl" else self.soft_beta)
        return scores.gather(0, idx[None]).squeeze(0), idx < n

    def cql_penalty(self, td: TensorDictBase, q_data: torch.Tensor) -> torch.Tensor:
        """(B,) conservative term, summed over heads: ``logmeanexp_j Q(s, a_j) - Q(s, a_data)`` over
        ``cql_actions`` uniform actions and as many actions of the acting policy (no gradient to it): noisy
        actions of the current RL actor, or with ``rl_proposal=False``, where that actor never acts nor
        learns, draws of the BC policy. The out-of-data Q values are raised to at least ``mc_return`` where
        the batch has it."""
        n, batch = self.cql_actions, td.batch_size
        obs = td.select(*self.actor_network.in_keys, strict=False)
        with torch.no_grad():
            pol = obs.detach().expand(n, *batch).clone()
            if not self.rl_proposal:
                a_pol = self._with_bc_action(pol).get(self.tensor_keys.bc_action)
            else:
                if self.residual:
                    pol = self._with_bc_action(pol)
                with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
                    pol = self.actor_network(pol)
                a_pol = self._noisy(pol.get(self.tensor_keys.action))
        a_data = td.get(self.tensor_keys.action)
        a_rand = torch.rand(n, *a_data.shape, device=a_data.device) * (self.max_action - self.min_action)
        actions = torch.cat([a_rand + self.min_action, a_pol])  # (2n, B, A)
        ood = td.select(*self.qvalue_network.in_keys, strict=False).expand(2 * n, *batch).clone()
        ood.set(self.tensor_keys.action, actions)
        if self.cql_autocast is None:
            q_ood = self._q_all(ood, self.qvalue_network_params)  # (heads, 2n, B)
        else:  # the bulk of an update's critic work, in the hardware's low precision (see the class doc)
            with torch.autocast(device_type=a_data.device.type, dtype=self.cql_autocast):
                q_ood = self._q_all(ood, self.qvalue_network_params).float()
        mc = td.get(self.tensor_keys.mc_return, None)
        if mc is not None:  # Cal-QL: never push a value below the return that was achieved from the state
            q_ood = torch.maximum(q_ood, mc.reshape(1, 1, -1).to(q_ood.dtype))
        soft_max = torch.logsumexp(q_ood, dim=1) - math.log(2 * n)  # (heads, B)
        return (soft_max - q_data).sum(0)

    def value_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        weights = self._maybe_get_priority_weight(tensordict)
        td = tensordict.clone(False)
        next_value, chose_bc = self.next_state_value(td)
        td.set(("next", self.tensor_keys.state_action_value), next_value.unsqueeze(-1))
        current = self._q_all(td, self.qvalue_network_params)
        target = self.value_estimator.value_estimate(td).squeeze(-1)
        loss = distance_loss(current, target.expand_as(current), loss_function=self.loss_function).sum(0)
        cql = torch.zeros((), device=current.device)
        if self.cql_alpha > 0:
            penalty = self.cql_penalty(td, current)
            loss = loss + self.cql_alpha * penalty
            cql = penalty.detach().mean()
        metadata = {
            "td_error": (current - target).pow(2).detach(),
            "next_state_value": next_value.detach(),
            "pred_value": current.detach(),
            "target_value": target.detach(),
            "bc_chosen_frac": chose_bc.float().mean(),
            "cql_penalty": cql,
        }
        loss = self._reduce_loss(loss, tensordict=tensordict, weights=weights)
        self._clear_weakrefs(tensordict, *_PARAMS)
        return loss, metadata

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        td = self.features(tensordict)
        loss_actor, meta_actor = self.actor_loss(td)
        loss_qvalue, meta_value = self.value_loss(td)
        tensordict.set(self.tensor_keys.priority, meta_value.pop("td_error").max(0)[0])
        return TensorDict(loss_actor=loss_actor, loss_qvalue=loss_qvalue, **meta_actor, **meta_value)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        super()._forward_value_estimator_keys(**kwargs)
        if self._value_estimator is not None:
            self._value_estimator.set_keys(steps_to_next_obs=self.tensor_keys.steps_to_next_obs)

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = set(super().in_keys) | {self.tensor_keys.steps_to_next_obs}
        if self.cql_alpha > 0:
            keys.add(self.tensor_keys.mc_return)
        if self.feature_network is not None:
            keys |= set(self.feature_network.in_keys) | {
                ("next", *_tup(k)) for k in self.feature_network.in_keys
            }
            keys -= {EMBEDDING_KEY, ("next", *EMBEDDING_KEY)}
        if self.residual:  # the loss draws the BC proposal itself
            bc = _tup(self.tensor_keys.bc_action)
            keys -= {self.tensor_keys.bc_action, bc, ("next", *bc)}
        return list(keys)

    @in_keys.setter
    def in_keys(self, values) -> None:  # noqa: ANN001
        self._in_keys = values


def _tup(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)
