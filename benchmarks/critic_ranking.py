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

With ``--pretrain MODEL --dataset DEMOS`` it instead warm-starts fresh critics from a BC checkpoint, one per
``--cql-alpha`` (EMaQ's selector: the critic's best of ``--il-samples`` BC draws; ``critic_pretrain_steps`` TD
steps on the first demos, with the conservative term whose negatives are BC draws at the same state), and ranks
each on states of the demos it trained on and of ``--heldout-demos`` it never saw, in minutes on the CPU:

    python benchmarks/critic_ranking.py --pretrain model.pt --dataset demos.hdf5 --cql-alpha 0 1 5 \
        --critic-steps 3000 --out results/critic_pretrain_sorting
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import torch

from viola_rl.atomic import atomic_write_text
from viola_rl.hardware import machine_info, machine_line

log = logging.getLogger("critic_ranking")


def rank_report(folder: str, states: int, draws: int, seed: int) -> dict:
    """The ranking of a saved run's critic on ``states`` of its own demo buffer's states."""
    from viola_rl.agents.online import OnlineFinetuner

    ft = OnlineFinetuner.load(folder)
    return {"folder": folder, **rank_states(ft, ft.demo_buffer, states, draws, seed)}


def rank_states(ft, buffer, states: int, draws: int, seed: int) -> dict:  # noqa: ANN001
    """Scores of the acting selector on ``states`` rows of ``buffer`` (a replay buffer or a TensorDict of
    transitions with stored embeddings): draws of the BC policy against the demonstrator's action there."""
    from viola_rl.modules.actor_critic import gmm_action, is_residual
    from viola_rl.modules.encoder import EMBEDDING_KEY

    if not len(buffer) or EMBEDDING_KEY not in buffer[:1].keys(True):
        raise SystemExit("these transitions hold no stored embeddings (finetune_encoder=True runs)")
    gen = torch.Generator().manual_seed(seed)
    demo = buffer[: len(buffer)]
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
        dist_draws = (a_bc - a_demo[None]).norm(dim=-1)  # (draws, B)
        report = {
            "config": {k: ft.config.to_dict()[k] for k in ("method", "rl_proposal", "il_samples", "self_imitation",
                                                           "residual_scale", "actor_bc_alpha", "cql_alpha",
                                                           "cql_precision")},
            "frames": ft.frames, "updates": ft.updates, "states": int(emb.shape[0]), "draws": draws,
            "q_demo_mean": float(q_demo.mean()), "q_demo_std_over_states": float(q_demo.std()),
            "q_spread_over_draws_mean": float((q_bc.max(0).values - q_bc.min(0).values).mean()),
            "draws_above_demo_action_frac": float((q_bc > q_demo[None]).float().mean()),
            "dist_to_demo_action_chosen": float((chosen - a_demo).norm(dim=-1).mean()),
            "dist_to_demo_action_random_draw": float((a_bc[0] - a_demo).norm(dim=-1).mean()),
            # rank correlation at one state: does a higher Q go with a draw nearer the demonstrator's action?
            "q_vs_nearness_spearman": _mean_spearman(q_bc, -dist_draws),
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


def _mean_spearman(x: torch.Tensor, y: torch.Tensor) -> float:
    """Mean over columns of the Spearman correlation of ``x[:, b]`` and ``y[:, b]`` (ties broken by order)."""
    rx, ry = x.argsort(0).argsort(0).float(), y.argsort(0).argsort(0).float()
    rx, ry = rx - rx.mean(0), ry - ry.mean(0)
    return float(((rx * ry).sum(0) / (rx.norm(dim=0) * ry.norm(dim=0)).clamp_min(1e-12)).mean())


def pretrain_reports(args, **settings) -> list[dict]:  # noqa: ANN001
    """Fresh critics warm-started on the first demos of ``args.dataset``, one per CQL weight, each ranked on
    train and held-out demo states."""
    from viola_rl.agents.imitation import ImitationAgent
    from viola_rl.agents.online import OnlineFinetuner
    from viola_rl.agents.online.config import OnlineConfig
    from viola_rl.agents.online.data import OnlineReplay
    from viola_rl.data.hdf5 import demo_names, open_dataset

    with open_dataset(args.dataset) as f:  # one transition per step, demos in the order they are loaded
        lengths = [int(f["data"][name]["actions"].shape[0]) for name in demo_names(f)]
    n_train = len(lengths) - args.heldout_demos
    if args.heldout_demos < 1 or n_train < 1:
        raise SystemExit(
            f"{args.dataset} has {len(lengths)} demos: --heldout-demos must be in [1, {len(lengths) - 1}]"
        )
    bc = ImitationAgent.load(args.pretrain)  # any family with an object-centric encoder
    common = dict(method="ibrl", rl_proposal=False, il_samples=args.il_samples, seed=args.seed,
                  critic_pretrain_steps=args.critic_steps, cql_calibrated=True,
                  cql_precision=args.cql_precision, **settings)  # fmt: skip
    # every demo's transitions, encoded once, with the Monte-Carlo return Cal-QL's bound reads
    everything = OnlineReplay(OnlineConfig(**common, cql_alpha=1.0), bc.encoder, bc.policy_config.history)
    everything.load_demos(args.dataset, bc.policy_config.num_proposals)
    rows = everything.demo_buffer[: len(everything.demo_buffer)]
    if len(rows) != sum(lengths):
        raise RuntimeError(f"loaded {len(rows)} transitions where the demos have {sum(lengths)} steps")
    cut = sum(lengths[:n_train])
    train_rows, heldout_rows = rows[:cut], rows[cut:]
    reports = []
    prec = "" if args.cql_precision == "fp32" else f", cql_precision={args.cql_precision}"
    for alpha in args.cql_alpha:
        ft = OnlineFinetuner(bc, dataset=args.dataset, **common, cql_alpha=alpha)
        ft.data.reset(len(train_rows))
        ft.demo_buffer.extend(train_rows)
        metrics = ft.warm_start()
        for name, split_rows in (("train demos", train_rows), ("held-out demos", heldout_rows)):
            report = rank_states(ft, split_rows, args.states, args.draws, args.seed)
            report["folder"] = f"cql_alpha={alpha:g}{prec}, {args.critic_steps} steps: {name}"
            report["warm_start"] = {k: round(float(v), 5) for k, v in metrics.items()}
            report["demos"] = {"train": n_train, "heldout": args.heldout_demos, "dataset": str(args.dataset)}
            reports.append(report)
            log.info("%s: %s", report["folder"], {k: v for k, v in report.items() if isinstance(v, float)})
    return reports


PRETRAIN_INTRO = (
    "Fresh critics warm-started from the BC checkpoint on the first demos only (no env step), one per CQL weight; "
    "EMaQ's selector (min over the target critic's heads; the conservative term's negatives: uniform actions "
    "and BC draws at the same state, Cal-QL's bound). Each is ranked on states of the demos it trained on and of "
    "demos it never saw. Draws of the BC policy, the demonstrator's action; Spearman: over the draws at one "
    "state, of Q against nearness to the demonstrator's action (0: no relation), averaged over states."
)


def markdown(reports: list[dict], machine: dict, command: str, pretrain: bool = False) -> str:
    intro = PRETRAIN_INTRO if pretrain else (
        "Per fine-tuned model: Q from the acting selector (min over the target critic's heads) of draws of its "
        "BC policy, of the demonstrator's action and of the RL proposal, on the same demo states."
    )  # fmt: skip
    rows = [
        "# Critic ranking at one state (demo states, stored embeddings)",
        "",
        intro,
        "",
        "| run | frames | Q(s, a_demo) mean (std over states) | Q spread over draws at one state | draws above "
        "a_demo | dist. to a_demo: critic's pick / random draw | Spearman(Q, nearness to a_demo) over draws "
        "| RL proposal beats every draw |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in reports:
        rl = r.get("rl_beats_every_draw_frac")
        rho = r.get("q_vs_nearness_spearman")
        rows.append(
            f"| `{r['folder']}` | {r['frames']} | {r['q_demo_mean']:.3f} ({r['q_demo_std_over_states']:.3f}) "
            f"| {r['q_spread_over_draws_mean']:.4f} | {100 * r['draws_above_demo_action_frac']:.0f}% "
            f"| {r['dist_to_demo_action_chosen']:.3f} / {r['dist_to_demo_action_random_draw']:.3f} "
            f"| {'-' if rho is None else f'{rho:+.2f}'} | {'-' if rl is None else f'{100 * rl:.0f}%'} |"
        )
    rows += [
        "",
        f"{reports[0]['states']} states, {reports[0]['draws']} draws per state. Command: `{command}`.",
        "",
    ]
    rows += [f"{machine_line(machine)}; commit `{machine['git_commit']}`.", ""]
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="*", help="OnlineFinetuner.save() folders")
    p.add_argument("--pretrain", help="a VIOLA.save() file: rank fresh warm-started critics instead of runs")
    p.add_argument("--dataset", help="with --pretrain: the demos (HDF5 with obs/proposals)")
    p.add_argument("--heldout-demos", type=int, default=10, help="with --pretrain: last demos kept out")
    p.add_argument("--critic-steps", type=int, default=3000, help="with --pretrain: critic warm-start steps")
    p.add_argument("--cql-alpha", type=float, nargs="+", default=[0.0, 1.0, 5.0])
    p.add_argument(
        "--cql-precision", choices=("fp32", "auto"), default="fp32",
        help="with --pretrain: precision of the conservative term's out-of-data Q values (OnlineConfig.cql_precision)",
    )  # fmt: skip
    p.add_argument(
        "--il-samples", type=int, default=4, help="with --pretrain: BC draws the selector picks among"
    )
    p.add_argument("--states", type=int, default=2000)
    p.add_argument("--draws", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="results/critic_ranking")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.states < 2 or args.draws < 2:
        raise SystemExit(f"need --states >= 2 and --draws >= 2, got {args.states}, {args.draws}")
    if bool(args.runs) == bool(args.pretrain) or (args.pretrain and not args.dataset):
        raise SystemExit("give either OnlineFinetuner.save() folders, or --pretrain MODEL --dataset DEMOS")
    torch.set_num_threads(args.threads)
    if args.pretrain:
        reports = pretrain_reports(args)
    else:
        reports = [rank_report(f, args.states, args.draws, args.seed) for f in args.runs]
    machine = machine_info()
    out = Path(args.out)
    command = " ".join(["python benchmarks/critic_ranking.py", *(sys.argv[1:] if argv is None else argv)])
    md = markdown(reports, machine, command, pretrain=bool(args.pretrain))
    for suffix, text in (
        (".json", json.dumps({"reports": reports, "machine": machine}, indent=2)),
        (".md", md),
    ):
        atomic_write_text(out.with_suffix(suffix), text)
    print(md)


if __name__ == "__main__":
    main()
