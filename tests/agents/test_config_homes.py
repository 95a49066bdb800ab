"""One home per setting (issue 25): the network's settings live in the family's policy config only, a preset
sets them in its ``model`` dict, and configs written when TrainConfig held five of them too still load."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from viola_rl.agents.imitation import ImitationAgent
from viola_rl.agents.presets import MOVED_TO_MODEL, PRESETS, TrainConfig, get_preset
from viola_rl.agents.settings import make_policy_config, split_hyperparameters
from viola_rl.data.synthetic import write_synthetic
from viola_rl.modules import PolicyConfig, policy_config_class
from viola_rl.modules.config import all_policy_fields

POLICIES = ("viola", "patch", "bc", "bc_rnn")
#: the settings the issue names, and the one derived from them
NETWORK = (*MOVED_TO_MODEL, "rnn_horizon")

#: ``PRESETS[name].to_dict()`` as the code before the change wrote it (``train_config`` of its model files, the
#: ``config`` of its trainer checkpoints): the five settings at the top level, ``model`` without them
_OLD_COMMON = {
    "policy": "viola", "batch_size": 16, "lr": 0.0001, "weight_decay": 0.0001, "lr_min": 1e-06,
    "lr_schedule": "cosine", "grad_clip": 10.0, "epochs": None, "total_steps": None, "checkpoint_every": None,
    "checkpoint_batches": 32, "snapshot_every": None, "log_every": 10, "crop_pad": 4, "random_erasing": True,
    "seed": 7, "precision": "auto", "channels_last": True, "compile": False, "device": "auto", "model": {},
    "eval_horizon": None, "eval_episodes": 50,
}  # fmt: skip
OLD_LAYOUT = {
    "paper": {**_OLD_COMMON, "image_size": 128, "num_proposals": 20, "history": 10, "num_demos": 100,
              "lr_schedule": "cosine_restarts", "epochs": 50, "eval_episodes": 100},
    "cpu": {**_OLD_COMMON, "image_size": 64, "num_proposals": 10, "history": 5, "num_demos": None, "lr": 0.001,
            "total_steps": 4000, "checkpoint_every": 250, "checkpoint_batches": 16, "eval_horizon": 600,
            "model": {"proprio_norm": True}},
    "quick": {**_OLD_COMMON, "image_size": 32, "num_proposals": 4, "history": 3, "num_demos": 2, "batch_size": 4,
              "total_steps": 6, "checkpoint_every": 3, "checkpoint_batches": 2, "log_every": 1,
              "eval_horizon": 20, "eval_episodes": 2,
              "model": {"num_layers": 1, "mlp_dims": [64, 64], "rnn_hidden": 32, "rnn_layers": 1}},
}  # fmt: skip
#: TrainConfig's fields before the change, in their order
OLD_FIELDS = (
    "policy image_size num_proposals history num_demos batch_size lr weight_decay lr_min lr_schedule grad_clip "
    "epochs total_steps checkpoint_every checkpoint_batches snapshot_every log_every crop_pad random_erasing "
    "seed precision channels_last compile device model eval_horizon eval_episodes"
).split()


def _read(names: set[str]) -> list[str]:
    """The settings of NETWORK a family's network reads: its fields, and random erasing (off where it has none)."""
    return [k for k in NETWORK if k in names or k == "random_erasing"]


def old_network_settings(old: dict) -> dict:
    """What the code before the change built from an old-layout config (its ``make_policy_config``): the
    ``model`` dict first, else the top-level setting; random erasing only for VIOLA and VIOLA-Patch. Only the
    settings the family reads (a BC network read no ``num_proposals``)."""
    kw = dict(old["model"])
    for key in ("image_size", "num_proposals", "history", "channels_last"):
        kw.setdefault(key, old[key])
    kw.setdefault("rnn_horizon", old["history"])
    kw.setdefault("random_erasing", old["random_erasing"] and old["policy"] in ("viola", "patch"))
    return {k: kw[k] for k in _read(policy_config_class(old["policy"]).field_names())}


def network_settings(config: PolicyConfig) -> dict:
    return {k: getattr(config, k) for k in _read(config.field_names())}


def test_fixtures_are_the_old_field_set():
    assert all(set(d) == set(OLD_FIELDS) for d in OLD_LAYOUT.values()) and set(OLD_LAYOUT) == set(PRESETS)


def test_each_setting_has_one_home():
    train = {f.name for f in dataclasses.fields(TrainConfig)}
    assert not train & all_policy_fields()
    assert set(MOVED_TO_MODEL) <= all_policy_fields()
    assert get_preset("cpu").model["image_size"] == 64
    assert get_preset("quick").policy_setting("channels_last") is True  # PolicyConfig's default
    # a PolicyConfig name given to a preset goes into its model dict
    cfg = get_preset("cpu", image_size=48, history=4, random_erasing=False)
    assert cfg.model == {**PRESETS["cpu"].model, "image_size": 48, "history": 4, "random_erasing": False}
    assert PRESETS["cpu"].model["image_size"] == 64  # the preset itself is untouched
    with pytest.raises(TypeError, match="imag_size"):
        get_preset("cpu", imag_size=48)
    with pytest.raises(TypeError, match="bogus"):
        TrainConfig(total_steps=1, model={"bogus": 1})
    # VIOLA's keywords: each to its one home
    train, model = split_hyperparameters({"image_size": 64, "history": 5, "lr": 1e-3, "channels_last": False})
    assert train == {"lr": 1e-3} and model == {"image_size": 64, "history": 5, "channels_last": False}


def test_benchmark_ablation_switches_are_network_settings(load_script):
    tt = load_script("benchmarks/task_table.py")
    for method in tt.ABLATION_METHODS:
        flag, value = tt.switch_overrides(method)[1].split("=")
        train, model = split_hyperparameters({flag: value == "true"})
        assert not train and model == {flag: False}
        assert getattr(make_policy_config(get_preset("cpu"), model, {}), flag) is False


@pytest.mark.parametrize("policy", POLICIES)
@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_build_the_network_they_built_before(name, policy):
    before = old_network_settings({**OLD_LAYOUT[name], "policy": policy})
    assert network_settings(make_policy_config(get_preset(name, policy=policy), {}, {})) == before
    # and a config saved before the change rebuilds it too, with the rest of the run unchanged
    old = TrainConfig.from_dict({**OLD_LAYOUT[name], "policy": policy})
    assert network_settings(make_policy_config(old, {}, {})) == before
    assert old.replace(model={}) == get_preset(name, policy=policy).replace(model={})
    assert not set(MOVED_TO_MODEL) & set(old.to_dict())


def test_old_layout_keeps_its_precedence():
    """In the old layout a ``model`` entry beat the top-level setting; off switches stay off."""
    old = {**OLD_LAYOUT["quick"], "history": 4, "random_erasing": False, "channels_last": False}
    old["model"] = {**old["model"], "num_proposals": 2}
    cfg = TrainConfig.from_dict(old)
    assert cfg.model["num_proposals"] == 2 and cfg.model["history"] == 4 and cfg.model["image_size"] == 32
    assert network_settings(make_policy_config(cfg, {}, {})) == old_network_settings(old)
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg


def _weights_equal(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_saved_model_and_checkpoint_round_trip_in_both_layouts(tmp_path: Path):
    torch.set_num_threads(1)
    data = write_synthetic(tmp_path / "d.hdf5", [6, 7], image_size=32, num_proposals=4, action_dim=4, seed=0)
    kw = dict(logger=None, log_dir=tmp_path, history=2, random_erasing=False, channels_last=False)
    agent = ImitationAgent(None, data, "quick", exp_name="run", total_steps=1, **kw)
    agent.learn(progress_bar=False)
    path = agent.save(tmp_path / "model.pt")
    loaded = ImitationAgent.load(path)
    assert loaded.policy_config == agent.policy_config and loaded.config == agent.config
    assert network_settings(loaded.policy_config) == {
        "image_size": 32, "num_proposals": 4, "history": 2, "random_erasing": False, "channels_last": False,
    }  # fmt: skip
    assert loaded.window_length == 2 and _weights_equal(loaded.policy, agent.policy)

    # the same file as the code before the change wrote it: the five settings at the top of train_config
    def old_layout(config: dict) -> dict:
        top = {k: v for k, v in config.items() if k != "model"}
        top.update({k: getattr(agent.policy_config, k) for k in MOVED_TO_MODEL})
        top["model"] = {k: v for k, v in config["model"].items() if k not in MOVED_TO_MODEL}
        return {k: top[k] for k in OLD_FIELDS}

    payload = torch.load(path, weights_only=True)
    payload["train_config"] = old_layout(payload["train_config"])
    torch.save(payload, tmp_path / "old.pt")
    old = ImitationAgent.load(tmp_path / "old.pt")
    assert old.policy_config == agent.policy_config and _weights_equal(old.policy, agent.policy)
    assert old.config.replace(model={}) == agent.config.replace(model={})

    # a trainer checkpoint of the old layout resumes (its config is recorded, the run's own is used)
    last = tmp_path / "run/checkpoints/last.pt"
    state = torch.load(last, weights_only=True)
    state["config"] = old_layout(state["config"])
    torch.save(state, tmp_path / "old_last.pt")
    again = ImitationAgent(None, data, "quick", exp_name="again", **kw)
    again.learn(total_steps=2, progress_bar=False, resume=tmp_path / "old_last.pt")
    assert again.trainer.step == 2
