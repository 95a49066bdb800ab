"""Can a fine-tuned critic tell good actions from bad ones at the same state? (a probe for the online issue)

    python benchmarks/critic_ranking.py outputs/online_ft8k/ibrl outputs/online_ft8k_emaq/ibrl

IBRL and EMaQ act with the critic's choice among proposals (BC draws, the RL actor's), so they can only beat
the BC policy where the critic ranks actions AT ONE STATE better than chance. For each ``OnlineFinetuner.save``
folder this scores, on ``--states`` demonstration states (their stored embeddings), ``--draws`` samples of the
fine-tuned BC policy's GMM, the demonstrator's own action and (IBRL) the RL actor's proposal with the acting
selector (min over the target critic's heads), and reports:

- the spread of Q over the draws at one state (max - min) against the spread of Q(s, a_demo) over states;
- how many draws score above the demonstrator's action (chance: half of them);
- how far the critic's choice lies from the demonstrator's action, against a draw taken at random;
- the share of states where the RL proposal outscores every draw, and its mean |a| per dimension.

Writes ``<out>.json`` (the reports and the machine) and ``<out>.md``. Runs in seconds on the CPU (no
simulator).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from viola_rl.atomic import atomic_write_text
from viola_rl.hardware import machine_info, machine_line


def rank_report(folder: str, states: int, draws: int, seed: int) -> dict:
    from viola_rl.agents.online import OnlineFinetuner
    from viola_rl.modules.actor_critic import gmm_action, is_residual
    from viola_rl.modules.encoder import EMBEDDING_KEY

    ft = OnlineFinetuner.load(folder)
    if not len(ft.demo_buffer) or EMBEDDING_KEY not in ft.demo_buffer[:1].keys(True):
        raise SystemExit(f"{folder}: its demo buffer holds no stored embeddings (finetune_encoder=True runs)")
    gen = torch.Generator().manual_seed(seed)
    demo = ft.demo_buffer[: len(ft.demo_buffer)]
    rows = demo[torch.randperm(len(demo), generator=gen)[:states]]
    emb, a_demo = rows.get(EMBEDDING_KEY), rows.get("action").clamp(-1, 1)
    torch.manual_seed(seed)
    ft.actor.eval()
    with torch.no_grad():
        a_bc = gmm_action(ft.bc_head, emb.expand(draws, *emb.shape), True)  # (draws, B, A)
        q_bc = ft.selector.scores(emb, a_bc)  # (draws, B)
        q_demo = ft.selector.scores(emb, a_demo[None])[0]
        best = q_bc.argmax(0)
        chosen = a_bc.gather(0, best[None, :, None].expand(1, *a_bc.shape[1:]))[0]
        report = {
            "folder": folder,
            "config": {k: ft.config.to_dict()[k] for k in ("method", "rl_proposal", "il_samples", "self_imitation",
                                                           "residual_scale", "actor_bc_alpha", "cql_alpha")},
            "frames": ft.frames, "updates": ft.updates, "states": int(emb.shape[0]), "draws": draws,
            "q_demo_mean": float(q_demo.mean()), "q_demo_std_over_states": float(q_demo.std()),
            "q_spread_over_draws_mean": float((q_bc.max(0).values - q_bc.min(0).values).mean()),
            "draws_above_demo_action_frac": float((q_bc > q_demo[None]).float().mean()),
            "dist_to_demo_action_chosen": float((chosen - a_demo).norm(dim=-1).mean()),
            "dist_to_demo_action_random_draw": float((a_bc[0] - a_demo).norm(dim=-1).mean()),
        }  # fmt: skip
        if ft.config.rl_proposal and ft.config.method == "ibrl":
            module = ft.actor.module
            a_rl = module(emb, a_bc[0]) if is_residual(module) else module(emb)
            q_rl = ft.selector.scores(emb, a_rl[None])[0]
            report["rl_beats_every_draw_frac"] = float((q_rl > q_bc.max(0).values).float().mean())
            report["rl_abs_action_per_dim"] = [round(float(v), 3) for v in a_rl.abs().mean(0)]
            report["dist_to_demo_action_rl"] = float((a_rl - a_demo).norm(dim=-1).mean())
        report["bc_abs_action_per_dim"] = [round(float(v), 3) for v in a_bc[0].abs().mean(0)]
    return report


def markdown(reports: list[dict], machine: dict) -> str:
    rows = [
        "# Critic ranking at one state (demo states, stored embeddings)",
        "",
        "Per fine-tuned model: Q from the acting selector (min over the target critic's heads) of draws of its",
        "BC policy, of the demonstrator's action and of the RL proposal, on the same demo states.",
        "",
        "| run | frames | Q(s, a_demo) mean (std over states) | Q spread over draws at one state | draws above "
        "a_demo | dist. to a_demo: critic's pick / random draw | RL proposal beats every draw |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in reports:
        rl = r.get("rl_beats_every_draw_frac")
        rows.append(
            f"| `{r['folder']}` | {r['frames']} | {r['q_demo_mean']:.3f} ({r['q_demo_std_over_states']:.3f}) "
            f"| {r['q_spread_over_draws_mean']:.4f} | {100 * r['draws_above_demo_action_frac']:.0f}% "
            f"| {r['dist_to_demo_action_chosen']:.3f} / {r['dist_to_demo_action_random_draw']:.3f} "
            f"| {'-' if rl is None else f'{100 * rl:.0f}%'} |"
        )
    rows += ["", f"{reports[0]['states']} states, {reports[0]['draws']} draws per state.", ""]
    rows += [f"{machine_line(machine)}; commit `{machine['git_commit']}`.", ""]
    return "\n".join(rows)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="OnlineFinetuner.save() folders")
    p.add_argument("--states", type=int, default=2000)
    p.add_argument("--draws", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="results/critic_ranking")
    args = p.parse_args()
    if args.states < 2 or args.draws < 2:
        raise SystemExit(f"need --states >= 2 and --draws >= 2, got {args.states}, {args.draws}")
    torch.set_num_threads(args.threads)
    reports = [rank_report(f, args.states, args.draws, args.seed) for f in args.runs]
    machine = machine_info()
    out = Path(args.out)
    md = markdown(reports, machine)
    for suffix, text in (
        (".json", json.dumps({"reports": reports, "machine": machine}, indent=2)),
        (".md", md),
    ):
        atomic_write_text(out.with_suffix(suffix), text)
    print(md)


if __name__ == "__main__":
    main()
