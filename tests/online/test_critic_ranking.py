"""After a short critic pretraining on the demos, the conservative critic ranks each demo action above
perturbed actions at the same state (what IBRL's choice between proposals needs)."""

from __future__ import annotations

import torch

from tests.online.tiny import ONLINE, tiny_bc
from viola_rl.agents.online import OnlineFinetuner
from viola_rl.modules.encoder import EMBEDDING_KEY


def _demo_action_ranked_first(demos, **settings) -> float:
    """Fraction of (state, perturbation) pairs where Q(s, a_demo) > Q(s, a_demo + 0.5 N(0, 1)), 32 each."""
    torch.manual_seed(0)
    ft = OnlineFinetuner(tiny_bc(), dataset=demos, critic_pretrain_steps=300, lr=1e-3, bootstrap="td3",
                         **settings, **ONLINE)  # fmt: skip
    ft.load_demos()
    ft.warm_start()
    demo = ft.demo_buffer[: len(ft.demo_buffer)].select(EMBEDDING_KEY, "action")
    same = demo.expand(32, *demo.shape).reshape(-1).clone()
    noise = torch.randn(same["action"].shape, generator=torch.Generator().manual_seed(1))
    perturbed = same.clone().set("action", (same["action"] + 0.5 * noise).clamp(-1, 1))
    with torch.no_grad():
        q = ft.loss._q_all(same, ft.loss.qvalue_network_params).min(0).values
        q_perturbed = ft.loss._q_all(perturbed, ft.loss.qvalue_network_params).min(0).values
    return float((q > q_perturbed).float().mean())


def test_conservative_critic_ranks_demo_actions_above_perturbed_ones(demos):
    conservative = _demo_action_ranked_first(demos, cql_alpha=1.0, cql_calibrated=False)
    plain = _demo_action_ranked_first(demos, cql_alpha=0.0)
    assert conservative > 0.85, conservative
    assert conservative > plain + 0.1, (conservative, plain)
