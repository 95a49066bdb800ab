"""VIOLA: its configuration (:class:`VIOLAConfig`) and its network (:func:`make_viola_actor`)."""

from __future__ import annotations

from dataclasses import dataclass

from torchrl.modules import ProbabilisticActor

from viola_rl.modules.config import ObjectCentricConfig, check_positive, register_policy_config
from viola_rl.modules.encoder import ObjectCentricEncoder
from viola_rl.modules.policies.common import gmm_actor

__all__ = ["VIOLAConfig", "make_viola_actor"]


@register_policy_config("viola")
@dataclass
class VIOLAConfig(ObjectCentricConfig):
    """VIOLA's settings: the object-centric encoder's (:class:`ObjectCentricConfig`) over the top-K region
    proposals of each frame."""

    num_proposals: int = 20
    """K region proposals per step (the first K of the ``proposals`` the env or dataset gives)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive(self, ("num_proposals",))


def make_viola_actor(config: VIOLAConfig) -> ProbabilisticActor:
    """VIOLA: :class:`ObjectCentricEncoder` -> MLP(1024, 1024) -> 5-mode GMM. Samples by default (as the
    authors did); use ``set_interaction_type("deterministic")`` for the most probable mode's mean. Reads
    ``proposals`` from its input (a :class:`~viola_rl.proposals.transform.ProposalTransform` on the env)."""
    return gmm_actor(ObjectCentricEncoder(config), config.embed_dim, config, config.mlp_dims)
