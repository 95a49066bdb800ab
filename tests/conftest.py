"""Shared pytest set-up: headless rendering must be configured before anything imports MuJoCo."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault(
    "PYOPENGL_PLATFORM", "egl" if os.environ["MUJOCO_GL"] == "egl" else os.environ["MUJOCO_GL"]
)
