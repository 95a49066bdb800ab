"""Precision chosen from the hardware at run time (``viola_rl.hardware``), not frozen into presets or checkpoints.

The machine's bf16 support is monkeypatched both ways, so every path runs on any CPU. Which path really ran
is checked on the CNN trunks themselves (a global forward hook records whether autocast was on and the
dtype each trunk produced), not only on the configuration.
"""

from __future__ import annotations

import contextlib
import copy
import json
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from viola_rl import hardware
from viola_rl.agents.imitation import ImitationAgent
from viola_rl.agents.runtime import resolve_precision
from viola_rl.data.hdf5 import load_demos
from viola_rl.data.synthetic import write_synthetic
from viola_rl.hardware import cnn_autocast_for
from viola_rl.modules import POLICY_CONFIGS, VIOLAConfig
from viola_rl.modules.encoder import ObjectCentricEncoder, _CnnRunner, set_cnn_autocast
from viola_rl.modules.trunks import ResNet18Trunk

SIZE, K, T = 32, 4, 3  # the quick preset's sizes
#: how far the same weights' action distribution may move between bf16 and fp32 trunks (GMM means and
#: per-mode logits: absolute, in action units / nats; log-probs: absolute, nats). bf16 keeps 8 mantissa bits
#: (relative rounding 2^-9 per op); the trunk features feed a transformer and an MLP that stay in fp32.
LOC_ATOL, LOGITS_ATOL, LOGPROB_ATOL = 1e-3, 1e-3, 1e-2


def _no_bf16() -> bool:
    return False


def _has_bf16() -> bool:
    return True


@contextlib.contextmanager
def bf16_hardware(present: bool) -> Iterator[None]:
    """Pretend the CPU has (or lacks) native bf16 kernels."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(hardware, "cpu_has_bf16", _has_bf16 if present else _no_bf16)
        yield


@contextlib.contextmanager
def conv_log() -> Iterator[list[tuple[bool, torch.dtype]]]:
    """(autocast enabled on CPU, output dtype) of every CNN trunk forward inside the block, the trunks'
    BatchNorm-folded acting copies included (a global hook: it sees modules built after it was set, too)."""
    seen: list[tuple[bool, torch.dtype]] = []

    def hook(module: nn.Module, args: tuple, output: torch.Tensor) -> None:
        if isinstance(module, ResNet18Trunk):
            seen.append((torch.is_autocast_enabled("cpu"), output.dtype))

    handle = nn.modules.module.register_module_forward_hook(hook)
    try:
        yield seen
    finally:
        handle.remove()


def assert_ran_fp32(seen: list[tuple[bool, torch.dtype]]) -> None:
    assert seen, "no CNN trunk ran"
    assert not any(on for on, _ in seen), "autocast was entered on the fp32 path"
    assert {dtype for _, dtype in seen} == {torch.float32}


def assert_ran_bf16(seen: list[tuple[bool, torch.dtype]]) -> None:
    assert seen, "no CNN trunk ran"
    assert all(on for on, _ in seen) and {dtype for _, dtype in seen} == {torch.bfloat16}


def runners(module: nn.Module) -> list[_CnnRunner]:
    found = [m for m in module.modules() if isinstance(m, _CnnRunner)]
    assert found
    return found


# ---------------------------------------------------------------------------------------------- decision
@pytest.mark.parametrize("has_bf16", [True, False])
def test_autocast_dtype_for_each_precision_on_cpu(monkeypatch, has_bf16):
    monkeypatch.setattr(hardware, "cpu_has_bf16", lambda: has_bf16)
    cpu = torch.device("cpu")
    assert hardware.autocast_dtype(cpu, "fp32") is None
    assert hardware.autocast_dtype(cpu, "bf16") is torch.bfloat16
    assert hardware.autocast_dtype("cpu", "fp16") is torch.float16
    assert hardware.autocast_dtype(cpu, "auto") is (torch.bfloat16 if has_bf16 else None)
    assert hardware.autocast_dtype(cpu) is hardware.autocast_dtype(cpu, "auto")
    # around a whole training step: on CPU "auto" leaves it to the CNN trunks, forced precisions apply
    assert hardware.step_autocast_dtype(cpu, "auto") is None
    for precision in hardware.PRECISIONS:
        assert resolve_precision(precision, cpu) is hardware.step_autocast_dtype(cpu, precision)
    assert resolve_precision("bf16", cpu) is torch.bfloat16 and resolve_precision("fp32", cpu) is None
    with pytest.raises(ValueError, match="precision"):
        hardware.autocast_dtype(cpu, "int8")


def test_cpu_has_bf16_asks_torch_then_reads_cpuinfo(monkeypatch, tmp_path):
    hardware.cpu_has_bf16.cache_clear()
    hardware._cpuinfo_first_block.cache_clear()
    try:
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False, raising=False)
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: True, raising=False)
        assert hardware.cpu_has_bf16() is True
        hardware.cpu_has_bf16.cache_clear()
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
        assert hardware.cpu_has_bf16() is False
        # a torch without the probes: the kernel's flags decide
        monkeypatch.delattr(torch.cpu, "_is_amx_tile_supported")
        monkeypatch.delattr(torch.cpu, "_is_avx512_bf16_supported")
        info = tmp_path / "cpuinfo"
        monkeypatch.setattr(hardware, "_CPUINFO", info)
        for flags, expected in (("fpu avx2 avx512f", False), ("fpu avx2 amx_tile amx_bf16", True)):
            info.write_text(f"processor\t: 0\nmodel name\t: Test CPU\nflags\t\t: {flags}\n\nprocessor\t: 1\n")
            hardware.cpu_has_bf16.cache_clear()
            hardware._cpuinfo_first_block.cache_clear()
            assert hardware.cpu_has_bf16() is expected
            assert hardware.cpu_model_name() == "Test CPU"
            assert hardware.cpu_flags() == frozenset(flags.split())
    finally:
        hardware.cpu_has_bf16.cache_clear()
        hardware._cpuinfo_first_block.cache_clear()


@pytest.mark.parametrize("has_bf16", [True, False])
def test_machine_info_records_the_machine(monkeypatch, has_bf16):
    monkeypatch.setattr(hardware, "cpu_has_bf16", lambda: has_bf16)
    info = hardware.machine_info()
    keys = (
        "cpu cpu_flags cpu_flags_all cpu_flags_sha256 cpu_has_bf16 cpu_count platform python torch torchrl "
        "tensordict robosuite mujoco autocast_dtype bf16_autocast torch_num_threads load_average git_commit git_dirty"
    ).split()
    assert set(keys) <= set(info)
    assert isinstance(info["cpu"], str) and info["cpu"].strip()
    assert set(info["cpu_flags"]) == set(hardware.RELEVANT_CPU_FLAGS)
    assert all(isinstance(v, bool) for v in info["cpu_flags"].values())
    assert info["cpu_has_bf16"] is has_bf16 and info["bf16_autocast"] is has_bf16
    assert info["autocast_dtype"] == ("bfloat16" if has_bf16 else None)
    assert info["torch"] == torch.__version__ and info["torch_num_threads"] == torch.get_num_threads()
    assert info["git_commit"] is None or len(info["git_commit"]) == 40
    json.dumps(info)  # plain values, for results files
    forced = hardware.machine_info(precision="fp32")
    assert forced["autocast_dtype"] is None and forced["bf16_autocast"] is False


def test_git_label_names_the_commit_and_marks_modified_tracked_files(monkeypatch):
    sha = "0123456789abcdef0123456789abcdef01234567"
    answers = {"rev-parse": sha, "status": ""}
    monkeypatch.setattr(hardware, "_git", lambda *args: answers[args[0]])
    assert hardware.git_label() == sha and hardware.git_dirty() is False
    answers["status"] = " M viola_rl/hardware.py"
    assert hardware.git_label() == sha + "+dirty" and hardware.git_dirty() is True
    monkeypatch.setattr(hardware, "_git", lambda *args: None)  # not a checkout, or no git
    assert (
        hardware.git_label() == "unknown" and hardware.git_commit() is None and hardware.git_dirty() is None
    )


def test_git_dirty_ignores_untracked_files(tmp_path, monkeypatch):
    """Run outputs written into a checkout are untracked; they must not make a results file read ``+dirty``."""
    import subprocess

    if subprocess.run(["git", "--version"], capture_output=True, check=False).returncode != 0:
        pytest.skip("no git here")
    repo = tmp_path / "repo"
    (repo / "pkg").mkdir(parents=True)
    (repo / "pkg" / "hardware.py").write_text("x = 1\n")
    git = ["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run([*git, "init", "-q"], check=True)
    subprocess.run([*git, "add", "."], check=True)
    subprocess.run([*git, "commit", "-q", "-m", "init"], check=True)
    monkeypatch.setattr(hardware, "__file__", str(repo / "pkg" / "hardware.py"))
    assert len(hardware.git_commit()) == 40 and hardware.git_dirty() is False
    (repo / "outputs.json").write_text("{}")
    assert hardware.git_dirty() is False
    (repo / "pkg" / "hardware.py").write_text("x = 2\n")
    assert hardware.git_dirty() is True and hardware.git_label().endswith("+dirty")


def test_machine_line_names_the_cpu_its_flags_and_the_precision():
    info = {**hardware.machine_info(), "cpu": "Test CPU", "cpu_count": 4, "cpu_has_bf16": True}
    info["cpu_flags"] = {name: name in ("avx2", "amx_bf16") for name in hardware.RELEVANT_CPU_FLAGS}
    line = hardware.machine_line(info)
    assert line.startswith("CPU: Test CPU (4 cores; avx2 amx_bf16; flags sha256 ")
    assert info["cpu_flags_sha256"] in line and "bf16 kernels: yes" in line and "precision auto" in line
    assert "avx512f" not in line and "GPU" not in line
    old = hardware.machine_line({"cpu": "Old CPU"})  # a record from before some keys existed
    assert old.startswith("CPU: Old CPU (? cores; ?;") and "precision ?" in old


def test_precision_maps_to_cnn_autocast():
    for cls in POLICY_CONFIGS.values():  # every family's, from the common base
        assert cls().cnn_autocast is None  # the hardware decides
        with pytest.raises(ValueError, match=f"{cls.__name__}.cnn_autocast"):
            cls(cnn_autocast="yes")
    assert [cnn_autocast_for(p) for p in ("auto", "fp32", "bf16", "fp16")] == [None, False, True, False]


# ---------------------------------------------------------------------------------------------- the trunks
def tiny_encoder(**kw) -> ObjectCentricEncoder:
    cfg = dict(
        image_size=SIZE, num_proposals=K, history=T, embed_dim=16, num_layers=1, num_heads=2, head_dim=8,
        ff_dim=32, mlp_dims=(32,), action_dim=4,
    )  # fmt: skip
    cfg.update(kw)
    return ObjectCentricEncoder(VIOLAConfig(**cfg))


def encoder_batch() -> TensorDict:
    g = torch.Generator().manual_seed(0)
    xy = torch.rand(1, T, K, 2, generator=g) * 20
    img = torch.randint(0, 256, (2, 1, T, 3, SIZE, SIZE), dtype=torch.uint8, generator=g)
    return TensorDict(
        {
            "agentview_image": img[0],
            "robot0_eye_in_hand_image": img[1],
            "robot0_joint_pos": torch.randn(1, T, 7, generator=g),
            "robot0_gripper_qpos": torch.randn(1, T, 2, generator=g),
            "proposals": torch.cat([xy, xy + 8], -1),
            "mask": torch.ones(1, T, dtype=torch.bool),
        },
        [1, T],
    )


@pytest.mark.parametrize("has_bf16", [True, False])
def test_trunks_run_in_the_precision_of_the_hardware(has_bf16):
    td = encoder_batch()
    with bf16_hardware(has_bf16):
        enc = tiny_encoder()  # cnn_autocast=None
        with conv_log() as train_convs:  # training: gradients, the trunk itself
            enc.train()(td.clone())
        enc.eval()
        with torch.no_grad(), conv_log() as act_convs:  # acting: eval, no gradients
            enc(td.clone())
    check = assert_ran_bf16 if has_bf16 else assert_ran_fp32
    check(train_convs)
    check(act_convs)
    for runner in runners(enc):
        assert runner.autocast is None
        assert runner.autocast_dtype(torch.device("cpu")) is (torch.bfloat16 if has_bf16 else None)
        # fp32 acting runs the BatchNorm-folded copy; under autocast the trunk itself
        assert (runner._inference._copy is not None) is (not has_bf16)


def test_the_decision_is_cached_until_changed_or_copied():
    td = encoder_batch()
    with bf16_hardware(False):
        enc = tiny_encoder().eval()
        with torch.no_grad():
            enc(td.clone())
    with bf16_hardware(True):  # same process: the decision made on the first forward stands
        with torch.no_grad(), conv_log() as seen:
            enc(td.clone())
        assert_ran_fp32(seen)
        moved = copy.deepcopy(enc)  # a copy (or another process) decides again, on its hardware
        with torch.no_grad(), conv_log() as seen:
            moved(td.clone())
        assert_ran_bf16(seen)
    assert set_cnn_autocast(enc, True) == 2  # forcing clears the cache too
    with torch.no_grad(), conv_log() as seen:
        enc(td.clone())
    assert_ran_bf16(seen)
    set_cnn_autocast(enc, False)
    with bf16_hardware(True), torch.no_grad(), conv_log() as seen:
        enc(td.clone())
    assert_ran_fp32(seen)


# ---------------------------------------------------------------------------------------------- checkpoints
@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("data") / "syn.hdf5"
    write_synthetic(path, [14, 16], image_size=SIZE, num_proposals=K, action_dim=4, seed=0)
    return path


def trained(dataset: Path, tmp: Path, has_bf16: bool) -> Path:
    """A quick-preset VIOLA trained a few steps under precision "auto" on a machine with / without bf16."""
    torch.set_num_threads(1)
    with bf16_hardware(has_bf16):
        agent = ImitationAgent(
            None, dataset, "quick", log_dir=tmp, exp_name="run", logger=None, total_steps=4, lr=3e-3
        )
        assert agent.policy_config.cnn_autocast is None
        with conv_log() as seen:
            agent.learn(progress_bar=False)
        (assert_ran_bf16 if has_bf16 else assert_ran_fp32)(seen)
        return agent.save(tmp / "model.pt")


@pytest.fixture(scope="module")
def bf16_checkpoint(dataset, tmp_path_factory) -> Path:
    return trained(dataset, tmp_path_factory.mktemp("bf16"), has_bf16=True)


@pytest.fixture(scope="module")
def fp32_checkpoint(dataset, tmp_path_factory) -> Path:
    return trained(dataset, tmp_path_factory.mktemp("fp32"), has_bf16=False)


def window(dataset: Path) -> TensorDict:
    w = load_demos(dataset)[[3, 4, 5]].unsqueeze(0)
    w["mask"] = torch.ones(1, T, dtype=torch.bool)
    return w


def acting(
    path: Path, has_bf16: bool, dataset: Path, expect_bf16: bool | None = None, **load_kw
) -> tuple[ImitationAgent, dict[str, torch.Tensor]]:
    """Load ``path`` on a machine with / without bf16 (``load_kw``: overrides); its action distribution over a
    fixed window and one predicted action, with the path every convolution took checked (bf16 where
    ``expect_bf16``, by default where the hardware has it)."""
    check = assert_ran_bf16 if (has_bf16 if expect_bf16 is None else expect_bf16) else assert_ran_fp32
    demos = load_demos(dataset)
    frame = {k: demos[k][0] for k in ("agentview_image", "robot0_eye_in_hand_image", "proposals")}
    frame.update({k: demos[k][0] for k in ("robot0_joint_pos", "robot0_gripper_qpos")})
    with bf16_hardware(has_bf16):
        agent = ImitationAgent.load(path, **load_kw)
        with conv_log() as seen:
            dist = agent.action_distribution(window(dataset))
        check(seen)
        with conv_log() as seen:
            agent.predict(frame, episode_start=True, deterministic=True)
        check(seen)
    actions = torch.linspace(-0.9, 0.9, T * 4).reshape(1, T, 4)
    return agent, {"loc": dist.loc, "logits": dist.logits, "log_prob": dist.log_prob(actions)}


def assert_agree(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    torch.testing.assert_close(a["loc"], b["loc"], atol=LOC_ATOL, rtol=0)
    torch.testing.assert_close(a["logits"], b["logits"], atol=LOGITS_ATOL, rtol=0)
    torch.testing.assert_close(a["log_prob"], b["log_prob"], atol=LOGPROB_ATOL, rtol=0)
    # and the two really are different computations (bf16 rounding shows)
    assert not torch.equal(a["loc"], b["loc"])


@pytest.mark.parametrize("train_bf16", [True, False], ids=["trained_bf16", "trained_fp32"])
def test_a_model_trained_in_one_precision_acts_in_the_other(request, dataset, train_bf16):
    path = request.getfixturevalue("bf16_checkpoint" if train_bf16 else "fp32_checkpoint")
    payload = torch.load(path, weights_only=True)
    assert payload["policy_config"]["cnn_autocast"] is None  # nothing machine-specific saved
    same_agent, same = acting(path, train_bf16, dataset)
    other_agent, other = acting(path, not train_bf16, dataset)
    assert same_agent.policy_config.cnn_autocast is None and other_agent.policy_config.cnn_autocast is None
    assert_agree(same, other)
    # fp32 acting folds BatchNorm into the convs; bf16 acting runs the trunk itself
    fp32_agent = other_agent if train_bf16 else same_agent
    assert all(r._inference._copy is not None for r in runners(fp32_agent.policy))


def legacy(path: Path, tmp: Path, precision: str, cnn_autocast: bool) -> Path:
    """``path`` rewritten as files were saved before precision was chosen at run time."""
    payload = torch.load(path, weights_only=True)
    payload.pop("cnn_autocast_at_runtime")
    payload["policy_config"]["cnn_autocast"] = cnn_autocast
    payload["train_config"]["precision"] = precision
    out = tmp / f"legacy_{precision}_{cnn_autocast}.pt"
    torch.save(payload, out)
    return out


def test_old_checkpoints_with_cnn_autocast_true_act_in_the_hardware_precision(
    dataset, bf16_checkpoint, tmp_path
):
    old = legacy(bf16_checkpoint, tmp_path, "auto", True)  # what every "auto" run used to save
    agent, fp32 = acting(old, False, dataset)  # no bf16 here: fp32
    assert agent.policy_config.cnn_autocast is None
    agent, bf16 = acting(old, True, dataset)  # bf16 there
    assert agent.policy_config.cnn_autocast is None
    assert_agree(fp32, bf16)
    # an override on load wins over the hardware
    agent, _ = acting(old, True, dataset, expect_bf16=False, cnn_autocast=False)
    assert agent.policy_config.cnn_autocast is False
    agent, _ = acting(old, True, dataset, expect_bf16=False, precision="fp32")
    assert agent.policy_config.cnn_autocast is False and agent.config.precision == "fp32"


@pytest.mark.parametrize(
    "precision, saved, expected",
    [
        ("fp32", False, False),  # forced precisions keep their meaning
        ("bf16", True, True),
        ("fp16", True, False),  # the trunks run under the step's fp16 autocast, not a nested bf16 one
        ("auto", False, False),  # not what "auto" derived: chosen on purpose, kept
        ("fp32", True, True),
    ],
)
def test_old_checkpoints_keep_what_was_chosen(bf16_checkpoint, tmp_path, precision, saved, expected):
    with bf16_hardware(False):
        agent = ImitationAgent.load(legacy(bf16_checkpoint, tmp_path, precision, saved))
    assert agent.policy_config.cnn_autocast is expected
    assert all(r.autocast is expected for r in runners(agent.policy))


def test_new_checkpoints_keep_a_chosen_cnn_autocast(dataset, fp32_checkpoint, tmp_path):
    payload = torch.load(fp32_checkpoint, weights_only=True)
    payload["policy_config"]["cnn_autocast"] = True  # set on purpose in an "auto" run
    torch.save(payload, tmp_path / "forced.pt")
    agent, _ = acting(tmp_path / "forced.pt", True, dataset)
    assert agent.policy_config.cnn_autocast is True
    with bf16_hardware(False):
        agent = ImitationAgent.load(tmp_path / "forced.pt")
        with conv_log() as seen:
            agent.action_distribution(window(dataset))
    assert_ran_bf16(seen)  # forced bf16, even without bf16 hardware
