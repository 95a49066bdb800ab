"""The policy families, each as configuration + modeling (as LeRobot's policy folders): one module per family
holds its config class, registered under the family's name (:data:`viola_rl.modules.config.POLICY_CONFIGS`),
and its builder, a GMM ``ProbabilisticActor``:

* ``viola``: :class:`VIOLAConfig`, :func:`make_viola_actor` (:mod:`.viola`);
* ``patch``: :class:`VIOLAPatchConfig`, :func:`make_patch_actor` (:mod:`.patch`);
* ``bc``: :class:`BCConfig`, :func:`make_bc_actor` (:mod:`.bc`);
* ``bc_rnn``: :class:`BCRNNConfig`, :func:`make_bc_rnn_actor`, :class:`BCRNNNet`, :class:`BCRNNStepper`
  (:mod:`.bc_rnn`).

:func:`make_actor` builds the network of any family's config. What the builders share is in :mod:`.common`;
the settings the families share in :mod:`viola_rl.modules.config`.
"""

from __future__ import annotations

from torchrl.modules import ProbabilisticActor

from viola_rl.modules.config import (
    POLICY_CONFIGS,
    ImageProprioConfig,
    ObjectCentricConfig,
    PolicyConfig,
    policy_config_class,
)
from viola_rl.modules.policies.bc import BCConfig, make_bc_actor
from viola_rl.modules.policies.bc_rnn import BCRNNConfig, BCRNNNet, BCRNNStepper, make_bc_rnn_actor
from viola_rl.modules.policies.common import find_module
from viola_rl.modules.policies.patch import VIOLAPatchConfig, make_patch_actor
from viola_rl.modules.policies.viola import VIOLAConfig, make_viola_actor

__all__ = [
    "POLICY_CONFIGS",
    "BCConfig",
    "BCRNNConfig",
    "BCRNNNet",
    "BCRNNStepper",
    "ImageProprioConfig",
    "ObjectCentricConfig",
    "PolicyConfig",
    "VIOLAConfig",
    "VIOLAPatchConfig",
    "find_module",
    "make_actor",
    "make_bc_actor",
    "make_bc_rnn_actor",
    "make_patch_actor",
    "make_viola_actor",
    "policy_config_class",
]

#: policy type -> its builder
BUILDERS = {
    "viola": make_viola_actor,
    "patch": make_patch_actor,
    "bc": make_bc_actor,
    "bc_rnn": make_bc_rnn_actor,
}


def make_actor(config: PolicyConfig) -> ProbabilisticActor:
    """The network of ``config``'s family (its registered type picks the builder)."""
    if config.policy_type not in BUILDERS:
        raise ValueError(f"no builder for policy type {config.policy_type!r}; valid: {sorted(BUILDERS)}")
    return BUILDERS[config.policy_type](config)
