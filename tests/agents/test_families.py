"""One agent class per policy family: VIOLA, VIOLAPatch, BC and BC-RNN train their own policy only, and
``ImitationAgent.load`` gives back the family a model file holds."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

import viola_rl
from viola_rl.agents.imitation import ImitationAgent
from viola_rl.modules import BCRNNNet, ImageProprioNet, ObjectCentricEncoder, find_module

SMALL = dict(image_size=32, history=3, embed_dim=16, num_layers=1, num_heads=2, head_dim=8, ff_dim=32,
             mlp_dims=(32,), patch_grid=2, rnn_hidden=16, rnn_layers=1, bc_feature_dim=16)  # fmt: skip
FAMILIES = {"viola": "VIOLA", "patch": "VIOLAPatch", "bc": "BC", "bc_rnn": "BCRNN"}


def small(policy: str = "viola") -> viola_rl.agents.TrainConfig:
    """The quick preset with SMALL in its model dict: a preset is shared by every family (each takes its own
    settings), where an agent's keywords must be its family's."""
    return viola_rl.agents.get_preset("quick", policy=policy, **SMALL)


def _agent(cls: type[ImitationAgent], **kw) -> ImitationAgent:
    torch.manual_seed(0)
    return cls("sorting", None, small(), logger=None, **kw)


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_each_class_builds_its_own_network(family: str) -> None:
    agent = _agent(getattr(viola_rl, FAMILIES[family]))
    assert agent.config.policy == family
    parts = {
        "viola": ObjectCentricEncoder, "patch": ObjectCentricEncoder, "bc": ImageProprioNet, "bc_rnn": BCRNNNet,
    }  # fmt: skip
    assert find_module(agent.policy, parts[family]) is not None
    assert agent.uses_proposals == (family == "viola")


def test_a_family_class_refuses_another_policy() -> None:
    with pytest.raises(
        ValueError, match=r"VIOLA trains the 'viola' policy, not policy='bc': use viola_rl\.BC\("
    ):
        _agent(viola_rl.VIOLA, policy="bc")
    with pytest.raises(ValueError, match=r"BCRNN trains the 'bc_rnn' policy, not policy='patch'.*VIOLAPatch"):
        _agent(viola_rl.BCRNN, policy="patch")
    # a TrainConfig's policy field (default "viola") does not override the class
    config = small()
    assert config.policy == "viola"
    torch.manual_seed(0)
    assert viola_rl.BC("sorting", None, config, logger=None).config.policy == "bc"
    with pytest.raises(ValueError, match="the TrainConfig says policy='bc_rnn'"):
        viola_rl.BC("sorting", None, config.replace(policy="bc_rnn"), logger=None)


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_load_returns_the_files_family(family: str, tmp_path: Path) -> None:
    cls = getattr(viola_rl, FAMILIES[family])
    saved = _agent(cls)
    path = saved.save(tmp_path / f"{family}.pt")
    for loader in (ImitationAgent, cls):
        agent = loader.load(path)
        assert type(agent) is cls and agent.config.policy == family
        for (name, a), b in zip(saved.policy.state_dict().items(), agent.policy.state_dict().values()):
            assert torch.equal(a, b), name
    other = viola_rl.BC if family != "bc" else viola_rl.VIOLA
    with pytest.raises(ValueError, match=rf"holds a policy='{family}' model.*viola_rl\.{cls.__name__}\.load"):
        other.load(path)


def test_the_generic_class_builds_the_family_named() -> None:
    """Code that handles every family alike (tables, commands) builds through ImitationAgent(policy=...)."""
    agent = _agent(ImitationAgent, policy="bc_rnn")
    assert type(agent) is viola_rl.BCRNN and agent.window_length == agent.policy_config.rnn_horizon
    assert type(_agent(ImitationAgent)) is viola_rl.VIOLA  # the presets' policy
    assert type(ImitationAgent("sorting", None, small("patch"), logger=None)) is viola_rl.VIOLAPatch
    with pytest.raises(
        ValueError, match=r"unknown policy 'rnn'; valid: \['bc', 'bc_rnn', 'patch', 'viola'\]"
    ):
        _agent(ImitationAgent, policy="rnn")
