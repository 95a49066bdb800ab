"""Scripted expert of the Kitchen task (privileged state, delta end-effector position control).

Sequence: bread into the pot, pot (by its -y handle) onto the stove, push the button on (lever top toward
-y), pot (by its +y handle) to the serving region, push the button off (lever top toward +y). Each phase is a list of
waypoints whose targets are recomputed from the current object poses at every step; the end effector is
driven toward the current waypoint by a clipped proportional law, so actions are smooth. The waypoint runner
is this module's own rather than `viola_envs.experts.WaypointFollower` because it needs per-waypoint speed
caps, completion predicates (the switch flipped) and completion callbacks (recording the grasp offset). The
sub-goals are the task's own predicates, the pieces of its strict success check (`KitchenEnv.bread_in_pot`,
`KitchenEnv.pot_on_stove`, the stove on, `KitchenEnv.pot_in_serving_region`, the stove off). A phase that ends
without its sub-goal (bread not in the pot, pot not on the stove, stove not switched) is retried (`MAX_TRIES` in
all); bread found outside the pot when any later phase ends is put back (phase 0 again, into the pot wherever it
stands, `MAX_BREAD_REPLACES` times at most) before the expert resumes the phase it was in.

The pot is lifted straight up from where it was grasped and carried with its bottom `POT_LIFT` above the table:
held by one handle it tilts by up to ~15 degrees, so a lower carry catches its far side or far handle on the
stove's edge.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .experts import to_action
from .kitchen_objects import POT_HALF, ButtonObject, KitchenPotObject

logger = logging.getLogger(__name__)

OPEN, CLOSED = -1.0, 1.0
# OSC position: an action of 1 asks for 0.05 m; the gain maps a position error (m) to an action
GAIN = 12.0
HOVER = 0.10  # eef height above the table while carrying the bread
POT_LIFT = 0.13  # pot bottom height above the table (stove top is at 0.04) while carrying the pot
MAX_TRIES = 3
MAX_BREAD_REPLACES = 2  # how often bread that fell out of the pot is put back before giving up
GRASP_OUT, GRASP_UP = 0.004, 0.004  # handle grasp point relative to the bar centre (world +y, +z)


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass
class Waypoint:
    """Drive the end effector to ``target()`` with the gripper at ``grip``.

    The waypoint is done ``wait`` steps after the error first fell under ``tol`` or ``until()`` became true
    (or after ``max_steps``).
    ``speed`` caps the action magnitude per axis; ``on_done`` runs once when the waypoint completes.
    """

    target: Callable[[], np.ndarray]
    grip: float
    tol: float = 0.012
    wait: int = 0
    max_steps: int = 120
    speed: float = 0.6
    on_done: Callable[[], None] | None = None
    until: Callable[[], bool] | None = None


class KitchenExpert:
    """Scripted Kitchen demonstrator.

    Args:
        env: a `viola_envs.core.TaskEnv` of the kitchen task (or a `KitchenEnv` itself).
        noise: std of Gaussian noise added to the xyz action (before clipping).
        seed: seed of the noise generator.
    """

    def __init__(self, env, noise: float = 0.0, seed: int | None = None) -> None:
        self.env = env
        self.noise = float(noise)
        self.rng = np.random.default_rng(seed)
        self.reset()

    # ------------------------------------------------------------------ plumbing
    @property
    def task(self):
        """The underlying `KitchenEnv` (robosuite environment)."""
        inner = getattr(self.env, "env", None)
        return inner if inner is not None and hasattr(inner, "hinge_angle") else self.env

    def reset(self) -> None:
        self._phase = 0
        self._tries = 0
        self._plan: list[Waypoint] = []
        self._wp = 0
        self._wp_steps = 0
        self._wp_hold = -1
        self._grip_offset = np.zeros(3)
        self._lift_xy = np.zeros(2)
        self._resume: int | None = None
        self._replaces = 0
        self._gave_up: int | None = None
        self.done = False

    def _phases(self) -> list[tuple[Callable[[], list[Waypoint]], Callable[[], bool]]]:
        t = self.task
        return [
            (self._plan_bread, t.bread_in_pot),
            (lambda: self._plan_pot(t.stove_center()[2]), t.pot_on_stove),
            (lambda: self._plan_button(on=True), lambda: t.stove_on),
            (lambda: self._plan_pot(None), t.pot_in_serving_region),
            (lambda: self._plan_button(on=False), lambda: not t.stove_on),
        ]

    def act(self, obs: dict) -> np.ndarray:
        """Next action (dx, dy, dz, gripper) in [-1, 1]; OSC_POSE adds three zero rotation entries."""
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        self._eef = eef
        while not self._plan:
            if not self._next_plan():
                break
        if not self._plan:
            return self._format(np.zeros(3), OPEN)
        wp = self._plan[self._wp]
        err = wp.target() - eef
        move = np.clip(GAIN * err, -wp.speed, wp.speed)
        self._advance(wp, float(np.linalg.norm(err)))
        if self.noise > 0:
            move = move + self.rng.normal(0.0, self.noise, size=3)
        return self._format(np.clip(move, -1.0, 1.0), wp.grip)

    def _format(self, move: np.ndarray, grip: float) -> np.ndarray:
        return to_action(move, grip, int(getattr(self.env, "action_dim", 4)))

    def _advance(self, wp: Waypoint, err: float) -> None:
        self._wp_steps += 1
        if self._wp_hold < 0 and (err < wp.tol or (wp.until is not None and wp.until())):
            self._wp_hold = 0
        if self._wp_hold >= 0:
            self._wp_hold += 1
        if self._wp_hold > wp.wait or self._wp_steps >= wp.max_steps:
            if wp.on_done is not None:
                wp.on_done()
            self._wp += 1
            self._wp_steps, self._wp_hold = 0, -1
            if self._wp >= len(self._plan):
                self._plan, self._wp = [], 0

    @property
    def phase(self) -> int:
        """Index of the current phase (0 bread, 1 pot to stove, 2 stove on, 3 pot to serving, 4 stove off;
        5 = finished or given up)."""
        return self._phase

    @property
    def gave_up(self) -> int | None:
        """The phase the expert gave up on after `MAX_TRIES` failed tries (None if it did not)."""
        return self._gave_up

    def _next_plan(self) -> bool:
        """Check the finished phase's sub-goal, then build the next (or retry) plan. False when all done."""
        phases = self._phases()
        if self.done:
            return False
        if self._tries > 0:
            _, goal = phases[self._phase]
            if goal():
                self._phase = (
                    self._resume if self._phase == 0 and self._resume is not None else self._phase + 1
                )
                self._resume = None
                self._tries = 0
            elif self._tries >= MAX_TRIES:
                logger.info("kitchen expert: phase %d failed %d times; giving up", self._phase, self._tries)
                self._gave_up = self._phase
                self._phase = len(phases)
        self._check_bread()
        if self._phase >= len(phases):
            self.done = True
            return False
        make_plan, _ = phases[self._phase]
        self._plan, self._wp, self._wp_steps, self._wp_hold = make_plan(), 0, 0, -1
        self._tries += 1
        return True

    def _check_bread(self) -> None:
        """If the bread fell out of the pot after it was put in, go back to phase 0, then resume."""
        if self._phase == 0 or self._gave_up is not None or self.task.bread_in_pot():
            return
        if self._replaces >= MAX_BREAD_REPLACES:
            return
        logger.info("kitchen expert: bread out of the pot in phase %d; putting it back", self._phase)
        self._resume, self._phase, self._tries = self._phase, 0, 0
        self._replaces += 1

    # ------------------------------------------------------------------ geometry
    def _table(self) -> float:
        return self.task.table_top_z

    def _handle(self, side: int) -> np.ndarray:
        pos, quat = self.task.body_pos("pot"), self.task.body_quat("pot")
        return pos + _quat_to_mat(quat) @ KitchenPotObject.handle_offset(side)

    # ------------------------------------------------------------------ plans
    def _plan_bread(self) -> list[Waypoint]:
        t, z0 = self.task, self._table()

        def bread(dz: float) -> Callable[[], np.ndarray]:
            return lambda: t.body_pos("bread") + np.array([0.0, 0.0, dz])

        def over_pot(z: float) -> Callable[[], np.ndarray]:
            # ``z`` is relative to the table for a pot standing on it; the pot may also be on the stove
            def f() -> np.ndarray:
                pot = t.body_pos("pot")
                return np.array([*pot[:2], pot[2] - POT_HALF[2] + z])

            return f

        def lift_z() -> float:
            return max(z0 + HOVER, t.body_pos("pot")[2] - POT_HALF[2] + HOVER)

        return [
            Waypoint(bread(0.08), OPEN, tol=0.015),
            Waypoint(bread(0.003), OPEN, tol=0.008, speed=0.35),
            Waypoint(bread(0.003), CLOSED, tol=1.0, wait=12),
            Waypoint(lambda: np.array([*self._eef[:2], lift_z()]), CLOSED, tol=0.02, speed=0.5),
            Waypoint(over_pot(HOVER), CLOSED, tol=0.012, speed=0.5),
            Waypoint(over_pot(0.05), CLOSED, tol=0.01, speed=0.3),
            Waypoint(over_pot(0.05), OPEN, tol=1.0, wait=10),
            Waypoint(over_pot(HOVER + 0.03), OPEN, tol=0.02),
        ]

    def _record_grip(self) -> None:
        pot = self.task.body_pos("pot")
        self._grip_offset = self._eef - pot
        # the lift goes straight up from where the pot was grasped: a target that followed the pot's current
        # position would chase a pot that tilts or slides and drag the arm away
        self._lift_xy = pot[:2].copy()

    def _plan_pot(self, support_z: float | None) -> list[Waypoint]:
        """Carry the pot to the stove (``support_z`` = stove top) or to the serving region (None).

        To the stove it is held by its -y handle (the +y one starts next to the stove, where the outer finger
        would hit the plate); to the serving region by its +y handle (closer to the robot's reach there).
        """
        t, z0 = self.task, self._table()
        if support_z is None:
            goal_xy, rest_z, side = t.serving_center()[:2], z0 + POT_HALF[2] + 0.003, 1
        else:
            goal_xy, rest_z, side = t.stove_center()[:2], support_z + POT_HALF[2] + 0.003, -1
        carry_z = z0 + POT_LIFT + POT_HALF[2]

        def handle(dz: float) -> Callable[[], np.ndarray]:
            # slightly outward of the bar centre so the inner finger clears the pot wall
            return lambda: self._handle(side) + np.array([0.0, side * GRASP_OUT, GRASP_UP + dz])

        def pot_at(xy: Callable[[], np.ndarray] | np.ndarray, z: float) -> Callable[[], np.ndarray]:
            def f() -> np.ndarray:
                p = np.array([*(xy() if callable(xy) else xy), z])
                return p + self._grip_offset

            return f

        here = lambda: self._lift_xy  # noqa: E731
        return [
            Waypoint(handle(0.08), OPEN, tol=0.015),
            Waypoint(handle(0.0), OPEN, tol=0.006, speed=0.3),
            Waypoint(handle(0.0), CLOSED, tol=1.0, wait=15, on_done=self._record_grip),
            Waypoint(pot_at(here, carry_z), CLOSED, tol=0.015, speed=0.3),
            Waypoint(pot_at(goal_xy, carry_z), CLOSED, tol=0.012, speed=0.35, max_steps=200),
            Waypoint(pot_at(goal_xy, rest_z), CLOSED, tol=0.008, speed=0.2),
            Waypoint(pot_at(goal_xy, rest_z), OPEN, tol=1.0, wait=10),
            Waypoint(lambda: self._handle(side) + np.array([0.0, 0.0, 0.09]), OPEN, tol=0.02),
        ]

    def _plan_button(self, on: bool) -> list[Waypoint]:
        """Press the lever top toward -y (on) or +y (off) with the closed gripper."""
        t = self.task
        side = 1.0 if on else -1.0
        base = t.button_position()
        push_z = base[2] + ButtonObject.CAP_HEIGHT - 0.006
        high_z = base[2] + ButtonObject.CAP_HEIGHT + 0.06

        def switched() -> bool:
            angle = t.hinge_angle
            return angle > 0.25 if on else angle < -0.25

        def at(dy: float, z: float) -> Callable[[], np.ndarray]:
            return lambda: np.array([base[0], base[1] + dy, z])

        return [
            Waypoint(at(side * 0.075, high_z), CLOSED, tol=0.015),
            Waypoint(at(side * 0.07, push_z), CLOSED, tol=0.008, speed=0.35),
            Waypoint(at(-side * 0.03, push_z), CLOSED, tol=0.008, speed=0.25, max_steps=80, until=switched),
            Waypoint(lambda: np.array([*self._eef[:2], high_z]), CLOSED, tol=0.02),
        ]
