"""The results of an evaluation: the per-episode JSONL file, the model it belongs to, and summaries.

Results file (JSONL): a ``{"type": "header", ...}`` line (the task, the action mode, the model: its checkpoint's
sha256, policy kind, method label, ablation switches, policy and training configurations), then one
``{"type": "episode", ...}`` line per finished episode, each written with flush + fsync. Reading it cuts off a
torn last line (a run killed mid-write) and drops episodes another model appended, so the finished
``(variant, run, episode)`` triples (:meth:`ResultsFile.done`) are what an interrupted evaluation resumes after
(:func:`viola_rl.evaluation.parallel.evaluate_parallel`). The summary (success mean +- std over runs, per
variant) is computed from the episodes, so it covers resumed ones too.

One writer at a time: writing (:meth:`ResultsFile.start`, :meth:`ResultsFile.add`) takes the advisory lock
``<file>.lock`` (:class:`viola_rl.atomic.OutputLock`) for the life of the object, so a second evaluation aimed at
the same file is refused with a message naming the first instead of interleaving its lines; readers never
block, and a reader cuts a torn last line only when no writer holds the lock (else it may be a line being
written). A full disk or a read-only folder raises :class:`viola_rl.atomic.OutputError` (one line) and the
file is cut back to its last complete line.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from viola_rl.atomic import OutputLock, OutputLockedError, as_output_error, atomic_path

__all__ = [
    "ABLATION_FLAGS",
    "ResultsFile",
    "method_label",
    "model_record",
    "name_subgoals",
    "restore_results",
    "results_header",
    "subgoal_line",
    "subgoal_rates",
    "summarize",
    "summary_line",
]

log = logging.getLogger(__name__)

#: VIOLA's config switches of the ablation ladder (MODEL.md), recorded with every result.
ABLATION_FLAGS = ("temporal_window", "temporal_code", "region_visual", "region_position", "random_erasing")
METHOD_NAMES = {"viola": "VIOLA", "patch": "VIOLA-Patch", "bc": "BC", "bc_rnn": "BC-RNN"}
#: policies the trainer applies random erasing to (viola_rl.agents.imitation.ImitationAgent._make_trainer).
ERASING_POLICIES = ("viola", "patch")


# ---------------------------------------------------------------------------- model description
def method_label(policy: str, ablation: dict[str, bool]) -> str:
    """Paper name of a method: ``VIOLA``, ``VIOLA-Patch``, ``BC``, ``BC-RNN``; a VIOLA with ablation switches
    off is named after them, e.g. ``VIOLA -random_erasing -region_position``."""
    name = METHOD_NAMES.get(policy, policy)
    if policy not in ERASING_POLICIES:
        return name
    off = [f"-{k}" for k in ABLATION_FLAGS if not ablation.get(k, True)]
    return " ".join([name, *off])


def _file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def model_record(agent: Any, model_path: str | os.PathLike | None = None, method: str | None = None) -> dict:
    """What the results file records about the policy: policy kind, method label, ablation switches (from the
    policy configuration the checkpoint stores), both configurations and the checkpoint's sha256 (the key that
    keeps two models out of one results file)."""
    # an OnlineFinetuner acts with its BC agent's policy (plus its RL actor and critics): the policy kind and
    # the training configuration are the BC agent's, the online configuration is recorded beside them
    base = getattr(agent, "bc", agent)
    policy_config = base.policy_config.to_dict()  # the family's fields and "type"
    train_config = base.config.to_dict()
    policy = train_config["policy"]
    # a switch the family has no setting for is not ablated (True); random erasing: BC / BC-RNN train without
    # it (their configs have no such setting and read as False)
    ablation = {k: bool(getattr(base.policy_config, k, True)) for k in ABLATION_FLAGS}
    ablation["random_erasing"] = bool(base.policy_config.random_erasing) and policy in ERASING_POLICIES
    if model_path is not None:
        model_id = _file_sha256(model_path)
    else:  # an unsaved agent, or a fine-tuner (its checkpoint is a folder): hash the weights it acts with
        weights = agent.weights() if base is not agent else agent.policy.state_dict()
        h = hashlib.sha256()
        for k, v in sorted(weights.items()):
            h.update(k.encode())
            h.update(v.detach().cpu().contiguous().numpy().tobytes())
        model_id = h.hexdigest()
    online = {} if base is agent else {"online_config": agent.config.to_dict()}
    if base is not agent and method is None:
        method = f"{method_label(policy, ablation)} + {agent.config.method}"
    return {
        **online,
        "model": None if model_path is None else str(model_path),
        "model_sha256": model_id,
        "policy": policy,
        "method": method or method_label(policy, ablation),
        "ablation": ablation,
        "policy_config": json.loads(json.dumps(policy_config, default=list)),
        "train_config": json.loads(json.dumps(train_config, default=list)),
    }


# ---------------------------------------------------------------------------- results file
class ResultsFile:
    """Append-only JSONL results of one model: a header line, then one line per episode (flush + fsync)."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.header: dict | None = None
        self.episodes: list[dict] = []
        self._lock = OutputLock(self.path, "another evaluation")
        self._read()

    def _read(self) -> None:
        self.header, self.episodes = None, []
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        good = 0
        foreign: dict[str, int] = {}
        for line in data.splitlines(keepends=True):
            if not line.endswith(b"\n"):
                break
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                break
            good += len(line)
            if rec.get("type") == "header" and self.header is None:
                self.header = rec
            elif rec.get("type") == "episode":
                # another process appending to this path with another model (a folder moved under a running
                # evaluation): its episodes are not this model's, so they neither count nor mark scenes done
                sha, own = rec.get("model_sha256"), (self.header or {}).get("model_sha256")
                if sha is not None and own is not None and sha != own:
                    foreign[sha] = foreign.get(sha, 0) + 1
                    continue
                self.episodes.append(rec)
        for sha, n in foreign.items():
            log.warning(
                "%s: %d episode(s) of another model (model_sha256 %s…) ignored; the header's model is %s…",
                self.path, n, sha[:12], self.header["model_sha256"][:12],
            )  # fmt: skip
        if good < len(data):
            self._cut_torn_line(good, len(data) - good)

    def _cut_torn_line(self, good: int, torn: int) -> None:
        lock = self._lock if self._lock.held else OutputLock(self.path)
        try:
            lock.acquire()
        except OutputLockedError:  # a live evaluation holds the file: its last line may be in the writing
            log.info("%s: last line incomplete (%d bytes); another evaluation is writing it", self.path, torn)
            return
        try:
            log.warning("%s: cutting a torn last line (%d bytes) left by an interrupted run", self.path, torn)
            with open(self.path, "r+b") as f:
                f.truncate(good)
                f.flush()
                os.fsync(f.fileno())
        finally:
            if lock is not self._lock:
                lock.release()

    def done(self) -> set[tuple[str, int, int]]:
        return {(r["variant"], int(r["run"]), int(r["episode"])) for r in self.episodes}

    def start(self, header: dict) -> None:
        """Take the file's lock (:class:`~viola_rl.atomic.OutputLockedError` while another evaluation writes it),
        then write the header, or check that the file belongs to the same model and task."""
        if not self._lock.held:
            self._lock.acquire()
            self._read()  # what was appended before the lock was ours
        if self.header is None:
            self.header = {"type": "header", **header}
            self._append(self.header)
            return
        # files written before the header recorded the action mode lack "deterministic": not checked there
        keys = (
            ("model_sha256", "task", "deterministic")
            if "deterministic" in self.header
            else ("model_sha256", "task")
        )
        for key in keys:
            if self.header.get(key) != header.get(key):
                raise ValueError(
                    f"{self.path} holds results of {key}={self.header.get(key)!r}, not {header.get(key)!r}; "
                    f"give another --results file (or delete this one to start over)"
                )

    def add(self, record: dict) -> None:
        rec = {"type": "episode", **record}
        self._append(rec)
        self.episodes.append(rec)

    def _append(self, record: dict) -> None:
        self._lock.acquire()
        line = (json.dumps(record, sort_keys=True) + "\n").encode()
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        except OSError as e:
            raise (as_output_error(e, self.path) or e) from e
        try:
            size = os.fstat(fd).st_size
            try:
                view = memoryview(line)
                while view:  # unbuffered: nothing is left in a buffer to be flushed (torn) at close
                    view = view[os.write(fd, view) :]
                os.fsync(fd)
            except OSError as e:
                os.ftruncate(fd, size)  # no torn line left behind (a full disk can still shrink a file)
                raise (as_output_error(e, self.path) or e) from e
        finally:
            os.close(fd)


def results_header(
    agent: Any,
    task: str,
    deterministic: bool = False,
    model_path: str | os.PathLike | None = None,
    method: str | None = None,
) -> dict:
    """The header :func:`~viola_rl.evaluation.parallel.evaluate_parallel` writes (and checks) at the top of a
    results file."""
    return {"task": task, "deterministic": bool(deterministic), **model_record(agent, model_path, method)}


def restore_results(
    path: str | os.PathLike,
    agent: Any,
    episodes: Iterable[dict],
    *,
    task: str,
    deterministic: bool = False,
    model_path: str | os.PathLike | None = None,
    method: str | None = None,
) -> int:
    """Put episode records kept elsewhere (a committed results JSON, another machine's file) back into the
    results file of ``agent``, so that :func:`~viola_rl.evaluation.parallel.evaluate_parallel` resumes after
    them instead of replaying them.

    Every record must come from this very model (same ``model_sha256`` as ``agent`` / ``model_path``) and
    task; otherwise nothing is written and a ValueError says whose results they are. Records already in the
    file are kept once; the file is rewritten atomically (a kill leaves the old file or the new one). Returns
    how many episodes were added.
    """
    header = results_header(agent, task, deterministic, model_path, method)
    records = [dict(r) for r in episodes]
    for r in records:
        for key in ("model_sha256", "task"):
            if r.get(key) != header[key]:
                raise ValueError(
                    f"episode {r.get('variant')}/run {r.get('run')}/{r.get('episode')} is from {key}="
                    f"{r.get(key)!r}, not {header[key]!r} ({model_path or 'the given agent'}): those results "
                    "belong to another model; evaluate this one afresh (or rebuild the model they came from)"
                )
    results = ResultsFile(path)
    results.start(header)  # a file of another model raises here
    done = results.done()
    added = []
    for r in records:
        key = (r["variant"], int(r["run"]), int(r["episode"]))
        if key not in done:
            done.add(key)
            added.append({**r, "type": "episode"})
    if not added:
        return 0
    lines = [results.header, *results.episodes, *added]
    with atomic_path(results.path) as tmp, open(tmp, "w", encoding="utf-8") as f:
        f.write("".join(json.dumps(rec, sort_keys=True) + "\n" for rec in lines))
        f.flush()
        os.fsync(f.fileno())
    return len(added)


def name_subgoals(record: dict, names: Sequence[str]) -> dict:
    """``record`` with its ``subgoals`` list (the engine's, in the task's order) as {name: reached}; a record
    without them is returned as it is."""
    values = record.get("subgoals")
    if values is None or isinstance(values, dict):
        return record
    if len(values) != len(names):
        raise ValueError(
            f"the episode reports {len(values)} sub-goals, but the task names {len(names)}: {names}"
        )
    return {**record, "subgoals": dict(zip(names, (bool(v) for v in values)))}


def subgoal_rates(episodes: Iterable[dict]) -> dict[str, float]:
    """{sub-goal: fraction of the episodes that reached it}, over the episodes that record sub-goals (those
    evaluated before they were recorded have none), in the order the names first appear."""
    counts: dict[str, int] = {}
    n = 0
    for r in episodes:
        reached = r.get("subgoals")
        if not isinstance(reached, dict):
            continue
        n += 1
        for name, hit in reached.items():
            counts[name] = counts.get(name, 0) + bool(hit)
    return {name: c / n for name, c in counts.items()} if n else {}


def _task_order(rates: dict[str, float], header: dict | None) -> dict[str, float]:
    """``rates`` in the order of the header's task's sub-goals (the results file stores them sorted by name)."""
    task = (header or {}).get("task")
    if not rates or task is None:
        return rates
    from viola_envs.core import TASKS, subgoal_names  # here: it imports robosuite, which tables do not need

    names = subgoal_names(task) if task in TASKS else ()
    return {n: rates[n] for n in names} if set(names) == set(rates) else rates


def summarize(episodes: Iterable[dict], header: dict | None = None) -> dict[str, Any]:
    """Per variant: success rate per run, then mean +- std (population std, ``ddof=0``) over runs; where the
    episodes record them, the fraction that reached each sub-goal (``subgoals``, over ``subgoal_episodes``)."""
    by_variant: dict[str, dict[int, list[bool]]] = {}
    lengths: dict[str, list[int]] = {}
    records: dict[str, list[dict]] = {}
    for r in episodes:
        by_variant.setdefault(r["variant"], {}).setdefault(int(r["run"]), []).append(bool(r["success"]))
        lengths.setdefault(r["variant"], []).append(int(r["length"]))
        records.setdefault(r["variant"], []).append(r)
    variants = {}
    for variant, runs in sorted(by_variant.items()):
        rates = {run: float(np.mean(s)) for run, s in sorted(runs.items())}
        values = np.array(list(rates.values()))
        variants[variant] = {
            "success_mean": float(values.mean()),
            "success_std": float(values.std()),
            "runs": {str(k): v for k, v in rates.items()},
            "episodes_per_run": {str(k): len(s) for k, s in sorted(runs.items())},
            "mean_length": float(np.mean(lengths[variant])),
        }
        reached = _task_order(subgoal_rates(records[variant]), header)
        if reached:
            variants[variant]["subgoals"] = reached
            variants[variant]["subgoal_episodes"] = sum(
                isinstance(r.get("subgoals"), dict) for r in records[variant]
            )
    head = {k: header[k] for k in ("task", "method", "policy", "ablation", "model") if header and k in header}
    return {**head, "variants": variants}


def subgoal_line(s: dict) -> str:
    """A variant's sub-goal rates (:func:`summarize`) in words, in the task's order ('' when none were
    recorded): ``reached: cream_cheese_lifted 80 %, ...``."""
    rates = s.get("subgoals")
    if not rates:
        return ""
    parts = ", ".join(f"{name} {100 * rate:.0f} %" for name, rate in rates.items())
    return f"reached ({s['subgoal_episodes']} episodes): {parts}"


def summary_line(s: dict) -> str:
    """A variant's summary (:func:`summarize`) in words: ``mean +- std`` over runs, or the one run's rate (one
    run has no spread to show)."""
    n, runs = sum(s["episodes_per_run"].values()), len(s["runs"])
    episodes = f"{n} episode{'' if n == 1 else 's'}"
    if runs == 1:
        return f"success {100 * s['success_mean']:.1f} % (1 run, {episodes})"
    return f"success {100 * s['success_mean']:.1f} +- {100 * s['success_std']:.1f} % over {runs} runs, {episodes}"
