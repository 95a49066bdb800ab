"""Stacking: put each "top" grocery box onto the "base" box of the same type (docs/tasks.md)."""

from __future__ import annotations

import numpy as np

from .base import Placement, ViolaTableEnv
from .objects import butter_box, cream_cheese_box, distractor_box, region_marker

PI = np.pi
TARGET_REGION_CENTER = (0.25, 0.0)  # table frame
TARGET_REGION_SIZE = (0.20, 0.30)
STACK_XY_TOL = 0.03
REST_Z_TOL = 0.01  # |top box's lowest point - base box's highest point| when resting on it
BASE_DENSITY = 1500.0  # heavier than the top boxes so a placed box does not push its base away
PAIRS = (("top_cream_cheese", "base_cream_cheese"), ("top_butter", "base_butter"))


class StackingEnv(ViolaTableEnv):
    """Stacking task. Objects: ``top_cream_cheese``, ``top_butter`` (to be moved), ``base_cream_cheese``,
    ``base_butter``, the visual ``target_region`` and, in the distractor variant, ``distractor_box``."""

    TASK_NAME = "stacking"
    HORIZONS = {"canonical": 800, "placement": 1000, "distractor": 1000, "camera_jitter": 1000}

    def _create_objects(self):
        base_a = cream_cheese_box("base_cream_cheese", density=BASE_DENSITY)
        base_b = butter_box("base_butter", density=BASE_DENSITY)
        marker = region_marker("target_region", TARGET_REGION_SIZE)
        pos = self.table_to_world(*TARGET_REGION_CENTER, self.table_top_z + 0.0005)
        marker.get_obj().set("pos", " ".join(str(v) for v in pos))
        objects = [cream_cheese_box("top_cream_cheese"), butter_box("top_butter"), base_a, base_b, marker]
        if self.variant == "distractor":
            objects.append(distractor_box("distractor_box"))
        return objects

    def _placements(self):
        if self.variant == "placement":
            top_regions = [(0.05, 0.10, -0.12, -0.10), (0.05, 0.10, 0.10, 0.12)]
        else:
            top_regions = [(0.05, 0.10, -0.10, 0.10)]
        yaw_top, yaw_base = (-PI / 10, PI / 10), (-PI / 20, PI / 20)
        placements = [
            Placement("top_cream_cheese", top_regions, yaw=yaw_top),
            Placement("top_butter", top_regions, yaw=yaw_top),
            Placement("base_cream_cheese", [(0.22, 0.28, -0.10, -0.05)], yaw=yaw_base),
            Placement("base_butter", [(0.22, 0.28, 0.05, 0.10)], yaw=yaw_base),
        ]
        if self.variant == "distractor":
            placements.append(Placement("distractor_box", [(0.0, 0.05, -0.2, 0.2)], yaw=(-PI / 6, PI / 6)))
        return placements

    def _marker_names(self) -> set[str]:
        return {"target_region"}

    def in_target_region(self, name: str) -> bool:
        """xy of ``name``'s centre inside the 0.20 x 0.30 m target region (table frame)."""
        xy = self.body_pos(name)[:2] - self.table_to_world(*TARGET_REGION_CENTER)[:2]
        return bool(np.all(np.abs(xy) <= np.array(TARGET_REGION_SIZE) / 2))

    def _half_height(self, name: str) -> float:
        """Vertical half extent of box ``name`` at its current orientation."""
        rot = self.sim.data.body_xmat[self._body_ids[name]].reshape(3, 3)
        return float(np.abs(rot[2]) @ np.asarray(self.objects[name].size))

    def on_base(self, top: str, base: str) -> bool:
        """``top`` rests on ``base``, held or not, anywhere: its centre within 0.03 m (xy) of the base's, its
        lowest point within 0.01 m of the base's highest point, and the two boxes touch. Cheap tests first."""
        top_pos, base_pos = self.body_pos(top), self.body_pos(base)
        if np.linalg.norm(top_pos[:2] - base_pos[:2]) >= STACK_XY_TOL:
            return False
        gap = (top_pos[2] - self._half_height(top)) - (base_pos[2] + self._half_height(base))
        if abs(gap) > REST_Z_TOL:
            return False
        return bool(self.check_contact(self.objects[top], self.objects[base]))

    def pair_stacked(self, top: str, base: str) -> bool:
        """``top`` rests on ``base`` (`on_base`) and has been let go, inside the target region: its centre inside
        the region and the gripper not grasping it."""
        return self.in_target_region(top) and self.on_base(top, base) and not self.held(top)

    #: per pair: its top box lifted, resting on its base (held or not), stacked (released, in the region)
    SUBGOALS = tuple(f"{top}_{stage}" for top, _ in PAIRS for stage in ("lifted", "on_base", "stacked"))

    def subgoal_states(self) -> np.ndarray:
        states = []
        for top, base in PAIRS:
            stacked = self.pair_stacked(top, base)
            states += [self.lifted(top), stacked or self.on_base(top, base), stacked]
        return np.array(states, dtype=bool)

    def _check_success(self) -> bool:
        return all(self.pair_stacked(top, base) for top, base in PAIRS)
