"""A script that renders a task before it imports the learning stack does not crash (envs/gl_order.py)."""

from __future__ import annotations

import subprocess
import sys

SCRIPT = """
import viola_envs
env = viola_envs.make_task("sorting", image_size=32)
env.reset(seed=0)
assert env.render_obs()["agentview_image"].shape == (32, 32, 3)
import tensordict  # imports torch._dynamo and, with it, Triton's native library
print("imported after rendering")
"""


def test_importing_tensordict_after_rendering_works():
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "imported after rendering" in r.stdout
