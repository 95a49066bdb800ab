"""A task's rows of the paper's Table 1 on the results protocol: tuned methods, training seeds, test scenes.

    python benchmarks/task_table.py --task sorting --dataset outputs/bc_sorting/cpu/sorting_64px_50demos_noise0.05.hdf5
    python benchmarks/task_table.py --task sorting --max-items 3     # stop after three more work items

One resumable command (``docs/evaluation.md`` has the protocol; :mod:`viola_rl.evaluation.protocol` its code):

1. **Tune** every method by the same procedure and budget: one run per learning rate of the grid (training
   seed 0, ``cpu`` preset otherwise), snapshots every 1000 steps, the lowest held-out-demo loss picks the
   learning rate and the training length. Nothing here reads a stored scene.
2. **Train** the other seeds of the chosen setting (the same run with another seed, stopped at the chosen step).
3. **Evaluate** each (method, seed) on the ``test`` scenes only (runs 1 and 2, the first ``--episodes`` of
   each), at the task's horizons (Sorting 1000 Canonical, 1200 the other variants), sampled actions.
4. **Rebuild** ``results/<task>_table.{md,json,png}`` and ``results/<task>_tuning.{md,json}`` after every
   item: per cell the mean +- std over seeds, paired McNemar tests over the pooled (seed, run, episode) pairs,
   the paper's targets checked, and what is still missing.

Work order (most informative first): VIOLA and BC-RNN tuned and evaluated on Canonical and Placement, their
seeds 1 and 2 on the same two variants, then BC and VIOLA-Patch, then Distractor and Camera-Jitter for every
trained seed; the paper's Table 2 ablations (VIOLA's tuned setting with one part off, seed 0) on Canonical
and Placement come before those, on the other two variants last. ``--baseline-seeds`` gives BC and
VIOLA-Patch more seeds. ``results/<task>_ablations.{md,json}`` is rebuilt with the table, and so is
``results/<task>_rpn_retest.md``: VIOLA's seeds retrained on the same demos proposed by the other shipped RPN
weights (after BC and VIOLA-Patch, before the ablations), which decides the weights the project ships.

Resuming: a training run continues from its ``last.pt`` (exact: the trainer checkpoints its RNG states); a
results file skips the episodes it holds. On a new machine (an empty ``--out``) the committed
``results/<task>_tuning.json`` and ``results/<task>_table.json`` of the same grid and dataset name are taken
back: a tuned method is not re-tuned, a finished cell is not re-run, and a partial cell's episodes go back into
its results file once its model is rebuilt (kept only if the rebuilt model has the same sha256).

Training runs that do not depend on each other (the learning rates of one method's grid, the seeds of one
method) run as ``--train-jobs`` parallel processes of one torch thread each: on a 2-core CPU two 1-thread
runs side by side make more steps per second together than one 2-thread run (measure it on yours with
``--train-jobs 1`` against 2). Evaluation uses the whole machine; nothing else
should run beside it. Every output records the commit of the code that made it.

``--git-commit REPO`` commits the rebuilt results files into that repository after every item (only those
paths), so a run that dies keeps everything it finished.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from viola_rl.atomic import atomic_write_json, atomic_write_text  # noqa: E402
from viola_rl.distributed_ray import add_ray_argument, check_ray  # noqa: E402
from viola_rl.evaluation.protocol import Candidate, TuningGrid, choose, pooled_pairs, seed_cells  # noqa: E402
from viola_rl.evaluation.splits import runs_of  # noqa: E402
from viola_rl.hardware import git_label  # noqa: E402

log = logging.getLogger("task_table")
REPO = Path(__file__).resolve().parents[1]
METHODS = ("viola", "bc_rnn", "bc", "patch")
NAMES = {"viola": "VIOLA", "bc_rnn": "BC-RNN", "bc": "BC", "patch": "VIOLA-Patch"}
COLUMN_ORDER = ("bc", "bc_rnn", "patch", "viola")
VARIANTS = ("canonical", "placement", "distractor", "camera_jitter")
VARIANT_NAMES = {"canonical": "Canonical", "placement": "Placement", "distractor": "Distractor",
                 "camera_jitter": "Camera-Jitter"}  # fmt: skip
#: the paper's numbers (Zhu et al. 2022, Table 1) that this project's docs carry; None: not carried here
PAPER = {
    "sorting": {
        ("viola", "canonical"): 87.6,
        ("viola", "placement"): 68.3,
        ("bc_rnn", "canonical"): 62.8,
    },
}
#: the paper's Table 2 rows: VIOLA with one switch of ``VIOLAConfig`` / ``TrainConfig`` off, same setting as VIOLA
ABLATIONS = {
    "temporal_window": "w/o temporal observation (each step attends to its own tokens)",
    "temporal_code": "w/o temporal positional code",
    "region_visual": "w/o region visual features",
    "region_position": "w/o region positional features",
    "random_erasing": "w/o random erasing",
}
ABLATION_METHODS = tuple(f"viola-{flag}" for flag in ABLATIONS)
#: the RPN retest: VIOLA, with VIOLA's tuned setting, on the same demos proposed by the other shipped weights
#: (the main dataset of ``examples/bc_sorting.py`` is proposed with ``sim_rpn_v3.pt``; this one with the
#: default ``sim_rpn.pt``)
RPN_METHOD = "viola-rpn_default"
NAMES[RPN_METHOD] = "VIOLA (default-RPN proposals)"
NAMES.update({f"viola-{flag}": f"VIOLA -{flag}" for flag in ABLATIONS})
#: targets of the issue this table answers (VIOLA's own floors, per task and variant)
VIOLA_FLOORS = {"sorting": {"canonical": 80.0, "placement": 40.0}}


# ----------------------------------------------------------------------------------------------- work items
@dataclasses.dataclass(frozen=True)
class Item:
    kind: str  # "tune" | "train" | "eval"
    method: str
    seeds: tuple[int, ...] = ()
    variant: str | None = None

    def __str__(self) -> str:
        s = f"{self.kind} {self.method}"
        if self.seeds:
            s += " seed " + ",".join(map(str, self.seeds))
        return s + (f" {self.variant}" if self.variant else "")


def work_plan(seeds: dict[str, int]) -> list[Item]:
    """Every item in the order it is done (see the module docstring)."""
    first, rest = ("canonical", "placement"), ("distractor", "camera_jitter")
    items: list[Item] = []
    for m in ("viola", "bc_rnn"):
        items += [Item("tune", m), *(Item("eval", m, (0,), v) for v in first)]
    for m in ("viola", "bc_rnn"):
        more = tuple(range(1, seeds[m]))
        if more:
            items.append(Item("train", m, more))
            items += [Item("eval", m, (s,), v) for s in more for v in first]
    for m in ("bc", "patch"):
        items += [Item("tune", m), *(Item("eval", m, (0,), v) for v in first)]
    items.append(Item("train", RPN_METHOD, tuple(range(seeds["viola"]))))  # the RPN retest, Canonical
    items += [Item("eval", RPN_METHOD, (s,), "canonical") for s in range(seeds["viola"])]
    for m in ABLATION_METHODS:  # Table 2: one seed on the first two variants
        items += [Item("train", m, (0,)), *(Item("eval", m, (0,), v) for v in first)]
    for v in rest:
        items += [
            Item("eval", m, (s,), v)
            for m in METHODS
            for s in range(seeds[m] if m in ("viola", "bc_rnn") else 1)
        ]
    for m in ("bc", "patch"):
        more = tuple(range(1, seeds[m]))
        if more:
            items.append(Item("train", m, more))
            items += [Item("eval", m, (s,), v) for s in more for v in VARIANTS]
    items += [Item("eval", m, (0,), v) for v in rest for m in ABLATION_METHODS]
    return items


def policy_of(method: str) -> str:
    """The ``--policy`` a method trains: an ablation is a VIOLA with one switch off."""
    return "viola" if method in ABLATION_METHODS or method == RPN_METHOD else method


def switch_overrides(method: str) -> list[str]:
    return ["--set", f"{method.split('-', 1)[1]}=false"] if method in ABLATION_METHODS else []


# ---------------------------------------------------------------------------------------------- the runner
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class Table:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.task = args.task
        self.out = Path(args.out)
        self.results = Path(args.results_dir)
        self.grid = TuningGrid(lrs=tuple(args.lrs), steps=args.steps, snapshot_every=args.snapshot_every)
        self.seeds = {"viola": args.seeds, "bc_rnn": args.seeds, "bc": args.baseline_seeds,
                      "patch": args.baseline_seeds}  # fmt: skip
        self.commit = git_label()
        self.dataset = Path(args.dataset)
        self.committed = self._committed_episodes()
        self._restore_tuning()

    # ---- what earlier machines committed (the job's own folder does not outlive a machine; results/ does)
    def _committed(self, name: str) -> dict | None:
        f = self.results / f"{self.task}_{name}.json"
        if not f.exists():
            return None
        data = json.loads(f.read_text())
        return data if data.get("task", self.task) == self.task else None

    def _committed_episodes(self) -> dict[str, list[dict]]:
        """Episode records of the committed table, by ``<method>_seed<seed>``, when they were made on a dataset
        of the same name (the same collection settings). A cell they complete is done without its model; a
        partial one is put back into its results file once its model is rebuilt (``evaluate``)."""
        data = self._committed("table")
        if not data or Path(data.get("dataset", "")).name != self.dataset.name:
            return {}
        kept = {**data.get("other_episodes", {}), **data.get("episodes", {})}
        return {k: v for k, v in kept.items() if v}

    def _restore_tuning(self) -> None:
        """Put the committed tuning choice of a method back into ``--out`` when it is missing there and was
        made on the same grid: the choice read held-out demos only, so it is not redone on another machine."""
        data = self._committed("tuning") or {}
        for method, record in data.get("methods", {}).items():
            f = self.tuning_file(method)
            if f.exists() or record.get("grid") != self.grid.to_dict():
                continue
            source = str(self.results / f"{self.task}_tuning.json")
            atomic_write_json(f, {**record, "restored_from": source}, indent=1)
            log.info("%s: tuning restored from %s (lr %g, step %d)", method, source,
                     record["chosen"]["lr"], record["chosen"]["step"])  # fmt: skip

    # ---- data
    def dataset_of(self, method: str) -> Path:
        """The demos a method trains on: the main dataset, or for the RPN retest its copy proposed with the
        default shipped RPN weights (made here once: a copy, then ``viola-rl propose``, which resumes)."""
        if method != RPN_METHOD:
            return self.dataset
        from viola_rl.proposals.rpn import DEFAULT_WEIGHTS

        path = self.out / "data" / f"{self.dataset.stem}_rpn_default.hdf5"
        if not path.exists():
            import shutil

            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.tmp")
            shutil.copyfile(self.dataset, tmp)
            os.replace(tmp, path)
        import h5py

        from viola_rl.proposals.dataset import propose_dataset, sim_rpn_source
        from viola_rl.proposals.rpn import pretrained_proposals

        with h5py.File(path, "r") as f:
            k = int(f["data"].attrs.get("proposal_k", 10))
            size = int(f["data"][sorted(f["data"].keys())[0]]["obs"]["agentview_image"].shape[1])
        propose_dataset(path, pretrained_proposals(size, k, DEFAULT_WEIGHTS), sim_rpn_source(DEFAULT_WEIGHTS), k=k,
                        progress=False)  # fmt: skip
        return path

    # ---- paths
    def exp_name(self, method: str, lr: float, seed: int) -> str:
        return f"{method}_lr{lr:g}_seed{seed}"

    def run_dir(self, method: str, lr: float, seed: int) -> Path:
        return self.out / "runs" / self.exp_name(method, lr, seed)

    def model_path(self, method: str, seed: int) -> Path:
        return self.out / "models" / f"{method}_seed{seed}.pt"

    def eval_path(self, method: str, seed: int) -> Path:
        return self.out / "eval" / f"{method}_seed{seed}.jsonl"

    # ---- training
    def _train_cmd(self, method: str, lr: float, seed: int) -> list[str]:
        run = self.run_dir(method, lr, seed)
        return [
            sys.executable, "-m", "viola_rl", "train", "--task", self.task, "--dataset", str(self.dataset_of(method)),
            "--preset", self.args.preset, "--policy", policy_of(method), "--total-steps", str(self.grid.steps),
            *switch_overrides(method),
            "--lr", repr(lr), "--seed", str(seed), "--set", f"snapshot_every={self.grid.snapshot_every}",
            "--log-dir", str(run.parent), "--exp-name", run.name, "--resume", "--no-progress",
            "--out", str(run / "model.pt"),
        ]  # fmt: skip

    def train_runs(self, runs: list[tuple[str, float, int]]) -> None:
        """Train (or finish) runs, ``--train-jobs`` at a time, one torch thread each when parallel."""
        todo = [r for r in runs if not (self.run_dir(*r) / "model.pt").exists()]
        jobs = max(1, min(self.args.train_jobs, len(todo)))
        env = dict(os.environ, OMP_NUM_THREADS="1" if jobs > 1 else str(self.args.threads))
        pending, running = list(todo), []
        while pending or running:
            while pending and len(running) < jobs:
                run = pending.pop(0)
                d = self.run_dir(*run)
                d.mkdir(parents=True, exist_ok=True)
                log.info("training %s (%s)", self.exp_name(*run), d)
                logf = open(d / "train.log", "a")  # noqa: SIM115 - closed when the process ends
                proc = subprocess.Popen(self._train_cmd(*run), stdout=logf, stderr=subprocess.STDOUT, env=env)
                running.append((run, proc, logf, time.perf_counter()))
            time.sleep(5)
            for entry in list(running):
                run, proc, logf, t0 = entry
                if proc.poll() is None:
                    continue
                logf.close()
                running.remove(entry)
                if proc.returncode != 0:
                    for _, other, f, _ in running:
                        other.terminate()
                        f.close()
                    raise SystemExit(f"training {self.exp_name(*run)} failed (exit {proc.returncode}); "
                                     f"see {self.run_dir(*run) / 'train.log'}")  # fmt: skip
                timing = {"wall_s": time.perf_counter() - t0, "parallel_jobs": jobs, "commit": self.commit}
                atomic_write_json(self.run_dir(*run) / "train_time.json", timing)

    def candidates(self, method: str) -> list[Candidate]:
        import torch

        out = []
        for lr in self.grid.lrs:
            ckpts = self.run_dir(method, lr, self.grid.seed) / "checkpoints"
            for step in self.grid.candidate_steps:
                path = ckpts / f"step_{step:06d}.pt"
                if path.exists():
                    loss = torch.load(path, map_location="cpu", weights_only=True).get("loss")
                    if loss is not None:
                        out.append(Candidate(lr, step, float(loss)))
        return out

    def tuning_file(self, method: str) -> Path:
        return self.out / "tuning" / f"{method}.json"

    def choice(self, method: str) -> dict | None:
        """The method's tuned setting (an ablation uses VIOLA's, as the paper's Table 2 does)."""
        f = self.tuning_file(policy_of(method))
        return json.loads(f.read_text()) if f.exists() else None

    def tune(self, method: str) -> dict:
        if (c := self.choice(method)) is not None:
            return c
        self.train_runs([(method, lr, self.grid.seed) for lr in self.grid.lrs])
        cands = self.candidates(method)
        best = choose(cands, self.grid)
        record = {
            "method": method, "grid": self.grid.to_dict(), "chosen": dataclasses.asdict(best),
            "candidates": [dataclasses.asdict(c) for c in cands], "commit": self.commit,
            "criterion": "lowest loss on the dataset's held-out demos (mask/valid), fixed windows",
        }  # fmt: skip
        atomic_write_json(self.tuning_file(method), record, indent=1)
        log.info(
            "%s: chose lr %g, step %d (held-out loss %.4f)", method, best.lr, best.step, best.heldout_loss
        )
        return record

    def model(self, method: str, seed: int):
        """The (method, seed) model: its run's snapshot at the chosen step, saved once as a model file."""
        from viola_rl.agents.imitation import ImitationAgent

        path = self.model_path(method, seed)
        if path.exists():
            return ImitationAgent.load(path), path
        choice = self.choice(method)
        if choice is None:
            raise RuntimeError(f"{method} is not tuned yet")
        lr, step = choice["chosen"]["lr"], choice["chosen"]["step"]
        run = self.run_dir(method, lr, seed)
        if not (run / "model.pt").exists():
            self.train_runs([(method, lr, seed)])
        agent = ImitationAgent.load(run / "model.pt")
        agent.load_weights(run / "checkpoints" / f"step_{step:06d}.pt")
        path.parent.mkdir(parents=True, exist_ok=True)
        agent.save(path)
        return ImitationAgent.load(path), path

    # ---- evaluation
    def evaluate(self, method: str, seed: int, variant: str) -> None:
        from viola_rl.evaluation.parallel import evaluate_parallel
        from viola_rl.evaluation.results import ResultsFile

        f = self.eval_path(method, seed)
        runs = runs_of("test")
        if f.exists():
            done = {(r["run"], r["episode"]) for r in ResultsFile(f).episodes if r["variant"] == variant}
            if len(done) >= len(runs) * self.args.episodes:
                return
        agent, path = self.model(method, seed)
        f.parent.mkdir(parents=True, exist_ok=True)
        kept = self.committed.get(f"{method}_seed{seed}")
        if kept and not f.exists():
            from viola_rl.evaluation.results import restore_results

            try:
                n = restore_results(f, agent, kept, task=self.task, model_path=path)
                log.info("%s seed %d: %d committed episodes put back into %s", method, seed, n, f)
            except ValueError as e:  # the rebuilt model is not the one those episodes came from
                log.warning(
                    "%s seed %d: committed episodes not reused, evaluating afresh: %s", method, seed, e
                )
        evaluate_parallel(
            agent, self.task, [variant], runs=runs, episodes=self.args.episodes, results_path=f,
            num_workers=self.args.workers, model_path=path, progress_bar=not self.args.no_progress,
            seed=seed, ray=self.args.ray,
        )  # fmt: skip

    def item_done(self, item: Item) -> bool:
        if item.kind == "tune":
            return self.choice(item.method) is not None
        if item.kind == "train":
            c = self.choice(item.method)
            return c is not None and all(self.model_path(item.method, s).exists() for s in item.seeds)
        from viola_rl.evaluation.results import ResultsFile

        f = self.eval_path(item.method, item.seeds[0])
        eps = (ResultsFile(f).episodes if f.exists()
               else self.committed.get(f"{item.method}_seed{item.seeds[0]}", []))  # fmt: skip
        n = sum(1 for r in eps if r["variant"] == item.variant)
        return n >= len(runs_of("test")) * self.args.episodes

    def _runs_of(self, item: Item) -> list[tuple[str, float, int]]:
        c = self.choice(item.method)
        if c is None:
            raise RuntimeError(f"{item} before its method is tuned")
        return [(item.method, c["chosen"]["lr"], s) for s in item.seeds]

    def do(self, item: Item, plan: list[Item] = ()) -> None:
        if item.kind == "tune":
            self.tune(item.method)
        elif item.kind == "train":
            runs = self._runs_of(item)
            # fill the parallel training slots with the runs of the next training items (their models are
            # then ready when their turn comes)
            for later in plan[plan.index(item) + 1 :] if item in plan else []:
                if len(runs) >= self.args.train_jobs:
                    break
                if (
                    later.kind == "train"
                    and self.choice(later.method) is not None
                    and not self.item_done(later)
                ):
                    runs += self._runs_of(later)
            self.train_runs(runs)
            for s in item.seeds:
                self.model(item.method, s)
        else:
            self.evaluate(item.method, item.seeds[0], item.variant)

    # ---- the tables
    def episodes(self) -> dict[str, dict[int, list[dict]]]:
        from viola_rl.evaluation.results import ResultsFile

        out: dict[str, dict[int, list[dict]]] = {}
        for m in (*METHODS, *ABLATION_METHODS, RPN_METHOD):
            for s in range(max(self.seeds.values())):
                f = self.eval_path(m, s)
                eps = ResultsFile(f).episodes if f.exists() else self.committed.get(f"{m}_seed{s}", [])
                if eps:
                    out.setdefault(m, {})[s] = eps
        return out

    def write(self, plan: list[Item]) -> list[Path]:
        written = self._write_tuning()
        all_eps = self.episodes()
        written += self._write_ablations(all_eps, plan)
        written += self._write_rpn_retest(all_eps, plan)
        eps = {m: e for m, e in all_eps.items() if m in METHODS}
        cells = {m: seed_cells(by_seed, "test") for m, by_seed in eps.items()}
        n_target = len(runs_of("test")) * self.args.episodes
        lines = [f"# {self.task.capitalize()}: BC, BC-RNN, VIOLA-Patch and VIOLA on the results protocol", ""]
        todo = [str(i) for i in plan if not self.item_done(i)]
        if todo:
            lines += [
                f"**PARTIAL**: {len(todo)} of {len(plan)} work items left (next: {', '.join(todo[:4])}).",
                "",
            ]
        lines += [
            f"Success % on `test` scenes only (runs {', '.join(map(str, runs_of('test')))}, scenes "
            f"0-{self.args.episodes - 1} of each: {n_target} per seed and cell), at the task's horizons, sampled "
            "actions. A cell is mean ± std (ddof=0) over training seeds, with the number of seeds; "
            "hyper-parameters chosen on held-out demos by the same procedure for every method "
            f"(`results/{self.task}_tuning.md`, `docs/evaluation.md`). Made by `python benchmarks/task_table.py "
            f"--task {self.task}` at commit `{self.commit}` on {self._machine()}.",
            "",
        ]
        cols = [m for m in COLUMN_ORDER if m in cells or m in self.seeds]
        paper = PAPER.get(self.task, {})
        lines.append("| Variant | " + " | ".join(NAMES[m] for m in cols) + " | paper VIOLA | paper BC-RNN |")
        lines.append("|---|" + "---:|" * (len(cols) + 2))
        for v in VARIANTS:
            row = []
            for m in cols:
                c = cells.get(m, {}).get(v)
                if c is None:
                    row.append("-")
                    continue
                seeds = len(c["seeds"])
                text = f"{100 * c['mean']:.1f}" + (f" ± {100 * c['std']:.1f}" if seeds > 1 else "")
                partial = any(n < n_target for n in c["episodes"].values())
                row.append(f"{text} ({seeds} seed{'s' if seeds > 1 else ''}{', partial' if partial else ''})")
            pv = [paper.get((m, v)) for m in ("viola", "bc_rnn")]
            row += [f"{x:.1f}" if x is not None else "n/a" for x in pv]
            lines.append(f"| {VARIANT_NAMES[v]} | " + " | ".join(row) + " |")
        lines += ["", "Paper numbers: only those this project's docs carry (n/a: not carried here).", ""]
        lines += self._pairs_and_targets(eps, cells)
        lines += ["", "Per seed (success % over its test episodes; episodes in brackets):", ""]
        for m in cols:
            for v in VARIANTS:
                c = cells.get(m, {}).get(v)
                if c:
                    per = ", ".join(
                        f"seed {s}: {100 * r:.0f} ({c['episodes'][s]})" for s, r in c["seeds"].items()
                    )
                    lines.append(f"- {NAMES[m]} {VARIANT_NAMES[v]}: {per}")
        lines += ["", "Models (sha256 of the file every episode records):", ""]
        for m, by_seed in eps.items():
            for s, e in sorted(by_seed.items()):
                lines.append(f"- {NAMES[m]} seed {s}: `{e[0]['model_sha256'][:16]}…`")
        base = self.results / f"{self.task}_table"
        atomic_write_text(base.with_suffix(".md"), "\n".join(lines) + "\n")
        data = {
            "task": self.task, "commit": self.commit, "machine": self._machine_info(),
            "dataset": str(self.dataset), "episodes_per_test_run": self.args.episodes,
            "test_runs": list(runs_of("test")), "cells": cells, "todo": todo,
            "pairs": {v: [p.to_dict() for p in pooled_pairs(eps, v, ("viola", "bc_rnn", "patch", "bc"))]
                      for v in VARIANTS},
            "episodes": {f"{m}_seed{s}": e for m, by_seed in eps.items() for s, e in by_seed.items()},
            # the ablations' and the RPN retest's episodes, kept here so that a job on a new machine resumes them
            "other_episodes": {f"{m}_seed{s}": e for m, by_seed in all_eps.items() if m not in METHODS
                               for s, e in by_seed.items()},
        }  # fmt: skip
        atomic_write_json(base.with_suffix(".json"), data, indent=1, sort_keys=True)
        written += [base.with_suffix(".md"), base.with_suffix(".json")]
        chart = self._chart(cells, base.with_suffix(".png")) if cells else None
        if chart is not None:  # None: no matplotlib (the chart is skipped with a warning)
            written.append(chart)
        return written

    def _pairs_and_targets(self, eps: dict, cells: dict) -> list[str]:
        from viola_rl.evaluation.stats import format_p

        lines = [
            "Paired over the pooled (seed, run, episode) keys both methods have (McNemar's exact test on the "
            "discordant pairs):",
            "",
            "| Variant | A vs B | pairs | A | B | A - B (points) | only A | only B | p |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|",
        ]
        verdicts = []
        for v in VARIANTS:
            pairs = pooled_pairs(eps, v, ("viola", "bc_rnn", "patch", "bc"))
            for p in pairs:
                lines.append(
                    f"| {VARIANT_NAMES[v]} | {NAMES[p.a]} vs {NAMES[p.b]} | {p.pairs} | {100 * p.rate_a:.0f} % "
                    f"| {100 * p.rate_b:.0f} % | {100 * (p.rate_a - p.rate_b):+.0f} | {p.only_a} | {p.only_b} "
                    f"| {format_p(p.p)} |"
                )
            have = {m: cells[m][v]["mean"] for m in ("viola", "bc_rnn", "bc") if v in cells.get(m, {})}
            if len(have) == 3:
                order = have["viola"] > have["bc_rnn"] > have["bc"]
                verdicts.append(f"- {VARIANT_NAMES[v]}: VIOLA > BC-RNN > BC {'holds' if order else 'does NOT hold'}"
                                f" ({', '.join(f'{NAMES[m]} {100 * r:.1f}' for m, r in have.items())})")  # fmt: skip
            vb = next((p for p in pairs if {p.a, p.b} == {"viola", "bc_rnn"}), None)
            if vb is not None:
                gap = 100 * (vb.rate_a - vb.rate_b) * (1 if vb.a == "viola" else -1)
                ok = gap >= 20 and vb.p < 0.05
                verdicts.append(f"- {VARIANT_NAMES[v]}: VIOLA - BC-RNN = {gap:+.0f} points, p {format_p(vb.p)} "
                                f"over {vb.pairs} pairs: target (>= 20, p < 0.05) {'met' if ok else 'NOT met'}")  # fmt: skip
            floor = VIOLA_FLOORS.get(self.task, {}).get(v)
            if floor is not None and v in cells.get("viola", {}):
                got = 100 * cells["viola"][v]["mean"]
                verdicts.append(f"- {VARIANT_NAMES[v]}: VIOLA {got:.1f} % against the floor {floor:.0f} %: "
                                f"{'met' if got >= floor else 'NOT met'}")  # fmt: skip
        return lines + [
            "",
            "Targets (judged on what is in so far):",
            "",
            *(verdicts or ["- nothing to judge yet"]),
        ]

    def _write_ablations(self, eps: dict, plan: list[Item]) -> list[Path]:
        from viola_rl.evaluation.stats import format_p

        methods = ["viola", *ABLATION_METHODS]
        cells = {m: seed_cells(eps[m], "test") for m in methods if m in eps}
        todo = [str(i) for i in plan if i.method in ABLATION_METHODS and not self.item_done(i)]
        choice = self.choice("viola")
        setting = (
            "not tuned yet"
            if choice is None
            else (f"lr {choice['chosen']['lr']:g}, {choice['chosen']['step']} steps")
        )
        lines = [f"# {self.task.capitalize()}: the paper's Table 2 (VIOLA with one part switched off)", ""]
        if todo:
            lines += [f"**PARTIAL**: {len(todo)} ablation work items left (next: {', '.join(todo[:3])}).", ""]
        lines += [
            f"Success % on `test` scenes (runs {', '.join(map(str, runs_of('test')))}, scenes 0-"
            f"{self.args.episodes - 1} of each), task horizons, sampled actions. Every row trains with VIOLA's "
            f"tuned setting ({setting}; `results/{self.task}_tuning.md`), training seed 0; the VIOLA row is its "
            "seed 0 (the main table has its mean over seeds). p: McNemar's exact test against VIOLA seed 0 on "
            f"the same scenes. Made by `python benchmarks/task_table.py --task {self.task}` at commit "
            f"`{self.commit}`.",
            "",
            "| Row | " + " | ".join(f"{VARIANT_NAMES[v]} | p" for v in VARIANTS) + " |",
            "|---|" + "---:|---:|" * len(VARIANTS),
        ]
        for m in methods:
            if m not in eps:
                continue
            row = []
            for v in VARIANTS:
                seed0 = [r for r in eps[m].get(0, []) if r["variant"] == v]
                if not seed0:
                    row += ["-", ""]
                    continue
                rate = 100 * sum(r["success"] for r in seed0) / len(seed0)
                pv = ""
                if m != "viola" and "viola" in eps:
                    pairs = pooled_pairs(
                        {"viola": {0: eps["viola"].get(0, [])}, m: {0: eps[m][0]}}, v, ("viola", m)
                    )
                    pv = format_p(pairs[0].p) if pairs else ""
                row += [f"{rate:.1f} ({len(seed0)})", pv]
            label = "VIOLA (seed 0)" if m == "viola" else ABLATIONS[m.split("-", 1)[1]]
            lines.append(f"| {label} | " + " | ".join(row) + " |")
        base = self.results / f"{self.task}_ablations"
        atomic_write_text(base.with_suffix(".md"), "\n".join(lines) + "\n")
        atomic_write_json(base.with_suffix(".json"), {"commit": self.commit, "cells": cells, "todo": todo,
                                                      "episodes": {f"{m}_seed{s}": e for m in methods if m in eps
                                                                   for s, e in eps[m].items()}},
                          indent=1, sort_keys=True)  # fmt: skip
        return [base.with_suffix(".md"), base.with_suffix(".json")]

    def _write_rpn_retest(self, eps: dict, plan: list[Item]) -> list[Path]:
        from viola_rl.evaluation.stats import format_p

        todo = [str(i) for i in plan if i.method == RPN_METHOD and not self.item_done(i)]
        lines = [
            f"# {self.task.capitalize()}: VIOLA on v3-RPN vs default-RPN proposals, over training seeds",
            "",
        ]
        if todo:
            lines += [f"**PARTIAL**: {len(todo)} work items left (next: {', '.join(todo[:3])}).", ""]
        lines += [
            "The same demos, proposed by the shipped `sim_rpn_v3.pt` (the main dataset, `examples/bc_sorting.py`'s "
            "default) or by the default `sim_rpn.pt`; VIOLA's tuned setting for both, the same training seeds, "
            "`test` scenes, Canonical. This retests `results/rpn_weights_policy.md`, whose 35/50 vs 13/50 was one "
            "seed on run-0 scenes that also made the choice. Made by `python benchmarks/task_table.py "
            f"--task {self.task}` at commit `{self.commit}`.",
            "",
            "| Proposals | " + " | ".join(VARIANT_NAMES[v] for v in VARIANTS) + " |",
            "|---|" + "---:|" * len(VARIANTS),
        ]
        for m, label in (("viola", "v3 RPN (VIOLA)"), (RPN_METHOD, "default RPN")):
            cells = seed_cells(eps[m], "test") if m in eps else {}
            row = []
            for v in VARIANTS:
                c = cells.get(v)
                row.append(
                    "-"
                    if c is None
                    else f"{100 * c['mean']:.1f} ± {100 * c['std']:.1f} ({len(c['seeds'])} seeds)"
                )
            lines.append(f"| {label} | " + " | ".join(row) + " |")
        lines += ["", "Paired over the pooled (seed, run, episode) keys both have:", ""]
        for v in VARIANTS:
            for p in pooled_pairs(
                {k: eps[k] for k in ("viola", RPN_METHOD) if k in eps}, v, ("viola", RPN_METHOD)
            ):
                lines.append(f"- {VARIANT_NAMES[v]}: v3 {100 * p.rate_a:.0f} % vs default {100 * p.rate_b:.0f} % over "
                             f"{p.pairs} pairs (seeds {p.seeds}); only v3 {p.only_a}, only default {p.only_b}; "
                             f"McNemar p {format_p(p.p)}")  # fmt: skip
        base = self.results / f"{self.task}_rpn_retest"
        atomic_write_text(base.with_suffix(".md"), "\n".join(lines) + "\n")
        return [base.with_suffix(".md")]

    def _write_tuning(self) -> list[Path]:
        records = {m: self.choice(m) for m in METHODS}
        records = {m: r for m, r in records.items() if r}
        lines = [
            f"# {self.task.capitalize()}: the tuning of every method (held-out demos, no stored scene)",
            "",
            f"Grid for every method: lr in {list(self.grid.lrs)}, one run of {self.grid.steps} steps each "
            f"(cosine schedule, training seed {self.grid.seed}, `{self.args.preset}` preset otherwise), a "
            f"snapshot every {self.grid.snapshot_every} steps scored by its loss on the dataset's held-out demos "
            "(`mask/valid`, fixed windows). Lowest loss wins: learning rate and training length. Made by "
            f"`python benchmarks/task_table.py --task {self.task}`.",
            "",
            "| Method | lr | " + " | ".join(f"step {s}" for s in self.grid.candidate_steps) + " | chosen |",
            "|---|---:|" + "---:|" * (len(self.grid.candidate_steps) + 1),
        ]
        for m, r in records.items():
            by = {(c["lr"], c["step"]): c["heldout_loss"] for c in r["candidates"]}
            for lr in r["grid"]["lrs"]:
                chosen = r["chosen"]["lr"] == lr
                vals = [by.get((lr, s)) for s in self.grid.candidate_steps]
                cells = [
                    ("**%.3f**" if chosen and s == r["chosen"]["step"] else "%.3f") % x
                    if x is not None
                    else "-"
                    for s, x in zip(self.grid.candidate_steps, vals)
                ]
                pick = f"step {r['chosen']['step']}" if chosen else ""
                lines.append(f"| {NAMES[m]} | {lr:g} | " + " | ".join(cells) + f" | {pick} |")
        lines += ["", "Held-out loss: the BC negative log-likelihood, lower is better."]
        base = self.results / f"{self.task}_tuning"
        atomic_write_text(base.with_suffix(".md"), "\n".join(lines) + "\n")
        atomic_write_json(base.with_suffix(".json"), {"commit": self.commit, "methods": records}, indent=1)
        return [base.with_suffix(".md"), base.with_suffix(".json")]

    def _chart(self, cells: dict, path: Path) -> Path | None:
        from viola_rl.evaluation.tables import bar_chart

        chart: dict = {}
        for m, by_v in cells.items():
            for v, c in by_v.items():
                chart.setdefault((self.task, v), {})[NAMES[m]] = {
                    "success_mean": c["mean"], "success_std": c["std"], "runs": c["seeds"]}  # fmt: skip
        methods = [NAMES[m] for m in COLUMN_ORDER if m in cells]
        return bar_chart(chart, methods, path)

    def _machine_info(self) -> dict:
        from viola_rl.hardware import machine_info

        return machine_info()

    def _machine(self) -> str:
        info = self._machine_info()
        from viola_rl.hardware import machine_line

        return machine_line(info)


def _commit_results(repo: Path, paths: list[Path], message: str) -> None:
    rel = [str(p.resolve().relative_to(repo.resolve())) for p in paths if p.exists()]
    try:
        subprocess.run(["git", "-C", str(repo), "add", "--", *rel], check=True, capture_output=True)
        r = subprocess.run(["git", "-C", str(repo), "commit", "-m", message, "--only", "--", *rel],
                           capture_output=True, text=True)  # fmt: skip
        if r.returncode != 0 and "nothing" not in (r.stdout + r.stderr):
            log.warning("git commit of the results failed: %s", (r.stdout + r.stderr).strip())
    except (OSError, subprocess.CalledProcessError, ValueError) as e:
        log.warning("could not commit the results into %s: %s", repo, e)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="sorting", choices=("sorting", "stacking", "kitchen"))
    p.add_argument("--dataset", default=None,
                   help="demos with proposals (default: examples/bc_sorting.py's output for the task)")  # fmt: skip
    p.add_argument("--preset", default="cpu")
    p.add_argument(
        "--out", default=None, help="models, runs, per-episode files (default outputs/<task>_table)"
    )
    p.add_argument("--results-dir", default=str(REPO / "results"))
    p.add_argument("--episodes", type=int, default=25, help="scenes per test run (2 test runs)")
    p.add_argument("--seeds", type=int, default=3, help="training seeds of VIOLA and BC-RNN")
    p.add_argument("--baseline-seeds", type=int, default=1, help="training seeds of BC and VIOLA-Patch")
    p.add_argument("--lrs", type=float, nargs="+", default=list(TuningGrid.lrs))
    p.add_argument("--steps", type=int, default=TuningGrid.steps)
    p.add_argument("--snapshot-every", type=int, default=TuningGrid.snapshot_every)
    p.add_argument("--workers", type=int, default=2, help="env workers of an evaluation")
    add_ray_argument(p, "evaluate on --workers Ray actors of the cluster at ADDRESS (alone: a local cluster)")
    p.add_argument("--train-jobs", type=int, default=2, help="parallel training processes (1 thread each)")
    p.add_argument("--threads", type=int, default=2, help="torch threads of a training run alone")
    p.add_argument("--max-items", type=int, default=None, help="stop after this many work items")
    p.add_argument("--only", choices=("tune", "train", "eval"), default=None, help="do only items of a kind")
    p.add_argument("--git-commit", default=None, metavar="REPO",
                   help="commit the rebuilt results files into this repository after every item")  # fmt: skip
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--plan", action="store_true", help="print the work items and what is done, then stop")
    args = p.parse_args(argv)
    check_ray(args.ray, "task_table.py")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    args.out = args.out or f"outputs/{args.task}_table"
    if args.dataset is None:
        args.dataset = f"outputs/bc_{args.task}/cpu/{args.task}_64px_50demos_noise0.05.hdf5"
    if not Path(args.dataset).exists():
        raise SystemExit(f"--dataset {args.dataset}: not found; collect and propose it first "
                         f"(python examples/bc_{args.task}.py writes it) or pass its path")  # fmt: skip
    table = Table(args)
    plan = work_plan(table.seeds)
    if args.plan:
        for item in plan:
            print(("done  " if table.item_done(item) else "todo  ") + str(item))
        return 0
    table.write(plan)
    done_now = 0
    for item in plan:
        if table.item_done(item) or (args.only and item.kind != args.only):
            continue
        if args.max_items is not None and done_now >= args.max_items:
            log.info("--max-items %d reached; run again to continue", args.max_items)
            break
        log.info("work item: %s", item)
        t0 = time.perf_counter()
        table.do(item, plan)
        done_now += 1
        written = table.write(plan)
        log.info("%s done in %.1f min", item, (time.perf_counter() - t0) / 60)
        if args.git_commit:
            _commit_results(
                Path(args.git_commit),
                written,
                f"results: {args.task} table, {item} (commit {table.commit[:12]})",
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
