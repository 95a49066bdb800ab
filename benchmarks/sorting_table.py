"""The Sorting rows of the paper's Table 1 at the ``cpu`` preset: VIOLA, BC-RNN and BC x 4 variants.

    python benchmarks/sorting_table.py                  # resumable: re-run it until every cell has 50 episodes
    python benchmarks/sorting_table.py --max-cells 2    # stop after two more (method, variant) cells

All three methods learn from the same demonstrations (the 50 noisy-expert demos that ``examples/bc_sorting.py``
collected, with their shipped-RPN proposals), with the ``cpu`` preset and the same number of gradient steps
as the VIOLA model (read from its checkpoint). BC and BC-RNN are trained here (``viola-rl train --policy bc |
bc_rnn --preset cpu``) and resume from their last checkpoint when interrupted. Every cell is evaluated on the
same stored scenes (run 0, scenes 0..N-1) with sampled actions as in the paper, at one horizon for every cell
(600 policy steps by default: the ``cpu`` preset's, shorter than TASKS.md's 1000 / 1200, to fit this machine).

Cost on the 2-core machine, alone: BC-RNN trains at about 1.0 s per step (its two ResNet-18 trunks run to
``layer4``, VIOLA's to ``layer2``: VIOLA's 4000 steps took 22 min, BC-RNN's take about 67), BC at 0.6-0.7 s per
step. A cell of 50 episodes took 20-28 min with the evaluator before 2026-12-14; it is about 1.35x faster since
(``results/eval_throughput.md``). Do not run other CPU work beside it: the trainer's 2 OpenMP threads slowed
from 1.0 to 5.6 s per step while a 1-thread job shared the machine, and the evaluator's policy uses every core
while the env workers wait. To measure something briefly, pause the job and its workers (SIGSTOP / SIGCONT
to every process of it); no episode is lost.

Work goes method-major by default (VIOLA's four variants, then BC's, then BC-RNN's; ``--order variant`` for
every method on Canonical first), one results JSONL per model in ``--out``; an episode is appended as it
ends, so a killed run loses at most the episodes in flight. After each cell the table is rebuilt from
whatever is done: ``results/sorting_table_cpu.{md,json,png}`` (the JSON lists every cell's episodes, and
the commands that reproduce it).

A machine that lost ``outputs/`` (a fresh checkout) rebuilds the models with the same commands. On this
machine's CPU stack that is deterministic as long as the code is, as far as checked on 2026-12-16: 2 demos
re-collected with 1 worker matched the 2-worker collection array for array, and two 10-step training runs
gave byte-identical checkpoints. Code that changes the data, the proposals
or training changes the checkpoint: the first table's models (v3 RPN proposals, the trainer of 2026-12-13)
cannot be rebuilt by today's code, ``results/sorting_table_cpu_v3rpn.md``. ``--restore`` (the committed
JSON by default) puts each method's committed episodes back into its results file when, and only when,
that method's checkpoint has the sha256 the episodes record; a different checkpoint stops the run instead
of mixing two models in one cell. Until a method's checkpoint exists and is checked, the table carries its
committed episodes and says so; every checkpoint that exists is checked at the start of a run. ``--methods``
sets the order of the methods; a baseline is trained only when one of its cells is to be evaluated.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import time
from pathlib import Path

from viola_rl.atomic import atomic_write_json, atomic_write_text

os.environ.setdefault("MUJOCO_GL", "egl")

log = logging.getLogger("sorting_table")
VARIANTS = ("canonical", "placement", "distractor", "camera_jitter")
METHODS = ("viola", "bc_rnn", "bc")
#: evaluation order: one method's four cells, then the next (its model is then no longer needed: a machine that
#: lost outputs/ rebuilds only the models of methods with cells left), cheapest training first
DEFAULT_ORDER = ("viola", "bc", "bc_rnn")


def train_baseline(policy: str, dataset: str, steps: int, out: Path) -> Path:
    """Train (or resume training) one baseline with the cpu preset; returns its model file."""
    from viola_rl.agents.viola import VIOLA

    model_path = out / policy / "model.pt"
    if model_path.exists():
        return model_path
    log.info("training %s for %d steps on %s", policy, steps, dataset)
    agent = VIOLA("sorting", dataset, "cpu", policy=policy, logger="csv", log_dir=str(out / "runs"),
                  exp_name=policy)  # fmt: skip
    t0 = time.perf_counter()
    agent.learn(steps, progress_bar=True, resume=True)
    agent.save(model_path)  # VIOLA.save writes atomically
    timing = {"policy": policy, "steps": steps, "train_s_this_call": time.perf_counter() - t0}
    atomic_write_json(out / policy / "train_time.json", timing)
    return model_path


def write_table(
    sources: dict[str, Path], args: argparse.Namespace, models: dict[str, str], steps: int
) -> None:
    """Rebuild the table from each method's results file (or, for a method whose checkpoint is not checked
    yet, the file of its carried committed episodes)."""
    from viola_rl.evaluation.parallel import METHOD_NAMES, ResultsFile
    from viola_rl.evaluation.stats import pairwise_markdown
    from viola_rl.evaluation.tables import bar_chart, collect, markdown_table

    files = [sources[m] for m in METHODS]
    read = {m: ResultsFile(f) for m, f in zip(METHODS, files) if f.exists()}  # each file read once
    cells, methods = collect([f for f in files if f.exists()])
    if not cells:
        return
    table = markdown_table(cells, methods)
    done = {
        f"{variant}/{method}": sum(s["episodes_per_run"].values())
        for (_, variant), row in cells.items()
        for method, s in row.items()
    }
    complete = all(n >= args.episodes for n in done.values()) and len(done) == len(VARIANTS) * len(METHODS)
    cmds = [
        f"viola-rl train --dataset {args.dataset} --preset cpu --policy {p} --total-steps {steps} "
        f"--log-dir {args.out}/runs --exp-name {p} --resume --out {args.out}/{p}/model.pt"
        for p in ("bc_rnn", "bc")
    ]
    cmds += [
        f"viola-rl eval {models[m]} --task sorting --variants {','.join(VARIANTS)} --runs 0 "
        f"--episodes {args.episodes} --horizon {args.horizon} --results {args.out}/eval_{m}.jsonl"
        for m in METHODS
    ]
    header = [
        "# Sorting, cpu preset: VIOLA vs BC-RNN vs BC"
        + ("" if complete else " (PARTIAL: cells still running)"),
        "",
        f"Success % (mean over the run(s) of stored scenes; episodes per cell in the JSON). Same {args.dataset} "
        f"demos, cpu preset, {steps} gradient steps for every method; sampled actions; horizon {args.horizon} "
        "policy steps in every cell; run 0, scenes 0.."
        f"{args.episodes - 1}. Made by `python benchmarks/sorting_table.py`; one cell by hand:",
        "",
        *[f"    {c}" for c in cmds],
        "",
        "Episodes done per cell: " + ", ".join(f"{k} {v}" for k, v in sorted(done.items())),
        "",
        "Checkpoints (sha256 of the model file, as every episode records it):",
        "",
    ]
    for m, rf in read.items():
        sha = (rf.header or {}).get("model_sha256", "?")
        carried = (rf.header or {}).get("carried_from")
        state = (
            f"episodes carried from `{carried}`; this checkpoint is not rebuilt and checked in this run yet"
            if carried
            else f"`{models[m]}`"
        )
        header.append(f"- {METHOD_NAMES[m]}: `{sha[:16]}…`, {state}")
    header += ["", ""]  # the table starts after a blank line
    paired, comparisons = pairwise_markdown({m: f for m, f in zip(METHODS, files)}, VARIANTS, METHODS)
    paired = (
        "\nPaired on the same scenes (a scene solved by only one method of a pair is the evidence; McNemar's "
        "exact test, `viola_rl.evaluation.stats`):\n\n" + paired
    )
    atomic_write_text(Path(args.results + ".md"), "\n".join(header) + table + paired)
    data = {
        "complete": complete,
        "episodes_per_cell": done,
        "horizon": args.horizon,
        "train_steps": steps,
        "dataset": args.dataset,
        "models": models,
        "commands": cmds,
        "cells": {f"{v}/{m}": s for (_, v), row in cells.items() for m, s in row.items()},
        "paired": {v: {k: c[k] for k in ("methods", "pairs")} for v, c in comparisons.items()},
        "model_sha256": {m: (rf.header or {}).get("model_sha256") for m, rf in read.items()},
        "carried": sorted(m for m, rf in read.items() if "carried_from" in (rf.header or {})),
        "episodes": {rf.path.name: rf.episodes for rf in read.values()},
    }
    atomic_write_json(Path(args.results + ".json"), data, indent=1, sort_keys=True)
    bar_chart(cells, methods, args.results + ".png")


def _carried_file(out: Path, name: str, episodes: list[dict], source: str) -> Path:
    """Committed episodes of a method whose checkpoint is not checked yet, as a results file for the table."""
    path = out / "committed" / name
    header = {"type": "header", "task": episodes[0]["task"], "method": episodes[0]["method"],
              "model_sha256": episodes[0]["model_sha256"], "carried_from": source}  # fmt: skip
    lines = [header, *({**r, "type": "episode"} for r in episodes)]
    atomic_write_text(path, "".join(json.dumps(r, sort_keys=True) + "\n" for r in lines))
    return path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--viola", default="outputs/bc_sorting/cpu/model.pt", help="the VIOLA model (bc_sorting.py)"
    )
    p.add_argument("--dataset", default="outputs/bc_sorting/cpu/sorting_64px_50demos_noise0.05.hdf5")
    p.add_argument(
        "--viola-results",
        default="outputs/bc_sorting/cpu/eval_canonical_h600_sampled.jsonl",
        help="bc_sorting.py's Canonical results of the same model (reused: same scenes and protocol)",
    )
    p.add_argument("--out", default="outputs/sorting_table")
    p.add_argument("--results", default="results/sorting_table_cpu", help="table path without suffix")
    p.add_argument(
        "--restore",
        default=None,
        help="a table JSON this script wrote: its episodes of a model with the same checkpoint sha256 are put "
        "back instead of replayed (default: --results' JSON when it exists; '' for none)",
    )
    p.add_argument("--methods", default=",".join(DEFAULT_ORDER), help="order of the methods")
    p.add_argument(
        "--order",
        choices=("method", "variant"),
        default="method",
        help="method: a method's four variants, then the next method; variant: every method on a variant first",
    )
    p.add_argument(
        "--variants", default=",".join(VARIANTS), help="order of the variants (every one is in the table)"
    )
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--horizon", type=int, default=600)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--threads", type=int, default=2, help="torch threads while training")
    p.add_argument("--max-cells", type=int, default=None, help="stop after evaluating this many cells")
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    import torch

    from viola_rl.agents.viola import VIOLA
    from viola_rl.evaluation.parallel import ResultsFile, evaluate_parallel, restore_results

    order = [m.strip() for m in args.methods.split(",") if m.strip()]
    if sorted(order) != sorted(METHODS):
        raise SystemExit(f"--methods must name each of {', '.join(METHODS)} once, got {args.methods!r}")
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    if sorted(variants) != sorted(VARIANTS):
        raise SystemExit(f"--variants must name each of {', '.join(VARIANTS)} once, got {args.variants!r}")
    torch.set_num_threads(args.threads)
    for path in (args.viola, args.dataset):
        if not Path(path).exists():
            raise SystemExit(f"{path} not found: run `python examples/bc_sorting.py` first (or pass it)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    viola = VIOLA.load(args.viola)
    steps = int(viola.config.total_steps)
    models = {"viola": args.viola, **{m: str(out / m / "model.pt") for m in METHODS if m != "viola"}}
    files = {m: out / f"eval_{m}.jsonl" for m in METHODS}
    committed: dict[str, list[dict]] = {}
    if args.restore is None:
        args.restore = args.results + ".json" if Path(args.results + ".json").exists() else ""
    if args.restore:
        if not Path(args.restore).exists():
            raise SystemExit(
                f"--restore {args.restore}: no such file (pass --restore '' to start without it)"
            )
        committed = json.loads(Path(args.restore).read_text()).get("episodes", {})
    seed_file = Path(args.viola_results)
    if not files["viola"].exists() and seed_file.exists():
        header = ResultsFile(seed_file).header or {}
        horizons = {r["horizon"] for r in ResultsFile(seed_file).episodes}
        if (
            header.get("model")
            and Path(header["model"]).resolve() == Path(args.viola).resolve()
            and horizons <= {args.horizon}
        ):
            shutil.copyfile(seed_file, files["viola"])
            log.info("reusing %s for VIOLA's Canonical cell", seed_file)
    agents: dict[str, VIOLA] = {"viola": viola}

    def ready(method: str) -> VIOLA:
        """The method's agent, trained first if its checkpoint does not exist yet."""
        if method in agents:
            return agents[method]
        if method != "viola":
            train_baseline(method, args.dataset, steps, out)
        agents[method] = VIOLA.load(models[method])
        return agents[method]

    checked: set[str] = set()

    def restore(method: str) -> None:
        episodes = committed.get(files[method].name, [])
        if method in checked or not episodes:
            checked.add(method)
            return
        try:
            n = restore_results(files[method], ready(method), episodes, task="sorting",
                                model_path=models[method])  # fmt: skip
        except ValueError as e:
            raise SystemExit(
                f"{e}\n{args.restore} holds {method}'s episodes of another checkpoint: the rebuilt model "
                f"differs. Start a separate table (--restore '' --out <new> --results <new>) rather than mix."
            ) from None
        log.info("%s: %d committed episodes restored into %s (checkpoint sha256 matches)", method, n,
                 files[method])  # fmt: skip
        checked.add(method)

    # committed episodes stand in for a method until its checkpoint is checked (written once: they do not change)
    carried = {
        m: _carried_file(out, files[m].name, committed[files[m].name], args.restore)
        for m in METHODS
        if committed.get(files[m].name)
    }

    def sources() -> dict[str, Path]:
        return {m: carried[m] if m in carried and m not in checked else files[m] for m in METHODS}

    # every checkpoint at hand is checked now (loading one takes seconds), so the table's provenance line for a
    # method does not depend on whether this run happens to evaluate one of its cells
    for m in METHODS:
        if Path(models[m]).exists():
            restore(m)
    write_table(sources(), args, models, steps)
    evaluated = 0
    if args.order == "method":
        todo = [(v, m) for m in order for v in variants]
    else:
        todo = [(v, m) for v in variants for m in order]
    for variant, method in todo:
        src = sources()[method]
        have = sum(1 for r in ResultsFile(src).episodes if r["variant"] == variant) if src.exists() else 0
        if have >= args.episodes:
            continue
        if args.max_cells is not None and evaluated >= args.max_cells:
            log.info("--max-cells %d reached; re-run to continue", args.max_cells)
            return
        agent = ready(method)
        restore(method)
        evaluate_parallel(
            agent, "sorting", [variant], runs=[0], episodes=args.episodes, results_path=files[method],
            num_workers=args.workers, horizon=args.horizon, model_path=models[method], progress_bar=True,
        )  # fmt: skip
        evaluated += 1
        write_table(sources(), args, models, steps)
    log.info("every cell has %d episodes: %s.md", args.episodes, args.results)


if __name__ == "__main__":
    main()
