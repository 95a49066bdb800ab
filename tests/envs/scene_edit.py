"""Placing objects of a task scene directly (free joints), for tests that build a situation without an expert."""

from __future__ import annotations

import numpy as np


def teleport(env, name: str, pos, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
    """Put object ``name`` of a ``TaskEnv`` at ``pos`` (world, m) with orientation ``quat`` (wxyz), at rest."""
    sim = env.env.sim
    joint = env.env.objects[name].joints[0]
    sim.data.set_joint_qpos(joint, np.concatenate([pos, quat]))
    sim.data.set_joint_qvel(joint, np.zeros(6))
    sim.forward()
