"""BC (robomimic): its configuration (:class:`BCConfig`) and its network (:func:`make_bc_actor`)."""

from __future__ import annotations

from dataclasses import dataclass

from torchrl.modules import ProbabilisticActor

from viola_rl.modules.config import ImageProprioConfig, check_sizes, register_policy_config
from viola_rl.modules.encoder import ImageProprioNet
from viola_rl.modules.policies.common import ObsModule, gmm_actor

__all__ = ["BCConfig", "make_bc_actor"]


@register_policy_config("bc")
@dataclass
class BCConfig(ImageProprioConfig):
    """BC's settings: robomimic's observation net (:class:`ImageProprioConfig`) and the MLP before the GMM."""

    mlp_dims: tuple[int, ...] = (1024, 1024)

    def __post_init__(self) -> None:
        super().__post_init__()
        check_sizes(self, "mlp_dims")


def make_bc_actor(config: BCConfig) -> ProbabilisticActor:
    """BC (robomimic): per step, two ResNet18Conv + SpatialSoftmax(32) + Linear(64) and proprio -> MLP ->
    GMM. Each step of the (B, T) batch is predicted from its own frame only."""
    net = ImageProprioNet(config)
    return gmm_actor(ObsModule(net, pass_mask=False), net.out_dim, config, config.mlp_dims)
