"""`ViolaTableEnv`: the robosuite environment all viola_envs tasks subclass.

The base class builds the shared scene (Panda with its default gripper in front of a 1.0 x 0.8 x 0.05 m
table at offset (-0.2, 0, 0.90)), the `agentview` and `robot0_eye_in_hand` cameras, seeded object
placement, fast offscreen rendering and ground-truth instance boxes. Rendering is done here (not by
robosuite's camera observables) so that it can be switched on and off without rebuilding the model.

Subclass hooks (override in a task class; see `viola_envs.sorting.SortingEnv` for a complete example):

- ``_create_objects(self) -> list[MujocoObject]``: **required**. Build and return the task's objects
  (called once per model build, from `_load_model`). Objects that are randomly placed must have a free
  joint (robosuite's default ``joints="default"``), so that their pose is part of the flat MuJoCo state
  (``get_state``/``reset_to`` and initial-state files rely on this). Fixed fixtures and visual markers
  (``joints=None``) must be given their final position here (``obj.get_obj().set("pos", ...)``) and stay
  put. Store the objects you need later as attributes.
- ``_placements(self) -> list[Placement]``: **required**. The randomised initial poses of the free objects
  for ``self.variant`` (table-frame regions, yaw range, optional base orientation). Called at every reset.
- ``_check_success(self) -> bool``: **required**. Task success at the current state.
- ``_post_step(self) -> None``: optional, called once after every control step (after physics, before
  the reward/success check). Use it for state machines such as the kitchen stove button. Keep any state it
  needs in attributes and reset them in ``_reset_task_state``.
- ``_reset_task_state(self) -> None``: optional, called at every reset after the objects are placed.
- ``restore_task_state(self) -> None``: optional, called after a flat MuJoCo state was loaded
  (`TaskEnv.reset_to`); recompute any Python-side task state from the simulation (e.g. stove on/off from
  the hinge angle) so a restored state behaves like the original.
- ``_marker_names(self) -> set[str]``: optional, names of visual-only objects that must not get a
  ground-truth box (default: every object created with ``obj_type="visual"``).
- ``_extra_object_state(self) -> np.ndarray``: optional, extra entries appended to the privileged
  ``object`` observation vector (e.g. stove state).
- ``SUBGOALS`` (class attribute, tuple of names) and ``subgoal_states(self) -> np.ndarray``: optional, the
  task's stages in the order a solution passes them, and which of them hold now (bool, one per name).
  `TaskEnv` keeps which were ever reached in an episode, and evaluation records them, so a failed episode
  says how far it got. ``held(name)`` and ``lifted(name)`` are the usual first stages.
- class attributes: ``AGENTVIEW_POSE = (pos(3), quat_wxyz(4))`` (default: the Sorting/Stacking pose of
  docs/tasks.md),
  ``HORIZONS = {"canonical": ..., "placement": ..., "distractor": ..., "camera_jitter": ...}``,
  ``TASK_NAME`` (str) and ``N_MAX_BOXES`` (default 16).

Variants are a constructor argument (``variant=...``); ``self.variant`` is set before `_create_objects`
is called, so subclasses may add distractors only for ``variant == "distractor"``.

Useful helpers for subclasses: ``self.table_top_z`` (world z of the table surface), ``table_to_world``,
``body_pos(name)``/``body_quat(name)`` (by object name), ``self.objects`` ({name: object}),
``self.check_contact(geoms_a, geoms_b)`` (robosuite).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
from robosuite.models.arenas import TableArena
from robosuite.models.objects import MujocoObject
from robosuite.models.tasks import ManipulationTask
from robosuite.utils.binding_utils import MjRenderContextOffscreen

from .meshes import DEFAULT_FACE_BUDGET, LowPolyReport, use_low_poly_visuals, validate_render_quality

logger = logging.getLogger(__name__)

# offscreen contexts left by envs that went on rendering in another thread (ViolaTableEnv._release_render_context)
_CONTEXTS_OF_OTHER_THREADS: list[MjRenderContextOffscreen] = []

TABLE_FULL_SIZE = (1.0, 0.8, 0.05)
TABLE_OFFSET = (-0.2, 0.0, 0.90)
TABLE_FRICTION = (0.6, 0.005, 0.0001)
AGENTVIEW_QUAT = (0.63802, 0.30485, 0.30485, 0.63802)
DEFAULT_AGENTVIEW_POSE = ((0.45613, 0.0, 1.35035), AGENTVIEW_QUAT)
CAMERA_NAMES = ("agentview", "robot0_eye_in_hand")
N_JITTER_POSES = 5
#: geom group that "fast" rendering parks the geoms outside a camera's view in while it renders (switched off)
CULL_GROUP = 5
#: subdivisions of primitive geoms in "fast" quality (MuJoCo's defaults: 4 quads per box side, 28 slices,
#: 16 stacks): the table, boxes and bottle cost more triangles than their silhouettes need at these sizes
FAST_PRIMITIVE_QUALITY = {"numquads": 1, "numslices": 16, "numstacks": 8}

Region = tuple[float, float, float, float]  # (x_lo, x_hi, y_lo, y_hi) in the table frame
#: how far (m) above its pose at the episode's start a held object must be to count as lifted (`lifted`)
LIFT_HEIGHT = 0.03


@dataclass
class Placement:
    """Random initial pose of one free-jointed object.

    Attributes:
        name: the object's name (``MujocoObject.name``).
        regions: allowed (x_lo, x_hi, y_lo, y_hi) rectangles in the table frame (world x = -0.2 + x);
            one is chosen uniformly, then the position is uniform inside it.
        yaw: (lo, hi) range of the rotation about world z, uniform.
        base_quat: wxyz orientation applied before the yaw (e.g. a bottle lying on its side).
        z_offset: height of the body origin above the table surface; default: the object's
            ``-bottom_offset[2]`` (resting upright) plus 1 mm.
        footprint: half extents (x, y) of the object's footprint in its yawed frame, used to reject
            overlapping placements; default: the object's bounding box.
    """

    name: str
    regions: Sequence[Region]
    yaw: tuple[float, float] = (0.0, 0.0)
    base_quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    z_offset: float | None = None
    footprint: tuple[float, float] | None = None


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of two wxyz quaternions."""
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


def yaw_quat(yaw: float) -> np.ndarray:
    """wxyz quaternion of a rotation by ``yaw`` about z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def jitter_pose(
    base_pos: Sequence[float], base_quat: Sequence[float], index: int
) -> tuple[np.ndarray, np.ndarray]:
    """Camera-jitter pose ``index mod 5`` (docs/tasks.md):
    quat[2]+0.03, quat[1]+0.03, x+0.05, z-0.05, z+0.05."""
    pos = np.array(base_pos, dtype=np.float64)
    quat = np.array(base_quat, dtype=np.float64)
    k = int(index) % N_JITTER_POSES
    if k == 0:
        quat[2] += 0.03
    elif k == 1:
        quat[1] += 0.03
    elif k == 2:
        pos[0] += 0.05
    elif k == 3:
        pos[2] -= 0.05
    else:
        pos[2] += 0.05
    return pos, quat / np.linalg.norm(quat)


def _rects_overlap(c1, r1, yaw1, c2, r2, yaw2, margin: float) -> bool:
    """Separating-axis test of two yawed rectangles (centre, half extents, yaw), grown by ``margin``."""
    axes = []
    for yaw in (yaw1, yaw2):
        axes += [np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])]
    d = np.asarray(c2) - np.asarray(c1)
    for ax in axes:
        p1 = sum(abs(h) * abs(ax @ u) for h, u in zip(r1, axes[:2]))
        p2 = sum(abs(h) * abs(ax @ u) for h, u in zip(r2, axes[2:]))
        if abs(d @ ax) > p1 + p2 + margin:
            return False
    return True


class ViolaTableEnv(ManipulationEnv):
    """Base robosuite environment of the viola_envs tasks (see the module docstring for the hooks).

    Args:
        variant: one of "canonical", "placement", "distractor", "camera_jitter".
        controller_configs: robosuite composite controller config (see `viola_envs.core`).
        image_size: square image size of both cameras.
        control_freq: control rate in Hz.
        seed: seed of the placement / initial-joint-noise generator (re-seeded by `TaskEnv.reset`).
        render_quality: "fast" (visual meshes over ``face_budget`` faces replaced by decimated copies,
            `viola_envs.meshes`; physics unchanged) or "full" (robosuite's meshes as they are).
        face_budget: faces a visual mesh may keep in "fast" quality.
    """

    TASK_NAME = "base"
    AGENTVIEW_POSE = DEFAULT_AGENTVIEW_POSE
    HORIZONS = {"canonical": 1000, "placement": 1200, "distractor": 1200, "camera_jitter": 1200}
    N_MAX_BOXES = 16
    PLACEMENT_MARGIN = 0.01
    MAX_PLACEMENT_TRIES = 500

    def __init__(
        self,
        variant: str = "canonical",
        controller_configs: dict | None = None,
        image_size: int = 128,
        control_freq: float = 20,
        seed: int | None = None,
        render_quality: str = "fast",
        face_budget: int = DEFAULT_FACE_BUDGET,
    ):
        self.variant = variant
        self.render_quality = validate_render_quality(render_quality)
        self.face_budget = int(face_budget)
        self.low_poly: LowPolyReport | None = None
        self.image_size = int(image_size)
        self.objects: dict[str, MujocoObject] = {}
        self.camera_pose_index: int | None = None
        self._render_sim_id: int | None = None
        # the thread the GL context was made in (see _make_render_current)
        self._render_thread: int | None = None
        self._geom_group: np.ndarray | None = None
        self._seg_lut: np.ndarray | None = None
        self._box_instances: list[str] = []
        self._last_success = False
        super().__init__(
            robots="Panda",
            controller_configs=controller_configs,
            gripper_types="default",
            initialization_noise="default",
            use_camera_obs=False,
            has_renderer=False,
            has_offscreen_renderer=True,
            render_camera=None,
            control_freq=control_freq,
            horizon=max(self.HORIZONS.values()) + 1000,
            ignore_done=True,
            hard_reset=False,
            camera_names=list(CAMERA_NAMES),
            camera_heights=self.image_size,
            camera_widths=self.image_size,
            renderer="mujoco",
            seed=seed,
        )

    # ------------------------------------------------------------------ hooks (override in tasks)
    def _create_objects(self) -> list[MujocoObject]:
        raise NotImplementedError(f"{type(self).__name__} must implement _create_objects()")

    def _placements(self) -> list[Placement]:
        raise NotImplementedError(f"{type(self).__name__} must implement _placements()")

    def _check_success(self) -> bool:
        raise NotImplementedError(f"{type(self).__name__} must implement _check_success()")

    def _post_step(self) -> None:
        """Called once after every control step, before reward/success. Default: nothing."""

    def _reset_task_state(self) -> None:
        """Called at every reset after placement. Default: nothing."""

    def restore_task_state(self) -> None:
        """Called after a flat MuJoCo state was loaded. Default: nothing."""

    def _marker_names(self) -> set[str]:
        return {name for name, obj in self.objects.items() if obj.obj_type == "visual"}

    def _extra_object_state(self) -> np.ndarray:
        return np.zeros(0)

    #: the task's sub-goals, in the order a solution reaches them (see `subgoal_states`)
    SUBGOALS: tuple[str, ...] = ()

    def subgoal_states(self) -> np.ndarray:
        """Which of ``SUBGOALS`` hold at the current state, bool ``(len(SUBGOALS),)``. Default: none."""
        return np.zeros(0, dtype=bool)

    def mark_episode_start(self) -> None:
        """Remember every object's position as the episode's start (`lifted` measures from it); `TaskEnv`
        calls it after each reset and each loaded state."""
        self._start_pos = {name: pos for name, (pos, _) in self.object_poses().items()}

    def held(self, name: str) -> bool:
        """robosuite's grasp check: both finger pads touch object ``name``."""
        return bool(self._check_grasp(gripper=self.robots[0].gripper, object_geoms=self.objects[name]))

    def lifted(self, name: str) -> bool:
        """Object ``name`` is held and at least `LIFT_HEIGHT` above where it was at the episode's start."""
        start = getattr(self, "_start_pos", {}).get(name)
        if start is None or self.body_pos(name)[2] - start[2] < LIFT_HEIGHT:
            return False
        return self.held(name)

    # ------------------------------------------------------------------ model
    @property
    def table_top_z(self) -> float:
        return float(TABLE_OFFSET[2])

    @staticmethod
    def table_to_world(x: float, y: float, z: float | None = None) -> np.ndarray:
        """Table-frame (x, y) to world coordinates (z is world z, default the table surface)."""
        return np.array([TABLE_OFFSET[0] + x, TABLE_OFFSET[1] + y, TABLE_OFFSET[2] if z is None else z])

    def _load_model(self) -> None:
        super()._load_model()
        robot = self.robots[0].robot_model
        robot.set_base_xpos(robot.base_xpos_offset["table"](TABLE_FULL_SIZE[0]))
        arena = TableArena(
            table_full_size=TABLE_FULL_SIZE, table_friction=TABLE_FRICTION, table_offset=TABLE_OFFSET
        )
        arena.set_origin([0, 0, 0])
        pos, quat = self.AGENTVIEW_POSE
        arena.set_camera("agentview", pos=list(pos), quat=list(quat))
        objects = self._create_objects()
        self.objects = {obj.name: obj for obj in objects}
        self.model = ManipulationTask(
            mujoco_arena=arena, mujoco_robots=[r.robot_model for r in self.robots], mujoco_objects=objects
        )
        if self.render_quality == "fast":
            self.low_poly = use_low_poly_visuals(self.model.root, self.face_budget)

    def _setup_references(self) -> None:
        super()._setup_references()
        self._body_ids = {
            name: self.sim.model.body_name2id(obj.root_body) for name, obj in self.objects.items()
        }
        self._agentview_id = self.sim.model.camera_name2id("agentview")
        self._build_seg_lut()

    def _build_seg_lut(self) -> None:
        """Geom id -> ground-truth instance index (objects first, then robot parts); -1 = no box."""
        markers = self._marker_names()
        robot_insts = [self.robots[0].robot_model.name] + [m.name for m in self.robots[0].robot_model.models]
        names = [n for n in self.objects if n not in markers] + robot_insts
        if len(names) > self.N_MAX_BOXES:
            raise ValueError(f"{len(names)} box instances exceed N_MAX_BOXES={self.N_MAX_BOXES}")
        index = {n: i for i, n in enumerate(names)}
        lut = np.full(self.sim.model.ngeom + 1, -1, dtype=np.int64)
        for geom_id, inst in self.model.geom_ids_to_instances.items():
            lut[geom_id] = index.get(inst, -1)
        self._seg_lut = lut
        self._box_instances = names

    # ------------------------------------------------------------------ reset / step
    def _reset_internal(self) -> None:
        super()._reset_internal()
        self._setup_fast_render()
        self._apply_camera_pose()
        if not self.deterministic_reset:
            self._place_objects()
        self.sim.forward()
        self._reset_task_state()
        self._last_success = False

    def _place_objects(self) -> None:
        placements = self._placements()
        for _ in range(self.MAX_PLACEMENT_TRIES):
            poses = [self._sample_pose(p) for p in placements]
            if not self._any_overlap(placements, poses):
                break
        else:
            logger.warning(
                "%s: no overlap-free placement after %d tries", self.TASK_NAME, self.MAX_PLACEMENT_TRIES
            )
        for p, (pos, quat, _) in zip(placements, poses):
            obj = self.objects[p.name]
            self.sim.data.set_joint_qpos(obj.joints[0], np.concatenate([pos, quat]))
            self.sim.data.set_joint_qvel(obj.joints[0], np.zeros(6))

    def _sample_pose(self, p: Placement) -> tuple[np.ndarray, np.ndarray, float]:
        region = p.regions[int(self.rng.integers(len(p.regions)))]
        x = self.rng.uniform(region[0], region[1])
        y = self.rng.uniform(region[2], region[3])
        yaw = float(self.rng.uniform(p.yaw[0], p.yaw[1]))
        obj = self.objects[p.name]
        z_off = p.z_offset if p.z_offset is not None else float(-obj.bottom_offset[2]) + 0.001
        pos = self.table_to_world(x, y, self.table_top_z + z_off)
        quat = quat_mul(yaw_quat(yaw), np.asarray(p.base_quat, dtype=np.float64))
        return pos, quat / np.linalg.norm(quat), yaw

    def _any_overlap(self, placements: list[Placement], poses: list) -> bool:
        rects = []
        for p, (pos, _, yaw) in zip(placements, poses):
            fp = p.footprint
            if fp is None:
                fp = tuple(self.objects[p.name].get_bounding_box_half_size()[:2])
            rects.append((pos[:2], fp, yaw))
        for i in range(len(rects)):
            for j in range(i + 1, len(rects)):
                if _rects_overlap(*rects[i], *rects[j], self.PLACEMENT_MARGIN):
                    return True
        return False

    def _post_action(self, action):
        self._post_step()
        return super()._post_action(action)

    def reward(self, action=None) -> float:
        self._last_success = bool(self._check_success())
        return 1.0 if self._last_success else 0.0

    @property
    def last_success(self) -> bool:
        """Success computed by the last `reward` call (i.e. at the end of the last step)."""
        return self._last_success

    # ------------------------------------------------------------------ cameras
    def set_camera_pose_index(self, index: int | None) -> None:
        """Use camera-jitter pose ``index mod 5`` (None: the task's nominal pose); applied now and on reset."""
        self.camera_pose_index = None if index is None else int(index) % N_JITTER_POSES
        if getattr(self, "sim", None) is not None:
            self._apply_camera_pose()
            self.sim.forward()  # recompute the camera's world pose (data.cam_xpos / cam_xmat)

    def agentview_pose(self) -> tuple[np.ndarray, np.ndarray]:
        pos, quat = self.AGENTVIEW_POSE
        if self.camera_pose_index is None:
            return np.array(pos, dtype=np.float64), np.array(quat, dtype=np.float64)
        return jitter_pose(pos, quat, self.camera_pose_index)

    def _apply_camera_pose(self) -> None:
        pos, quat = self.agentview_pose()
        cid = self.sim.model.camera_name2id("agentview")
        self.sim.model.cam_pos[cid] = pos
        self.sim.model.cam_quat[cid] = quat

    def _setup_fast_render(self) -> None:
        """MSAA off (new context), collision geoms hidden, reflections off; once per MjSim.

        In "fast" quality also: primitives drawn with fewer subdivisions (`FAST_PRIMITIVE_QUALITY`), and the
        group that `_render_camera` parks culled geoms in is switched off."""
        if self._render_sim_id == id(self.sim):
            return
        model = self.sim.model
        model.vis.quality.offsamples = 0
        if self.render_quality == "fast":
            for name, value in FAST_PRIMITIVE_QUALITY.items():
                setattr(model.vis.quality, name, value)
            if np.any(model.light_castshadow):
                raise RuntimeError(
                    "frustum culling assumes no light casts shadows; use render_quality='full'"
                )
            if np.any(model.geom_group == CULL_GROUP):
                raise RuntimeError(
                    f"{self.TASK_NAME}: geom group {CULL_GROUP} is reserved for frustum culling"
                )
        model.vis.global_.offwidth = max(self.image_size, 64)
        model.vis.global_.offheight = max(self.image_size, 64)
        self._release_render_context()
        ctx = MjRenderContextOffscreen(self.sim, device_id=-1)
        ctx.vopt.geomgroup[0] = 0
        ctx.vopt.geomgroup[1] = 1
        ctx.vopt.geomgroup[CULL_GROUP] = 0
        ctx.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._render_sim_id = id(self.sim)
        self._render_thread = threading.get_ident()
        self._geom_group = np.array(model.geom_group)

    def _outside_view(self, camera_id: int) -> np.ndarray:
        """(ngeom,) bool: geoms whose bounding sphere lies wholly outside the camera's view frustum.

        Conservative (a sphere that touches the frustum is kept), so culling them does not change a pixel
        while no light casts shadows and reflections are off (both hold for these scenes). Planes (rbound 0)
        are never culled."""
        model, data = self.sim.model._model, self.sim.data._data
        rot = data.cam_xmat[camera_id].reshape(3, 3)
        local = (data.geom_xpos - data.cam_xpos[camera_id]) @ rot  # camera frame: looks along -z, y up
        depth = -local[:, 2]
        tan_y = np.tan(np.deg2rad(model.cam_fovy[camera_id]) / 2)  # square images: same half-angle in x
        radius = model.geom_rbound
        side = (np.abs(local[:, :2]) - depth[:, None] * tan_y) / np.sqrt(1 + tan_y**2)
        behind = depth < model.vis.map.znear * model.stat.extent - radius
        return (np.any(side > radius[:, None], axis=1) | behind) & (radius > 0)

    def _render_camera(self, camera: str, segmentation: bool = False) -> np.ndarray:
        """One upright frame of ``camera``; in "fast" quality, geoms outside its view are not drawn."""
        s = self.image_size
        if self.render_quality != "fast":
            return self.sim.render(s, s, camera_name=camera, segmentation=segmentation)[::-1]
        model = self.sim.model._model
        culled = self._outside_view(self.sim.model.camera_name2id(camera))
        model.geom_group[culled] = CULL_GROUP
        try:
            return self.sim.render(s, s, camera_name=camera, segmentation=segmentation)[::-1]
        finally:
            model.geom_group[:] = self._geom_group

    def _release_render_context(self) -> None:
        """Drop the sim's offscreen context, before a new one is made or the sim is destroyed.

        robosuite's ``MjRenderContext.__del__`` runs ``mjr_freeContext``, which deletes the GL objects of
        whatever context is current in the calling thread, by number, and then ``eglReleaseThread``. So a
        context made in this thread is made current before it goes (else it would free another env's buffers,
        or the new context's if that was made first). A context made in another thread is current there and
        cannot be made current here (EGL_BAD_ACCESS), so it is not freed at all: it is kept in
        ``_CONTEXTS_OF_OTHER_THREADS`` until the process ends (one per env and change of thread, as in a Ray
        actor that builds its env in one thread and steps it in another)."""
        old = self.sim._render_context_offscreen
        if old is None:
            return
        self.sim._render_context_offscreen = None
        if self._render_thread in (None, threading.get_ident()):
            old.gl_ctx.make_current()
        else:
            _CONTEXTS_OF_OTHER_THREADS.append(old)
        del old  # the last reference of a context of this thread: freed here, with its own GL objects current

    def _destroy_sim(self) -> None:
        """robosuite's, after this env's GL context is released as it should be: freed by robosuite with
        another env's context current, it would delete that env's buffers (its next frames black)."""
        if self.sim is not None:
            self._release_render_context()
        super()._destroy_sim()

    def _make_render_current(self) -> None:
        """Make this env's GL context current before rendering. robosuite's ``MjRenderContext.render`` does not,
        so with two envs in one process (or after a second env was built and closed, e.g. by a state-size check)
        the other context would be current and the frames would be garbage. A GL context is current in one
        thread at a time, so an env rendering from another thread than before gets a new context there (e.g. in
        a Ray actor with concurrency groups, as TorchRL's RayCollector makes them: built in the actor's main
        thread, stepped in another; reusing the old context fails with EGL_BAD_ACCESS), and the old one is
        left alone (:meth:`_release_render_context`)."""
        if self.sim._render_context_offscreen is None or self._render_thread != threading.get_ident():
            self._render_sim_id = None
            self._setup_fast_render()
        self.sim._render_context_offscreen.gl_ctx.make_current()

    def render_images(self) -> dict[str, np.ndarray]:
        """Upright (H, W, 3) uint8 images of both cameras at the current state."""
        self._make_render_current()
        return {f"{cam}_image": np.ascontiguousarray(self._render_camera(cam)) for cam in CAMERA_NAMES}

    def render_gt_boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground-truth agentview boxes: (N_MAX_BOXES, 4) float32 XYXY pixels and (N_MAX_BOXES,) bool."""
        self._make_render_current()
        seg = self._render_camera("agentview", segmentation=True)
        geom = np.where(seg[..., 0] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 1], -1)
        inst = self._seg_lut[geom]  # geom -1 -> last entry (-1)
        boxes = np.zeros((self.N_MAX_BOXES, 4), dtype=np.float32)
        valid = np.zeros(self.N_MAX_BOXES, dtype=bool)
        for k in np.unique(inst[inst >= 0]):
            rows, cols = np.nonzero(inst == k)
            boxes[k] = (cols.min(), rows.min(), cols.max() + 1, rows.max() + 1)
            valid[k] = True
        return boxes, valid

    @property
    def box_instance_names(self) -> list[str]:
        """Names of the ground-truth box slots (index i of `render_gt_boxes`)."""
        return list(self._box_instances)

    # ------------------------------------------------------------------ privileged state
    def body_pos(self, name: str) -> np.ndarray:
        return np.array(self.sim.data.body_xpos[self._body_ids[name]])

    def body_quat(self, name: str) -> np.ndarray:
        """wxyz world orientation of the object's root body."""
        return np.array(self.sim.data.body_xquat[self._body_ids[name]])

    def object_poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """{name: (pos(3), quat_wxyz(4))} of every non-marker object."""
        markers = self._marker_names()
        return {n: (self.body_pos(n), self.body_quat(n)) for n in self.objects if n not in markers}

    def object_state(self) -> np.ndarray:
        """Privileged object vector: per object pos(3) + quat xyzw(4), then `_extra_object_state()`."""
        parts = []
        for pos, quat in self.object_poses().values():
            parts += [pos, quat[[1, 2, 3, 0]]]
        parts.append(np.asarray(self._extra_object_state(), dtype=np.float64).ravel())
        return np.concatenate(parts) if parts else np.zeros(0)
