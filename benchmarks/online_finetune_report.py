"""Collect runs of ``examples/online_finetune.py`` into one committed table.

    python benchmarks/online_finetune_report.py outputs/online_ft8k outputs/online_ft8k_td3bc \
        --out results/online_finetune_sorting

Each argument is an ``--out`` folder of the example (its ``results.json``); a method that appears in several
runs is labelled with the run's non-default IBRL settings. A folder without ``results.json`` (a run whose
evaluation was cut short) is read from what it left: each method's checkpoint (``<method>/online.pt`` and its
``config.json``), the per-episode evaluation files and ``stage_times.json``; its row says how many of the
evaluation episodes are done. Writes ``<out>.json`` (every run's results, curves included, and the machine
the report was made on), ``<out>.md`` (before/after per method, env steps, speeds, stage times) and copies the
first run's ``success_vs_steps.png`` to ``<out>.png``.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from viola_rl.atomic import atomic_write_text
from viola_rl.hardware import machine_info, machine_line


def _deterministic(args: dict) -> bool:
    """Whether a run evaluated with the mixture mode (its args say ``deterministic``; older runs ``greedy``)."""
    return bool(args.get("deterministic", args.get("greedy")))


def _label(method: str, args: dict) -> str:
    """``method`` plus its non-default IBRL settings (``args``: the example's arguments or an OnlineConfig)."""
    if method == "awr":
        return f"awr (advantage-weighted BC, beta {args.get('awr_beta', 1.0)})"
    if method != "ibrl":
        return method
    extra = []
    no_rl = args.get("no_rl_proposal") or args.get("rl_proposal") is False
    if no_rl:
        extra.append(f"no RL actor: best of {args.get('il_samples', 1)} BC draws by the critic (EMaQ)")
    elif args.get("il_samples", 1) > 1:
        extra.append(f"{args['il_samples']} BC draws")
    if args.get("self_imitation"):
        extra.append("self-imitation BC step")
    if args.get("residual_scale"):
        extra.append(f"residual actor, scale {args['residual_scale']}")
    if args.get("steer_shift"):
        extra.append(f"actor steering the BC mixture, shift {args['steer_shift']}")
    if args.get("bootstrap", "ibrl") != "ibrl":
        extra.append(f"{args['bootstrap']} selection")
    if args.get("cql_alpha"):
        extra.append(f"Cal-QL critic, alpha {args['cql_alpha']}")
        if args.get("cql_precision", "fp32") != "fp32":
            extra.append(f"its term's precision {args['cql_precision']}")
    if args.get("actor_bc_alpha"):
        extra.append(f"TD3+BC actor, alpha {args['actor_bc_alpha']}")
    if args.get("actor_pretrain_steps") or args.get("critic_pretrain_steps"):
        actor = 0 if no_rl else args.get("actor_pretrain_steps", 0)  # the example skips it without an actor
        extra.append(f"warm start {actor}/{args.get('critic_pretrain_steps', 0)}")
    return "ibrl" + (f" ({'; '.join(extra)})" if extra else "")


def _command(folder: str, run: dict) -> str:
    """The example's command line that (re)produces ``run`` (and resumes it where it was cut)."""
    a = run["args"]
    opts = {}
    if a.get("partial"):  # rebuilt from an OnlineConfig: the example's names for its settings
        opts["methods"] = ",".join(run["methods"])
        for k in ("actor_pretrain_steps", "critic_pretrain_steps"):
            if a.get(k) not in (None, {"actor_pretrain_steps": 2000, "critic_pretrain_steps": 1000}[k]):
                opts[k] = a[k]
    else:
        opts = {k: a[k] for k in ("methods", "actor_pretrain_steps", "critic_pretrain_steps") if k in a}
        opts = {k: v for k, v in opts.items() if v not in ("awr,filtered_bc", 2000, 1000)}  # the defaults
    for k in ("actor_bc_alpha", "residual_scale", "steer_shift", "cql_alpha"):
        if a.get(k):
            opts[k] = a[k]
    # the example's protocol arguments, where the run did not use its default (frames, evaluation size ...)
    # (runs made before the example moved to the test scenes and the paper's horizon recorded no split: run 0)
    for k, default in (("frames", 8000), ("eval_episodes", 50), ("horizon", 1000), ("workers", 2)):
        if a.get(k, default) != default:
            opts[k] = a[k]
    if a.get("split", "val") != "test":
        opts["split"] = a.get("split", "val")
    if a.get("eval_points", 1) != 1:
        opts["eval_points"] = a["eval_points"]
    if a.get("seed", 0):
        opts["seed"] = a["seed"]
    if a.get("awr_beta", 1.0) != 1.0:
        opts["awr_beta"] = a["awr_beta"]
    if a.get("il_samples", 1) > 1:
        opts["il_samples"] = a["il_samples"]
    flags = [f for f in ("no_rl_proposal", "self_imitation") if a.get(f)]
    flags += ["deterministic"] if _deterministic(a) else []
    if a.get("rl_proposal") is False:  # rebuilt from an OnlineConfig
        flags = ["no_rl_proposal", *flags]
    if a.get("bootstrap", "ibrl") != "ibrl":
        opts["bootstrap"] = a["bootstrap"]
    return (
        f"python examples/online_finetune.py --out {folder}"
        + "".join(f" --{k.replace('_', '-')} {v}" for k, v in opts.items())
        + "".join(f" --{f.replace('_', '-')}" for f in flags)
    )


def _scenes(args: dict) -> str:
    """Which stored scenes a run evaluated on: its ``split`` (runs made before the example recorded one used
    run 0, today's ``val``)."""
    from viola_rl.evaluation.splits import runs_of

    split = args.get("split", "val")
    runs = runs_of(split)
    return f"split `{split}`: run{'s' if len(runs) > 1 else ''} {' and '.join(map(str, runs))}"


def _paired_lines(runs: dict) -> list[str]:
    """Each evaluation against the BC policy on the same scenes, and the methods against each other at equal
    env steps (McNemar's exact test), from the runs' results.json (absent in older runs and partial ones). The
    pairs with the BC policy at equal steps are the first table's last rows, so the second leaves them out."""
    from viola_rl.evaluation.stats import format_p

    rows, between = [], []
    for folder, r in runs.items():
        for method, v in r["methods"].items():
            for e in v.get("evals", []):
                vs = e.get("vs_before")
                if vs:
                    rows.append(
                        f"| {method} | {e['frames']} | {100 * e['success_rate']:.0f} % ({e['n_episodes']}) "
                        f"| {vs['gain_points']:+.0f} | {vs['only_after']} | {vs['only_before']} | {format_p(vs['p'])} "
                        f"| `{folder}` |"
                    )
        eq = r.get("at_equal_steps") or {}
        for pair in eq.get("pairs", []):
            if eq.get("baseline") in (pair["a"], pair["b"]):
                continue
            between.append(
                f"| {pair['a']} vs {pair['b']} | {eq['frames']} | {len(eq.get('scenes', []))} | {pair['only_a']} "
                f"| {pair['only_b']} | {format_p(pair['mcnemar_p'])} | `{folder}` |"
            )
    if not rows and not between:
        return []
    out = ["", "Paired with the BC policy's episodes on the same scenes (McNemar's exact test on the scenes only "
           "one of the two solved):", "",
           "| method | env steps | success | gain (points) | only after | only before | p | run |",
           "|---|---:|---:|---:|---:|---:|---:|---|", *rows]  # fmt: skip
    if between:
        out += ["", "The methods against each other at equal env steps, on the scenes every method played:", "",
                "| A vs B | env steps | scenes | only A | only B | p | run |",
                "|---|---:|---:|---:|---:|---:|---|", *between]  # fmt: skip
    return out


def _after_files(folder: Path) -> dict[str, list[tuple[int, Path]]]:
    """Each method's after-fine-tuning evaluation files in ``folder`` (``after_<method>_<N>frames_*.jsonl``),
    in order of env steps."""
    import re

    found: dict[str, list[tuple[int, Path]]] = {}
    for path in folder.glob("after_*frames_*.jsonl"):
        m = re.fullmatch(r"after_(.+)_(\d+)frames_.+\.jsonl", path.name)
        if m:
            found.setdefault(m.group(1), []).append((int(m.group(2)), path))
    return {k: sorted(v) for k, v in sorted(found.items())}


def _outcomes(path: Path) -> dict[tuple, bool]:
    return {(e["variant"], e["run"], e["episode"]): bool(e["success"]) for e in _episodes(path)}


def scene_consistency(folder: Path) -> dict[str, dict]:
    """Per method, over its after-fine-tuning evaluations of ``folder`` (the scenes every one of them played):
    how many scenes succeeded in all, some and none of them, and how those split by the BC policy's outcome on
    the same scene (``before_*.jsonl``). What a flat curve is made of: the same scenes failing at every
    point, or chance moving between scenes."""
    befores = sorted(folder.glob("before_*.jsonl"))
    before = _outcomes(befores[0]) if befores else {}
    out = {}
    for method, files in _after_files(folder).items():
        per_point = [_outcomes(p) for _, p in files]
        scenes = sorted(set.intersection(*(set(o) for o in per_point)))
        if not scenes:
            continue
        wins = {s: sum(o[s] for o in per_point) for s in scenes}
        groups = {
            "all": [s for s in scenes if wins[s] == len(files)],
            "none": [s for s in scenes if wins[s] == 0],
        }
        groups["some"] = [s for s in scenes if 0 < wins[s] < len(files)]
        out[method] = {
            "frames": [f for f, _ in files], "scenes": len(scenes),
            **{k: len(v) for k, v in groups.items()},
            **{f"{k}_bc_solved": sum(before.get(s, False) for s in v) for k, v in groups.items()},
            "never_solved": [f"run {s[1]} ep {s[2]}" for s in groups["none"]],
        }  # fmt: skip
    return out


def _scene_lines(runs: dict) -> list[str]:
    rows = []
    for folder in runs:
        for method, c in scene_consistency(Path(folder)).items():
            rows.append(
                f"| {method} | {', '.join(map(str, c['frames']))} | {c['scenes']} | {c['all']} ({c['all_bc_solved']}) "
                f"| {c['some']} ({c['some_bc_solved']}) | {c['none']} ({c['none_bc_solved']}) "
                f"| {'; '.join(c['never_solved']) or '-'} | `{folder}` |"
            )
    if not rows:
        return []
    return ["", "Per scene, over each method's evaluations after fine-tuning (in brackets: of those, the scenes the "
            "BC policy solved before):", "",
            "| method | at env steps | scenes | solved at every point | at some | at none | never solved | run |",
            "|---|---|---:|---:|---:|---:|---|---|", *rows]  # fmt: skip


def _episodes(path: Path) -> list[dict]:
    from viola_rl.evaluation.results import ResultsFile

    return ResultsFile(path).episodes


def _rate(episodes: list[dict]) -> dict:
    n = len(episodes)
    return {"success_rate": sum(bool(e["success"]) for e in episodes) / n if n else 0.0, "n_episodes": n}


def partial_run(folder: Path, eval_episodes: int) -> dict:
    """A results.json-shaped record of a run whose evaluation did not finish (see the module doc)."""
    import torch

    befores = sorted(folder.glob("before_bc_*.jsonl"))
    if not befores:
        raise SystemExit(f"{folder}: no results.json and no before_bc_*.jsonl: not a run of the example")
    tag = befores[0].stem.removeprefix("before_bc_")
    times = (
        json.loads((folder / "stage_times.json").read_text())
        if (folder / "stage_times.json").exists()
        else {}
    )
    methods, config = {}, {}
    for ckpt in sorted(folder.glob("*/online.pt")):
        state = torch.load(ckpt, map_location="cpu", weights_only=True)
        config = state["config"]
        method, frames = config["method"], int(state["counters"]["frames"])
        after_path = folder / f"after_{method}_{frames}frames_{tag}.jsonl"
        after_eps = _episodes(after_path) if after_path.exists() else []
        after = _rate(after_eps)
        seconds = times.get(f"finetune_{method}_s")
        methods[method] = {
            "after": after, "frames": frames, "updates": int(state["counters"]["updates"]),
            "online_episodes": int(state["counters"]["episodes"]),
            "online_successes": int(sum(state["curve"]["success"])), "warm_start": state["counters"]["pretrain"],
            "finetune_frames_per_s": frames / seconds if seconds else None, "train_curve": state["curve"],
            "config": config, "partial": after["n_episodes"] < eval_episodes, "_episodes": after_eps,
        }  # fmt: skip
    before_eps = _episodes(befores[0])
    before = _rate(before_eps)
    for v in methods.values():  # an unfinished evaluation is compared with BC on the same scenes
        done = {(e["run"], e["episode"]) for e in v.pop("_episodes")}
        same = _rate([e for e in before_eps if (e["run"], e["episode"]) in done])
        v["bc_on_same_scenes"] = same
        v["gain_points"] = 100 * (v["after"]["success_rate"] - same["success_rate"])
    args = {**config, "eval_episodes": eval_episodes, "partial": True}
    return {"args": args, "bc_before": before, "methods": methods, "times_s": times}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="--out folders of examples/online_finetune.py")
    p.add_argument("--out", default="results/online_finetune_sorting", help="path without suffix")
    p.add_argument("--note", default="", help="free text appended to the Markdown (what the runs were under)")
    args = p.parse_args()
    runs = {}
    for folder in args.runs:
        path = Path(folder) / "results.json"
        if path.exists():
            runs[folder] = json.loads(path.read_text())
        elif runs:  # judged against the finished runs' evaluation size
            runs[folder] = partial_run(Path(folder), next(iter(runs.values()))["args"]["eval_episodes"])
        else:
            raise SystemExit(f"{path} not found: the first run must be a finished one (it sets the protocol)")
    befores = {json.dumps(round(r["bc_before"]["success_rate"], 6)) for r in runs.values()}
    if len(befores) != 1:
        raise SystemExit(f"the runs start from different evaluations (before = {befores}); not one table")
    first = next(iter(runs.values()))
    b = first["bc_before"]
    a = first["args"]
    lines = [
        "# Online fine-tuning on Sorting Canonical: the RL paths vs filtered BC at equal env steps",
        "",
        f"From the cpu-preset VIOLA checkpoint `{a['bc_checkpoint']}` (demos `{a['dataset']}`); "
        f"{a['eval_episodes']} fixed Canonical scenes ({_scenes(a)}) before and after, horizon {a['horizon']}, "
        f"{'greedy' if _deterministic(a) else 'sampled'} actions, {a['workers']} env workers; "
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
            label = _label(method, v.get("config", r["args"]))
            fps = v.get("finetune_frames_per_s")
            n = v["after"]["n_episodes"]
            eps = f"{n} eps"
            if v.get("partial"):
                same = v["bc_on_same_scenes"]
                eps = (
                    f"first {n} of {r['args']['eval_episodes']} eps, unfinished; BC solved "
                    f"{round(same['success_rate'] * same['n_episodes'])} of these {n}; gain vs them"
                )
            lines.append(
                f"| {label} | {v['frames']} | {v['online_episodes']} ({v['online_successes']}) "
                f"| **{100 * v['after']['success_rate']:.0f} %** ({eps}) "
                f"| {v['gain_points']:+.0f} | {'-' if fps is None else f'{fps:.2f}'} | `{folder}` |"
            )
            table[label] = {k: v[k] for k in v if k != "train_curve"} | {"run": folder}
    lines += _paired_lines(runs)
    lines += _scene_lines(runs)
    lines += ["", "Stage times (s), per run:", ""]
    for folder, r in runs.items():
        # a stage that ran in an earlier, killed call of the example has no time here (~0 s: only resumed)
        timed = {k: t for k, t in r["times_s"].items() if t >= 1}
        if not timed:
            continue
        lines.append(f"- `{folder}`: " + ", ".join(f"{k} {t:.0f}" for k, t in timed.items()))
    cmds = [_command(folder, r) for folder, r in runs.items()]
    lines += ["", "Commands:", "", *[f"    {c}" for c in cmds]]
    # the example's results.json does not say where a run ran: this is the machine that collects them
    machine = machine_info()
    lines += ["", f"Report made at commit `{machine['git_commit']}`; {machine_line(machine)}."]
    if args.note:
        lines += ["", args.note]
    out = Path(args.out)
    atomic_write_text(out.with_suffix(".md"), "\n".join(lines) + "\n")
    atomic_write_text(
        out.with_suffix(".json"),
        json.dumps(
            {
                "table": table,
                "runs": runs,
                "commands": cmds,
                "machine": machine,
                "scenes": {f: scene_consistency(Path(f)) for f in runs},
            },
            indent=1,
        ),  # fmt: skip
    )
    png = Path(args.runs[0]) / "success_vs_steps.png"
    if png.exists():
        shutil.copyfile(png, out.with_suffix(".png"))
    print(out.with_suffix(".md").read_text())


if __name__ == "__main__":
    main()
