"""Closed-loop evaluation with the paper's protocol: one episode loop (``engine``) played in this process
(``rollout.evaluate_policy``) or in env worker processes (``parallel.evaluate_parallel``, resumable), the
per-episode results file and its summaries (``results``), results tables, paired statistics over shared scenes
and attention drawings."""

from __future__ import annotations

from viola_rl.evaluation.attention import AttentionRecorder
from viola_rl.evaluation.engine import warmup
from viola_rl.evaluation.parallel import evaluate_parallel
from viola_rl.evaluation.results import ResultsFile, summarize
from viola_rl.evaluation.rollout import EvalResult, as_initial_states, evaluate_policy, write_video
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
