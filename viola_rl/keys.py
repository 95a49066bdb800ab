"""The TensorDict keys of observations, as the policies read them (one definition for the library).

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
