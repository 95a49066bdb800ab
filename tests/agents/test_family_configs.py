"""Each policy family as configuration + modeling (issue 25): one config class per family holding what its
network reads, registered by the family's name; presets shared by every family; a setting the family lacks
refused when given explicitly; model files of format 1 (one dict of every family's fields) still load."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, get_args, get_type_hints

import numpy as np
import pytest
import torch

import viola_rl
from tests.agents.test_config_homes import OLD_LAYOUT
from viola_rl.agents.imitation import ImitationAgent
from viola_rl.agents.presets import PRESETS, TrainConfig, get_preset
from viola_rl.agents.settings import make_policy_config
from viola_rl.commands import train as train_command
from viola_rl.data.synthetic import write_synthetic
from viola_rl.modules import (
    POLICY_CONFIGS,
    BCConfig,
    BCRNNConfig,
    PolicyConfig,
    VIOLAConfig,
    VIOLAPatchConfig,
    make_actor,
    policy_config_from_dict,
)
from viola_rl.modules.compose import load_encoder
from viola_rl.modules.config import all_policy_fields
from viola_rl.modules.policies import BUILDERS
from viola_rl.modules.saved import FORMAT, FORMAT_V1, CheckpointError

AGENTS = {"viola": viola_rl.VIOLA, "patch": viola_rl.VIOLAPatch, "bc": viola_rl.BC, "bc_rnn": viola_rl.BCRNN}

#: ``dataclasses.asdict(PolicyConfig())`` of the code before each family had its config: the one dict of every
#: family's fields (``policy_config`` of a format-1 model file, ``extra["policy_config"]`` of its checkpoints)
OLD_DEFAULTS: dict[str, Any] = {
    "image_size": 128, "action_dim": 7, "joint_dim": 7, "gripper_dim": 2, "num_proposals": 20, "embed_dim": 64,
    "num_layers": 4, "num_heads": 6, "head_dim": 64, "ff_dim": 256, "dropout": 0.1, "drop_path": 0.1,
    "history": 10, "global_keypoints": 32, "eye_keypoints": 16, "roi_size": 6, "box_noise": 1.0,
    "action_token_init": "normal", "mlp_dims": [1024, 1024], "num_modes": 5, "min_std": 1e-4,
    "roi_impl": "grid_sample", "channels_last": True, "cnn_autocast": None, "temporal_window": True,
    "temporal_code": True, "region_visual": True, "region_position": True, "random_erasing": True,
    "proprio_norm": False, "patch_grid": 4, "bc_trunk_depth": "layer4", "bc_keypoints": 32, "bc_feature_dim": 64,
    "rnn_hidden": 1000, "rnn_layers": 2, "rnn_horizon": 10,
}  # fmt: skip
#: settings read after the build (sampler window, augmentation, precision, layout, acting memory)
RUNTIME = ("history", "random_erasing", "channels_last", "cnn_autocast", "proprio_norm")
RUNTIME_OF = {"viola": ("num_proposals",), "patch": (), "bc": (), "bc_rnn": ("rnn_horizon",)}


def test_each_family_names_its_registered_config_class():
    assert (
        set(POLICY_CONFIGS)
        == set(AGENTS)
        == set(get_args(get_type_hints(TrainConfig)["policy"]))
        == set(BUILDERS)
    )
    for name, agent in AGENTS.items():
        assert agent.config_class is POLICY_CONFIGS[name] and agent.policy_family == name
        assert agent.config_class.policy_type == name
    # every old setting has a home, and each class only its family's groups
    assert all_policy_fields() == set(OLD_DEFAULTS)
    region = {"num_proposals", "roi_size", "box_noise", "temporal_window", "temporal_code", "embed_dim",
              "dropout"}  # fmt: skip
    assert not (region | {"patch_grid", "rnn_hidden", "random_erasing"}) & BCConfig.field_names()
    assert not (region | {"mlp_dims", "patch_grid"}) & BCRNNConfig.field_names()
    assert (
        "patch_grid" not in VIOLAConfig.field_names()
        and "num_proposals" not in VIOLAPatchConfig.field_names()
    )
    assert not {"bc_keypoints", "rnn_layers"} & (VIOLAConfig.field_names() | VIOLAPatchConfig.field_names())
    with pytest.raises(TypeError, match="PolicyConfig is the common base.*VIOLAConfig \\('viola'\\)"):
        PolicyConfig()
    with pytest.raises(TypeError, match="unexpected keyword argument 'num_proposals'"):
        BCConfig(num_proposals=3)


class Recorder:
    """A config stand-in holding the old one dict of values, recording which settings a builder reads."""

    def __init__(self, values: dict[str, Any]) -> None:
        self._values, self._read = values, set()

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        self._read.add(name)
        return self._values[name]


def old_values(preset: str, family: str) -> dict[str, Any]:
    """What the code before built for ``family`` from ``preset`` without a dataset (its make_policy_config):
    PolicyConfig's defaults, the preset's settings, BC-RNN's chunk = history, erasing only for VIOLA / Patch."""
    old = OLD_LAYOUT[preset]
    kw = {**OLD_DEFAULTS, **{k: old[k] for k in ("image_size", "num_proposals", "history", "channels_last")}}
    kw.update(old["model"])
    kw["rnn_horizon"] = old["model"].get("rnn_horizon", kw["history"])
    kw["random_erasing"] = old["random_erasing"] and family in ("viola", "patch")
    kw.update(action_dim=4, cnn_autocast=None, mlp_dims=tuple(kw["mlp_dims"]))  # OSC_POSITION; precision auto
    return kw


@pytest.mark.parametrize("family", sorted(AGENTS))
@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_presets_give_every_family_the_values_its_network_read_before(preset: str, family: str):
    """Per preset x family: the builder reads only the family's fields, each with the value the one shared
    config gave it before, and builds the same weights; the settings read after the build agree too."""
    torch.set_num_threads(1)
    before = old_values(preset, family)
    new = make_policy_config(get_preset(preset, policy=family), {}, {})
    assert type(new) is POLICY_CONFIGS[family]
    recorder = Recorder(before)
    torch.manual_seed(0)
    old_actor = BUILDERS[family](recorder)
    torch.manual_seed(0)
    new_actor = make_actor(new)
    read = recorder._read - {"policy_type"}
    assert read <= new.field_names(), f"{family} reads settings its class lacks: {read - new.field_names()}"
    assert {k: getattr(new, k) for k in read} == {k: before[k] for k in read}
    later = (*RUNTIME, *RUNTIME_OF[family])
    assert {k: getattr(new, k) for k in later} == {k: before[k] for k in later}
    assert new.field_names() <= read | set(later), "a field nothing reads"
    sa, sb = old_actor.state_dict(), new_actor.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    if family != "viola":  # VIOLA is the only family that reads proposals
        assert new.num_proposals is None


def test_a_preset_is_shared_but_explicit_settings_must_be_the_familys(tmp_path: Path):
    shared = get_preset("quick", embed_dim=16, num_layers=1, rnn_hidden=16, patch_grid=2, bc_feature_dim=16)
    for family, cls in AGENTS.items():  # one preset builds every family; each takes its own settings
        agent = cls(None, None, shared, logger=None)
        assert agent.policy_config == POLICY_CONFIGS[family](
            **POLICY_CONFIGS[family].own_values({**shared.model, "action_dim": 4})
        )
    refused = [
        (viola_rl.BC, {"model": {"num_proposals": 10}}, r"BCConfig \(policy 'bc'\) has no setting 'num_proposals'"
         r" \(given in BC\(\.\.\.\)'s model=\): 'num_proposals' is a setting of VIOLAConfig"),
        (viola_rl.BC, {"num_proposals": 10}, r"BCConfig.*'num_proposals'.*VIOLAConfig"),
        (viola_rl.BC, {"random_erasing": False}, r"BCConfig.*'random_erasing'.*VIOLAConfig, VIOLAPatchConfig"),
        (viola_rl.VIOLA, {"patch_grid": 3}, r"VIOLAConfig \(policy 'viola'\).*'patch_grid'.*VIOLAPatchConfig"),
        (viola_rl.VIOLAPatch, {"num_proposals": 3}, r"VIOLAPatchConfig.*'num_proposals'"),
        (viola_rl.BCRNN, {"mlp_dims": [8]}, r"BCRNNConfig.*'mlp_dims'.*BCConfig"),
        (ImitationAgent, {"policy": "bc_rnn", "box_noise": 0.0}, r"BCRNNConfig.*'box_noise'"),
    ]  # fmt: skip
    for cls, kw, match in refused:
        with pytest.raises(TypeError, match=match):
            cls(None, None, "quick", logger=None, **kw)
    with pytest.raises(TypeError, match="TrainConfig.model has unknown policy setting.*'nope'"):
        get_preset("quick", model={"nope": 1})
    # the command line: --set of another family's setting is refused before anything trains
    data = write_synthetic(tmp_path / "d.hdf5", [5], image_size=32, num_proposals=4, action_dim=4, seed=0)
    argv = ["--dataset", str(data), "--preset", "quick", "--logger", "none", "--log-dir", str(tmp_path)]
    with pytest.raises(TypeError, match=r"VIOLAConfig \(policy 'viola'\) has no setting 'patch_grid'"):
        train_command.main([*argv, "--set", "patch_grid=3"])
    with pytest.raises(TypeError, match=r"BCConfig.*'num_proposals'"):
        train_command.main([*argv, "--policy", "bc", "--k", "4"])
    assert not (tmp_path / "runs").exists()


def _obs(seed: int, k: int | None) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = {
        "agentview_image": rng.integers(0, 256, (3, 32, 32), dtype=np.uint8),
        "robot0_eye_in_hand_image": rng.integers(0, 256, (3, 32, 32), dtype=np.uint8),
        "robot0_joint_pos": rng.normal(size=7).astype(np.float32),
        "robot0_gripper_qpos": rng.normal(size=2).astype(np.float32),
    }
    if k is not None:
        xy = rng.uniform(0, 14, (k, 2))
        obs["proposals"] = np.concatenate([xy, xy + rng.uniform(4, 16, (k, 2))], axis=1).astype(np.float32)
    return obs


def _actions(agent: ImitationAgent, k: int | None) -> np.ndarray:
    agent.reset()
    return np.stack(
        [agent.predict(_obs(i, k), episode_start=i == 0, deterministic=True)[0] for i in range(4)]
    )


def old_format(payload: dict[str, Any]) -> dict[str, Any]:
    """A model file as the code before wrote it: format 1, ``policy_config`` one dict of every family's fields
    (the other families' at their defaults, as ``dataclasses.asdict(PolicyConfig(...))`` gave)."""
    own = {k: v for k, v in payload["policy_config"].items() if k != "type"}
    old = {**OLD_DEFAULTS, **own}
    if payload["train_config"]["policy"] in ("bc", "bc_rnn"):
        old["random_erasing"] = False  # what the code before recorded for the baselines
    return {**payload, "format": FORMAT_V1, "policy_config": {k: old[k] for k in OLD_DEFAULTS}}


@pytest.mark.parametrize("family", sorted(AGENTS))
def test_a_model_file_of_the_old_layout_loads_bit_equal(family: str, tmp_path: Path):
    torch.set_num_threads(1)
    shared = get_preset("quick", embed_dim=16, num_layers=1, num_heads=2, head_dim=8, ff_dim=32,
                        mlp_dims=[32], rnn_hidden=16, rnn_layers=1, bc_feature_dim=16, channels_last=False)  # fmt: skip
    torch.manual_seed(0)
    agent = AGENTS[family]("sorting", None, shared, logger=None)
    k = agent.policy_config.num_proposals
    expected = _actions(agent, k)
    new_path = agent.save(tmp_path / "new.pt")
    payload = torch.load(new_path, weights_only=True)
    assert payload["format"] == FORMAT and payload["policy_config"]["type"] == family
    assert set(payload["policy_config"]) == {"type", *agent.config_class.field_names()}
    torch.save(old_format(payload), tmp_path / "old.pt")

    for loader in (ImitationAgent, AGENTS[family]):
        old = loader.load(tmp_path / "old.pt")
        assert type(old) is AGENTS[family] and old.policy_config == agent.policy_config
        sa, sb = agent.policy.state_dict(), old.policy.state_dict()
        assert sa.keys() == sb.keys() and all(torch.equal(sa[n], sb[n]) for n in sa)
        np.testing.assert_array_equal(_actions(old, k), expected)
    # an explicit setting of another family is refused at load too; the file's own are accepted
    other = "num_proposals" if family != "viola" else "rnn_hidden"
    with pytest.raises(TypeError, match=f"has no setting '{other}'"):
        ImitationAgent.load(tmp_path / "old.pt", **{other: 3})
    assert ImitationAgent.load(tmp_path / "old.pt", history=2).policy_config.history == 2
    if family == "viola":  # the encoder alone, from the old file
        enc = load_encoder(tmp_path / "old.pt")
        assert isinstance(enc.net.config, VIOLAConfig) and enc.net.config == agent.policy_config
        assert all(torch.equal(v, agent.encoder.state_dict()[n]) for n, v in enc.state_dict().items())
    # a trainer checkpoint of the old layout (extra["policy_config"]: every family's fields) fits this agent
    state = {"policy": payload["policy"], "step": 3, "loss": 0.5,
             "extra": {"policy": family, "policy_config": old_format(payload)["policy_config"]}}  # fmt: skip
    torch.save(state, tmp_path / "old_step.pt")
    assert agent.load_weights(tmp_path / "old_step.pt") == {"step": 3, "loss": 0.5}
    bad = dict(state["extra"]["policy_config"], history=7)
    torch.save({**state, "extra": {**state["extra"], "policy_config": bad}}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="history differ"):
        agent.load_weights(tmp_path / "other.pt")


def test_stored_configs_round_trip_and_bad_files_are_refused(tmp_path: Path):
    for name, cls in POLICY_CONFIGS.items():
        config = cls(image_size=64, history=4)
        stored = json.loads(json.dumps(config.to_dict()))
        assert stored["type"] == name and policy_config_from_dict(stored) == config
        # format 1: one dict of every family's fields, the family from the run's train_config
        assert policy_config_from_dict({**OLD_DEFAULTS, **config.to_dict(), "type": None}, name) == config
    with pytest.raises(TypeError, match="unknown policy setting.*'bogus'"):
        policy_config_from_dict({**OLD_DEFAULTS, "bogus": 1}, "bc")
    torch.manual_seed(0)
    path = viola_rl.BC(None, None, "quick", logger=None).save(tmp_path / "bc.pt")
    payload = torch.load(path, weights_only=True)
    torch.save(
        {**payload, "policy_config": {**payload["policy_config"], "type": "viola"}}, tmp_path / "mixed.pt"
    )
    with pytest.raises(CheckpointError, match="policy_config is of type 'viola' but its train_config trains"):
        ImitationAgent.load(tmp_path / "mixed.pt")
    torch.save({**old_format(payload), "policy_config": {**OLD_DEFAULTS, "bogus": 1}}, tmp_path / "odd.pt")
    with pytest.raises(CheckpointError, match="unknown policy setting.*'bogus'"):
        ImitationAgent.load(tmp_path / "odd.pt")
    torch.save({**payload, "format": "viola_rl.VIOLA/3"}, tmp_path / "newer.pt")
    with pytest.raises(CheckpointError, match="newer viola_rl.*'viola_rl.VIOLA/3'"):
        ImitationAgent.load(tmp_path / "newer.pt")
    assert dataclasses.asdict(ImitationAgent.load(path).policy_config) == {
        k: v for k, v in payload["policy_config"].items() if k != "type"
    } | {"mlp_dims": tuple(payload["policy_config"]["mlp_dims"])}
