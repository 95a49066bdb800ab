"""Objects of the Kitchen task: a pot with two handles, a stove with a burner, a hinged push button, bread,
a serving-region marker and wooden distractor cubes.

All sizes are in metres. Every object is a plain robosuite ``MujocoObject`` so it can be merged into any
robosuite arena; the fixtures (stove, button, serving region) have no free joint and are placed by setting their
body position before the model is compiled (``place_fixture``).

Frames:
- The pot's body origin is the centre of its bounding box (base bottom at ``-POT_HALF[2]``). Its two handles
  stick out along the pot's local +y and -y axes; each ends in a bar along local x that a top-down Panda grasp
  (fingers closing along world y) can pinch. ``KitchenPotObject.handle_offset(side)`` gives the grasp point.
- The button is a lever on a hinge about world x. Positive angles tilt the lever top toward -y. The lever is
  top-heavy, so it rests against either joint limit (+-0.3 rad) and flips when pushed past 0: a rocker switch.
"""

from __future__ import annotations

import os
import tempfile

import numpy as np
from robosuite.models.objects import BoxObject, CompositeObject, MujocoXMLObject
from robosuite.utils.mjcf_utils import CustomMaterial, add_to_dict, array_to_string

# pot: outer base 0.09 x 0.11, walls 0.035 high (half sizes below), wall thickness
POT_HALF = np.array([0.045, 0.055, 0.0175])
POT_WALL = 0.006
# handle: length it sticks out from the wall, bar cross-section (y thickness, z height), bar width along x
HANDLE_LENGTH = 0.07
HANDLE_BAR = (0.012, 0.016)
HANDLE_WIDTH = 0.056
# stove plate 0.19 x 0.19 x 0.04
STOVE_HALF = np.array([0.095, 0.095, 0.02])
BURNER_RADIUS = 0.065
BURNER_OFF_RGBA = np.array([0.15, 0.15, 0.15, 1.0])
BURNER_ON_RGBA = np.array([0.95, 0.25, 0.05, 1.0])
# bread box 0.03 x 0.05 x 0.04
BREAD_HALF = np.array([0.015, 0.025, 0.02])
# button geometry: base block half sizes, hinge height above the table, lever half sizes, cap half sizes
BUTTON_BASE_HALF = np.array([0.03, 0.04, 0.01])
BUTTON_LEVER_HALF = np.array([0.012, 0.006, 0.035])
BUTTON_CAP_HALF = np.array([0.02, 0.012, 0.008])
BUTTON_RANGE = 0.3
BUTTON_STICK_GAP = 0.004


def _wood(texture: str, name: str) -> CustomMaterial:
    return CustomMaterial(
        texture=texture,
        tex_name=f"{name}_tex",
        mat_name=f"{name}_mat",
        tex_attrib={"type": "cube"},
        mat_attrib={"texrepeat": "1 1", "specular": "0.3", "shininess": "0.1"},
    )


class KitchenPotObject(CompositeObject):
    """An open pot (base + four walls) with a U-shaped handle on each of its local +y and -y sides.

    Args:
        name: object name (prefix of every element).
        density: density of all geoms (kg/m^3); light, so a one-handle grasp can carry it.
        handle_friction: sliding friction of the handle geoms.
    """

    def __init__(self, name: str, density: float = 350.0, handle_friction: float = 1.5) -> None:
        self.handle_friction = handle_friction
        self.handle_geoms: dict[int, list[str]] = {1: [], -1: []}
        args = self._geom_args(name, density)
        super().__init__(**args)
        self.append_material(_wood("SteelBrushed", "pot_body"))
        self.append_material(_wood("WoodDark", "pot_handle"))

    def _geom_args(self, name: str, density: float) -> dict:
        hx, hy, hz = POT_HALF
        t = POT_WALL
        args: dict = {}

        def add(gname: str, loc, size, mat: str, friction=None, condim=None) -> None:
            add_to_dict(
                dic=args,
                geom_types="box",
                geom_locations=tuple(loc),
                geom_quats=(1, 0, 0, 0),
                geom_sizes=np.array(size),
                geom_names=gname,
                geom_rgbas=None,
                geom_materials=mat,
                geom_frictions=friction,
                geom_condims=condim,
                density=density,
            )

        add("base", (0, 0, -hz + t / 2), (hx, hy, t / 2), "pot_body_mat")
        add("wall_xp", (hx - t / 2, 0, 0), (t / 2, hy, hz), "pot_body_mat")
        add("wall_xn", (-hx + t / 2, 0, 0), (t / 2, hy, hz), "pot_body_mat")
        add("wall_yp", (0, hy - t / 2, 0), (hx - t, t / 2, hz), "pot_body_mat")
        add("wall_yn", (0, -hy + t / 2, 0), (hx - t, t / 2, hz), "pot_body_mat")
        bar_y, bar_z = HANDLE_BAR
        z = hz - bar_z / 2
        friction = (self.handle_friction, 0.005, 0.0001)
        for side, tag in ((1, "p"), (-1, "n")):
            bar_center = side * (hy + HANDLE_LENGTH - bar_y / 2)
            add(
                f"handle_{tag}_bar",
                (0, bar_center, z),
                (HANDLE_WIDTH / 2, bar_y / 2, bar_z / 2),
                "pot_handle_mat",
                friction,
                4,
            )
            self.handle_geoms[side].append(f"handle_{tag}_bar")
            arm_len = HANDLE_LENGTH - bar_y
            arm_center = side * (hy + arm_len / 2)
            for sx, sx_tag in ((1, "a"), (-1, "b")):
                gname = f"handle_{tag}_arm{sx_tag}"
                arm_x = sx * (HANDLE_WIDTH / 2 - 0.004)
                add(
                    gname,
                    (arm_x, arm_center, z),
                    (0.004, arm_len / 2, bar_z / 2),
                    "pot_handle_mat",
                    friction,
                    4,
                )
                self.handle_geoms[side].append(gname)
        args.update(
            {
                "name": name,
                "total_size": np.array([hx, hy + HANDLE_LENGTH, hz]),
                "locations_relative_to_center": True,
                "obj_types": "all",
            }
        )
        return args

    @staticmethod
    def handle_offset(side: int) -> np.ndarray:
        """Grasp point (centre of the handle bar) of the +y (side=1) or -y (side=-1) handle, pot frame."""
        if side not in (1, -1):
            raise ValueError(f"handle side must be 1 or -1, got {side!r}")
        return np.array(
            [0.0, side * (POT_HALF[1] + HANDLE_LENGTH - HANDLE_BAR[0] / 2), POT_HALF[2] - HANDLE_BAR[1] / 2]
        )

    @property
    def bottom_offset(self) -> np.ndarray:
        return np.array([0.0, 0.0, -POT_HALF[2]])

    @property
    def top_offset(self) -> np.ndarray:
        return np.array([0.0, 0.0, POT_HALF[2]])

    @property
    def horizontal_radius(self) -> float:
        return float(np.linalg.norm([POT_HALF[0], POT_HALF[1] + HANDLE_LENGTH]))


class StoveObject(CompositeObject):
    """A fixed 0.19 x 0.19 x 0.04 m stove plate with a visual burner disc whose colour shows on/off."""

    def __init__(self, name: str) -> None:
        args: dict = {}
        add_to_dict(
            dic=args,
            geom_types="box",
            geom_locations=(0, 0, 0),
            geom_quats=(1, 0, 0, 0),
            geom_sizes=STOVE_HALF.copy(),
            geom_names="plate",
            geom_rgbas=None,
            geom_materials="stove_plate_mat",
            geom_frictions=(1.0, 0.005, 0.0001),
            density=1000.0,
        )
        add_to_dict(
            dic=args,
            geom_types="cylinder",
            geom_locations=(0, 0, STOVE_HALF[2] + 0.0008),
            geom_quats=(1, 0, 0, 0),
            geom_sizes=np.array([BURNER_RADIUS, 0.001]),
            geom_names="burner",
            geom_rgbas=BURNER_OFF_RGBA.copy(),
            geom_materials=None,
            geom_frictions=None,
            density=1000.0,
        )
        super().__init__(
            name=name,
            total_size=STOVE_HALF.copy(),
            joints=None,
            locations_relative_to_center=True,
            obj_types=["all", "visual"],
            **args,
        )
        self.append_material(_wood("SteelScratched", "stove_plate"))

    @property
    def burner_geom(self) -> str:
        """Full name of the visual burner geom (its rgba shows whether the stove is on)."""
        return f"{self.naming_prefix}burner_vis"


def _button_xml() -> str:
    b, lever, cap = BUTTON_BASE_HALF, BUTTON_LEVER_HALF, BUTTON_CAP_HALF
    hinge_z = 2 * b[2]
    # the stick starts a little above the hinge so that, tilted to +-0.3 rad, it never touches the base
    stick_z = BUTTON_STICK_GAP + lever[2]
    cap_z = BUTTON_STICK_GAP + 2 * lever[2] + cap[2]
    top = hinge_z + cap_z + cap[2]
    return f"""<mujoco model="button">
  <worldbody>
    <body>
      <body name="object">
        <geom name="base" type="box" size="{array_to_string(b)}" pos="0 0 {b[2]}" rgba="0.2 0.2 0.22 1"
              group="0" density="2000" friction="1 0.005 0.0001"/>
        <body name="lever" pos="0 0 {hinge_z}">
          <joint name="hinge" type="hinge" axis="1 0 0" pos="0 0 0" limited="true"
                 range="{-BUTTON_RANGE} {BUTTON_RANGE}" damping="0.02" armature="0.0005"/>
          <geom name="stick" type="box" size="{array_to_string(lever)}" pos="0 0 {stick_z}"
                rgba="0.75 0.75 0.78 1" group="0" density="800" friction="1 0.005 0.0001"/>
          <geom name="cap" type="box" size="{array_to_string(cap)}" pos="0 0 {cap_z}"
                rgba="0.85 0.1 0.1 1" group="0" density="800" friction="1 0.005 0.0001"/>
        </body>
        <body name="memory" pos="0 0 0">
          <inertial pos="0 0 0" mass="0.001" diaginertia="1e-7 1e-7 1e-7"/>
          <joint name="memory" type="slide" axis="1 0 0" limited="false" damping="0"/>
        </body>
      </body>
      <site rgba="0 0 0 0" size="0.005" pos="0 0 0" name="bottom_site"/>
      <site rgba="0 0 0 0" size="0.005" pos="0 0 {top}" name="top_site"/>
      <site rgba="0 0 0 0" size="0.005" pos="{b[0]} {b[1]} 0" name="horizontal_radius_site"/>
    </body>
  </worldbody>
</mujoco>
"""


class ButtonObject(MujocoXMLObject):
    """A fixed base with a lever on a hinge about x (range +-0.3 rad): the stove's on/off switch.

    It also carries a geometry-free body on a horizontal slide joint (``memory_joint``) that feels no force:
    its qpos is a small memory the task writes as a level (0 = the stove was never on, 1 = it was on at some
    point, 2 = cooked: on while the pot with the bread stood on it, 3 = served hot: the cooked pot reached the
    serving region while the stove was still on), so that memory is part of the flat MuJoCo state and survives
    ``get_state``/``reset_to``.

    The MJCF is generated in memory and written to a temporary file only for robosuite's XML parser.
    """

    #: height of the lever cap centre above the table when the lever is upright
    CAP_HEIGHT = 2 * BUTTON_BASE_HALF[2] + BUTTON_STICK_GAP + 2 * BUTTON_LEVER_HALF[2] + BUTTON_CAP_HALF[2]
    #: hinge height above the table
    HINGE_HEIGHT = 2 * BUTTON_BASE_HALF[2]

    def __init__(self, name: str) -> None:
        fd, path = tempfile.mkstemp(prefix="viola_button_", suffix=".xml")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(_button_xml())
            super().__init__(path, name=name, joints=None, obj_type="all", duplicate_collision_geoms=True)
        finally:
            os.remove(path)

    @property
    def hinge_joint(self) -> str:
        """Full name of the hinge joint."""
        return f"{self.naming_prefix}hinge"

    @property
    def memory_joint(self) -> str:
        """Full name of the force-free slide joint used as the stove's "was on" memory."""
        return f"{self.naming_prefix}memory"


def make_bread(name: str) -> BoxObject:
    """The bread: a 0.03 x 0.05 x 0.04 m box with robosuite's bread texture."""
    return BoxObject(
        name=name,
        size=BREAD_HALF.tolist(),
        density=150.0,
        friction=(1.2, 0.005, 0.0001),
        material=CustomMaterial(
            texture="Bread",
            tex_name=f"{name}_tex",
            mat_name=f"{name}_mat",
            tex_attrib={"type": "cube"},
            mat_attrib={"texrepeat": "2 2", "specular": "0.1", "shininess": "0.1"},
        ),
    )


def place_fixture(obj, pos) -> None:
    """Set the (world) position of a fixed object's root body before the model is compiled."""
    obj.get_obj().set("pos", array_to_string(np.asarray(pos, dtype=float)))
