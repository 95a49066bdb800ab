"""Closed-loop evaluation with the paper's protocol: single-process rollouts, the parallel resumable evaluator,
results tables, paired statistics over shared scenes and attention drawings."""

from __future__ import annotations

from viola_rl.evaluation.attention import AttentionRecorder
from viola_rl.evaluation.parallel import ResultsFile, evaluate_parallel, summarize
from viola_rl.evaluation.rollout import EvalResult, as_initial_states, evaluate_policy, warmup, write_video
from viola_rl.evaluation.stats import (
    mcnemar_exact,
    paired_comparison,
    pairwise_markdown,
    read_successes,
    wilson_interval,
)

__all__ = [
    "AttentionRecorder",
    "EvalResult",
    "ResultsFile",
    "as_initial_states",
    "evaluate_parallel",
    "evaluate_policy",
    "mcnemar_exact",
    "paired_comparison",
    "pairwise_markdown",
    "read_successes",
    "summarize",
    "warmup",
    "wilson_interval",
    "write_video",
]
