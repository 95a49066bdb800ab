"""A policy acts on proposals made as its training demos' were: on the env's own frames, at the size the
dataset's proposals were made on (recorded in the model file), with the same RPN, before the frames are resized
to the policy's size. Before this, a foreign env's frames were resized first and the agent re-proposed on them:
other boxes than the ones it was trained on."""

from __future__ import annotations

import numpy as np
import pytest
import torch

K, FILE_SIZE = 4, 84  # the policy ("quick") sees 32 px frames of the file's 84 px ones


class FakeForeignTask:
    """The few methods :class:`viola_rl.envs.ViolaEnv` and ``evaluate_policy`` use of a robosuite task: every
    reset and step shows ``frames[i]`` of a demo file (robosuite's keys, HWC 84 px)."""

    task, horizon, action_dim = "FakeLift", 50, 4

    def __init__(self, frames: dict[str, np.ndarray]) -> None:
        self.frames, self.i = frames, 0

    def _obs(self) -> dict[str, np.ndarray]:
        return {k: v[self.i % len(v)] for k, v in self.frames.items()}

    def reset(self, seed=None, initial_state=None, episode_index=None):  # noqa: ANN001, ANN201
        self.i = 0
        return self._obs()

    def step(self, action):  # noqa: ANN001, ANN201
        self.i += 1
        return self._obs(), 0.0, False, False, {}

    def close(self) -> None:
        pass


@pytest.fixture(scope="module")
def proposed(tmp_path_factory):
    """An 84 px demo file proposed by `viola-rl propose`'s path, and a quick-preset agent saved from it."""
    from viola_rl import VIOLA
    from viola_rl.data.synthetic import write_synthetic
    from viola_rl.proposals.dataset import propose_dataset, sim_rpn_source
    from viola_rl.proposals.rpn import pretrained_proposals

    tmp = tmp_path_factory.mktemp("acting")
    path = write_synthetic(tmp / "d.hdf5", [3, 3], image_size=FILE_SIZE, action_dim=4)
    propose_dataset(path, pretrained_proposals(FILE_SIZE, k=K), sim_rpn_source(), K, progress=False)
    VIOLA(None, path, "quick", logger=None, log_dir=tmp, num_proposals=K).save(tmp / "m.pt")
    return path, tmp / "m.pt"


def _frames(path) -> dict[str, np.ndarray]:
    import h5py

    from viola_rl.keys import OBS_KEYS

    with h5py.File(path) as f:
        return {k: f["data/demo_0/obs"][k][()] for k in OBS_KEYS}


def test_acting_proposes_on_the_frames_the_demos_were_proposed_on(proposed):
    from viola_rl import VIOLA
    from viola_rl.data.inputs import load_policy_inputs
    from viola_rl.envs import ViolaEnv
    from viola_rl.keys import ObsKeys

    path, model = proposed
    assert torch.load(model, weights_only=True)["proposal_image_size"] == FILE_SIZE  # recorded in the file
    agent = VIOLA.load(model)
    assert agent.proposal_image_size == FILE_SIZE and agent.policy_config.image_size == 32
    trained = load_policy_inputs(path, ["demo_0"], ObsKeys(), 32, proposals=True)["proposals"]
    env = ViolaEnv(
        FakeForeignTask(_frames(path)), obs_keys=ObsKeys(), image_size=32,
        proposal_module=agent.get_proposal_module(), proposal_image_size=agent.proposal_image_size,
    )  # fmt: skip
    td = env.reset()
    acted = [td["proposals"]]
    for _ in range(2):  # each step shows the demo's next frame
        td = env.rand_step(td)["next"]
        acted.append(td["proposals"])
    torch.testing.assert_close(torch.stack(acted), trained[:3])
    action, _ = agent.predict(td)  # the env's proposals are taken as they are
    assert action.shape == (4,)
    # proposing on the policy's 32 px frames instead (what acting did) is refused: other boxes than training's
    with pytest.raises(ValueError, match=f"made on {FILE_SIZE} px workspace frames"):
        agent.predict(td.exclude("proposals"))


def test_env_of_another_frame_size_than_the_proposals_refused(proposed):
    from viola_rl import VIOLA
    from viola_rl.envs import ViolaEnv
    from viola_rl.keys import ObsKeys

    path, model = proposed
    agent = VIOLA.load(model)
    frames = {k: v[:, :64, :64] if v.ndim == 4 else v for k, v in _frames(path).items()}
    with pytest.raises(ValueError, match="camera_heights=camera_widths=84"):
        ViolaEnv(FakeForeignTask(frames), obs_keys=ObsKeys(), image_size=32,
                 proposal_module=agent.get_proposal_module(), proposal_image_size=84)  # fmt: skip


def test_evaluate_policy_maps_a_foreign_env_and_refuses_the_bare_task(proposed):
    from viola_rl import VIOLA, evaluate_policy
    from viola_rl.envs import ViolaEnv
    from viola_rl.keys import ObsKeys

    path, model = proposed
    agent = VIOLA.load(model)
    env = ViolaEnv(
        FakeForeignTask(_frames(path)), obs_keys=ObsKeys(), image_size=32,
        proposal_module=agent.get_proposal_module(), proposal_image_size=FILE_SIZE,
    )  # fmt: skip
    result = evaluate_policy(agent, env, 2, horizon=3, warmup_steps=0)
    assert result.n_episodes == 2 and result.episode_lengths == [3, 3]
    # the raw 84 px observations of the task alone are not the policy's inputs
    bare = ViolaEnv(FakeForeignTask(_frames(path)), obs_keys=ObsKeys(), image_size=32)
    with pytest.raises(ValueError, match="no 'proposals'"):
        evaluate_policy(agent, bare, 1, horizon=2, warmup_steps=0)
