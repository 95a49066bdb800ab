"""Does exploration noise alone break the cpu-preset Sorting policy? (a probe for the online fine-tuning issue)

    python benchmarks/action_noise_probe.py --sigma 0.1 --episodes 20

TD3-style fine-tuning acts with ``N(0, sigma)`` noise on its actions (``OnlineConfig.sigma``, IBRL's 0.1). This
evaluates the BC policy itself (its GMM samples, as in the paper) with that noise added and clamped to
[-1, 1], on the same fixed Canonical scenes and protocol as ``examples/bc_sorting.py``'s evaluation, and
compares with that evaluation's episodes on the same scenes. Results per episode go to
``outputs/action_noise/<sigma>.jsonl`` (resumable); the summary to ``results/action_noise_sorting.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from viola_rl.atomic import atomic_write_text
from viola_rl.hardware import machine_info, machine_line

os.environ.setdefault("MUJOCO_GL", "egl")


class NoisyActions:
    """``agent``'s actions plus ``N(0, sigma)`` noise, clamped to [-1, 1]; every other attribute is the agent's."""

    def __init__(self, agent: Any, sigma: float, seed: int = 0) -> None:
        if sigma < 0:
            raise ValueError(f"sigma must be >= 0, got {sigma!r}")
        self._agent, self.sigma = agent, float(sigma)
        self._rng = np.random.default_rng(seed)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._agent, name)

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False
    ):
        action, state = self._agent.predict(observation, state, episode_start, deterministic)
        noise = self._rng.normal(0.0, self.sigma, size=np.shape(action)).astype(np.float32)
        return np.clip(action + noise, -1.0, 1.0), state


def _successes(path: Path, scenes: set[int]) -> dict[int, bool]:
    from viola_rl.evaluation.results import ResultsFile

    return {int(e["episode"]): bool(e["success"]) for e in ResultsFile(path).episodes
            if e["episode"] in scenes and e["run"] == 0}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="outputs/bc_sorting/cpu/model.pt")
    p.add_argument("--reference", default="outputs/bc_sorting/cpu/eval_canonical_h600_sampled.jsonl",
                   help="the noise-free evaluation of the same model (bc_sorting.py's)")  # fmt: skip
    p.add_argument("--sigma", type=float, nargs="+", default=[0.1])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--horizon", type=int, default=600)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default="outputs/action_noise")
    p.add_argument("--results", default="results/action_noise_sorting")
    args = p.parse_args()

    from viola_rl.agents.imitation import ImitationAgent
    from viola_rl.evaluation.parallel import evaluate_parallel

    agent = ImitationAgent.load(args.model)
    scenes = set(range(args.episodes))
    reference = _successes(Path(args.reference), scenes)
    if len(reference) != len(scenes):
        raise SystemExit(
            f"{args.reference} lacks scenes {sorted(scenes - set(reference))}: evaluate them first"
        )
    rows = [{"sigma": 0.0, "successes": int(sum(reference.values())), "episodes": len(reference),
             "source": args.reference}]  # fmt: skip
    for sigma in args.sigma:
        path = Path(args.out) / f"sigma{sigma:g}.jsonl"
        summary = evaluate_parallel(
            NoisyActions(agent, sigma), "sorting", ("canonical",), (0,), args.episodes, results_path=path,
            num_workers=args.workers, horizon=args.horizon, method=f"VIOLA + N(0, {sigma:g}) action noise",
        )  # fmt: skip
        got = _successes(path, scenes)
        rows.append({"sigma": sigma, "successes": int(sum(got.values())), "episodes": len(got),
                     "source": str(path), "timing": summary.get("timing")})  # fmt: skip
    result = {"model": args.model, "task": "sorting", "variant": "canonical", "horizon": args.horizon,
              "scenes": f"run 0, scenes 0..{args.episodes - 1}", "sampled": True, "rows": rows,
              "machine": machine_info(agent.device, agent.config.precision)}  # fmt: skip
    Path(args.results).parent.mkdir(parents=True, exist_ok=True)
    lines = [
        "# BC policy with exploration noise on its actions (Sorting Canonical)",
        "",
        f"`{args.model}`, GMM samples plus N(0, sigma) per action dimension, clamped to [-1, 1]; "
        f"{result['scenes']}, horizon {args.horizon}.",
        "",
        "| sigma | successes | success rate |",
        "|---:|---:|---:|",
        *[
            f"| {r['sigma']:g} | {r['successes']}/{r['episodes']} | {100 * r['successes'] / r['episodes']:.0f} % |"
            for r in rows
        ],  # fmt: skip
        "",
        f"Command: `python benchmarks/action_noise_probe.py --sigma {' '.join(f'{s:g}' for s in args.sigma)} "
        f"--episodes {args.episodes}`",
        "",
        f"{machine_line(result['machine'])}; commit `{result['machine']['git_commit']}`.",
    ]
    for suffix, text in ((".json", json.dumps(result, indent=2)), (".md", "\n".join(lines) + "\n")):
        atomic_write_text(args.results + suffix, text)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
