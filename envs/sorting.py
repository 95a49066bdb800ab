"""Sorting: put both grocery boxes (A "cream cheese", B "butter") into the open bin (docs/tasks.md)."""

from __future__ import annotations

import numpy as np

from .base import Placement, ViolaTableEnv, quat_mul
from .objects import (
    BIN_SIZE,
    BOTTLE_HALF_LENGTH,
    BOTTLE_RADIUS,
    bottle,
    butter_box,
    cream_cheese_box,
    distractor_box,
    open_bin,
)

PI = np.pi
# lying on its side: axis (local z) turned onto world y
BOTTLE_LYING = tuple(
    quat_mul(np.array([1.0, 0.0, 0.0, 0.0]), np.array([np.cos(PI / 4), np.sin(PI / 4), 0.0, 0.0]))
)


class SortingEnv(ViolaTableEnv):
    """Sorting task. Objects: ``bin``, ``cream_cheese`` (box A), ``butter`` (box B), ``bottle`` and, in the
    distractor variant, ``distractor_box``."""

    TASK_NAME = "sorting"
    HORIZONS = {"canonical": 1000, "placement": 1200, "distractor": 1200, "camera_jitter": 1200}

    def _create_objects(self):
        self.bin = open_bin("bin")
        self.box_a = cream_cheese_box("cream_cheese")
        self.box_b = butter_box("butter")
        self.bottle = bottle("bottle")
        objects = [self.bin, self.box_a, self.box_b, self.bottle]
        if self.variant == "distractor":
            objects.append(distractor_box("distractor_box"))
        return objects

    def _placements(self):
        yaw_box = (-PI / 6, PI / 6)
        if self.variant == "placement":
            a_regions = [(0.20, 0.22, -0.02, 0.00), (0.20, 0.22, 0.05, 0.07)]
            b_regions = [(0.20, 0.22, 0.08, 0.10), (0.20, 0.22, 0.15, 0.17)]
        else:
            a_regions = [(0.15, 0.20, 0.00, 0.05)]
            b_regions = [(0.15, 0.20, 0.10, 0.15)]
        side_regions_y = (-0.1, 0.1)
        placements = [
            Placement("bin", [(0.18, 0.20, -0.20, -0.18)], yaw=(0.0, 0.0)),
            Placement("cream_cheese", a_regions, yaw=yaw_box),
            Placement("butter", b_regions, yaw=yaw_box),
            Placement(
                "bottle",
                [(0.0, 0.05, *side_regions_y), (0.25, 0.30, *side_regions_y)],
                yaw=(-PI / 6, PI / 6),
                base_quat=BOTTLE_LYING,
                z_offset=BOTTLE_RADIUS + 0.001,
                footprint=(BOTTLE_RADIUS, BOTTLE_HALF_LENGTH),
            ),
        ]
        if self.variant == "distractor":
            placements.append(
                Placement(
                    "distractor_box",
                    [(0.0, 0.05, 0.10, 0.20), (0.25, 0.30, 0.10, 0.20)],
                    yaw=(-PI / 6, PI / 6),
                )
            )
        return placements

    def box_in_bin(self, name: str) -> bool:
        """Body position of ``name`` inside the bin's box (bin position +- half size, z lower bound - 0.01)."""
        rel = self.body_pos(name) - self.body_pos("bin")
        half = np.array(BIN_SIZE) / 2
        return bool(np.all(np.abs(rel[:2]) < half[:2]) and -half[2] - 0.01 < rel[2] < half[2])

    def _check_success(self) -> bool:
        return self.box_in_bin("cream_cheese") and self.box_in_bin("butter")

    #: per box: lifted, then inside the bin
    SUBGOALS = ("cream_cheese_lifted", "cream_cheese_in_bin", "butter_lifted", "butter_in_bin")

    def subgoal_states(self) -> np.ndarray:
        return np.array(
            [f(box) for box in ("cream_cheese", "butter") for f in (self.lifted, self.box_in_bin)], dtype=bool
        )
