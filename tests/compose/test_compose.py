"""Composing VIOLA's encoder into other agents: gradients, checkpoint loading, next-embedding reuse, the example."""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, TensorDictModule, TensorDictSequential, set_interaction_type
from torch import nn
from torchrl.modules import MLP, NormalParamExtractor, ProbabilisticActor, TanhNormal

from viola_rl.agents.imitation import ImitationAgent
from viola_rl.modules import GMM, ObjectCentricEncoder, VIOLAConfig
from viola_rl.modules.compose import EncoderEmbedding, add_next_embedding, load_encoder
from viola_rl.modules.encoder import EMBEDDING_KEY

S, K, T, D, A = 32, 4, 3, 32, 4
TINY = dict(
    image_size=S, num_proposals=K, history=T, embed_dim=D, num_layers=1, num_heads=2, head_dim=16, ff_dim=64,
    mlp_dims=(32,), num_modes=2, action_dim=A, dropout=0.0, drop_path=0.0,
)  # fmt: skip


def frames(n: int, seed: int = 0) -> TensorDict:
    """n random single-step observations (with proposals), batch [n]."""
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(n, K, 2, generator=g) * (S - 10)
    return TensorDict(
        {
            "agentview_image": torch.randint(0, 256, (n, 3, S, S), generator=g, dtype=torch.uint8),
            "robot0_eye_in_hand_image": torch.randint(0, 256, (n, 3, S, S), generator=g, dtype=torch.uint8),
            "robot0_joint_pos": torch.randn(n, 7, generator=g),
            "robot0_gripper_qpos": torch.randn(n, 2, generator=g),
            "proposals": torch.cat([xy, xy + 4 + torch.rand(n, K, 2, generator=g) * 6], -1),
        },
        [n],
    )


def window(seq: TensorDict, start: int, t: int) -> TensorDict:
    """The history_transform window at time t of an episode that began at ``start`` (first frame repeated)."""
    idx = torch.tensor([max(start, t - T + 1 + j) for j in range(T)])
    td = seq[idx].clone()
    out = TensorDict({k: td.get(k) for k in td.keys()}, [])  # (T, ...) per key, no batch dim
    out.set("step_count", torch.tensor([t - start]))
    return out


def composed_actor(embed: EncoderEmbedding) -> TensorDictSequential:
    net = nn.Sequential(MLP(in_features=D, out_features=2 * A, num_cells=[16]), NormalParamExtractor())
    actor = ProbabilisticActor(
        TensorDictModule(net, in_keys=[EMBEDDING_KEY], out_keys=["loc", "scale"]), in_keys=["loc", "scale"],
        distribution_class=TanhNormal, return_log_prob=True,
    )  # fmt: skip
    return TensorDictSequential(embed, actor)


@pytest.mark.parametrize("frozen", [False, True])
def test_composed_actor_gradients_reach_encoder_only_when_unfrozen(frozen: bool) -> None:
    torch.manual_seed(0)
    torch.set_num_threads(1)
    encoder = ObjectCentricEncoder(VIOLAConfig(**TINY, cnn_autocast=False))
    policy = composed_actor(EncoderEmbedding(encoder, frozen=frozen))
    policy.train()
    seq = frames(5)
    batch = torch.stack([window(seq, 0, t) for t in range(1, 5)])
    with set_interaction_type(InteractionType.RANDOM):
        out = policy(batch)
    # a SAC-style actor objective: reparameterised action and its log-probability
    (out["action"].pow(2).sum() + out["action_log_prob"].sum()).backward()
    head_grads = [p.grad for n, p in policy.named_parameters() if ".encoder." not in n]
    assert head_grads
    assert all(g is not None and g.abs().sum() > 0 for g in head_grads)
    trunk = encoder.net.workspace.trunk
    parts = {"cnn": next(trunk.parameters()), "transformer": next(encoder.net.transformer.parameters())}
    for name, p in parts.items():
        if frozen:
            assert p.grad is None and not p.requires_grad, name
        else:
            assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert encoder.training is not frozen  # a frozen encoder stays in eval mode under policy.train()


def test_load_encoder_gives_the_viola_policys_embedding(tmp_path: Path) -> None:
    torch.manual_seed(0)
    torch.set_num_threads(1)
    agent = ImitationAgent(None, None, "quick", logger=None, **TINY)
    path = agent.save(tmp_path / "viola.pt")
    encoder = load_encoder(path)
    assert encoder is not agent.encoder
    for (name, a), b in zip(agent.encoder.state_dict().items(), encoder.state_dict().values()):
        assert torch.equal(a, b), name
    embed = EncoderEmbedding(encoder)
    seq = frames(6, seed=1)
    agent.reset()
    for t in range(6):  # VIOLA acting (cached tokens, padded + masked young windows) vs a stacked window
        obs = {k: seq[t].get(k) for k in seq.keys()}
        action, _ = agent.predict(obs, episode_start=t == 0, deterministic=True)
        emb = embed(window(seq, 0, t))[EMBEDDING_KEY]
        assert emb.shape == (D,)
        with torch.no_grad():
            mine = GMM(*agent.head(emb[None])).deterministic_sample.clamp(-1, 1)[0]
        torch.testing.assert_close(mine, torch.from_numpy(action), atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="not a VIOLA.save"):
        torch.save({"format": "other"}, tmp_path / "x.pt")
        load_encoder(tmp_path / "x.pt")


def test_embedding_without_proposals_names_the_env_transform(tmp_path: Path) -> None:
    """Proposals come from the env (``history_transform(..., proposal_module=...)``): the embedding never
    proposes boxes itself, a VIOLA encoder's window without them is a KeyError, and neither
    ``EncoderEmbedding`` nor ``load_encoder`` takes a proposal module."""
    embed = EncoderEmbedding(ObjectCentricEncoder(VIOLAConfig(**TINY, cnn_autocast=False)))
    seq = frames(4)
    assert embed(window(seq, 0, 2))[EMBEDDING_KEY].shape == (D,)
    bare = window(seq, 0, 2).exclude("proposals")
    with pytest.raises(KeyError, match="ProposalTransform"):
        embed(bare)
    with pytest.raises(TypeError):
        EncoderEmbedding(embed.encoder, proposal_module=nn.Identity())
    with pytest.raises(TypeError):
        load_encoder(tmp_path / "m.pt", proposal_module=nn.Identity())


def test_add_next_embedding_matches_recomputing() -> None:
    torch.manual_seed(0)
    torch.set_num_threads(1)
    embed = EncoderEmbedding(ObjectCentricEncoder(VIOLAConfig(**TINY, cnn_autocast=False)))
    seq = frames(9, seed=2)
    # episode 0: frames 0..4 (rows t = 0..3, done at t = 3 -> next is frame 4); episode 1: frames 5..8
    rows = [(0, t) for t in range(4)] + [(5, t) for t in range(5, 8)]
    batch = torch.stack([window(seq, s, t) for s, t in rows])
    batch.set("next", torch.stack([window(seq, s, t + 1) for s, t in rows]))
    batch.set(("collector", "traj_ids"), torch.tensor([0, 0, 0, 0, 1, 1, 1]))
    batch.set(("next", "done"), torch.tensor([0, 0, 0, 1, 0, 0, 0], dtype=torch.bool)[:, None])
    embed(batch)
    add_next_embedding(batch, embed)
    expected = embed.embed(batch.get("next"))
    torch.testing.assert_close(batch.get(("next", *EMBEDDING_KEY)), expected, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("finetune", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_example_smoke_run_trains(finetune: bool, load_script) -> None:
    example = load_script("examples/compose_encoder.py")
    start = time.time()
    log = example.main(
        ["--total-frames", "60", "--frames-per-batch", "20", "--horizon", "10", "--learning-starts", "20",
         "--batch-size", "16", "--image-size", "32", "--hidden", "64", "--threads", "1"]
        + (["--finetune-encoder"] if finetune else [])
    )  # fmt: skip
    assert time.time() - start < 120
    q = log["loss_qvalue"]
    assert len(q) == 3 and all(math.isfinite(v) for v in q + log["loss_actor"])
    assert q[0] != q[-1] and log["loss_actor"][0] != log["loss_actor"][-1]
