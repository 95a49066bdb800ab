"""Collect runs of ``examples/online_finetune.py`` into one committed table.

    python benchmarks/online_finetune_report.py outputs/online_ft8k outputs/online_ft8k_td3bc \
        --out results/online_finetune_sorting

Each argument is an ``--out`` folder of the example (its ``results.json``); a method that appears in several
runs is labelled with the run's non-default IBRL settings. Writes ``<out>.json`` (every run's results, curves
included), ``<out>.md`` (before/after per method, env steps, speeds, stage times) and copies the first run's
``success_vs_steps.png`` to ``<out>.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path


def _label(method: str, args: dict) -> str:
    if method != "ibrl":
        return method
    extra = []
    if args.get("actor_bc_alpha"):
        extra.append(f"TD3+BC actor, alpha {args['actor_bc_alpha']}")
    if args.get("actor_pretrain_steps") or args.get("critic_pretrain_steps"):
        extra.append(
            f"warm start {args.get('actor_pretrain_steps', 0)}/{args.get('critic_pretrain_steps', 0)}"
        )
    return "ibrl" + (f" ({'; '.join(extra)})" if extra else "")


def _write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="--out folders of examples/online_finetune.py")
    p.add_argument("--out", default="results/online_finetune_sorting", help="path without suffix")
    p.add_argument("--note", default="", help="free text appended to the Markdown (what the runs were under)")
    args = p.parse_args()
    runs = {}
    for folder in args.runs:
        path = Path(folder) / "results.json"
        if not path.exists():
            raise SystemExit(f"{path} not found: run examples/online_finetune.py --out {folder} first")
        runs[folder] = json.loads(path.read_text())
    befores = {json.dumps(r["bc_before"]["success_rate"]) for r in runs.values()}
    if len(befores) != 1:
        raise SystemExit(f"the runs start from different evaluations (before = {befores}); not one table")
    first = next(iter(runs.values()))
    b = first["bc_before"]
    a = first["args"]
    lines = [
        "# Online fine-tuning on Sorting Canonical: IBRL vs filtered BC at equal env steps",
        "",
        f"From the cpu-preset VIOLA checkpoint `{a['bc_checkpoint']}` (demos `{a['dataset']}`); "
        f"{a['eval_episodes']} fixed Canonical scenes (run 0) before and after, horizon {a['horizon']}, "
        f"{'greedy' if a.get('greedy') else 'sampled'} actions, {a['workers']} env workers; "
        f"{a['frames']} env steps of fine-tuning per method.",
        "",
        f"Before: **{100 * b['success_rate']:.0f} %** ({b['n_episodes']} episodes).",
        "",
        "| method | env steps | online episodes (successes) | after | gain (points) | fine-tune env steps/s "
        "| run |",
        "|---|---|---|---|---|---|---|",
    ]
    table = {}
    for folder, r in runs.items():
        for method, v in r["methods"].items():
            label = _label(method, r["args"])
            fps = v.get("finetune_frames_per_s")
            lines.append(
                f"| {label} | {v['frames']} | {v['online_episodes']} ({v['online_successes']}) "
                f"| **{100 * v['after']['success_rate']:.0f} %** ({v['after']['n_episodes']} eps) "
                f"| {v['gain_points']:+.0f} | {'-' if fps is None else f'{fps:.2f}'} | `{folder}` |"
            )
            table[label] = {k: v[k] for k in v if k != "train_curve"} | {"run": folder}
    lines += ["", "Stage times (s), per run:", ""]
    for folder, r in runs.items():
        # a stage that ran in an earlier, killed call of the example has no time here (~0 s: only resumed)
        timed = {k: t for k, t in r["times_s"].items() if t >= 1}
        lines.append(f"- `{folder}`: " + ", ".join(f"{k} {t:.0f}" for k, t in timed.items()))
    cmds = [f"python examples/online_finetune.py --out {folder}" + "".join(
        f" --{k.replace('_', '-')} {v}" for k, v in r["args"].items()
        if k in ("methods", "actor_bc_alpha") and v not in (0, 0.0, "ibrl,filtered_bc"))
        for folder, r in runs.items()]  # fmt: skip
    lines += ["", "Commands:", "", *[f"    {c}" for c in cmds]]
    if args.note:
        lines += ["", args.note]
    out = Path(args.out)
    _write(out.with_suffix(".md"), "\n".join(lines) + "\n")
    _write(out.with_suffix(".json"), json.dumps({"table": table, "runs": runs, "commands": cmds}, indent=1))
    png = Path(args.runs[0]) / "success_vs_steps.png"
    if png.exists():
        shutil.copyfile(png, out.with_suffix(".png"))
    print(out.with_suffix(".md").read_text())


if __name__ == "__main__":
    main()
