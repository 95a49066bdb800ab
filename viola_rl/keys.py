"""The TensorDict keys of observations, as the policies read them (one definition for the library).

:class:`ObsKeys` maps a foreign file's (or env's) own keys onto them.

They are the task envs' own names (``viola_envs.core.IMAGE_KEYS`` / ``PROPRIO_KEYS``, checked equal by a test):
this module only holds strings, so importing it pulls in neither torch nor MuJoCo.
"""

from __future__ import annotations

__all__ = [
    "AGENTVIEW",
    "EYE_IN_HAND",
    "GRIPPER_QPOS",
    "IMAGE_KEYS",
    "JOINT_POS",
    "OBS_KEYS",
    "ObsKeys",
    "PROPOSALS",
    "PROPOSAL_SCORES",
    "PROPRIO_KEYS",
]

AGENTVIEW = "agentview_image"
EYE_IN_HAND = "robot0_eye_in_hand_image"
JOINT_POS = "robot0_joint_pos"
GRIPPER_QPOS = "robot0_gripper_qpos"
#: the two cameras, uint8 images ((3, H, W) in TensorDicts, (H, W, 3) in datasets and task envs)
IMAGE_KEYS: tuple[str, str] = (AGENTVIEW, EYE_IN_HAND)
#: the proprioception every policy here reads: joint positions (7) and gripper finger positions (2)
PROPRIO_KEYS: tuple[str, str] = (JOINT_POS, GRIPPER_QPOS)
#: what a policy reads besides proposals
OBS_KEYS: tuple[str, str, str, str] = (*IMAGE_KEYS, *PROPRIO_KEYS)
#: object proposals of the agentview image: boxes (K, 4) XYXY pixels and their scores (K,)
PROPOSALS = "proposals"
PROPOSAL_SCORES = "proposal_scores"


class ObsKeys:
    """Which of a dataset's (or a robosuite env's) observation keys fill the policy's inputs.

    A policy reads four inputs under the fixed TensorDict keys above: the workspace camera (:data:`AGENTVIEW`,
    the image proposals are made on), the wrist camera (:data:`EYE_IN_HAND`), the arm state (:data:`JOINT_POS`)
    and the gripper state (:data:`GRIPPER_QPOS`). A file may call them anything: ``workspace`` and ``wrist``
    name its camera keys; ``arm`` and ``gripper`` name the low-dimensional keys concatenated (in order) into
    the arm and gripper tokens, e.g. ``arm=("robot0_eef_pos", "robot0_eef_quat")`` for robomimic's low-dim
    set. The default is the project's own layout, which robosuite's envs also use.
    """

    __slots__ = ("arm", "gripper", "workspace", "wrist")

    def __init__(
        self,
        workspace: str = AGENTVIEW,
        wrist: str = EYE_IN_HAND,
        arm: tuple[str, ...] | list[str] | str = (JOINT_POS,),
        gripper: tuple[str, ...] | list[str] | str = (GRIPPER_QPOS,),
    ) -> None:
        self.workspace, self.wrist = str(workspace), str(wrist)
        self.arm = (arm,) if isinstance(arm, str) else tuple(arm)
        self.gripper = (gripper,) if isinstance(gripper, str) else tuple(gripper)
        if not self.arm or not self.gripper:
            raise ValueError(f"ObsKeys needs at least one arm and one gripper key, got {self.to_dict()}")
        if self.workspace == self.wrist:
            raise ValueError(f"ObsKeys: the workspace and wrist cameras are one key ({self.workspace!r})")

    @property
    def cameras(self) -> tuple[str, str]:
        """(workspace, wrist) camera keys of the file."""
        return self.workspace, self.wrist

    @property
    def low_dim(self) -> tuple[str, ...]:
        """The file's low-dimensional keys the policy reads (arm keys, then gripper keys)."""
        return (*self.arm, *self.gripper)

    def file_keys(self) -> tuple[str, ...]:
        """Every file key the policy reads."""
        return (*self.cameras, *self.low_dim)

    def is_default(self) -> bool:
        return self == ObsKeys()

    def to_dict(self) -> dict[str, object]:
        """JSON-able (stored in model files)."""
        return {"workspace": self.workspace, "wrist": self.wrist, "arm": list(self.arm),
                "gripper": list(self.gripper)}  # fmt: skip

    @classmethod
    def from_dict(cls, data: dict | None) -> ObsKeys:
        """The inverse of :meth:`to_dict`; None gives the default layout."""
        return cls() if not data else cls(**data)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ObsKeys) and self.to_dict() == other.to_dict()

    def __hash__(self) -> int:
        return hash((self.workspace, self.wrist, self.arm, self.gripper))

    def __repr__(self) -> str:
        return (f"ObsKeys(workspace={self.workspace!r}, wrist={self.wrist!r}, arm={self.arm!r}, "
                f"gripper={self.gripper!r})")  # fmt: skip
