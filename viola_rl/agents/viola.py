"""VIOLA and its patch-grid variant: the object-centric policies, as agents.

::

    from viola_rl import VIOLA
    model = VIOLA("sorting", dataset="data/sorting.hdf5", preset="cpu")
    model.learn()
    model.save("sorting_viola.pt")
    model = VIOLA.load("sorting_viola.pt")
    action, state = model.predict(obs)

Both are :class:`~viola_rl.agents.imitation.ImitationAgent` with the policy family fixed by their config class
(:class:`~viola_rl.modules.VIOLAConfig`, :class:`~viola_rl.modules.VIOLAPatchConfig`: what each network reads,
beside its builder in :mod:`viola_rl.modules.policies`); training, acting and the model file are that class's.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from viola_rl.agents.acting import PolicyState, step_window
from viola_rl.agents.imitation import ImitationAgent
from viola_rl.modules import (
    ObjectCentricEncoder,
    VIOLAConfig,
    VIOLAPatchConfig,
    find_module,
    make_patch_actor,
    make_viola_actor,
)

__all__ = ["VIOLA", "PolicyState", "VIOLAPatch"]


class _WindowAgent(ImitationAgent):
    """What VIOLA and VIOLA-Patch share: the object-centric encoder over windows of the last ``history``
    steps, whose per-step tokens acting caches (each control step encodes only the new frame)."""

    def _bind_parts(self) -> None:
        super()._bind_parts()
        self.encoder = find_module(self.policy, ObjectCentricEncoder)

    def _embed(
        self, td: TensorDict, st: PolicyState, starts: torch.Tensor
    ) -> tuple[torch.Tensor, PolicyState]:
        return step_window(self.encoder, self.policy_config.history, td, st, starts)


class VIOLA(_WindowAgent):
    """VIOLA (Zhu et al., CoRL 2022): region tokens of the RPN's top-K boxes and context tokens of the last
    T steps, read by a transformer's action token into a 5-mode GMM (``docs/model.md``).

    Arguments are :class:`~viola_rl.agents.imitation.ImitationAgent`'s; ``policy=`` other than ``"viola"`` is
    refused (build that family's class instead)."""

    config_class = VIOLAConfig  # policy "viola"

    def build_policy(self, config: VIOLAConfig) -> torch.nn.Module:
        return make_viola_actor(config)


class VIOLAPatch(_WindowAgent):
    """VIOLA-Patch, the paper's ablation: the same transformer over a fixed grid of image patches instead of
    object proposals (``patch_grid`` x ``patch_grid``), so it needs no RPN."""

    config_class = VIOLAPatchConfig  # policy "patch"

    def build_policy(self, config: VIOLAPatchConfig) -> torch.nn.Module:
        return make_patch_actor(config)
