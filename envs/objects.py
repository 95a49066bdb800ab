"""The project's MJCF objects, built from robosuite primitives and composites with textures.

All sizes are full sizes in metres unless a name says ``half``. The grocery boxes are long along their
local x axis and narrow along local y: with the default Panda gripper orientation the fingers close along
world y, so a box yawed by up to +-pi/6 is never wider than 0.08 m across the grasp.
"""

from __future__ import annotations

from robosuite.models.objects import BoxObject, CylinderObject
from robosuite.models.objects.composite import Bin
from robosuite.utils.mjcf_utils import CustomMaterial

# half sizes (x, y, z)
BOX_A_HALF = (0.032, 0.021, 0.022)  # "cream cheese": white/cream, chunky
BOX_B_HALF = (0.038, 0.018, 0.016)  # "butter": yellow, long and flat
DISTRACTOR_BOX_HALF = (0.03, 0.024, 0.035)
BIN_SIZE = (0.15, 0.15, 0.10)
BIN_WALL = 0.01
BOTTLE_RADIUS = 0.028
BOTTLE_HALF_LENGTH = 0.075
CUBE_HALF = 0.02
BOX_DENSITY = 300.0


def make_material(
    name: str, texture: str, rgba: tuple[float, float, float, float] | None = None
) -> CustomMaterial:
    """A robosuite `CustomMaterial` named ``name`` from a robosuite texture name (e.g. "WoodLight")."""
    mat_attrib = {"texrepeat": "1 1", "specular": "0.2", "shininess": "0.1"}
    if rgba is not None:
        mat_attrib["rgba"] = " ".join(str(v) for v in rgba)
    return CustomMaterial(
        texture=texture,
        tex_name=f"{name}_tex",
        mat_name=f"{name}_mat",
        tex_attrib={"type": "cube"},
        mat_attrib=mat_attrib,
    )


def cream_cheese_box(name: str = "cream_cheese", density: float = BOX_DENSITY) -> BoxObject:
    """Grocery box A: cream-white with a blue tint, 0.064 x 0.042 x 0.044 m."""
    return BoxObject(
        name=name,
        size=BOX_A_HALF,
        rgba=(0.85, 0.9, 1.0, 1.0),
        material=make_material(name, "PlasterCream", rgba=(0.75, 0.85, 1.0, 1.0)),
        density=density,
        friction=(1.5, 0.01, 0.0001),
    )


def butter_box(name: str = "butter", density: float = BOX_DENSITY) -> BoxObject:
    """Grocery box B: yellow, 0.076 x 0.036 x 0.032 m."""
    return BoxObject(
        name=name,
        size=BOX_B_HALF,
        rgba=(1.0, 0.85, 0.2, 1.0),
        material=make_material(name, "PlasterYellow", rgba=(1.0, 0.9, 0.3, 1.0)),
        density=density,
        friction=(1.5, 0.01, 0.0001),
    )


def distractor_box(name: str = "distractor_box") -> BoxObject:
    """A further grocery-like box (red), 0.06 x 0.048 x 0.07 m."""
    return BoxObject(
        name=name,
        size=DISTRACTOR_BOX_HALF,
        rgba=(0.8, 0.2, 0.15, 1.0),
        material=make_material(name, "WoodRed"),
        density=BOX_DENSITY,
    )


def open_bin(name: str = "bin") -> Bin:
    """Open bin 0.15 x 0.15 x 0.10 m, wall 0.01 m, opaque dark-wood walls, heavy so pushes barely move it."""
    return Bin(
        name=name,
        bin_size=BIN_SIZE,
        wall_thickness=BIN_WALL,
        transparent_walls=False,
        density=3000.0,
        friction=(1.0, 0.005, 0.0001),
    )


def bottle(name: str = "bottle") -> CylinderObject:
    """A green glass-like bottle; its axis is local z (place it with a base quaternion to lie down)."""
    return CylinderObject(
        name=name,
        size=(BOTTLE_RADIUS, BOTTLE_HALF_LENGTH),
        rgba=(0.2, 0.6, 0.3, 1.0),
        material=make_material(name, "Glass", rgba=(0.3, 0.8, 0.4, 1.0)),
        density=400.0,
        friction=(1.0, 0.01, 0.001),
    )


def wood_cube(name: str, dark: bool = False) -> BoxObject:
    """A 0.04 m cube of light (default) or dark wood."""
    return BoxObject(
        name=name,
        size=(CUBE_HALF, CUBE_HALF, CUBE_HALF),
        rgba=(0.4, 0.25, 0.1, 1.0) if dark else (0.9, 0.75, 0.5, 1.0),
        material=make_material(name, "WoodDark" if dark else "WoodLight"),
        density=400.0,
    )


def region_marker(
    name: str, size_xy: tuple[float, float], rgba: tuple[float, float, float, float] = (0.2, 0.4, 0.9, 0.35)
) -> BoxObject:
    """Visual-only (no collision, no joint) flat rectangle of full size ``size_xy`` marking a table region.

    Set its position with ``marker.get_obj().set("pos", "x y z")`` before the model is built.
    """
    return BoxObject(
        name=name,
        size=(size_xy[0] / 2, size_xy[1] / 2, 0.0005),
        rgba=rgba,
        obj_type="visual",
        joints=None,
    )
