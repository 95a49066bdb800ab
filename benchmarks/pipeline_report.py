"""A pipeline run's results file: what one timed run of ``examples/bc_<task>.py`` did, from its own outputs.

    VIOLA_RL_CACHE=/tmp/empty_cache /usr/bin/time -v python examples/bc_sorting.py --out OUT > OUT.log 2>&1
    python benchmarks/pipeline_report.py OUT/cpu --log OUT.log --wall-s SECONDS --commit SHA [--note TEXT]

Reads ``OUT/<preset>/results.json`` (task, success, stage times) and the per-episode evaluation file it names,
takes the end-to-end wall time from ``--wall-s`` (or ``/usr/bin/time``'s "Elapsed (wall clock)" line in
``--log``) and writes ``results/bc_<task>_<preset>.json`` and ``.md`` (``--name`` for another stem) with the
machine's CPU and the commit that ran. The 60-minute target is the main job's (``bc_sorting.py``); other
tasks' files report their times without it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
from pathlib import Path
from typing import Any

from viola_rl.atomic import atomic_write_json, atomic_write_text
from viola_rl.evaluation.results import ResultsFile
from viola_rl.hardware import machine_info, machine_line

TARGET_MIN = 60.0


def wall_seconds(log: Path) -> float | None:
    """``/usr/bin/time -v``'s elapsed wall clock ("h:mm:ss" or "m:ss.ss") from a log, if there."""
    match = re.search(
        r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): ([\d:.]+)", log.read_text(errors="replace")
    )
    if not match:
        return None
    parts = [float(x) for x in match.group(1).split(":")]
    return sum(p * 60**i for i, p in enumerate(reversed(parts)))


def locate(out: Path, recorded: str) -> Path:
    """A path that ``results.json`` recorded: relative ones are relative to the folder the run was started in,
    which is the current one or, for a run started elsewhere (the default ``--out outputs/...`` of a
    worktree), the ancestor of ``out`` that holds it."""
    path = Path(recorded)
    if path.is_absolute() or path.exists():
        return path
    for base in out.resolve().parents:
        if (base / path).exists():
            return base / path
    raise SystemExit(
        f"{recorded} (named in {out / 'results.json'}) is neither under the current folder nor under an "
        "ancestor of that folder; run this from the folder the pipeline ran in"
    )


def build(out: Path, wall_s: float | None, commit: str | None, note: str) -> dict[str, Any]:
    res = json.loads((out / "results.json").read_text())
    eval_results = locate(out, res["eval_results"])
    episodes = [e for e in ResultsFile(eval_results).episodes if e["variant"] == res["variant"]]
    if len(episodes) != res["n_episodes"]:
        raise SystemExit(
            f"{eval_results} holds {len(episodes)} {res['variant']} episodes, results.json reports "
            f"{res['n_episodes']}; is it the run's own file?"
        )
    lengths = [e["length"] for e in episodes if e.get("success")]
    model = locate(out, res["model_path"])
    env_args = None
    try:
        import h5py

        with h5py.File(locate(out, res["dataset"]), "r") as f:
            env_args = json.loads(f["data"].attrs["env_args"])
    except (OSError, KeyError):
        pass
    return {
        "command": f"python examples/bc_{res['task']}.py",
        "task": res["task"],
        "variant": res["variant"],
        "preset": out.name,
        "commit": commit,
        "note": note,
        # results.json files from before the pipeline evaluated on test recorded no split: they are run 0
        "scenes": f"{res['variant']}, fixed scenes of the {res.get('eval_split', 'val')} split (runs "
        f"{', '.join(map(str, res.get('eval_runs', [0])))}), {len(episodes)} episodes",
        "success_rate": res["success_rate"],
        "successes": int(sum(bool(e["success"]) for e in episodes)),
        "n_episodes": len(episodes),
        "success_lengths": {"min": min(lengths), "mean": sum(lengths) / len(lengths), "max": max(lengths)}
        if lengths
        else None,
        "eval_horizon": res["eval_horizon"],
        "best_selection_loss": res["best_selection_loss"],
        "best_step": res["best_step"],
        "stage_times_min": {k.removesuffix("_s"): round(v / 60, 2) for k, v in res["times_s"].items()},
        "wall_time_min": None if wall_s is None else round(wall_s / 60, 2),
        "target_min": TARGET_MIN if res["task"] == "sorting" else None,
        "eval_env_steps_per_s": res["eval_env_steps_per_s"],
        "render_quality": (env_args or {}).get("env_kwargs", {}).get("render_quality"),
        "train_config": res["train_config"],
        "model_sha256": hashlib.sha256(model.read_bytes()).hexdigest() if model.exists() else None,
        "episodes": [{k: e.get(k) for k in ("run", "episode", "success", "length")} for e in episodes],
        "machine": machine_info(),
    }


def markdown(r: dict[str, Any], name: str) -> str:
    m, t = r["machine"], r["stage_times_min"]
    wall = "not measured" if r["wall_time_min"] is None else f"**{r['wall_time_min']:.1f} min**"
    target = r.get("target_min")
    met = (
        ""
        if r["wall_time_min"] is None or target is None
        else (
            f" (target <= {target:g}: met)"
            if r["wall_time_min"] <= target
            else f" (target <= {target:g}: NOT met)"
        )
    )
    lengths = r["success_lengths"]
    task, variant = r.get("task", "sorting"), r.get("variant", "canonical")  # older files: the main job's
    lines = [
        f"# {r['command']}, default (`{r.get('preset', 'cpu')}` preset), {task.capitalize()} {variant}",
        "",
        f"One run from an empty output folder, timed in one piece, at commit `{r['commit']}`. "
        f"{machine_line(m)} (CNN trunks "
        f"{'bf16' if m['cpu_has_bf16'] else 'fp32, channels-last'}). Render quality of demos and evaluation: "
        f"`{r['render_quality']}`. {r['note']}",
        "",
        "| | |",
        "|---|---|",
        f"| success, {r['scenes']}, sampled actions | **{r['successes']}/{r['n_episodes']} = "
        f"{100 * r['success_rate']:.0f} %** |",
    ]
    if lengths:
        lines.append(
            f"| episode length, successes (min / mean / max) | {lengths['min']} / {lengths['mean']:.0f} / "
            f"{lengths['max']} steps (horizon {r['eval_horizon']}) |"
        )
    c = r["train_config"]
    # the network's sizes: the preset's model dict (a config written before they moved there: top level)
    net = {**c, **c.get("model", {})}
    lines += [
        f"| training | {c['total_steps']} steps, batch {c['batch_size']}, T {net['history']}, "
        f"K {net['num_proposals']}, {net['image_size']} px, lr {c['lr']:g} {c['lr_schedule']}, seed {c['seed']}; best selection loss "
        f"{r['best_selection_loss']:.3f} at step {r['best_step']} |",
        "| stage times | " + ", ".join(f"{k} {v:.1f} min" for k, v in t.items()) + " |",
        f"| end to end | {wall}{met} |",
        f"| evaluation throughput | {r['eval_env_steps_per_s']:.1f} env steps/s, 2 workers, batched inference |"
        if r["eval_env_steps_per_s"]
        else "| evaluation throughput | - |",
        "",
        f"Checkpoint sha256 `{(r['model_sha256'] or '')[:16]}...`; per-episode outcomes in `{name}.json`.",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("out", help="the run's preset folder: <--out>/<preset>")
    p.add_argument("--log", default=None, help="the run's log with /usr/bin/time -v output")
    p.add_argument("--wall-s", type=float, default=None, help="end-to-end seconds (default: from --log)")
    p.add_argument("--commit", default=None, help="the commit that ran (a fixed worktree)")
    p.add_argument("--note", default="", help="a sentence about the conditions of the run")
    p.add_argument("--results", default="results", help="default: results")
    p.add_argument("--name", default=None, help="file stem in --results (default: bc_<task>_<preset folder>)")
    args = p.parse_args(argv)
    wall = args.wall_s if args.wall_s is not None else (wall_seconds(Path(args.log)) if args.log else None)
    out = Path(args.out)
    if not (out / "results.json").is_file():
        p.error(f"{out / 'results.json'} does not exist: pass the run's preset folder (<--out>/<preset>)")
    report = build(out, wall, args.commit, args.note)
    name = args.name or f"bc_{report['task']}_{out.name}"
    atomic_write_json(Path(args.results) / f"{name}.json", report, indent=1)
    atomic_write_text(Path(args.results) / f"{name}.md", markdown(report, name))
    print(markdown(report, name))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
