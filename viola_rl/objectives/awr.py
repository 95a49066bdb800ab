"""Advantage-weighted regression (AWR; Peng et al. 2019) of the BC policy, with a state-value critic.

Why this loss exists beside :class:`~viola_rl.objectives.ibrl.IBRLLoss`: IBRL and EMaQ act with the critic's
choice between actions at one state, which needs a Q function that ranks actions there; critics fitted from a
few thousand online steps tell states apart far better than actions at one state (``benchmarks/critic_ranking.py``
measures it). AWR needs only state values, and it never acts with an action the policy
would not sample: it refits the policy to the replayed actions, each weighted by ``exp(A / beta)``. The
advantage is AWR's Monte-Carlo one by default, ``A = G - V(s)`` with G the discounted return that followed
the step (``target="mc"``; V regresses G), or the n-step TD one, ``A = R_n + gamma^k V_target(s') - V(s)``
(``target="td"``). Filtered BC is the special case of weight 1 on successful episodes and 0 on the rest; here
the failed episodes count too (below the average, as their return is 0), and the steps of a success that came
sooner than V expected count more than those of a slower one.

TorchRL 0.15 has no AWR loss (``IQLLoss`` extracts its policy the same way but from Q - V, which is the action
ranking this loss avoids), so this is a ``LossModule`` of its own: the value network is functionalised with a
target copy (``SoftUpdate`` keeps it), and the actor is a plain attribute (the BC policy's GMM head, shared).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

__all__ = ["AWRLoss"]


class AWRLoss(LossModule):
    """``loss_value`` (TD(n) regression of V) and ``loss_actor`` (advantage-weighted NLL of the replayed action).

    Args:
        actor_network: a ``ProbabilisticActor`` over the stored features (its ``get_dist`` gives the policy's
            distribution; the BC head, shared with the BC agent).
        value_network: ``(features) -> state_value`` (..., 1).

    Keyword Args:
        gamma: discount; the bootstrap factor is ``gamma ** steps_to_next_obs`` (n-step transitions).
        beta: temperature of the weights ``exp(A / beta)``; with ``normalize`` A is first centred and divided
            by its standard deviation over the batch, so ``beta`` is in units of that spread.
        max_weight: weights are clipped here (AWR: 20).
        normalize: centre the advantages and divide them by their batch standard deviation (the sparse-reward
            values here are in [0, 1] and their differences are small; without it ``beta`` would have to track
            them). The weighted mean below cancels a common factor of the weights, so the centring matters
            through ``max_weight`` only: a V that lags the returns (every A > 0) no longer clips most weights
            to the same ``max_weight``, which turned the update into plain BC on the batch.
        target: ``"mc"`` (regress V on ``mc_return``, the return that followed each step) or ``"td"``.

    The actor loss is the weighted mean ``-sum(w * log pi(a|s)) / sum(w)``, so its gradient has the size of
    the BC loss whatever the weights' scale. Input keys (flat batch [B]): the networks' inputs, ``action``,
    ``("next", <value inputs>)``, ``("next", "reward")`` (the n-step return), ``("next", "terminated")``,
    optionally ``steps_to_next_obs`` (B, 1); with ``target="mc"``, ``mc_return`` (B, 1) instead of the
    ``"next"`` entries. Output: ``loss_value``, ``loss_actor`` and detached
    ``advantage`` (mean), ``weight_max``, ``weight_ess`` (effective sample size of the weights over B) and
    ``value`` (mean V(s)).
    """

    @dataclass
    class _AcceptedKeys:
        """Where the loss reads its inputs and writes the value."""

        action: NestedKey = "action"
        state_value: NestedKey = "state_value"
        reward: NestedKey = "reward"
        terminated: NestedKey = "terminated"
        steps_to_next_obs: NestedKey = "steps_to_next_obs"
        mc_return: NestedKey = "mc_return"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_value", "loss_actor", "advantage", "weight_max", "weight_ess", "value"]
    # the functional copies LossModule.convert_to_functional makes (declared, as TorchRL's losses do)
    value_network: TensorDictModuleBase
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        value_network: TensorDictModuleBase,
        *,
        gamma: float = 0.99,
        beta: float = 1.0,
        max_weight: float = 20.0,
        normalize: bool = True,
        target: str = "mc",
    ) -> None:
        if target not in ("mc", "td"):
            raise ValueError(f"AWRLoss target must be 'mc' (Monte-Carlo return) or 'td', got {target!r}")
        if not 0 < gamma <= 1 or beta <= 0 or max_weight < 1:
            raise ValueError(
                f"AWRLoss needs 0 < gamma <= 1, beta > 0 and max_weight >= 1; got {gamma!r}, {beta!r}, "
                f"{max_weight!r}"
            )
        super().__init__()
        self.convert_to_functional(value_network, "value_network", create_target_params=True)
        self.actor_network = actor_network  # shared with the BC agent: not functionalised
        self.gamma, self.beta, self.max_weight = float(gamma), float(beta), float(max_weight)
        self.normalize, self.target = normalize, target

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # the n-step target is computed in forward (one line; no estimator object needed)

    @property
    def in_keys(self) -> list[NestedKey]:
        value_in = list(self.value_network.in_keys)
        keys = {*self.actor_network.in_keys, *value_in, self.tensor_keys.action}
        if self.target == "mc":
            return list(keys | {self.tensor_keys.mc_return})
        keys |= {("next", *_tup(k)) for k in value_in} | {self.tensor_keys.steps_to_next_obs}
        keys |= {("next", *_tup(self.tensor_keys.reward)), ("next", *_tup(self.tensor_keys.terminated))}
        return list(keys)

    def _value(self, td: TensorDictBase, params: TensorDictBase) -> torch.Tensor:
        with params.to_module(self.value_network):
            out = self.value_network(td.select(*self.value_network.in_keys).copy())
        return out.get(self.tensor_keys.state_value).reshape(td.shape[0]).float()

    def value_target(self, tensordict: TensorDictBase) -> torch.Tensor:
        """(B,) the return that followed (``"mc"``), or ``R_n + gamma^k V_target(s')`` without the bootstrap
        where the episode ended in success (``"td"``)."""
        b = tensordict.shape[0]
        if self.target == "mc":
            mc = tensordict.get(self.tensor_keys.mc_return, None)
            if mc is None:
                raise KeyError(
                    "AWRLoss(target='mc') needs `mc_return` in the batch (episode_transitions(..., "
                    "mc_return=True)); or use target='td'"
                )
            return mc.reshape(b).float()
        nxt = tensordict.get("next")
        with torch.no_grad():
            v_next = self._value(nxt, self.target_value_network_params)
        k = tensordict.get(self.tensor_keys.steps_to_next_obs, None)
        k = torch.ones(b) if k is None else k.reshape(b).float()
        alive = ~nxt.get(self.tensor_keys.terminated).reshape(b)
        return nxt.get(self.tensor_keys.reward).reshape(b).float() + self.gamma**k * v_next * alive

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims != 1:
            raise ValueError(f"AWRLoss expects a flat batch [B], got {tuple(tensordict.batch_size)}")
        target = self.value_target(tensordict)
        value = self._value(tensordict, self.value_network_params)
        loss_value = (value - target).pow(2).mean()
        with torch.no_grad():
            adv = target - value
            scaled = adv  # normalised: centred first, so a shift of every A does not reach the clip
            if self.normalize and adv.numel() > 1:
                scaled = (adv - adv.mean()) / adv.std().clamp_min(1e-6)
            weight = torch.exp(scaled / self.beta).clamp_max(self.max_weight)
        dist = self.actor_network.get_dist(tensordict.copy())
        log_prob = dist.log_prob(tensordict.get(self.tensor_keys.action))
        loss_actor = -(weight * log_prob).sum() / weight.sum()
        return TensorDict(
            {
                "loss_value": loss_value,
                "loss_actor": loss_actor,
                "advantage": adv.mean(),
                "weight_max": weight.max(),
                "weight_ess": weight.sum() ** 2 / weight.pow(2).sum(),
                "value": value.detach().mean(),
            },
            batch_size=[],
        )


def _tup(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)
