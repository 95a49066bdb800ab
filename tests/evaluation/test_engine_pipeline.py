"""The pipelined episode loop: several env batches, each stepping in a thread while the policy acts for another.
It must play every queued episode exactly once, with the protocol of the lock-step loop (warm-up, horizon,
episode starts), one policy state per batch, and the policy's calls in a fixed order."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from viola_rl.evaluation.engine import WARMUP_STEPS, play


class _FakeBatch:
    """``n`` envs of this process; an episode ``e`` succeeds at its ``e % 4 + 2``-th policy step when the policy
    acts with +1 in the first action dimension (warm-up steps send -1 in the gripper only, and 0 there)."""

    action_dim = 3

    def __init__(self, n: int, delay: float = 0.0) -> None:
        self.n, self.delay = n, delay
        self.episode: list = [None] * n
        self.good_steps = [0] * n
        self.threads: set[str] = set()

    def reset(self, episodes) -> None:  # noqa: ANN001
        for i, e in enumerate(episodes):
            if e is not None:
                self.episode[i], self.good_steps[i] = e, 0

    def observation(self) -> dict:
        return {"episode": np.array([-1 if e is None else e for e in self.episode])}

    def step(self, action, active) -> dict:  # noqa: ANN001
        self.threads.add(threading.current_thread().name)
        time.sleep(self.delay)
        out = {}
        for i in np.flatnonzero(active).tolist():
            self.good_steps[i] += int(action[i, 0] > 0.5)
            out[i] = (self.good_steps[i] >= self.episode[i] % 4 + 2, False, False)
        return out


class _Policy:
    """+1 in the first dimension; records each call's batch size, state and episode starts."""

    def __init__(self) -> None:
        self.calls: list[tuple[int, object, list[bool]]] = []

    def predict(self, observation, state=None, episode_start=None, deterministic=False):  # noqa: ANN001
        n = len(observation["episode"])
        state = state if state is not None else object()
        self.calls.append((n, state, list(map(bool, episode_start))))
        return np.tile([1.0, 0.0, 0.0], (n, 1)), state


def _run(batches, queues, horizon=10):  # noqa: ANN001, ANN202
    records: dict = {}
    policy = _Policy()
    timing = play(policy, batches, queues, horizon=horizon,
                  on_episode=lambda e, r: records.__setitem__(e, r))  # fmt: skip
    return records, timing, policy


def test_pipelined_loop_plays_the_lock_step_protocol_on_every_episode():
    queues = [[0, 4, 8], [1, 5], [2, 6, 9], [3, 7]]
    lock, lock_timing, _ = _run(_FakeBatch(4), queues)
    assert _run([_FakeBatch(4)], queues)[0] == lock  # a list of one batch is that batch, in lock step
    groups = [_FakeBatch(2, delay=0.002), _FakeBatch(2, delay=0.002)]
    piped, piped_timing, policy = _run(groups, queues)
    assert sorted(piped) == list(range(10)) == sorted(lock)
    assert piped == lock  # same lengths (policy steps to success) and outcomes, episode by episode
    assert all(r["success"] and r["length"] == e % 4 + 2 for e, r in piped.items())
    assert piped_timing["env_steps"] == lock_timing["env_steps"]  # warm-up steps included, as in lock step
    assert lock_timing["env_steps"] == sum(WARMUP_STEPS + e % 4 + 2 for e in range(10))
    # one policy state per batch, each called with its own batch's size, never the other's
    states = {id(s) for _, s, _ in policy.calls}
    assert len(states) == 2 and {n for n, _, _ in policy.calls} == {2}
    first = [id(s) for _, s, _ in policy.calls[:2]]
    assert first[0] != first[1]
    # the steps ran in the pool's threads, not in the policy's
    assert all(g.threads and all(t.startswith("env-batch") for t in g.threads) for g in groups)


def test_pipelined_loop_honours_the_horizon_and_uneven_batches():
    queues = [[0], [1], [2]]  # 3 workers: batches of 2 and 1
    records, _, _ = _run([_FakeBatch(2), _FakeBatch(1)], queues, horizon=2)
    assert sorted(records) == [0, 1, 2]
    assert records[0] == {"success": True, "length": 2, "sim_failure": False}  # needs 2 good steps
    assert records[1] == {"success": False, "length": 2, "sim_failure": False}  # needs 3: cut at the horizon
    with pytest.raises(ValueError, match="workers, but 4 queues"):
        _run([_FakeBatch(2), _FakeBatch(1)], [[0], [1], [2], [3]])


class _SubgoalBatch(_FakeBatch):
    """A :class:`_FakeBatch` that also reports two sub-goals: "acted" once a policy step came, "half" once half
    of the good steps to success were taken."""

    def step(self, action, active) -> dict:  # noqa: ANN001
        out = super().step(action, active)
        return {
            i: (*o, [self.good_steps[i] > 0, 2 * self.good_steps[i] >= self.episode[i] % 4 + 2])
            for i, o in out.items()
        }


def test_episode_records_carry_the_subgoals_the_batch_reports():
    records, _, _ = _run(_SubgoalBatch(2), [[0, 3], [1]], horizon=1)
    # episode 0 needs 2 good steps: cut after 1, with "acted" reached and "half" (1 of 2) reached too
    assert records[0] == {"success": False, "length": 1, "sim_failure": False, "subgoals": [True, True]}
    # episode 1 needs 3: after 1 only "acted"
    assert records[1]["subgoals"] == [True, False]
    plain, _, _ = _run(_FakeBatch(1), [[0]], horizon=1)
    assert "subgoals" not in plain[0]  # a batch that reports none adds none
