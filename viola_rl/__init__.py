"""viola_rl: object-centric visuomotor imitation learning (VIOLA) on TorchRL, with online fine-tuning.

Public names are imported lazily so that ``import viola_rl`` stays cheap:

- :class:`viola_rl.VIOLA` -- the stable-baselines-style agent (``learn``, ``predict``, ``save``, ``load``);
  the other policy families: :class:`viola_rl.VIOLAPatch`, :class:`viola_rl.BC`, :class:`viola_rl.BCRNN`,
  all :class:`viola_rl.ImitationAgent` (whose ``load`` returns whichever family a model file holds).
- :func:`viola_rl.evaluate_policy` -- closed-loop success rate on fixed initial states.
- :class:`viola_rl.OnlineFinetuner` -- online fine-tuning of a trained VIOLA policy from its own roll-outs (AWR, filtered BC, IBRL).
- :func:`viola_rl.make_env` -- a robosuite task as a TorchRL ``EnvBase``.

The robosuite tasks themselves live in the ``viola_envs`` package (the repository's ``envs/`` folder).
"""

from __future__ import annotations

import importlib
import os
from typing import Any

# Headless rendering by default, set before anything imports MuJoCo: MuJoCo picks its GL backend at import, and
# ``import torchrl.envs`` already imports it (torchrl's own MuJoCo envs), so viola_envs' own default would come
# too late whenever TorchRL is imported first (the failure is a GLFW "DISPLAY missing" error, then gladLoadGL).
os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

__version__ = "0.1.0"

_LAZY = {
    "VIOLA": "viola_rl.agents.viola",
    "VIOLAPatch": "viola_rl.agents.viola",
    "BC": "viola_rl.agents.baselines",
    "BCRNN": "viola_rl.agents.baselines",
    "ImitationAgent": "viola_rl.agents.imitation",
    "OnlineFinetuner": "viola_rl.agents.online",
    "evaluate_policy": "viola_rl.evaluation.rollout",
    "make_env": "viola_rl.envs",
    "ViolaEnv": "viola_rl.envs",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'viola_rl' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
