"""Closed-loop evaluation with the paper's protocol: single-process rollouts, the parallel resumable evaluator,
results tables and attention drawings."""

from __future__ import annotations

from viola_rl.evaluation.attention import AttentionRecorder
from viola_rl.evaluation.parallel import ResultsFile, evaluate_parallel, summarize
from viola_rl.evaluation.rollout import EvalResult, as_initial_states, evaluate_policy, warmup, write_video

__all__ = [
    "AttentionRecorder",
    "EvalResult",
    "ResultsFile",
    "as_initial_states",
    "evaluate_parallel",
    "evaluate_policy",
    "summarize",
    "warmup",
    "write_video",
]
