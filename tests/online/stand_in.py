"""A fast deterministic stand-in for a task (building a Sorting env takes seconds), for the resume tests.

Module-level, so collector worker processes (spawned: they import what they run) build it too:
``common.make_collector_env`` replaced by :func:`stand_in_env` pickles into them by reference.
"""

from __future__ import annotations

import numpy as np


class ChaoticTask:
    """The :class:`viola_envs.core.TaskEnv` interface ViolaEnv reads, deterministic given the seed and actions
    (as the real tasks are): a state that each action moves, images and proprioception read from it."""

    task, action_dim = "stand_in", 4

    def __init__(self, horizon: int) -> None:
        self.horizon = horizon
        self._w = np.random.default_rng(123).normal(size=(9, 13)) * 0.7

    def reset(self, seed=None, initial_state=None, episode_index=None) -> dict:
        self._x, self._t = np.random.default_rng(seed).normal(size=9), 0
        return self._obs()

    def step(self, action) -> tuple:
        self._x = np.tanh(self._w @ np.concatenate([self._x, np.asarray(action, dtype=np.float64)]))
        self._t += 1
        success = bool(self._x[0] > 0.95 and self._x[1] < -0.5)
        return self._obs(), float(success), success, self._t >= self.horizon and not success, {}

    def _obs(self) -> dict:
        grid = np.outer(self._x, self._x)[:, :, None] * np.arange(1, 4)
        image = ((np.tile(grid, (4, 4, 1))[:32, :32] + 3) * 40).astype(np.uint8)
        return {"agentview_image": image, "robot0_eye_in_hand_image": image[::-1].copy(),
                "robot0_joint_pos": self._x[:7].copy(), "robot0_gripper_qpos": self._x[7:].copy()}  # fmt: skip

    def close(self) -> None:
        pass


def stand_in_env(task, variant, image_size, horizon, seed, proprio_keys, *args):  # noqa: ANN001
    from torchrl.envs import InitTracker, TransformedEnv

    from viola_rl.envs import ViolaEnv

    return TransformedEnv(ViolaEnv(ChaoticTask(horizon), proprio_keys=proprio_keys, seed=seed), InitTracker())
