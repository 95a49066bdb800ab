"""Scripted experts with privileged state, for generating demonstrations.

Reusable primitives (the kitchen expert builds on them):

- `Waypoint(target, gripper, tol=0.01, hold=0, max_steps=150, gain=None)`: drive the end effector to
  ``target`` (a world position, or a zero-argument callable returning one, evaluated every step) with the
  gripper command ``gripper`` (-1 open, +1 closed); the waypoint is reached when the position error is below
  ``tol``, then it is held for ``hold`` more steps; after ``max_steps`` it is given up on (moved past).
- `WaypointFollower(waypoints, gain=12.0, max_action=1.0)`: runs a list of waypoints;
  ``step(eef_pos) -> (dxyz action in [-1, 1]^3, gripper)``, ``done``, ``index`` (current waypoint).
  Proportional control: ``action = clip(gain * (target - eef), -max_action, max_action)``.
- `PickAndPlace(object_pos, place_pos, table_z, ...)`: a phase machine (approach above, descend, close,
  lift, move above the goal, lower, release, retreat) built on `WaypointFollower`. While carrying, the goal
  is corrected by the measured object-to-gripper offset, and a failed grasp (object not lifted) restarts
  the pick. ``step(eef_pos) -> (dxyz, gripper)``, ``done``.
- `ScriptedExpert(env, primitives, noise=0.0, seed=None)`: runs primitives in sequence and writes actions
  in the env's action space (4-D OSC_POSITION, or 7-D OSC_POSE with zero rotation); ``reset()``,
  ``act(obs)``. Subclass it and implement ``_build()`` (called by ``reset``) returning the primitives.
- `to_action(dxyz, gripper, action_dim)`: pack a 4-D or 7-D action.

`make_expert(env, noise=0.0, seed=None)` returns the expert of ``env.task`` (kitchen:
`viola_envs.kitchen_expert.KitchenExpert`, imported lazily).
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

logger = logging.getLogger(__name__)

Target = np.ndarray | Callable[[], np.ndarray]
OPEN, CLOSED = -1.0, 1.0


def to_action(dxyz: np.ndarray, gripper: float, action_dim: int) -> np.ndarray:
    """A 4-D (dx, dy, dz, gripper) or 7-D (dx, dy, dz, 0, 0, 0, gripper) action, float64."""
    if action_dim == 4:
        return np.concatenate([dxyz, [gripper]])
    if action_dim == 7:
        return np.concatenate([dxyz, np.zeros(3), [gripper]])
    raise ValueError(f"scripted experts support 4-D or 7-D actions, got action_dim={action_dim}")


@dataclass
class Waypoint:
    """See the module docstring."""

    target: Target
    gripper: float
    tol: float = 0.01
    hold: int = 0
    max_steps: int = 150
    gain: float | None = None

    def position(self) -> np.ndarray:
        return np.asarray(self.target() if callable(self.target) else self.target, dtype=np.float64)


class WaypointFollower:
    """Proportional end-effector control through a list of `Waypoint`s."""

    def __init__(self, waypoints: Sequence[Waypoint], gain: float = 12.0, max_action: float = 1.0):
        self.waypoints = list(waypoints)
        self.gain = gain
        self.max_action = max_action
        self.index = 0
        self._steps = 0
        self._held = 0
        self._reached = False

    @property
    def done(self) -> bool:
        return self.index >= len(self.waypoints)

    def _advance(self) -> None:
        self.index += 1
        self._steps = 0
        self._held = 0
        self._reached = False

    def step(self, eef_pos: np.ndarray) -> tuple[np.ndarray, float]:
        if self.done:
            return np.zeros(3), self.waypoints[-1].gripper if self.waypoints else OPEN
        wp = self.waypoints[self.index]
        err = wp.position() - eef_pos
        self._steps += 1
        if np.linalg.norm(err) < wp.tol:
            self._reached = True
        if self._reached:
            self._held += 1
        gain = wp.gain if wp.gain is not None else self.gain
        action = np.clip(gain * err, -self.max_action, self.max_action)
        gripper = wp.gripper
        if (self._reached and self._held > wp.hold) or self._steps >= wp.max_steps:
            if not self._reached:
                logger.debug(
                    "waypoint %d not reached after %d steps (error %.3f)",
                    self.index,
                    self._steps,
                    np.linalg.norm(err),
                )
            self._advance()
        return action, gripper


class PickAndPlace:
    """Pick an object and release it so that its centre lands on ``place_pos()`` (see module docstring).

    Args:
        object_pos: callable returning the object's world position (its body origin).
        place_pos: callable returning the world position the object's centre should have on release.
        table_z: world z of the table surface (the grasp never goes below ``table_z + min_grasp_height``).
        grasp_dz: grasp height relative to the object's centre.
        lift_z: world z of the carrying height.
        lifted_dz: the object must be this much above its start height after lifting, else the pick restarts.
        max_retries: how many failed grasps are retried before moving on.
    """

    def __init__(
        self,
        object_pos: Callable[[], np.ndarray],
        place_pos: Callable[[], np.ndarray],
        table_z: float,
        *,
        grasp_dz: float = 0.0,
        lift_z: float | None = None,
        min_grasp_height: float = 0.012,
        lifted_dz: float = 0.03,
        release_dz: float = 0.01,
        max_retries: int = 3,
    ):
        self.object_pos = object_pos
        self.place_pos = place_pos
        self.table_z = table_z
        self.grasp_dz = grasp_dz
        self.lift_z = lift_z if lift_z is not None else table_z + 0.22
        self.min_grasp_height = min_grasp_height
        self.lifted_dz = lifted_dz
        self.release_dz = release_dz
        self.retries_left = max_retries
        self._offset = np.zeros(3)  # object centre minus eef position, measured after the grasp
        self._eef = np.zeros(3)
        self._start_z = 0.0
        self._phase = "pick"
        self._follower = self._pick_waypoints()

    @property
    def done(self) -> bool:
        return self._phase == "place" and self._follower.done

    def _grasp_point(self) -> np.ndarray:
        p = self.object_pos().copy()
        p[2] = max(p[2] + self.grasp_dz, self.table_z + self.min_grasp_height)
        return p

    def _above(self, fn: Callable[[], np.ndarray], z: float) -> Callable[[], np.ndarray]:
        def target() -> np.ndarray:
            p = fn().copy()
            p[2] = z
            return p

        return target

    def _pick_waypoints(self) -> WaypointFollower:
        self._start_z = float(self.object_pos()[2])
        hover = self._grasp_point()[2] + 0.08
        return WaypointFollower(
            [
                Waypoint(self._above(self._grasp_point, hover), OPEN, tol=0.015, max_steps=120),
                Waypoint(self._grasp_point, OPEN, tol=0.006, hold=2, max_steps=80, gain=10.0),
                Waypoint(self._grasp_point, CLOSED, tol=1.0, hold=8, max_steps=30),
                Waypoint(self._above(lambda: self._eef, self.lift_z), CLOSED, tol=0.02, max_steps=80),
            ]
        )

    def _carry_target(self, z_of_object: Callable[[], float]) -> Callable[[], np.ndarray]:
        """eef target that puts the object centre above the place point at height ``z_of_object()``."""

        def target() -> np.ndarray:
            goal = self.place_pos().copy()
            goal[2] = z_of_object()
            return goal - self._offset

        return target

    def _place_waypoints(self) -> WaypointFollower:
        self._offset = self.object_pos() - self._eef
        carry_z = self.lift_z + self._offset[2]
        release_z = self.place_pos()[2] + self.release_dz
        return WaypointFollower(
            [
                Waypoint(self._carry_target(lambda: carry_z), CLOSED, tol=0.015, max_steps=150),
                Waypoint(
                    self._carry_target(lambda: carry_z), CLOSED, tol=0.006, hold=2, max_steps=40, gain=8.0
                ),
                Waypoint(
                    self._carry_target(lambda: release_z), CLOSED, tol=0.008, hold=2, max_steps=80, gain=8.0
                ),
                Waypoint(lambda: self._eef, OPEN, tol=1.0, hold=8, max_steps=20),
                Waypoint(self._above(lambda: self._eef, self.lift_z), OPEN, tol=0.03, max_steps=40),
            ]
        )

    def step(self, eef_pos: np.ndarray) -> tuple[np.ndarray, float]:
        self._eef = np.asarray(eef_pos, dtype=np.float64)
        if self._phase == "pick" and self._follower.done:
            lifted = self.object_pos()[2] > self._start_z + self.lifted_dz
            if lifted or self.retries_left <= 0:
                self._phase = "place"
                self._follower = self._place_waypoints()
            else:
                self.retries_left -= 1
                logger.debug("grasp failed; retrying (%d retries left)", self.retries_left)
                self._follower = self._pick_waypoints()
        return self._follower.step(self._eef)


class ScriptedExpert:
    """Runs a sequence of primitives (objects with ``step(eef_pos)`` and ``done``) on a `TaskEnv`."""

    def __init__(self, env, noise: float = 0.0, seed: int | None = None):
        self.env = env
        self.noise = float(noise)
        self.rng = np.random.default_rng(seed)
        self.primitives: list = []
        self._current = 0

    def _build(self) -> list:
        raise NotImplementedError(f"{type(self).__name__} must implement _build()")

    def reset(self) -> None:
        """Plan for the env's current episode (call after `env.reset`)."""
        self.primitives = self._build()
        self._current = 0

    @property
    def done(self) -> bool:
        return self._current >= len(self.primitives)

    def pose(self, name: str) -> np.ndarray:
        return np.asarray(self.env.object_poses()[name][0], dtype=np.float64)

    def act(self, obs: dict) -> np.ndarray:
        if not self.primitives:
            self.reset()
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        while self._current < len(self.primitives) and self.primitives[self._current].done:
            self._current += 1
        if self.done:
            dxyz, grip = np.zeros(3), OPEN
        else:
            dxyz, grip = self.primitives[self._current].step(eef)
        if self.noise > 0:
            dxyz = dxyz + self.rng.normal(0.0, self.noise, size=3)
        return to_action(np.clip(dxyz, -1.0, 1.0), grip, self.env.action_dim)


class SortingExpert(ScriptedExpert):
    """Put both grocery boxes into the bin (box A towards the bin's -y half, box B towards +y)."""

    def _build(self) -> list:
        table_z = self.env.env.table_top_z

        def slot(dy: float, name: str) -> Callable[[], np.ndarray]:
            def target() -> np.ndarray:
                p = self.pose("bin").copy()
                p[1] += dy
                p[2] = p[2] - 0.05 + 0.01 + float(-self.env.env.objects[name].bottom_offset[2])
                return p

            return target

        return [
            PickAndPlace(lambda n=name: self.pose(n), slot(dy, name), table_z, release_dz=0.04)
            for name, dy in (("cream_cheese", -0.032), ("butter", 0.032))
        ]


class StackingExpert(ScriptedExpert):
    """Put each top box onto the base box of the same type."""

    def _build(self) -> list:
        table_z = self.env.env.table_top_z
        objects = self.env.env.objects
        prims = []
        for kind in ("cream_cheese", "butter"):
            top, base = f"top_{kind}", f"base_{kind}"
            h_base = float(objects[base].top_offset[2])
            h_top = float(-objects[top].bottom_offset[2])

            def place(base=base, dz=h_base + h_top) -> np.ndarray:
                p = self.pose(base).copy()
                p[2] += dz
                return p

            prims.append(PickAndPlace(lambda n=top: self.pose(n), place, table_z, release_dz=0.012))
        return prims


_EXPERTS = {"sorting": SortingExpert, "stacking": StackingExpert}


def make_expert(env, noise: float = 0.0, seed: int | None = None):
    """The scripted expert of ``env.task``; ``noise`` is the std of Gaussian noise on the dxyz action."""
    if env.task == "kitchen":
        cls = importlib.import_module("viola_envs.kitchen_expert").KitchenExpert
    elif env.task in _EXPERTS:
        cls = _EXPERTS[env.task]
    else:
        raise ValueError(
            f"no scripted expert for task {env.task!r}; valid: {', '.join([*_EXPERTS, 'kitchen'])}"
        )
    return cls(env, noise=noise, seed=seed)
