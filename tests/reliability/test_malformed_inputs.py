"""Malformed inputs (issue 28): each case builds one bad input in ``tmp_path`` (builders: ``malformed.py``)
from the small synthetic datasets and models the other tests use, hands it to the entry point a user would,
and checks that it is refused with the right exception and a one-line message that names what is wrong (file,
key, value) and says what to do.

The table cases are :data:`CASES` (``id`` and ``says``: the input and the expected outcome in one line); the
cases that need more than one call are functions, with that line as their docstring.
"""

from __future__ import annotations

import random
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import viola_envs.initial_states as ist
from tests.online.tiny import tiny_bc
from tests.reliability.malformed import (
    IMAGE0,
    IMAGE1,
    KEYS,
    OBS_KEYS,
    REDO,
    Case,
    RunsCode,
    agent,
    assign,
    case,
    cut_checkpoint,
    delete,
    demos,
    edited,
    file_with,
    load_sorting_scenes,
    nothing,
    npz_bytes,
    on,
    propose,
    put,
    scenes_dir,
    scenes_file,
    stacking_as_sorting,
    torch_file,
    truncated,
    validate_problem,
    windows,
)
from viola_rl import cli
from viola_rl.agents.imitation import ImitationAgent
from viola_rl.agents.online import OnlineConfig, OnlineFinetuner
from viola_rl.agents.presets import get_preset
from viola_rl.data.hdf5 import DatasetError, load_demos
from viola_rl.data.validation import validate
from viola_rl.modules.compose import load_encoder
from viola_rl.modules.saved import FORMAT, CheckpointError
from viola_rl.proposals.rpn import SimRPN, load_pretrained_rpn, pretrained_proposals


@pytest.fixture(scope="module")
def model_file(tmp_path_factory) -> Path:
    """A VIOLA.save() file of the tiny Patch policy the online tests use."""
    return tiny_bc().save(tmp_path_factory.mktemp("model") / "model.pt")


@pytest.fixture(scope="module")
def bc_model_file(tmp_path_factory) -> Path:
    """A VIOLA.save() file of a BC (no object-centric encoder) policy."""
    torch.manual_seed(0)
    bc = ImitationAgent("sorting", None, "quick", logger=None, policy="bc", image_size=32)
    return bc.save(tmp_path_factory.mktemp("bc") / "bc.pt")


# fmt: off
CASES = [
    # ---------------------------------------------------------------- HDF5 datasets
    case("hdf5-truncated-validate",
         "truncated HDF5 file -> validate() raises DatasetError: truncated or corrupt, re-create it",
         on(truncated, validate), DatasetError, ["cannot open"], "Re-create it"),
    case("hdf5-truncated-VIOLA",
         "truncated HDF5 file -> ImitationAgent(dataset=...) raises DatasetError naming the file",
         on(truncated, agent), DatasetError, ["truncated or corrupt"], "Re-create it"),
    case("hdf5-not-hdf5-load_demos",
         "a text file named .hdf5 -> load_demos raises DatasetError: cannot open as HDF5",
         on(file_with("notes.hdf5", b"some notes"), load_demos), DatasetError, ["as HDF5"], "Re-create it"),
    case("hdf5-missing-file-VIOLA",
         "a dataset path that does not exist -> VIOLA raises DatasetError: collect it",
         on(lambda t: t / "absent.hdf5", agent), DatasetError, ["does not exist"], "viola-rl collect"),
    case("hdf5-no-data-group-VIOLA",
         "HDF5 without the data/ group -> VIOLA raises DatasetError: not a robomimic-layout dataset",
         on(edited(delete("data")), agent), DatasetError, ["no 'data' group"], "viola-rl collect"),
    case("hdf5-no-data-group-validate",
         "HDF5 without the data/ group -> validate() raises DatasetError naming data/",
         on(edited(delete("data")), validate), DatasetError, ["no 'data' group"], "DemoWriter"),
    case("hdf5-no-env_args-VIOLA",
         "data/ without attr env_args -> VIOLA raises DatasetError: set env_args (was accepted)",
         on(edited(delete("data", "env_args")), agent), DatasetError, ["no attr env_args"],
         "json.dumps(env.env_args())"),
    case("hdf5-no-env_args-validate",
         "data/ without attr env_args -> validate() lists it with the fix",
         on(edited(delete("data", "env_args")), validate_problem("env_args")), DatasetError,
         ["no attr env_args"], REDO),
    case("hdf5-env_args-not-json-VIOLA",
         "env_args attr that is not JSON -> VIOLA raises DatasetError (was accepted)",
         on(edited(lambda f: f["data"].attrs.modify("env_args", "{oops")), agent), DatasetError,
         ["env_args is not a JSON object", "{oops"], "json.dumps"),
    case("hdf5-empty-demo-validate",
         "a demo with 0 samples -> validate() lists it (was a numpy reduction error)",
         on(edited(put("data/demo_1/actions", lambda a: a[:0])), validate_problem("0 samples")),
         DatasetError, ["data/demo_1", "0 samples"], REDO),
    case("hdf5-empty-demo-training",
         "a demo with 0 samples -> the training dataset raises DatasetError (was accepted)",
         on(edited(*(put(f"data/demo_1/{k}", lambda a: a[:0]) for k in ["actions", *OBS_KEYS])), windows),
         DatasetError, ["data/demo_1", "0 samples"], REDO),
    case("hdf5-nan-action-validate",
         "a NaN action -> validate() names the demo, key and step",
         on(edited(assign("data/demo_0/actions", (2, 1), np.nan)), validate_problem("NaN")), DatasetError,
         ["data/demo_0/actions", "step 2"], REDO),
    case("hdf5-inf-action-training",
         "an inf action -> the training dataset raises DatasetError naming the step",
         on(edited(assign("data/demo_1/actions", (3, 0), np.inf)), windows), DatasetError,
         ["data/demo_1/actions", "NaN/inf action at step 3"], REDO),
    case("hdf5-nan-proprio-load_demos",
         "a NaN in obs/robot0_joint_pos -> load_demos raises DatasetError (was accepted)",
         on(edited(assign("data/demo_0/obs/robot0_joint_pos", (4, 2), np.nan)), load_demos), DatasetError,
         ["data/demo_0/obs/robot0_joint_pos", "step 4"], REDO),
    case("hdf5-uint16-images-validate",
         "uint16 agentview frames -> validate() lists them (was accepted)",
         on(edited(put(IMAGE0, lambda a: a.astype(np.uint16) * 257)), validate_problem("uint16")),
         DatasetError,
         ["obs/agentview_image", "uint16"], "astype(np.uint8)"),
    case("hdf5-uint16-images-VIOLA",
         "uint16 agentview frames -> VIOLA raises DatasetError: images must be uint8 (was accepted)",
         on(edited(put(IMAGE0, lambda a: a.astype(np.uint16))), agent), DatasetError,
         ["obs/agentview_image", "uint16"], "convert them"),
    case("hdf5-channels-first-VIOLA",
         "(T, 3, H, W) eye-in-hand frames -> VIOLA raises DatasetError (was a misleading '3 px images')",
         on(edited(put("data/demo_0/obs/robot0_eye_in_hand_image", lambda a: a.transpose(0, 3, 1, 2))),
            agent),
         DatasetError, ["obs/robot0_eye_in_hand_image", "channels-first"], "transpose(0, 2, 3, 1)"),
    case("hdf5-channels-first-load_demos",
         "(T, 3, H, W) frames in one demo -> load_demos raises DatasetError (was read as garbage)",
         on(edited(put(IMAGE1, lambda a: a.transpose(0, 3, 1, 2))), load_demos), DatasetError,
         ["data/demo_1/obs/agentview_image", "(5, 3, 32, 32)"], "transpose(0, 2, 3, 1)"),
    case("hdf5-obs-length-mismatch-training",
         "obs/robot0_gripper_qpos 2 steps shorter than actions -> the training dataset raises DatasetError",
         on(edited(put("data/demo_0/obs/robot0_gripper_qpos", lambda a: a[:4])), windows), DatasetError,
         ["data/demo_0/obs/robot0_gripper_qpos", "4 steps", "actions has 6"], REDO),
    case("hdf5-obs-length-mismatch-validate",
         "obs keys of different lengths -> validate() lists the key and both lengths",
         on(edited(put(IMAGE1, lambda a: a[:2])), validate_problem("agentview_image")), DatasetError,
         ["data/demo_1/obs/agentview_image", "2 steps", "actions has 5"], REDO),
    case("hdf5-missing-obs-key-VIOLA",
         "demos without robot0_gripper_qpos -> VIOLA raises DatasetError (was a KeyError)",
         on(edited(*(delete(f"data/demo_{i}/obs/robot0_gripper_qpos") for i in (0, 1))), agent),
         DatasetError, ["robot0_gripper_qpos"], "--gripper-keys"),
    case("hdf5-missing-actions-load_demos",
         "a demo without actions -> load_demos raises DatasetError naming the demo",
         on(edited(delete("data/demo_1/actions")), load_demos), DatasetError, ["data/demo_1", "'actions'"],
         REDO),
    case("hdf5-1d-actions-load_demos",
         "actions of shape (T,) -> load_demos raises DatasetError: expected (T, A)",
         on(edited(put("data/demo_0/actions", lambda a: a[:, 0])), load_demos), DatasetError,
         ["data/demo_0/actions", "(6,)", "(T, A)"], REDO),
    case("hdf5-split-names-missing-demo",
         "mask/train naming an absent demo_7 -> loading the train split raises DatasetError",
         on(edited(put("mask/train", lambda a: np.array([b"demo_0", b"demo_7"]))),
            lambda p: load_demos(p, KEYS, split="train")),
         DatasetError, ["demo_7"], "rewrite mask/"),
    # ---------------------------------------------------------------- proposals
    case("proposals-fewer-than-K-VIOLA",
         "demos proposed with K=3, the policy needs K=4 -> VIOLA raises ValueError: run viola-rl propose",
         on(lambda t: demos(t, k=3), agent), ValueError, ["3 proposals per frame", "needs 4"],
         "viola-rl propose"),
    case("proposals-K-differs-between-demos",
         "demo_1 proposed with K=3, demo_0 with K=4 -> the training dataset raises (was a torch cat error)",
         on(edited(put("data/demo_1/obs/proposals", lambda a: a[:, :3])),
            lambda p: windows(p, [*KEYS, "proposals"])),
         DatasetError, ["data/demo_1/obs/proposals", "(3, 4)", "(4, 4)"], "same K"),
    case("proposals-not-boxes-load_demos",
         "proposals of shape (T, K, 5) -> load_demos raises DatasetError: (T, K, 4) boxes (was accepted)",
         on(edited(put("data/demo_0/obs/proposals", lambda a: np.concatenate([a, a[..., :1]], -1))),
            lambda p: load_demos(p, ["proposals"])),
         DatasetError, ["obs/proposals", "(6, 4, 5)"], "viola-rl propose"),
    case("propose-channels-first",
         "propose_dataset on (T, 3, H, W) frames -> DatasetError before proposing (was a shape error)",
         on(edited(put(IMAGE0, lambda a: a.transpose(0, 3, 1, 2))), propose()), DatasetError,
         ["data/demo_0/obs/agentview_image", "channels-first"], "transpose"),
    case("propose-truncated",
         "propose_dataset on a truncated file -> DatasetError (was h5py's OSError)",
         on(truncated, propose()), DatasetError, ["cannot open"], "Re-create it"),
    case("propose-k-zero",
         "propose_dataset with k=0 -> ValueError: k must be >= 1",
         on(demos, propose(k=0), named=False), ValueError, ["got 0"], "--k >= 1"),
    # ---------------------------------------------------------------- model files and checkpoints
    case("model-missing",
         "VIOLA.load of a path that does not exist -> FileNotFoundError: train one",
         on(lambda t: t / "absent.pt", ImitationAgent.load), FileNotFoundError, ["does not exist"], "viola-rl train"),
    case("model-not-torch",
         "VIOLA.load of random bytes -> CheckpointError: refused by weights_only, not a model file",
         on(file_with("noise.pt", random.Random(0).randbytes(600)), ImitationAgent.load), CheckpointError,
         ["not a viola_rl model file"],
         "VIOLA.save"),
    case("rpn-weights-not-torch",
         "load_pretrained_rpn of bytes that are not a torch file -> CheckpointError: not an RPN weights file",
         on(file_with("rpn.pt", b"these are not the bytes of a torch file\n" * 16), load_pretrained_rpn),
         CheckpointError, ["not a viola_rl RPN weights file", "IndexError"], "viola-rl rpn pretrain"),
    case("training-checkpoint-truncated",
         "Trainer.resume of a cut last.pt -> CheckpointError: not a training checkpoint",
         on(cut_checkpoint, lambda p: agent(p.parent / "demos.hdf5").learn(1, resume=p, progress_bar=False)),
         CheckpointError, ["not a viola_rl training checkpoint"], "Trainer.save"),
    case("model-newer-format",
         "a model file of format viola_rl.VIOLA/3 -> CheckpointError: upgrade viola_rl",
         on(torch_file("new.pt", lambda: {"format": "viola_rl.VIOLA/3"}), ImitationAgent.load), CheckpointError,
         ["'viola_rl.VIOLA/3'", FORMAT], "pip install -U viola_rl"),
    case("model-is-rpn-weights",
         "VIOLA.load of an RPN state dict -> CheckpointError: not a VIOLA.save() file",
         on(torch_file("rpn.pt", lambda: SimRPN(width=8, channels=16).state_dict()), ImitationAgent.load),
         CheckpointError, ["not a VIOLA.save() file", "format None"], "viola-rl train"),
    case("online-newer-format",
         "online.pt of format viola_rl.online/4 -> OnlineFinetuner.load raises CheckpointError: upgrade",
         on(torch_file("ft/online.pt", lambda: {"format": "viola_rl.online/4"}), OnlineFinetuner.load),
         CheckpointError, ["online.pt", "'viola_rl.online/4'"], "pip install -U viola_rl"),
    case("online-of-another-method",
         "an AWR fine-tuner's folder loaded with method='filtered_bc' -> ValueError naming both",
         on(torch_file("ft/online.pt", lambda: {"format": "viola_rl.online/2", "method": "awr"}),
            lambda p: OnlineFinetuner.load(p, method="filtered_bc")),
         ValueError, ["method='awr'", "'filtered_bc'"], "OnlineFinetuner.load(path)"),
    case("online-missing-folder",
         "OnlineFinetuner.load of a folder that does not exist -> FileNotFoundError naming online.pt",
         on(lambda t: t / "nowhere", OnlineFinetuner.load), FileNotFoundError,
         ["online.pt", "does not exist"],
         "OnlineFinetuner.save() wrote"),
    # ---------------------------------------------------------------- initial-state files
    case("scenes-of-another-task",
         "Stacking's scenes saved as sorting_canonical.npz -> ValueError naming both (was accepted)",
         on(stacking_as_sorting(with_manifest=False), load_sorting_scenes), ValueError,
         ["stacking/canonical", "not sorting/canonical"], "initial-states generate --tasks sorting"),
    case("scenes-of-another-task-manifest",
         "Stacking's file and manifest entry under Sorting's name -> ValueError (was accepted)",
         on(stacking_as_sorting(with_manifest=True), load_sorting_scenes), ValueError,
         ["stacking/canonical (its manifest entry)"], "initial-states generate --tasks sorting"),
    case("scenes-missing-arrays",
         "an .npz with states only -> ValueError: no episode_index/seeds arrays (was a KeyError)",
         on(scenes_file(npz_bytes(states=np.zeros((3, 2, 71)))), load_sorting_scenes), ValueError,
         ["'episode_index', 'seeds'"], "regenerate it"),
    case("scenes-not-npz",
         "garbage bytes as sorting_canonical.npz, no manifest -> ValueError: not an .npz (was numpy's)",
         on(scenes_file(b"not a zip"), load_sorting_scenes), ValueError, ["cannot be read as an .npz"],
         "regenerate it"),
    case("scenes-unknown-task",
         "initial states of task 'pouring' -> ValueError listing the tasks",
         on(nothing, lambda _: ist.load("pouring")), ValueError, ["'pouring'"],
         "sorting, stacking"),
    # ---------------------------------------------------------------- configuration values
    case("config-unknown-preset",
         "ImitationAgent(preset='fast') -> ValueError listing the presets",
         on(nothing, lambda _: ImitationAgent(None, None, "fast", logger=None)), ValueError, ["'fast'"], "'quick'"),
    case("config-negative-total-steps",
         "get_preset('quick', total_steps=-5) -> ValueError: must be >= 1",
         on(nothing, lambda _: get_preset("quick", total_steps=-5)), ValueError, ["total_steps=-5"], ">= 1"),
    case("config-negative-batch-size",
         "get_preset('cpu', batch_size=-1) -> ValueError: must be >= 1 (was a bare 'out of range')",
         on(nothing, lambda _: get_preset("cpu", batch_size=-1)), ValueError, ["batch_size=-1"],
         "must be >= 1"),
    case("config-negative-num-demos",
         "ImitationAgent(num_demos=-2) -> ValueError: >= 1 or None",
         on(nothing, lambda _: agent(None, num_demos=-2)), ValueError, ["num_demos=-2"], ">= 1 or None"),
    case("config-negative-history",
         "ImitationAgent(history=-3) -> ValueError: must be a positive int",
         on(nothing, lambda _: agent(None, history=-3)), ValueError, ["VIOLAConfig.history", "-3"],
         "positive int"),
    case("config-setting-of-another-family",
         "ImitationAgent(policy='bc', num_proposals=10) -> TypeError: BC has no such setting, VIOLA has",
         on(nothing, lambda _: agent(None, policy="bc", num_proposals=10)), TypeError,
         ["BCConfig (policy 'bc')", "'num_proposals'", "VIOLAConfig"], "its settings"),
    case("config-setting-of-another-family-in-model",
         "ImitationAgent(model={'patch_grid': 3}) -> TypeError: VIOLA has no patch_grid (VIOLA-Patch has)",
         on(nothing, lambda _: agent(None, model={"patch_grid": 3})), TypeError,
         ["VIOLAConfig (policy 'viola')", "'patch_grid'", "model="], "VIOLAPatchConfig"),
    case("config-negative-workers",
         "OnlineConfig(num_workers=-1) -> ValueError: must be positive",
         on(nothing, lambda _: OnlineConfig(num_workers=-1)), ValueError, ["num_workers", "-1"],
         "must be positive"),
    case("config-K-above-RPN",
         "pretrained_proposals(k=500), the RPN keeps 100 per frame -> ValueError (was padded silently)",
         on(nothing, lambda _: pretrained_proposals(64, k=500)), ValueError, ["k=500", "(100)"], "<= 100"),
    case("config-unknown-hyperparameter",
         "ImitationAgent(learning_rate=...) -> TypeError listing the valid settings",
         on(nothing, lambda _: agent(None, learning_rate=1e-3)), TypeError, ["'learning_rate'"],
         "training settings"),
]
# fmt: on


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_refused(case: Case, tmp_path: Path) -> None:
    call, path = case.make(tmp_path)
    with pytest.raises(case.error) as err:
        call()
    message = str(err.value)
    assert "\n" not in message, message  # one line: the CLI prints it as it is
    assert "Traceback" not in message
    for name in (*case.names, *([path.name] if path is not None else [])):
        assert name in message, f"{name!r} not in: {message}"
    assert case.fix in message, f"{case.fix!r} not in: {message}"


def test_cases_have_unique_ids_and_one_line_descriptions() -> None:
    """CASES -> each has a unique id and a one-line 'input -> outcome' description."""
    assert len({c.id for c in CASES}) == len(CASES)
    assert all("->" in c.says and "\n" not in c.says for c in CASES)


def _message(error: type[BaseException], call: Callable[[], Any], *names: str, fix: str) -> str:
    with pytest.raises(error) as err:
        call()
    message = str(err.value)
    assert "\n" not in message, message
    for name in (*names, fix):
        assert name in message, f"{name!r} not in: {message}"
    return message


# ------------------------------------------------------------------------------------------ checkpoints
def test_any_bytes_that_are_not_a_torch_file_are_refused_as_not_a_model_file(
    model_file: Path, tmp_path: Path
) -> None:
    """400 seeded random byte strings (1 B to 4 kB) and a model file cut at 40 places -> each VIOLA.load
    raises CheckpointError naming the file, never the unpickler's own IndexError or struct.error."""
    rng = random.Random(28)
    whole = model_file.read_bytes()
    blobs = [rng.randbytes(rng.choice([1, 8, 64, 600, 4000])) for _ in range(400)]
    blobs += [whole[: len(whole) * i // 40] for i in range(1, 40)] + [b""]
    bad = tmp_path / "bad.pt"
    for blob in blobs:
        bad.write_bytes(blob)
        _message(
            CheckpointError,
            lambda: ImitationAgent.load(bad),
            "bad.pt",
            "not a viola_rl model file",
            fix="VIOLA.save",
        )


def test_model_file_truncated(model_file: Path, tmp_path: Path) -> None:
    """a model file cut to half its size -> VIOLA.load raises CheckpointError: truncated or corrupt."""
    bad = tmp_path / "half.pt"
    bad.write_bytes(model_file.read_bytes()[: model_file.stat().st_size // 2])
    _message(
        CheckpointError, lambda: ImitationAgent.load(bad), "half.pt", "truncated or corrupt", fix="VIOLA.save"
    )


@pytest.mark.parametrize("where", ["VIOLA.load", "OnlineFinetuner.load", "load_encoder"])
def test_pickled_code_is_refused_and_never_runs(where: str, tmp_path: Path) -> None:
    """a checkpoint whose unpickling would run code (touch a file) -> refused (weights_only), nothing ran."""
    marker = tmp_path / "code_ran"
    payload = {"format": FORMAT, "policy": RunsCode(marker)}
    if where == "OnlineFinetuner.load":
        (tmp_path / "ft").mkdir()
        target = tmp_path / "ft" / "online.pt"
        torch.save({"format": "viola_rl.online/2", "method": "ibrl", "x": RunsCode(marker)}, target)
        call, name = (lambda: OnlineFinetuner.load(tmp_path / "ft")), "OnlineFinetuner checkpoint"
    else:
        target = tmp_path / "evil.pt"
        torch.save(payload, target)
        loader = ImitationAgent.load if where == "VIOLA.load" else load_encoder
        call, name = (lambda: loader(target)), "model file"
    _message(CheckpointError, call, target.name, f"not a viola_rl {name}", "weights_only=True",
             "pickled Python objects",
             "nothing in it was run", fix="pass")  # fmt: skip
    assert not marker.exists()
    # the payload is live: an unsafe load would have run it
    torch.load(target, weights_only=False)
    assert marker.exists()


def test_weights_of_another_policy_type(model_file: Path, bc_model_file: Path) -> None:
    """a BC policy's weights -> load_weights of a Patch agent raises CheckpointError naming both types."""
    patch = ImitationAgent.load(model_file)
    _message(CheckpointError, lambda: patch.load_weights(bc_model_file), "bc.pt", "policy='bc'",
             "not 'patch'",
             fix="ImitationAgent.load")  # fmt: skip


def test_encoder_of_a_policy_without_one(bc_model_file: Path) -> None:
    """a BC policy's model file -> load_encoder raises ValueError: it has no object-centric encoder."""
    _message(
        ValueError, lambda: load_encoder(bc_model_file), "bc.pt", "'bc' policy", fix="'viola' or 'patch'"
    )


def test_finetuner_folder_given_to_viola_load(model_file: Path, tmp_path: Path) -> None:
    """an OnlineFinetuner.save() folder -> VIOLA.load raises IsADirectoryError: use OnlineFinetuner.load."""
    folder = tmp_path / "ft"
    folder.mkdir()
    shutil.copy(model_file, folder / "bc.pt")
    torch.save({"format": "viola_rl.online/2"}, folder / "online.pt")
    _message(IsADirectoryError, lambda: ImitationAgent.load(folder), "ft", "OnlineFinetuner.save() folder",
             fix="OnlineFinetuner.load(")  # fmt: skip


def test_model_file_given_to_finetuner_load(model_file: Path) -> None:
    """a VIOLA model file -> OnlineFinetuner.load raises NotADirectoryError: it takes the save() folder."""
    _message(NotADirectoryError, lambda: OnlineFinetuner.load(model_file), "model.pt", "is a file",
             fix="ImitationAgent.load")  # fmt: skip


def test_online_checkpoint_corrupt(model_file: Path, tmp_path: Path) -> None:
    """online.pt cut short -> OnlineFinetuner.load raises CheckpointError: truncated or corrupt."""
    (tmp_path / "ft").mkdir()
    (tmp_path / "ft" / "online.pt").write_bytes(model_file.read_bytes()[:700])
    _message(CheckpointError, lambda: OnlineFinetuner.load(tmp_path / "ft"), "online.pt",
             "truncated or corrupt",
             fix="OnlineFinetuner.save() wrote")  # fmt: skip


def test_scenes_with_pickled_objects_are_refused(tmp_path: Path) -> None:
    """an initial-states .npz holding a pickled object array -> ValueError, the object never unpickled."""
    marker = tmp_path / "code_ran"
    arrays = {"states": np.array([RunsCode(marker)], dtype=object), "episode_index": np.zeros((1, 1)),
              "seeds": np.zeros((1, 1))}  # fmt: skip
    folder = scenes_dir(tmp_path, "sorting_canonical.npz", npz_bytes(**arrays))
    _message(ValueError, lambda: load_sorting_scenes(folder), "sorting_canonical.npz", "cannot be read",
             fix="regenerate it")  # fmt: skip
    assert not marker.exists()


# ------------------------------------------------------------------------------------------ command line
def test_cli_dataset_info_on_a_truncated_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`viola-rl dataset info` on a truncated file -> exit 1, one line naming the file and the fix."""
    bad = truncated(tmp_path)
    assert cli.main(["dataset", "info", "--dataset", str(bad)]) == 1
    out = capsys.readouterr().out.strip()
    assert "\n" not in out and "truncated.hdf5" in out and "Re-create it" in out, out


def test_cli_dataset_info_lists_uint16_frames(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`viola-rl dataset info` on uint16 frames -> exit 1, the problem names the key, dtype and conversion."""
    path = edited(put(IMAGE1, lambda a: a.astype(np.uint16)))(tmp_path)
    assert cli.main(["dataset", "info", "--dataset", str(path)]) == 1
    out = capsys.readouterr().out
    assert "problems: 1" in out and "data/demo_1/obs/agentview_image is uint16" in out, out


def test_cli_propose_k_above_rpn(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`viola-rl propose --k 500` (the RPN keeps 100) -> exit 1, one line: pass --k <= 100; file unchanged."""
    path = demos(tmp_path)
    before = path.read_bytes()
    assert cli.main(["propose", "--dataset", str(path), "--k", "500", "--no-progress"]) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "k=500" in err and "--k <= 100" in err, err
    assert path.read_bytes() == before


# ------------------------------------------------------------------------------------------ env actions
@pytest.fixture(scope="module")
def envs():
    """Sorting without cameras (actions are checked before anything renders) through its three APIs: the
    Gymnasium env, its viola_envs TaskEnv, and the TorchRL env over that same task."""
    from viola_envs.gym_env import ViolaGymEnv
    from viola_rl.envs import ViolaEnv

    gym_env = ViolaGymEnv("sorting", camera_obs=False)
    torchrl_env = ViolaEnv(gym_env.task_env)  # owns and closes the task
    yield {"gym": gym_env, "task": gym_env.task_env, "torchrl": torchrl_env}
    torchrl_env.close()


ACTIONS = [
    ("task-wrong-shape", "task", np.zeros(3), ValueError, ["shape (3,)", "expected (4,)"]),
    ("task-batched-shape", "task", np.zeros((1, 4)), ValueError, ["shape (1, 4)"]),
    ("task-bool", "task", np.zeros(4, bool), TypeError, ["dtype bool"]),
    ("task-none", "task", None, TypeError, ["dtype object"]),
    ("task-nan", "task", np.array([0.0, np.nan, 0.0, 0.0]), ValueError, ["NaN or inf"]),
    ("gym-strings", "gym", ["a", "b", "c", "d"], TypeError, ["dtype <U1"]),
    ("gym-complex", "gym", np.zeros(4, complex), TypeError, ["dtype complex128"]),
    ("gym-wrong-shape", "gym", np.zeros(7), ValueError, ["shape (7,)", "expected (4,)"]),
    ("torchrl-wrong-shape", "torchrl", torch.zeros(3), ValueError, ["shape (3,)", "expected (4,)"]),
    ("torchrl-int64", "torchrl", torch.zeros(4, dtype=torch.int64), TypeError, ["torch.int64", "float32"]),
]


@pytest.mark.parametrize("api, action, error, names", [a[1:] for a in ACTIONS], ids=[a[0] for a in ACTIONS])
def test_env_action_refused(envs, api, action, error, names) -> None:
    """an action of the wrong shape or dtype -> the env's step raises naming it and the (4,) floats wanted."""
    env = envs[api]
    if api == "torchrl":
        call, fix = (lambda: env.step(env.reset().set("action", action))), "float"
    else:
        env.reset()
        call, fix = (lambda: env.step(action)), "pass a (4,) float array in [-1, 1]"
    _message(error, call, *names, fix=fix)
