"""Losses of viola_rl (TorchRL ``LossModule``s)."""

from __future__ import annotations

from viola_rl.objectives.awr import AWRLoss
from viola_rl.objectives.bc import ViolaBCLoss
from viola_rl.objectives.ibrl import IBRLLoss

__all__ = ["AWRLoss", "IBRLLoss", "ViolaBCLoss"]
