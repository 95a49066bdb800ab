"""Agents: the imitation front door (learn / predict / save / load) per policy family (VIOLA, VIOLA-Patch, BC,
BC-RNN), their trainer and presets, and online fine-tuning."""

from __future__ import annotations

from viola_rl.agents.acting import PolicyState
from viola_rl.agents.baselines import BC, BCRNN
from viola_rl.agents.imitation import ImitationAgent
from viola_rl.agents.online import OnlineConfig, OnlineFinetuner
from viola_rl.agents.presets import PRESETS, TrainConfig, get_preset
from viola_rl.agents.trainer import Trainer
from viola_rl.agents.viola import VIOLA, VIOLAPatch

__all__ = [
    "BC",
    "BCRNN",
    "ImitationAgent",
    "OnlineConfig",
    "OnlineFinetuner",
    "PRESETS",
    "PolicyState",
    "TrainConfig",
    "Trainer",
    "VIOLA",
    "VIOLAPatch",
    "get_preset",
]
