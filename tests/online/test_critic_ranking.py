"""After a short critic pretraining on the demos, the conservative critic ranks each demo action above
perturbed actions at the same state (what IBRL's choice between proposals needs)."""

from __future__ import annotations

import pytest
import torch

from tests.online.tiny import ONLINE, tiny_bc
from viola_rl.agents.online import OnlineFinetuner
from viola_rl.hardware import machine_info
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


def test_pretrain_probe_ranks_fresh_critics_on_train_and_heldout_demo_states(
    load_script, viola_demos, tmp_path
):
    """``benchmarks/critic_ranking.py --pretrain``: one warm-started critic per CQL weight, each ranked on the
    demos it trained on and on a demo it never saw; the conservative one puts the demo action above more BC
    draws on its training states than the plain one."""
    import argparse

    from tests.online.tiny import tiny_viola_bc

    script = load_script("benchmarks/critic_ranking.py")
    model = tmp_path / "bc.pt"
    tiny_viola_bc().save(model)
    args = argparse.Namespace(pretrain=str(model), dataset=str(viola_demos), heldout_demos=1, critic_steps=300, cql_precision="fp32",
                              cql_alpha=[0.0, 2.0], il_samples=4, states=64, draws=8, seed=0)  # fmt: skip
    reports = script.pretrain_reports(args, batch_size=16, hidden=(32, 32), lr=1e-3)
    assert [r["folder"].split(":")[1].strip() for r in reports] == ["train demos", "held-out demos"] * 2
    assert [r["config"]["cql_alpha"] for r in reports] == [0.0, 0.0, 2.0, 2.0]
    assert [r["states"] for r in reports] == [12, 9, 12, 9]  # every state of each split (fewer than 64)
    assert all(r["warm_start"]["critic_steps"] == 300 for r in reports)
    plain, conservative = reports[0], reports[2]
    assert conservative["draws_above_demo_action_frac"] < plain["draws_above_demo_action_frac"] - 0.1
    md = script.markdown(
        reports, machine_info(), "python benchmarks/critic_ranking.py --pretrain", pretrain=True
    )
    assert md.count("held-out demos") == 2 and "Spearman" in md  # one row per CQL weight
    with pytest.raises(SystemExit, match="--heldout-demos must be in"):
        script.pretrain_reports(argparse.Namespace(**{**vars(args), "heldout_demos": 2}))
