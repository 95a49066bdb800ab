"""One class per online method, each with only its own networks; checkpoints of the format-1 layout (written
before the methods were split) still load and act the same. No simulator: demos are synthetic, episodes are
never collected."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch

from tests.online.tiny import ONLINE, tiny_bc
from viola_rl.agents.online import (
    AWRFinetuner,
    FilteredBCFinetuner,
    IBRLFinetuner,
    OnlineConfig,
    OnlineFinetuner,
)
from viola_rl.agents.online.checkpoint import FORMAT, FORMAT_V1
from viola_rl.modules.actor_critic import BCPolicy

#: the top-level keys of a format-1 ``online.pt`` (every method; "awr_loss" None unless AWR)
V1_KEYS = ["awr_loss", "bc_head", "config", "counters", "curve", "dataset", "encoder", "format", "loss",
           "optimizers", "rng", "task"]  # fmt: skip
#: the modules format 1 kept in "loss" for every method: IBRL's actor, twin critics, their targets, the BC head
V1_LOSS_PREFIXES = {"_value_estimator", "actor_network_params", "bc_proposal", "max_action", "min_action",
                    "qvalue_network_params", "target_actor_network_params", "target_qvalue_network_params"}  # fmt: skip


def _obs(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "agentview_image": rng.integers(0, 256, (2, 32, 32, 3), dtype=np.uint8),
        "robot0_eye_in_hand_image": rng.integers(0, 256, (2, 32, 32, 3), dtype=np.uint8),
        "robot0_joint_pos": rng.normal(size=(2, 7)).astype(np.float32),
        "robot0_gripper_qpos": rng.normal(size=(2, 2)).astype(np.float32),
    }


def _actions(ft: OnlineFinetuner) -> list[np.ndarray]:
    """Sampled and deterministic actions over 2 steps of 2 envs, from one seed."""
    out = []
    for deterministic in (False, True):
        torch.manual_seed(7)
        for t in range(2):
            out.append(ft.predict(_obs(t), episode_start=[t == 0] * 2, deterministic=deterministic)[0])
    return out


def _sha(weights: dict[str, torch.Tensor]) -> str:
    """The hash :func:`viola_rl.evaluation.results.model_record` takes of ``weights()``."""
    h = hashlib.sha256()
    for k, v in sorted(weights.items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _trained(method: str, demos) -> OnlineFinetuner:
    ft = OnlineFinetuner(tiny_bc(), dataset=demos, method=method, critic_pretrain_steps=2, **ONLINE)
    ft.load_demos()
    ft.warm_start()
    for _ in range(2):
        ft.update()
    return ft


def test_each_method_builds_only_its_own_networks(demos):
    bc = tiny_bc()
    ibrl, awr, fbc = (
        OnlineFinetuner(bc, dataset=demos, method=m, **ONLINE) for m in ("ibrl", "awr", "filtered_bc")
    )
    assert type(ibrl) is IBRLFinetuner and type(awr) is AWRFinetuner and type(fbc) is FilteredBCFinetuner
    assert all(isinstance(ft, OnlineFinetuner) for ft in (ibrl, awr, fbc))
    for ft in (awr, fbc):
        assert not any(
            hasattr(ft, name) for name in ("loss", "actor", "selector", "bc_proposal", "target_updater")
        )
        policy = ft.make_policy()
        assert isinstance(policy, BCPolicy) and not hasattr(policy, "rl_actor")
    assert set(awr.optimizers) == {"bc", "value"} and set(fbc.optimizers) == {"bc"}
    assert {k.split(".")[0] for k in awr.weights()} == {"bc", "awr"} and {
        k.split(".")[0] for k in fbc.weights()
    } == {"bc"}
    assert {k.split(".")[0] for k in ibrl.weights()} == {"bc", "online"}
    assert set(ibrl.optimizers) == {"actor", "critic"} and ibrl.bc_loss is None
    # a method's class named directly runs its own method, and refuses another
    assert AWRFinetuner(bc, dataset=demos, **ONLINE).config.method == "awr"
    with pytest.raises(ValueError, match="method='ibrl'"):
        AWRFinetuner(bc, dataset=demos, config=OnlineConfig(**ONLINE))


def test_learn_without_demonstrations_fails_before_collecting():
    ft = OnlineFinetuner(tiny_bc(), method="filtered_bc", **ONLINE)
    with pytest.raises(RuntimeError, match="load_demos"):
        ft.learn(8, progress_bar=False)


@pytest.mark.parametrize("method", ["awr", "filtered_bc", "ibrl"])
def test_format_1_checkpoint_loads_and_acts_the_same(method, demos, tmp_path):
    """A checkpoint in the layout the code before the split wrote: IBRL's networks under "loss" for every
    method. It loads into the method's class, which builds no IBRL network for AWR or filtered BC; it acts as
    the same model saved in the current format does, and hashes as before (its results files stay its own)."""
    ft = _trained(method, demos)
    ft.save(tmp_path / "v2")
    v2 = torch.load(tmp_path / "v2" / "online.pt", weights_only=True)
    assert v2["format"] == FORMAT and v2["method"] == method and v2["legacy_weights"] is None

    # the format-1 state of this same model: what the old code saved, written out here key by key
    if method == "ibrl":
        ibrl_loss = v2["networks"]["loss"]
    else:  # the old code built (and never trained) IBRL's networks for this method too
        ibrl_loss = OnlineFinetuner(tiny_bc(), method="ibrl", **ONLINE).loss.state_dict()
    v1 = {k: v for k, v in v2.items() if k not in ("networks", "method", "legacy_weights", "collection")}
    v1.update(format=FORMAT_V1, loss=ibrl_loss, awr_loss=v2["networks"].get("awr_loss"))
    assert sorted(v1) == V1_KEYS and {k.split(".")[0] for k in v1["loss"]} == V1_LOSS_PREFIXES
    old_weights = {**{f"bc.{k}": v for k, v in ft.bc.policy.state_dict().items()},
                   **{f"online.{k}": v for k, v in ibrl_loss.items()},
                   **({} if v1["awr_loss"] is None else {f"awr.{k}": v for k, v in v1["awr_loss"].items()})}  # fmt: skip
    (tmp_path / "v1").mkdir()
    for name in ("bc.pt", "config.json", "buffers"):
        (tmp_path / "v1" / name).symlink_to(tmp_path / "v2" / name)
    torch.save(v1, tmp_path / "v1" / "online.pt")

    new, old = OnlineFinetuner.load(tmp_path / "v2"), OnlineFinetuner.load(tmp_path / "v1")
    assert type(old) is type(new) and old.frames == new.frames and old.updates == new.updates == 2
    assert set(old.optimizers) == set(new.optimizers) and len(old.demo_buffer) == len(new.demo_buffer) == 21
    if method != "ibrl":
        assert not hasattr(old, "loss")  # the IBRL weights were read, on purpose, into no network
    for a, b in zip(_actions(old), _actions(new)):
        np.testing.assert_array_equal(a, b)
    assert _sha(old.weights()) == _sha(old_weights)  # the model hash of the old code, kept
    # saved again (the current format), it keeps that hash, and the file loads with weights_only=True
    old.save(tmp_path / "again")
    again = OnlineFinetuner.load(tmp_path / "again")
    assert torch.load(tmp_path / "again" / "online.pt", weights_only=True)["format"] == FORMAT
    assert _sha(again.weights()) == _sha(old_weights)
    again.update()  # and it trains on


def test_a_checkpoint_loads_only_as_its_own_method(demos, tmp_path):
    _trained("awr", demos).save(tmp_path / "awr")
    with pytest.raises(ValueError, match="method='awr'"):
        OnlineFinetuner.load(tmp_path / "awr", method="filtered_bc")
    with pytest.raises(ValueError, match="method='awr'"):
        IBRLFinetuner.load(tmp_path / "awr")
    torch.save({"format": "something/else"}, tmp_path / "awr" / "online.pt")
    with pytest.raises(ValueError, match="not an OnlineFinetuner checkpoint"):
        OnlineFinetuner.load(tmp_path / "awr")


def test_finish_save_completes_a_save_killed_after_its_commit_point(demos, tmp_path):
    """A save killed after ``online.pt`` was replaced leaves its buffers under the temporary name (and maybe no
    config.json); with no later save to tidy up (the finished run started again), finish_save does it."""
    from viola_rl.agents.online.checkpoint import finish_save

    ft = _trained("ibrl", demos)
    ft.save(tmp_path / "done")
    whole = sorted(p.name for p in (tmp_path / "done").iterdir())
    (tmp_path / "done" / "buffers").rename(tmp_path / "done" / ".buffers.killed")
    (tmp_path / "done" / "config.json").unlink()
    (tmp_path / "done" / ".buffers.partial").mkdir()  # a save killed before its commit point, earlier
    finish_save(tmp_path / "done")
    assert sorted(p.name for p in (tmp_path / "done").iterdir()) == whole
    again = OnlineFinetuner.load(tmp_path / "done")
    assert len(again.demo_buffer) == len(ft.demo_buffer) and again.config == ft.config
    before = {p: p.stat().st_mtime_ns for p in (tmp_path / "done").rglob("*")}
    finish_save(tmp_path / "done")  # a complete folder: nothing written
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "done").rglob("*")} == before
