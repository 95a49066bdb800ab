"""Evaluation throughput on Ray against the local evaluator, and what the Ray driver costs per episode.

    MUJOCO_GL=egl python benchmarks/distributed_eval.py --episodes 6 --horizon 20

Every case is one :func:`viola_rl.evaluation.parallel.evaluate_parallel` call on the same stored Sorting
scenes (run 0, the first ``--episodes``) with an untrained VIOLA of the ``--preset``'s size (it never succeeds,
so every case plays the same ``episodes * (5 + horizon)`` env steps), into a fresh results file:

- ``local_1`` / ``local_2``: the local evaluator with 1 and 2 env workers (TorchRL ``SerialEnv`` /
  ``ParallelEnv``; the policy in this process, batched over the workers);
- ``ray_1`` / ``ray_2``: 1 and 2 Ray actors of a local cluster (``ray.init(num_cpus=2)``), each with its own
  policy copy and env, one scene per call (:mod:`viola_rl.evaluation.ray_eval`).

Rates (episodes/s, env steps/s, warm-up included) are over the evaluation loop, after the envs are built
(``build_s``, reported apart, as are the cluster's and the actors' start). The driver's overhead per episode:
``overhead`` = a call's time from being sent to its result being back in the driver, minus the time the
actor spent in it (serialisation, scheduling, transfer, waiting for the driver), averaged over episodes;
``driver busy`` = the driver's time outside ``ray.wait`` (dealing, appending to the results file) per episode.
Writes ``results/distributed.json`` and ``.md`` with the CPU, the commit and the load average.
"""

from __future__ import annotations

import argparse
import logging
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from viola_rl.atomic import atomic_write_json, atomic_write_text  # noqa: E402
from viola_rl.hardware import machine_info, machine_line  # noqa: E402

log = logging.getLogger("distributed_eval")


def _case(agent, name: str, workers: int, ray: bool, args: argparse.Namespace, tmp: Path) -> dict:
    from viola_rl.evaluation.parallel import evaluate_parallel

    t0 = time.perf_counter()
    out = evaluate_parallel(
        agent, args.task, [args.variant], [0], args.episodes, results_path=tmp / f"{name}.jsonl",
        num_workers=workers, horizon=args.horizon, ray=True if ray else None, inference_threads=1,
    )  # fmt: skip
    t = dict(out["timing"][args.variant])
    t["wall_s"] = time.perf_counter() - t0
    n = args.episodes
    t["episodes"] = n
    t["episodes_per_s"] = n / t["seconds"]
    if ray:
        t["overhead_ms_per_episode"] = 1000 * t["overhead_s"] / n
        t["driver_busy_ms_per_episode"] = 1000 * t["driver_s"] / n
        t["actor_ms_per_episode"] = 1000 * t["actor_s"] / n
    return {k: round(v, 4) if isinstance(v, float) else v for k, v in t.items()}


def _markdown(res: dict) -> str:
    m, a = res["machine"], res["args"]
    rows = [
        "| case | episodes/s | env steps/s | env build s | driver overhead ms/episode | driver busy ms/episode |",
        "|---|---|---|---|---|---|",
    ]
    for name, c in res["cases"].items():
        over = f"{c['overhead_ms_per_episode']:.1f}" if "overhead_ms_per_episode" in c else "-"
        busy = f"{c['driver_busy_ms_per_episode']:.1f}" if "driver_busy_ms_per_episode" in c else "-"
        rows.append(f"| {res['labels'][name]} | {c['episodes_per_s']:.3f} | {c['steps_per_s']:.1f} | "
                    f"{c['build_s']:.1f} | {over} | {busy} |")  # fmt: skip
    local1 = res["cases"]["local_1"]["steps_per_s"]
    c1, c2 = res["cases"]["ray_1"], res["cases"]["ray_2"]
    ratios = ", ".join(f"{n} {c['steps_per_s'] / local1:.2f}x" for n, c in res["cases"].items())
    return "\n".join([
        "# Evaluation on Ray against the local evaluator",
        "",
        f"`python benchmarks/distributed_eval.py --episodes {a['episodes']} --horizon {a['horizon']}` "
        f"({res['date']}). {a['episodes']} stored {a['task']}/{a['variant']} scenes (run 0), horizon "
        f"{a['horizon']} policy steps + 5 warm-up, untrained VIOLA of the `{a['preset']}` preset "
        f"({res['image_size']} px), 1 torch thread per process, Ray {res['ray_version']} on a local cluster of "
        f"2 CPUs (started in {res['ray_init_s']:.1f} s).",
        "",
        "**The timings are contaminated**: a long training job ran at nice 10 on both cores (and other work "
        f"beside it); load average {m['load_average']} at the start, {res['load_average_end']} at the end. "
        "Read the ratios between cases of this run, not the absolute rates.",
        "",
        *rows,
        "",
        f"Env steps/s relative to the local evaluator with 1 worker: {ratios}.",
        "",
        f"A Ray actor's time per episode: {c1['actor_ms_per_episode']:.0f} ms with 1 actor, "
        f"{c2['actor_ms_per_episode']:.0f} ms with 2. Each actor runs its own policy (one call per env step, "
        "batch of one), where the local evaluator's workers share one batched call per step; on a machine "
        "whose cores are already taken, a second actor process mostly divides the same CPU time. The driver's "
        "share is the overhead column: milliseconds per episode against seconds of episode.",
        "",
        "Episodes/s and env steps/s are over the evaluation loop after every env was built (\"env build\"). "
        "Ray's driver overhead: per call, the time from sending it to its result being back in the driver "
        "minus the actor's own time in the call (serialisation, scheduling, transfer, waiting for the "
        "driver); driver busy: the driver's time outside `ray.wait` per episode (dealing, appending the "
        "result). Actors' start (policy copy received, stack imported): "
        + ", ".join(f"{n} {c['actors_start_s']:.1f} s" for n, c in res["cases"].items() if "actors_start_s" in c)
        + ".",
        "",
        f"{machine_line(m)}, torchrl {m['torchrl']}; commit `{m['git_commit']}`.",
        "",
    ])  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="sorting")
    p.add_argument("--variant", default="canonical")
    p.add_argument("--episodes", type=int, default=6)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--preset", default="cpu", help="agent preset whose model sizes are benchmarked")
    p.add_argument("--out", default="results/distributed")
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    import ray
    import torch

    from viola_rl.agents.viola import VIOLA

    torch.set_num_threads(1)
    agent = VIOLA(args.task, None, args.preset, logger=None)
    agent.get_proposal_module()  # built once here, not inside the first timed case
    machine = machine_info()
    t0 = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
    ray_init_s = time.perf_counter() - t0
    labels = {"local_1": "local, 1 env worker", "local_2": "local, 2 env workers",
              "ray_1": "Ray, 1 actor", "ray_2": "Ray, 2 actors"}  # fmt: skip
    cases = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, workers, on_ray in (("local_1", 1, False), ("local_2", 2, False), ("ray_1", 1, True),
                                      ("ray_2", 2, True)):  # fmt: skip
            cases[name] = _case(agent, name, workers, on_ray, args, Path(tmp))
            log.info("%s: %s", name, cases[name])
    ray.shutdown()
    res = {
        "args": vars(args), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "machine": machine,
        "load_average_end": [round(x, 2) for x in os.getloadavg()], "ray_version": ray.__version__,
        "ray_init_s": round(ray_init_s, 2), "image_size": agent.policy_config.image_size, "labels": labels,
        "cases": cases,
        "contamination": "a long training job ran at nice 10 on both cores during the measurement",
    }  # fmt: skip
    out = Path(args.out)
    atomic_write_json(out.with_suffix(".json"), res, indent=2)
    atomic_write_text(out.with_suffix(".md"), _markdown(res))
    print(_markdown(res))


if __name__ == "__main__":
    main()
