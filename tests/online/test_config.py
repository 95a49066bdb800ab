"""OnlineConfig refuses, when it is built, every combination that a later step could not run."""

from __future__ import annotations

import pytest

from viola_rl.agents.online import OnlineConfig


@pytest.mark.parametrize(
    ("settings", "match"),
    [
        # these three used to pass the config and fail later: the warm start and TD3+BC's demo term raised
        # NotImplementedError inside learn() / update() (they read stored embeddings)
        (dict(finetune_encoder=True, actor_pretrain_steps=5), "warm start.*finetune_encoder"),
        (dict(finetune_encoder=True, critic_pretrain_steps=5), "warm start.*finetune_encoder"),
        (dict(finetune_encoder=True, actor_bc_alpha=2.5), "actor_bc_alpha.*finetune_encoder"),
        (dict(method="awr", finetune_encoder=True), "finetune_encoder=False"),
        (dict(rl_proposal=False, bootstrap="td3"), "rl_proposal"),
        (dict(rl_proposal=False, actor_pretrain_steps=3), "rl_proposal"),
        # values a network, the collector's envs or load_demos would refuse inside learn()
        (dict(horizon=0), "horizon"),
        (dict(num_demos=0), "num_demos"),
        (dict(actor_dropout=1.0), "actor_dropout"),
        (dict(hidden=(32, 0)), "hidden"),
        (dict(tau=0.0), "tau"),
        (dict(lr=-1e-4), "lr"),
        (dict(sigma=-0.1), "sigma"),
        (dict(learning_starts=-1), "learning_starts"),
        (dict(method="sac"), "method"),
        (dict(il_proposal="mean"), "il_proposal"),
    ],
)
def test_bad_settings_are_refused_when_the_config_is_built(settings, match):
    with pytest.raises(ValueError, match=match):
        OnlineConfig(**settings)


def test_settings_other_methods_read_are_accepted_and_ignored():
    """``examples/online_finetune.py`` passes the IBRL warm start to every method; AWR and filtered BC ignore
    it (and saved configs of such runs must load)."""
    for method in ("awr", "filtered_bc"):
        cfg = OnlineConfig(
            method=method, actor_pretrain_steps=2000, critic_pretrain_steps=1000, cql_alpha=0.5
        )
        assert cfg.actor_pretrain_steps == 2000
    # warm start and TD3+BC are fine with the frozen encoder, and without an RL actor actor_bc_alpha is unused
    OnlineConfig(actor_pretrain_steps=5, critic_pretrain_steps=5, actor_bc_alpha=2.5)
    OnlineConfig(finetune_encoder=True, rl_proposal=False, actor_bc_alpha=2.5)
    OnlineConfig(method="filtered_bc", finetune_encoder=True, actor_pretrain_steps=5)
