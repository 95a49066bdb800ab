"""The RL actor acts with dropout off (IBRL acts in eval mode) and trains with it on, whatever ran last."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from tests.online.tiny import ONLINE, tiny_bc
from viola_rl.agents.online import OnlineFinetuner


def _first_observations(path, n: int = 3) -> dict[str, np.ndarray]:
    with h5py.File(path, "r") as f:
        obs = f["data/demo_0/obs"]
        return {k: obs[k][:n] for k in obs if k != "proposals"}


@pytest.fixture
def finetuner(demos):
    ft = OnlineFinetuner(tiny_bc(), dataset=demos, actor_dropout=0.5, actor_pretrain_steps=2,
                         critic_pretrain_steps=2, bootstrap="td3", **ONLINE)  # fmt: skip
    ft.load_demos()
    modes: list[bool] = []
    ft.actor.module.register_forward_pre_hook(lambda m, args: modes.append(m.training))
    ft.modes = modes
    return ft


def test_the_actor_acts_in_eval_mode_and_trains_in_train_mode(finetuner, demos):
    ft, modes = finetuner, finetuner.modes
    obs = _first_observations(demos)

    def act() -> np.ndarray:
        modes.clear()
        action, _ = ft.predict(obs, episode_start=np.ones(3, bool), deterministic=True)
        assert modes and not any(modes), "the RL actor acted with dropout on"
        return action

    assert (
        not ft.actor.training
    )  # a fresh agent is in acting mode: a collector built now acts without dropout
    first = act()
    modes.clear()
    ft.warm_start()
    assert modes and all(modes), "the warm start fitted the actor without its dropout"
    assert not ft.actor.training
    np.testing.assert_array_equal(act(), act())  # no dropout: the same observation gives the same action
    for _ in range(2):
        modes.clear()
        ft.update()
        assert modes and all(modes), "an update ran the actor without its dropout"
        assert not ft.actor.training
    act()
    assert first.shape == (3, 4)


def test_dropout_would_change_the_actions(finetuner, demos):
    """The check above can fail: with the actor in training mode, the same observation gives other actions."""
    ft = finetuner
    obs = _first_observations(demos)
    ft.actor.train()
    draws = [ft.predict(obs, episode_start=np.ones(3, bool), deterministic=True)[0] for _ in range(2)]
    assert not np.array_equal(*draws)
