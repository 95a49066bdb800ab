"""Kitchen: bread into the pot, pot onto the stove, stove on, pot to the serving region, stove off (TASKS.md).

Fixtures (table frame, world x = -0.2 + x): stove at (0.23, 0.095), button at (0.06, 0.10), serving region
centred at (0.345, -0.15). The stove is on while the button's hinge angle is >= 0 and off while it is < 0;
the lever rests against either joint limit (+-0.3 rad) and is reset to -0.4 rad (off; the joint limit
brings it back to -0.3 within a few steps).

"The stove was on at some point" is kept both as a Python attribute and in the qpos of the button's
force-free memory slide joint (0 = never, 1 = was on), so it is part of the flat MuJoCo state: a state
restored with ``reset_to`` gives the same flag. ``restore_task_state`` reads it (and also sets it when the
restored hinge angle is already >= 0).
"""

from __future__ import annotations

import numpy as np

from .base import Placement, ViolaTableEnv
from .kitchen_objects import (
    BREAD_HALF,
    BURNER_OFF_RGBA,
    BURNER_ON_RGBA,
    POT_HALF,
    STOVE_HALF,
    ButtonObject,
    KitchenPotObject,
    StoveObject,
    make_bread,
    place_fixture,
)
from .objects import CUBE_HALF, region_marker, wood_cube

PI = np.pi
STOVE_XY = (0.23, 0.095)
BUTTON_XY = (0.06, 0.10)
SERVING_XY = (0.345, -0.15)
SERVING_SIZE = (0.14, 0.20)
SERVING_TOLERANCE = np.array([0.05, 0.10, 0.05])
BUTTON_RESET_ANGLE = -0.4
N_DISTRACTOR_CUBES = 4


class KitchenEnv(ViolaTableEnv):
    """Kitchen task. Objects: ``pot``, ``bread``, ``stove`` (fixed), ``button`` (fixed, hinged lever),
    ``serving_region`` (visual marker) and, in the distractor variant, ``cube0`` .. ``cube3``.

    Extra privileged state (`_extra_object_state`): [hinge angle, stove on, stove was on].
    """

    TASK_NAME = "kitchen"
    AGENTVIEW_POSE = ((0.53861, 0.0, 1.49035), (0.63802, 0.30485, 0.30485, 0.63802))
    HORIZONS = {"canonical": 1500, "placement": 1700, "distractor": 1700, "camera_jitter": 1700}

    def __init__(self, *args, **kwargs):
        self.stove_on = False
        self.stove_ever_on = False
        super().__init__(*args, **kwargs)

    # ------------------------------------------------------------------ model
    def _create_objects(self):
        top = self.table_top_z
        self.pot = KitchenPotObject("pot")
        self.bread = make_bread("bread")
        self.stove = StoveObject("stove")
        place_fixture(self.stove, self.table_to_world(*STOVE_XY, top + STOVE_HALF[2]))
        self.button = ButtonObject("button")
        place_fixture(self.button, self.table_to_world(*BUTTON_XY, top))
        self.serving_region = region_marker("serving_region", SERVING_SIZE, rgba=(0.2, 0.6, 0.25, 0.6))
        place_fixture(self.serving_region, self.table_to_world(*SERVING_XY, top + 0.0005))
        objects = [self.pot, self.bread, self.stove, self.button, self.serving_region]
        if self.variant == "distractor":
            objects += [wood_cube(f"cube{i}", dark=bool(i % 2)) for i in range(N_DISTRACTOR_CUBES)]
        return objects

    def _setup_references(self) -> None:
        super()._setup_references()
        model = self.sim.model
        self._hinge_qpos = model.get_joint_qpos_addr(self.button.hinge_joint)
        self._hinge_qvel = model.get_joint_qvel_addr(self.button.hinge_joint)
        self._memory_qpos = model.get_joint_qpos_addr(self.button.memory_joint)
        self._burner_geom = model.geom_name2id(self.stove.burner_geom)

    def _placements(self):
        if self.variant == "placement":
            bread_regions = [(0.05, 0.08, -0.20, -0.18), (0.05, 0.08, -0.12, -0.10)]
            pot_regions = [(0.175, 0.18, -0.18, -0.15)]
        else:
            bread_regions = [(0.05, 0.08, -0.18, -0.12)]
            pot_regions = [(0.175, 0.18, -0.15, -0.13)]
        placements = [
            Placement("pot", pot_regions, yaw=(-0.1, 0.1)),
            Placement("bread", bread_regions, yaw=(-PI / 2, -PI / 2), footprint=tuple(BREAD_HALF[:2])),
        ]
        if self.variant == "distractor":
            cube_regions = [(0.40, 0.46, 0.05, 0.24), (0.35, 0.46, 0.20, 0.24)]
            placements += [
                Placement(f"cube{i}", cube_regions, yaw=(-PI / 2, PI / 2), footprint=(CUBE_HALF, CUBE_HALF))
                for i in range(N_DISTRACTOR_CUBES)
            ]
        return placements

    # ------------------------------------------------------------------ stove logic
    @property
    def hinge_angle(self) -> float:
        """Current button hinge angle (rad); >= 0 means the stove is on."""
        return float(self.sim.data.qpos[self._hinge_qpos])

    def set_hinge_angle(self, angle: float) -> None:
        """Teleport the button lever to ``angle`` (rad, zero velocity) and update the stove state."""
        self.sim.data.qpos[self._hinge_qpos] = angle
        self.sim.data.qvel[self._hinge_qvel] = 0.0
        self.sim.forward()
        self._update_stove()

    def set_stove_ever_on(self, value: bool) -> None:
        """Set the "stove was on at some point" flag (also written to the MuJoCo state)."""
        self.stove_ever_on = bool(value)
        self.sim.data.qpos[self._memory_qpos] = 1.0 if value else 0.0

    def _update_stove(self) -> None:
        self.stove_on = self.hinge_angle >= 0.0
        if self.stove_on and not self.stove_ever_on:
            self.set_stove_ever_on(True)
        self.sim.model.geom_rgba[self._burner_geom] = BURNER_ON_RGBA if self.stove_on else BURNER_OFF_RGBA

    def _post_step(self) -> None:
        self._update_stove()

    def _reset_task_state(self) -> None:
        self.stove_ever_on = False
        self.sim.data.qpos[self._memory_qpos] = 0.0
        self.sim.data.qvel[self.sim.model.get_joint_qvel_addr(self.button.memory_joint)] = 0.0
        self.set_hinge_angle(BUTTON_RESET_ANGLE)

    def restore_task_state(self) -> None:
        """Recompute the stove state from a loaded MuJoCo state (hinge angle and memory joint)."""
        self.stove_ever_on = bool(self.sim.data.qpos[self._memory_qpos] > 0.5)
        self._update_stove()

    def _extra_object_state(self) -> np.ndarray:
        return np.array([self.hinge_angle, float(self.stove_on), float(self.stove_ever_on)])

    # ------------------------------------------------------------------ success
    def serving_center(self) -> np.ndarray:
        """World position of the serving region's centre on the table surface."""
        return self.table_to_world(*SERVING_XY, self.table_top_z)

    def stove_center(self) -> np.ndarray:
        """World position of the centre of the stove's top surface."""
        return self.table_to_world(*STOVE_XY, self.table_top_z + 2 * STOVE_HALF[2])

    def button_position(self) -> np.ndarray:
        """World position of the button's base on the table."""
        return self.table_to_world(*BUTTON_XY, self.table_top_z)

    def pot_in_serving_region(self) -> bool:
        rel = self.body_pos("pot") - self.serving_center()
        return bool(np.all(np.abs(rel) < SERVING_TOLERANCE))

    def bread_in_pot(self) -> bool:
        """Bread touching the pot and its centre inside the pot's walls (used by the expert's sub-goal)."""
        rel = self.body_pos("bread") - self.body_pos("pot")
        inside = bool(np.all(np.abs(rel[:2]) < POT_HALF[:2]) and rel[2] < POT_HALF[2] + BREAD_HALF[2])
        return inside and self.bread_touching_pot()

    def bread_touching_pot(self) -> bool:
        return bool(self.check_contact(self.bread, self.pot))

    def _check_success(self) -> bool:
        return (
            self.pot_in_serving_region()
            and not self.stove_on
            and self.bread_touching_pot()
            and self.stove_ever_on
        )
