"""Online roll-outs on Ray: TorchRL's :class:`~torchrl.collectors.distributed.RayCollector` (``collector="ray"``).

``OnlineFinetuner(bc, collector="ray", num_workers=4, frames_per_batch=400)`` collects each batch from
``num_workers`` remote TorchRL ``Collector`` s (one env each, ``frames_per_batch / num_workers`` frames each,
in sync: a batch holds one slice of every worker) on the Ray cluster of
:func:`viola_rl.distributed_ray.connect` (``ray_address``; default: a local one or ``RAY_ADDRESS``'s). After
each round of updates ``learn()`` calls ``update_policy_weights_()``, which puts the policy's weights in Ray's
object store once and has every remote collector load them before its next batch.

Each actor runs a :class:`~viola_rl.agents.online.resume.ResumableCollector`, as each worker process of the
local ``MultiSyncCollector`` does: RNGs seeded from ``seed`` and the actor's index, trajectory ids from an
offset of its own (an actor's counter is not shared as the worker processes' is), and its episode in flight
goes into a checkpoint and comes back on resume (``resume.py``). So a run on Ray collects what the same run
with ``num_workers`` local worker processes collects, and a killed run resumes as they do.

Two choices, both because of what torchrl 0.15.0 does:

- The weights go through TorchRL's :class:`~torchrl.collectors.weight_update.RayWeightUpdater` (Ray's object
  store), not the collector's default ``RayWeightSyncScheme``: that scheme receives with gloo into the remote
  policy's own parameter tensors, and gloo refuses non-contiguous ones (the channels-last convolution weights
  of our trunks): ``RuntimeError: input tensor has to be contiguous`` on the first sync.
- RayCollector always gives its actors a concurrency group, so Ray runs their methods in a thread other than
  the one that built the env; the env's GL context therefore moves threads, which
  :meth:`viola_envs.base.ViolaTableEnv._make_render_current` handles (a new context in the new thread; the
  old one is not freed from there, which would blacken the new one's frames).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from tensordict import TensorDict

from viola_rl.distributed_ray import connect

__all__ = ["make_ray_collector"]


def make_ray_collector(
    env_fns: Sequence[Callable],
    policy: Any,
    frames_per_batch: int,
    total_frames: int,
    address: str | None = None,
    *,
    seed: int = 0,
) -> Any:
    """A sync :class:`~torchrl.collectors.distributed.RayCollector` of one remote
    :class:`~viola_rl.agents.online.resume.ResumableCollector` per env factory (``frames_per_batch`` over all
    of them, so a multiple of their number; actor ``w`` seeds its RNGs from ``seed`` and ``w``), weights
    synced through Ray's object store by ``update_policy_weights_()``."""
    from viola_rl.agents.online.resume import MAX_RAY_ACTORS, TRAJ_IDS_PER_ACTOR, ResumableCollector

    n = len(env_fns)
    if frames_per_batch % n:
        raise ValueError(
            f"collector='ray' deals frames_per_batch={frames_per_batch} over num_workers={n} remote "
            "collectors; make it a multiple of num_workers"
        )
    if n > MAX_RAY_ACTORS:
        raise ValueError(f"collector='ray' takes at most {MAX_RAY_ACTORS} workers, got {n}")
    connect(address)  # before TorchRL's own ray.init, which would start a cluster with its defaults
    from torchrl.collectors.distributed import RayCollector
    from torchrl.collectors.weight_update import RayWeightUpdater

    updater = RayWeightUpdater(TensorDict.from_module(policy).data, remote_collectors=[])
    collector = RayCollector(
        list(env_fns), policy, frames_per_batch=frames_per_batch, total_frames=total_frames,
        collector_class=ResumableCollector, sync=True, weight_updater=updater,
        collector_kwargs=[{"rng_seed": seed, "traj_id_start": w * TRAJ_IDS_PER_ACTOR} for w in range(n)],
        remote_configs={"num_cpus": 1, "num_gpus": 0},
    )  # fmt: skip
    # the remote collectors exist only now: the updater passed in learns them here
    updater.remote_collectors = collector.remote_collectors
    updater._batches_since_weight_update = [0] * len(collector.remote_collectors)
    return collector
