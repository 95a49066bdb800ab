"""VIOLA-Patch: its configuration (:class:`VIOLAPatchConfig`) and its network (:func:`make_patch_actor`)."""

from __future__ import annotations

from dataclasses import dataclass

from torchrl.modules import ProbabilisticActor

from viola_rl.modules.config import ObjectCentricConfig, check_positive, register_policy_config
from viola_rl.modules.encoder import ObjectCentricEncoder, grid_boxes
from viola_rl.modules.policies.common import gmm_actor

__all__ = ["VIOLAPatchConfig", "make_patch_actor"]


@register_policy_config("patch")
@dataclass
class VIOLAPatchConfig(ObjectCentricConfig):
    """VIOLA-Patch's settings: the object-centric encoder's (:class:`ObjectCentricConfig`) over a fixed grid of
    image patches, so it has no ``num_proposals`` (it reads no proposals)."""

    patch_grid: int = 4
    """The image is tiled into ``patch_grid x patch_grid`` region tokens."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive(self, ("patch_grid",))


def make_patch_actor(config: VIOLAPatchConfig) -> ProbabilisticActor:
    """VIOLA-Patch: the same model over a fixed ``patch_grid x patch_grid`` grid of image patches (ignores
    ``proposals``)."""
    boxes = grid_boxes(config.image_size, config.patch_grid)
    return gmm_actor(
        ObjectCentricEncoder(config, fixed_boxes=boxes), config.embed_dim, config, config.mlp_dims
    )
