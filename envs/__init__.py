"""viola_envs: the VIOLA simulation tasks (Sorting, Stacking, Kitchen) on robosuite 1.5 / MuJoCo.

Importing this package sets ``MUJOCO_GL=egl`` (unless already set) before MuJoCo is imported, so
offscreen rendering works headless, and robosuite's image convention to upright ("opencv"). robosuite's
import-time notices are filtered out (:mod:`viola_envs.quiet`; ``VIOLA_RL_VERBOSE=1`` keeps them).
"""

from __future__ import annotations

import importlib.util
import os

os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

from .quiet import quiet_robosuite_import  # noqa: E402

quiet_robosuite_import()

from . import experts, initial_states  # noqa: E402, F401  (documented as viola_envs.<module>)
from .core import TASKS, VARIANTS, TaskEnv, make_task, subgoal_names  # noqa: E402
from .meshes import RENDER_QUALITIES  # noqa: E402

__all__ = ["RENDER_QUALITIES", "TASKS", "VARIANTS", "TaskEnv", "make_task", "subgoal_names"]

# The Gymnasium registration lives in envs/gym_env.py; only skip it while that module does not exist,
# so that real import errors inside it are not hidden.
if importlib.util.find_spec(f"{__name__}.gym_env") is not None:
    from .gym_env import register_envs

    register_envs()
