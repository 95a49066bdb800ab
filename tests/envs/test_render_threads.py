"""An env's frames stay its own when it changes threads, and when another env closes beside it.

That is how a Ray actor runs an env under TorchRL's ``RayCollector``: the collector, its env and a first
rendering are made in the actor's main thread, and the batches are collected in a concurrency group's thread.
A GL context is current in one thread only, so the env makes a new one in the new thread; the old one must not
be freed from there (robosuite's destructor would delete the new context's buffers: black frames).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import numpy as np

import viola_envs

STEPS = 6


def _episode(env: Any) -> np.ndarray:
    """The agentview frames of the reset at seed 0 and ``STEPS`` fixed actions."""
    actions = np.random.default_rng(0).uniform(-1, 1, size=(STEPS, env.action_dim))
    frames = [env.reset(seed=0)["agentview_image"]]
    frames += [env.step(a)[0]["agentview_image"] for a in actions]
    return np.stack(frames)


def _in_thread(fn: Callable[[], Any]) -> Any:
    out: dict[str, Any] = {}
    thread = threading.Thread(target=lambda: out.setdefault("value", fn()))
    thread.start()
    thread.join()
    assert "value" in out, "the thread raised (see the warning above)"
    return out["value"]


def _env() -> Any:
    env = viola_envs.make_task("sorting", image_size=32)
    env.reset(seed=1)  # a first rendering in the thread that built it, as a collector's construction does
    return env


def test_frames_rendered_in_another_thread_equal_those_of_the_building_thread() -> None:
    reference = _episode(_env())
    built = _env()
    moved = _in_thread(lambda: _episode(built))
    assert reference.mean() > 50, "the reference frames are dark: the test's scene is not rendered"
    np.testing.assert_array_equal(moved, reference)
    # and back to the first thread, and a second env beside it still renders its own frames
    env = _env()
    _in_thread(lambda: _episode(env))
    np.testing.assert_array_equal(_episode(env), reference)
    np.testing.assert_array_equal(_episode(_env()), reference)


def test_closing_an_env_leaves_the_frames_of_another_env_intact() -> None:
    """robosuite frees a closed env's GL context with whatever context is current: the other env's, which
    lost its buffers (black frames) before the closing env made its own current first."""
    closing = _env()
    other = _env()
    reference = _episode(other)  # the other env's context is the current one now
    closing.close()
    np.testing.assert_array_equal(_episode(other), reference)
