"""Kitchen: bread into the pot, pot onto the stove, stove on, pot to the serving region, stove off.

The task, its numbers and its success check: docs/tasks.md.

Fixtures (table frame, world x = -0.2 + x): stove at (0.23, 0.095), button at (0.06, 0.10), serving region
centred at (0.345, -0.15). The stove is on while the button's hinge angle is >= 0 and off while it is < 0;
the lever rests against either joint limit (+-0.3 rad) and is reset to -0.4 rad (off; the joint limit
brings it back to -0.3 within a few steps).

Success is the strict form of the task sentence (docs/tasks.md), whose order is bread in the pot, pot on the
stove while it is on, served, then the stove off. A per-step state machine remembers ``cooked`` = at some step
the stove was on while the pot stood on the stove plate with the bread inside it, and ``served_hot`` = cooked
and, at some later step, the pot in the serving region with the bread inside it while the stove was still on;
success = served_hot and, now, the pot in the serving region with the bread inside it and the stove off. So
turning the stove off before serving fails (it would have to be switched on again while the pot is served).

The task memory is kept both as Python attributes (``stove_ever_on``, ``cooked``, ``served_hot``) and in the
qpos of the button's force-free memory slide joint, as a level: 0 = the stove was never on, 1 = it was on,
2 = cooked (which implies 1), 3 = served hot (which implies 2). So it is part of the flat MuJoCo state: a state
restored with ``reset_to`` gives the same flags (a stored initial scene, taken right after a reset, has level
0). ``restore_task_state`` reads it (and also sets a flag when the restored state itself satisfies it: hinge
angle >= 0, cooking right now, or, if already cooked, served hot right now). States saved before a level
existed hold only 0 or 1 (or 2) and load as what they are: not cooked (or cooked, not served hot).
"""

from __future__ import annotations

import numpy as np

from .base import Placement, ViolaTableEnv
from .kitchen_objects import (
    BREAD_HALF,
    BURNER_OFF_RGBA,
    BURNER_ON_RGBA,
    POT_HALF,
    POT_WALL,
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
# "bread in the pot": how far above the rim the bread's centre may be (bread leaning on the inner wall)
BREAD_RIM_MARGIN = 0.01
# "pot on the stove": how far the pot's base centre may be from the plate's top surface (m)
POT_ON_STOVE_TOL = 0.01
# memory joint levels
MEMORY_NEVER_ON, MEMORY_WAS_ON, MEMORY_COOKED, MEMORY_SERVED_HOT = 0.0, 1.0, 2.0, 3.0
# signs of the pot base's corners along its local x (row 0) and y (row 1)
_BASE_CORNERS = np.array([[1.0, 1.0, -1.0, -1.0], [1.0, -1.0, 1.0, -1.0]])


class KitchenEnv(ViolaTableEnv):
    """Kitchen task. Objects: ``pot``, ``bread``, ``stove`` (fixed), ``button`` (fixed, hinged lever),
    ``serving_region`` (visual marker) and, in the distractor variant, ``cube0`` .. ``cube3``.

    Extra privileged state (`_extra_object_state`): [hinge angle, stove on, stove was on] (``cooked`` and
    ``served_hot`` are not in it, so the observation size is unchanged; they are in the MuJoCo state).
    """

    TASK_NAME = "kitchen"
    AGENTVIEW_POSE = ((0.53861, 0.0, 1.49035), (0.63802, 0.30485, 0.30485, 0.63802))
    HORIZONS = {"canonical": 1500, "placement": 1700, "distractor": 1700, "camera_jitter": 1700}

    def __init__(self, *args, **kwargs):
        self.stove_on = False
        self.stove_ever_on = False
        self.cooked = False
        self.served_hot = False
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
        """Set the "stove was on at some point" flag (also written to the MuJoCo state); False also clears
        ``cooked`` and ``served_hot``, which imply it."""
        self.stove_ever_on = bool(value)
        if not value:
            self.cooked = self.served_hot = False
        self._write_memory()

    def set_cooked(self, value: bool) -> None:
        """Set the ``cooked`` flag (also written to the MuJoCo state); True also sets ``stove_ever_on``, False
        also clears ``served_hot``."""
        self.cooked = bool(value)
        if value:
            self.stove_ever_on = True
        else:
            self.served_hot = False
        self._write_memory()

    def set_served_hot(self, value: bool) -> None:
        """Set the ``served_hot`` flag (also written to the MuJoCo state); True also sets ``cooked`` and
        ``stove_ever_on``."""
        self.served_hot = bool(value)
        if value:
            self.cooked = self.stove_ever_on = True
        self._write_memory()

    def _write_memory(self) -> None:
        if self.served_hot:
            level = MEMORY_SERVED_HOT
        elif self.cooked:
            level = MEMORY_COOKED
        else:
            level = MEMORY_WAS_ON if self.stove_ever_on else MEMORY_NEVER_ON
        self.sim.data.qpos[self._memory_qpos] = level

    def _update_stove(self) -> None:
        self.stove_on = self.hinge_angle >= 0.0
        if self.stove_on and not self.stove_ever_on:
            self.set_stove_ever_on(True)
        self.sim.model.geom_rgba[self._burner_geom] = BURNER_ON_RGBA if self.stove_on else BURNER_OFF_RGBA

    def _update_cooked(self) -> None:
        """Remember the cooking step: the stove on, the pot on the plate, the bread inside the pot."""
        if not self.cooked and self.stove_on and self.pot_on_stove() and self.bread_in_pot():
            self.set_cooked(True)

    def _update_served_hot(self) -> None:
        """Remember serving hot: already cooked before this step, and now the stove on, the pot in the serving
        region, the bread inside the pot."""
        if (
            self.cooked
            and not self.served_hot
            and self.stove_on
            and self.pot_in_serving_region()
            and self.bread_in_pot()
        ):
            self.set_served_hot(True)

    def _post_step(self) -> None:
        self._update_stove()
        # served hot first: it needs ``cooked`` from an earlier step
        self._update_served_hot()
        self._update_cooked()

    def _reset_task_state(self) -> None:
        self.stove_ever_on = False
        self.cooked = False
        self.served_hot = False
        self.sim.data.qpos[self._memory_qpos] = MEMORY_NEVER_ON
        self.sim.data.qvel[self.sim.model.get_joint_qvel_addr(self.button.memory_joint)] = 0.0
        self.set_hinge_angle(BUTTON_RESET_ANGLE)

    def restore_task_state(self) -> None:
        """Recompute the task state from a loaded MuJoCo state (hinge angle and memory joint)."""
        level = float(self.sim.data.qpos[self._memory_qpos])
        self.stove_ever_on = level > 0.5
        self.cooked = level > 1.5
        self.served_hot = level > 2.5
        self._update_stove()
        self._update_served_hot()
        self._update_cooked()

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
        """The pot's centre within (0.05, 0.10, 0.05) m of the serving region's centre (x, y, z)."""
        rel = self.body_pos("pot") - self.serving_center()
        return bool(np.all(np.abs(rel) < SERVING_TOLERANCE))

    def _pot_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """The pot's world position and rotation matrix (columns: its local axes in world coordinates)."""
        i = self._body_ids["pot"]
        return np.array(self.sim.data.body_xpos[i]), np.array(self.sim.data.body_xmat[i]).reshape(3, 3)

    def bread_in_pot(self) -> bool:
        """The bread's centre, in the pot's frame, is inside the pot's inner walls, above its floor and below
        its rim + ``BREAD_RIM_MARGIN`` (geometric; bread resting on the rim or against the outside is out)."""
        pos, rot = self._pot_frame()
        rel = rot.T @ (self.body_pos("bread") - pos)
        return bool(
            abs(rel[0]) < POT_HALF[0] - POT_WALL
            and abs(rel[1]) < POT_HALF[1] - POT_WALL
            and -POT_HALF[2] + POT_WALL < rel[2] < POT_HALF[2] + BREAD_RIM_MARGIN
        )

    def pot_on_stove(self) -> bool:
        """The four corners of the pot's base are within the stove plate's xy footprint and the base centre is
        within ``POT_ON_STOVE_TOL`` of the plate's top surface."""
        pos, rot = self._pot_frame()
        base = pos - rot[:, 2] * POT_HALF[2]
        top = self.stove_center()
        if abs(base[2] - top[2]) >= POT_ON_STOVE_TOL:
            return False
        corners = rot[:2, :2] @ (_BASE_CORNERS * POT_HALF[:2, None])
        rel = base[:2, None] + corners - top[:2, None]
        return bool(np.all(np.abs(rel) < STOVE_HALF[:2, None]))

    def bread_touching_pot(self) -> bool:
        return bool(self.check_contact(self.bread, self.pot))

    def original_success(self) -> bool:
        """The original authors' looser check, for comparison only (not the task's success): the pot in the
        serving region, the stove off now, the bread touching the pot (inside or out) and the stove on at some
        point (the pot need not have been on it)."""
        return (
            self.pot_in_serving_region()
            and not self.stove_on
            and self.bread_touching_pot()
            and self.stove_ever_on
        )

    #: the task's stages in its order: the bread lifted and in the pot, the pot lifted and on the stove, the
    #: stove on, cooked (all three at once), served hot, then success (served, stove off)
    SUBGOALS = (
        "bread_lifted", "bread_in_pot", "pot_lifted", "pot_on_stove", "stove_on", "cooked", "served_hot", "success",
    )  # fmt: skip

    def subgoal_states(self) -> np.ndarray:
        return np.array(
            [self.lifted("bread"), self.bread_in_pot(), self.lifted("pot"), self.pot_on_stove(), self.stove_on,
             self.cooked, self.served_hot, self._check_success()], dtype=bool,
        )  # fmt: skip

    def _check_success(self) -> bool:
        """Strict: served hot (see `_update_served_hot`, which needs `_update_cooked` first), and now the pot
        served with the bread inside and the stove off."""
        return self.served_hot and not self.stove_on and self.pot_in_serving_region() and self.bread_in_pot()
