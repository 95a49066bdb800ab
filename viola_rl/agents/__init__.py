"""Agents: the VIOLA front door (learn / predict / save / load), its trainer and presets."""

from __future__ import annotations

from viola_rl.agents.acting import PolicyState
from viola_rl.agents.online import OnlineConfig, OnlineFinetuner
from viola_rl.agents.presets import PRESETS, TrainConfig, get_preset
from viola_rl.agents.trainer import Trainer
from viola_rl.agents.viola import VIOLA

__all__ = [
    "OnlineConfig",
    "OnlineFinetuner",
    "PRESETS",
    "PolicyState",
    "TrainConfig",
    "Trainer",
    "VIOLA",
    "get_preset",
]
