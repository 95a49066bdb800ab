"""Randomised table-top scenes for pretraining the class-agnostic region proposal network.

Each scene is a Panda arm (random joint pose and gripper opening) at a table with a random set of objects
from robosuite's object library (primitive boxes/cylinders/balls/capsules/cones, xml objects such as bottles,
cans, bread, milk, cereal, lemons, nuts, hammers, plates) and procedurally made composites (bins, pots with
handles, hollow cylinders, flat plates), with random sizes, colours, textures, lighting and camera poses near
the tasks' ``agentview`` view. Ground-truth boxes come from an element (geom id) segmentation render mapped to
instances: one per object, one for the arm, one for the gripper, one for the mount (as robosuite's
``geom_ids_to_instances`` splits the robot).

The three tasks' own object layouts are never used: objects are placed anywhere on the table, in random
numbers, and this module does not import the task definitions.

The model is compiled from robosuite's MJCF pieces and rendered with ``mujoco.Renderer`` directly (no
controller, no physics stepping: poses are set and ``mj_forward`` is called), with the fast-rendering
settings of the project (no MSAA, no reflections, collision geoms hidden). numpy only, no torch.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

logger = logging.getLogger(__name__)

TABLE_SIZE = (1.0, 0.8, 0.05)
TABLE_OFFSET = (-0.2, 0.0, 0.90)
# agentview poses of the tasks (Sorting/Stacking and Kitchen): pos, quat wxyz
CAMERA_POSES = (
    ((0.45613, 0.0, 1.35035), (0.63802, 0.30485, 0.30485, 0.63802)),
    ((0.53861, 0.0, 1.49035), (0.63802, 0.30485, 0.30485, 0.63802)),
)
_ARM_HOME = np.array([0, np.pi / 16.0, 0.00, -np.pi / 2.0 - np.pi / 3.0, 0.00, np.pi - 0.2, np.pi / 4])
# robosuite textures that tile as cube textures (the label images of bread/can/cereal/lemon do not)
_CUBE_TEXTURES = (
    "WoodRed",
    "WoodGreen",
    "WoodBlue",
    "WoodLight",
    "WoodDark",
    "WoodTiles",
    "WoodPanels",
    "WoodgrainGray",
    "PlasterCream",
    "PlasterPink",
    "PlasterYellow",
    "PlasterGray",
    "PlasterWhite",
    "BricksWhite",
    "Metal",
    "SteelBrushed",
    "SteelScratched",
    "Brass",
    "Ceramic",
    "Clay",
    "Dirt",
    "Glass",
    "FeltGray",
)
_XML_OBJECTS = (
    "BottleObject",
    "CanObject",
    "BreadObject",
    "MilkObject",
    "CerealObject",
    "LemonObject",
    "RoundNutObject",
    "SquareNutObject",
    "PlateWithHoleObject",
)


@dataclass
class SceneConfig:
    """Sizes of the randomisation. Defaults fit 128 px frames of the tasks' workspace view."""

    image_size: int = 128
    min_objects: int = 2
    max_objects: int = 9
    objects_per_build: int = 12
    frames_per_build: int = 40
    min_box_pixels: int = 12
    camera_pos_noise: float = 0.06
    camera_rot_noise_deg: float = 5.0
    arm_joint_noise: float = 0.4
    #: probability that an object is drawn from the small / fixture-like set (:func:`small_object`); 0 keeps
    #: the original object mix and random stream exactly
    small_object_frac: float = 0.0


def _random_material(rng: np.random.Generator, tag: str):
    from robosuite.utils.mjcf_utils import CustomMaterial

    tex = str(rng.choice(_CUBE_TEXTURES))
    return CustomMaterial(
        texture=tex,
        tex_name=f"tex_{tag}",
        mat_name=f"mat_{tag}",
        tex_attrib={"type": "cube"},
        mat_attrib={"texrepeat": "1 1", "specular": "0.3", "shininess": "0.1"},
    )


def _random_rgba(rng: np.random.Generator) -> list[float]:
    return [*rng.uniform(0.05, 1.0, size=3).tolist(), 1.0]


def _primitive(kind: str, name: str, rng: np.random.Generator):
    from robosuite.models import objects as O

    mat = _random_material(rng, name) if rng.random() < 0.5 else None
    kw = dict(name=name, rgba=_random_rgba(rng), material=mat)
    if kind == "box":
        return O.BoxObject(size=rng.uniform([0.012, 0.012, 0.012], [0.06, 0.06, 0.05]).tolist(), **kw)
    if kind == "plate":  # flat fixture-like boxes (stove plates, regions)
        return O.BoxObject(size=rng.uniform([0.04, 0.04, 0.003], [0.11, 0.11, 0.02]).tolist(), **kw)
    if kind == "cylinder":
        return O.CylinderObject(size=rng.uniform([0.012, 0.012], [0.045, 0.06]).tolist(), **kw)
    if kind == "ball":
        return O.BallObject(size=[float(rng.uniform(0.012, 0.04))], **kw)
    if kind == "capsule":
        return O.CapsuleObject(size=rng.uniform([0.01, 0.01], [0.03, 0.04]).tolist(), **kw)
    return O.ConeObject(
        name=name,
        outer_radius=float(rng.uniform(0.02, 0.05)),
        height=float(rng.uniform(0.03, 0.08)),
        rgba=_random_rgba(rng),
        material=mat,
    )


def _composite(kind: str, name: str, rng: np.random.Generator):
    from robosuite.models import objects as O
    from robosuite.models.objects.composite import Bin

    if kind == "bin":
        s = rng.uniform([0.08, 0.08, 0.04], [0.2, 0.2, 0.12])
        return Bin(
            name=name,
            bin_size=tuple(s),
            wall_thickness=0.01,
            transparent_walls=False,
            use_texture=False,
            rgba=tuple(_random_rgba(rng)),
        )
    if kind == "pot":
        h = rng.uniform([0.035, 0.04, 0.02], [0.06, 0.06, 0.04])
        return O.PotWithHandlesObject(
            name=name,
            body_half_size=tuple(h),
            handle_radius=0.008,
            handle_length=float(h[0] * 1.4),
            handle_width=float(h[0] * 1.2),
            use_texture=False,
            rgba_body=_random_rgba(rng),
            rgba_handle_0=_random_rgba(rng),
            rgba_handle_1=_random_rgba(rng),
        )
    r = float(rng.uniform(0.025, 0.05))
    return O.HollowCylinderObject(
        name=name,
        outer_radius=r,
        inner_radius=r * 0.75,
        height=float(rng.uniform(0.02, 0.07)),
        rgba=_random_rgba(rng),
    )


SMALL_KINDS = ("small_box", "loaf", "lever", "button", "flat_plate", "small_ball", "small_cylinder")


def small_object(kind: str, name: str, rng: np.random.Generator):
    """Small and fixture-like primitives (sizes are half-extents in m): small cubes and loaves, thin levers and
    handles, flat buttons and knobs, thin flat plates, small balls and cylinders. At the tasks' camera distance
    these are about 5-25 px in a 128 px frame."""
    from robosuite.models import objects as O

    mat = _random_material(rng, name) if rng.random() < 0.5 else None
    kw = dict(name=name, rgba=_random_rgba(rng), material=mat)
    if kind == "small_box":
        return O.BoxObject(size=rng.uniform([0.006, 0.006, 0.006], [0.02, 0.02, 0.02]).tolist(), **kw)
    if kind == "loaf":
        return O.BoxObject(size=rng.uniform([0.012, 0.006, 0.006], [0.03, 0.014, 0.014]).tolist(), **kw)
    if kind == "lever":
        return O.BoxObject(size=rng.uniform([0.003, 0.012, 0.003], [0.01, 0.04, 0.012]).tolist(), **kw)
    if kind == "button":
        return O.CylinderObject(size=rng.uniform([0.008, 0.003], [0.028, 0.014]).tolist(), **kw)
    if kind == "flat_plate":
        return O.BoxObject(size=rng.uniform([0.015, 0.015, 0.002], [0.06, 0.06, 0.006]).tolist(), **kw)
    if kind == "small_ball":
        return O.BallObject(size=[float(rng.uniform(0.007, 0.016))], **kw)
    return O.CylinderObject(size=rng.uniform([0.006, 0.008], [0.016, 0.03]).tolist(), **kw)


def random_object(name: str, rng: np.random.Generator, small_frac: float = 0.0):
    """One random robosuite object: with probability ``small_frac`` a small / fixture-like one
    (:func:`small_object`), else a primitive, xml or composite object."""
    from robosuite.models import objects as O

    if small_frac > 0 and rng.random() < small_frac:
        return small_object(str(rng.choice(SMALL_KINDS)), name, rng)
    group = rng.choice(["primitive", "xml", "composite"], p=[0.55, 0.3, 0.15])
    if group == "xml":
        return getattr(O, str(rng.choice(_XML_OBJECTS)))(name=name)
    if group == "composite":
        return _composite(str(rng.choice(["bin", "pot", "hollow"])), name, rng)
    kind = rng.choice(["box", "box", "plate", "cylinder", "ball", "capsule", "cone"])
    return _primitive(str(kind), name, rng)


def _build_model(objects: list) -> mujoco.MjModel:
    from robosuite.models.arenas import TableArena
    from robosuite.models.bases import robot_base_factory
    from robosuite.models.grippers import gripper_factory
    from robosuite.models.robots import create_robot
    from robosuite.models.tasks import ManipulationTask

    robot = create_robot("Panda", idn=0)
    robot.add_base(base=robot_base_factory(robot.default_base, idn=0))
    robot.add_gripper(gripper_factory("PandaGripper", idn="0_right"), robot.eef_name["right"])
    robot.set_base_xpos(robot.base_xpos_offset["table"](TABLE_SIZE[0]))
    arena = TableArena(table_full_size=TABLE_SIZE, table_offset=TABLE_OFFSET)
    arena.set_origin([0, 0, 0])
    task = ManipulationTask(mujoco_arena=arena, mujoco_robots=[robot], mujoco_objects=objects)
    model = task.get_model(mode="mujoco")
    model.vis.quality.offsamples = 0  # no MSAA (must be set before the render context is made)
    return model


def instance_table(model: mujoco.MjModel, object_names: list[str]) -> tuple[np.ndarray, list[str]]:
    """Map geom id -> instance index (0 = background): one per object, the arm, the gripper and the mount.

    The robot split follows robosuite's ``geom_ids_to_instances`` (which the tasks' ground truth uses): the arm
    (``robot0_*``) is one instance, the gripper (``gripper0_*``) another, the mount (``fixed_mount0_*``) a third.
    """
    robot_parts = {"robot0_": "robot", "gripper0_": "gripper", "fixed_mount0_": "mount"}
    names = list(object_names) + list(robot_parts.values())
    index = {n: i + 1 for i, n in enumerate(names)}
    table = np.zeros(model.ngeom + 1, dtype=np.int32)
    for g in range(model.ngeom):
        body = model.geom_bodyid[g]
        root = model.body(model.body_rootid[body]).name
        bname = model.body(body).name
        owner = next((n for n in object_names if root.startswith(n + "_")), None)
        if owner is None:
            owner = next((v for k, v in robot_parts.items() if bname.startswith(k)), None)
        if owner is not None:
            table[g] = index[owner]
    return table, names


def boxes_from_instances(inst: np.ndarray, min_pixels: int = 12) -> np.ndarray:
    """Tight XYXY pixel boxes (x0, y0, x1 + 1, y1 + 1) of every instance id > 0 with enough pixels."""
    ids = np.unique(inst)
    out = []
    for i in ids[ids > 0]:
        ys, xs = np.nonzero(inst == i)
        if ys.size < min_pixels:
            continue
        out.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
    return np.asarray(out, dtype=np.float32).reshape(-1, 4)


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def _small_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = np.deg2rad(rng.uniform(0, max_deg)) / 2
    return np.array([np.cos(ang), *(np.sin(ang) * axis)])


class RandomSceneGenerator:
    """Yields (image (H, W, 3) uint8, boxes (n, 4) float32 XYXY pixels) of random scenes.

    A new set of objects (and so a new MuJoCo model) is built every ``frames_per_build`` frames; within a build,
    every frame re-draws which objects are on the table, their poses, colours, lighting, camera, robot pose.
    """

    def __init__(self, seed: int = 0, config: SceneConfig | None = None):
        self.cfg = config or SceneConfig()
        self.rng = np.random.default_rng(seed)
        self._frames_left = 0
        self._builds = 0
        self._renderer: mujoco.Renderer | None = None

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def _new_build(self) -> None:
        self.close()
        n = self.cfg.objects_per_build
        frac = self.cfg.small_object_frac
        self.objects = [random_object(f"o{self._builds}_{i}", self.rng, frac) for i in range(n)]
        self.model = _build_model(self.objects)
        self.data = mujoco.MjData(self.model)
        size = self.cfg.image_size
        self._renderer = mujoco.Renderer(self.model, size, size)
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[0] = 0  # hide collision geoms
        self._inst, _ = instance_table(self.model, [o.name for o in self.objects])
        self._cam = self.model.camera("agentview").id
        self._obj_slot = [self._pose_slot(o) for o in self.objects]
        self._base = dict(
            mat_rgba=self.model.mat_rgba.copy(),
            geom_rgba=self.model.geom_rgba.copy(),
            light_diffuse=self.model.light_diffuse.copy(),
            light_pos=self.model.light_pos.copy(),
        )
        self._arm_qadr = [
            self.model.jnt_qposadr[self.model.joint(f"robot0_joint{i}").id] for i in range(1, 8)
        ]
        self._fing_qadr = [
            self.model.jnt_qposadr[self.model.joint(f"gripper0_right_finger_joint{i}").id] for i in (1, 2)
        ]
        self._builds += 1
        self._frames_left = self.cfg.frames_per_build

    def _pose_slot(self, obj) -> tuple[str, int]:
        """Where an object's pose lives: its free joint's qpos address, or (no joint) its root body."""
        if obj.joints:
            return "qpos", int(self.model.jnt_qposadr[self.model.joint(obj.joints[0]).id])
        return "body", int(self.model.body(obj.root_body).id)

    def _set_pose(self, i: int, pos, quat) -> None:
        kind, a = self._obj_slot[i]
        if kind == "qpos":
            self.data.qpos[a : a + 3] = pos
            self.data.qpos[a + 3 : a + 7] = quat
        else:
            self.model.body_pos[a] = pos
            self.model.body_quat[a] = quat

    def _randomise_look(self) -> None:
        m, rng = self.model, self.rng
        pos, quat = CAMERA_POSES[rng.integers(len(CAMERA_POSES))]
        m.cam_pos[self._cam] = np.asarray(pos) + rng.uniform(-1, 1, 3) * self.cfg.camera_pos_noise
        m.cam_quat[self._cam] = _quat_mul(
            _small_rotation(rng, self.cfg.camera_rot_noise_deg), np.asarray(quat)
        )
        m.cam_fovy[self._cam] = rng.uniform(40, 50)
        lo, hi = (0.85, 1.15) if rng.random() < 0.4 else (0.5, 1.4)  # sometimes close to the default look
        tint = rng.uniform(lo, hi, size=(m.nmat, 3))
        m.mat_rgba[:, :3] = np.clip(self._base["mat_rgba"][:, :3] * tint, 0, 1)
        # MuJoCo lets a non-default geom rgba override the material colour: tint only geoms without material
        bare = m.geom_matid < 0
        g_tint = rng.uniform(lo, hi, (int(bare.sum()), 3))
        m.geom_rgba[bare, :3] = np.clip(self._base["geom_rgba"][bare, :3] * g_tint, 0, 1)
        if m.nlight:
            m.light_diffuse[:] = np.clip(self._base["light_diffuse"] * rng.uniform(0.4, 1.5), 0, 1.5)
            m.light_pos[:] = self._base["light_pos"] + rng.uniform(-1.0, 1.0, size=m.light_pos.shape)
        m.vis.headlight.ambient[:] = rng.uniform(0.05, 0.4)
        m.vis.headlight.diffuse[:] = rng.uniform(0.2, 0.8)

    def _place_objects(self) -> None:
        rng = self.rng
        n_on = int(rng.integers(self.cfg.min_objects, min(self.cfg.max_objects, len(self.objects)) + 1))
        on = set(rng.choice(len(self.objects), size=n_on, replace=False).tolist())
        placed: list[tuple[float, float, float, float]] = []  # x, y, r, top z
        top = TABLE_OFFSET[2]
        for i, obj in enumerate(self.objects):
            if i not in on:
                self._set_pose(i, (5.0 + i, 5.0, 0.0), (1.0, 0.0, 0.0, 0.0))  # parked out of view
                continue
            r = float(obj.horizontal_radius)
            z = top - float(obj.bottom_offset[2])
            yaw = rng.uniform(-np.pi, np.pi)
            q = np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
            if placed and rng.random() < 0.2:  # stack on a previous object
                px, py, _, pz = placed[int(rng.integers(len(placed)))]
                x, y, z = (
                    px + rng.uniform(-0.01, 0.01),
                    py + rng.uniform(-0.01, 0.01),
                    pz - float(obj.bottom_offset[2]),
                )
            else:
                for _ in range(20):
                    x, y = rng.uniform(-0.45, 0.22), rng.uniform(-0.33, 0.33)
                    if all(np.hypot(x - px, y - py) > 0.8 * (r + pr) for px, py, pr, _ in placed):
                        break
            self._set_pose(i, (x, y, z), q)
            placed.append((x, y, r, z + float(obj.top_offset[2])))

    def _pose_robot(self) -> None:
        rng, d = self.rng, self.data
        q = _ARM_HOME + rng.uniform(-1, 1, 7) * self.cfg.arm_joint_noise
        # shoulder forward / elbow open: reach over the table as the tasks' arms do
        q[1] += rng.uniform(-0.2, 0.9) * (rng.random() < 0.7)
        q[3] += rng.uniform(-0.2, 1.1) * (rng.random() < 0.7)
        d.qpos[self._arm_qadr] = q
        w = rng.uniform(0.0, 0.04)
        d.qpos[self._fing_qadr] = (w, -w)

    def sample(self) -> tuple[np.ndarray, np.ndarray]:
        """One frame and its ground-truth boxes."""
        if self._frames_left <= 0:
            self._new_build()
        self._frames_left -= 1
        self._randomise_look()
        self._place_objects()
        self._pose_robot()
        mujoco.mj_forward(self.model, self.data)
        r = self._renderer
        r.update_scene(self.data, camera=self._cam, scene_option=self._opt)
        r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        image = r.render().copy()
        r.enable_segmentation_rendering()
        r.update_scene(self.data, camera=self._cam, scene_option=self._opt)
        seg = r.render()
        r.disable_segmentation_rendering()
        geom = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
        inst = self._inst[np.clip(geom, -1, self.model.ngeom - 1)]
        inst[geom < 0] = 0
        return image, boxes_from_instances(inst, self.cfg.min_box_pixels)
