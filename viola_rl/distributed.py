"""Data-parallel training: the torchrun environment, the process group, and synchronised BatchNorm.

``torchrun --nproc_per_node N -m viola_rl train ...`` starts N processes with ``RANK``, ``WORLD_SIZE`` and
``LOCAL_RANK`` set; :func:`env_context` reads them (None in a plain process) and :func:`init_process_group`
joins the group: gloo on the CPU, NCCL on CUDA (each rank on ``cuda:LOCAL_RANK``). The trainer wraps its
loss module in ``torch.nn.parallel.DistributedDataParallel``, which averages the gradients.

What makes N ranks at batch B/N follow one process at batch B (:class:`viola_rl.agents.trainer.Trainer`):

* the sampler of every rank draws the same global batch of B windows from a generator seeded the same on
  every rank, and each rank keeps its own B/N of them (:class:`viola_rl.data.sampler.SequenceDataset`
  ``shard``): the ranks' windows are disjoint draws, and the global batch at a step does not depend on N;
* the masked-mean loss of each rank is weighted by its share of the global batch's real steps, so the
  averaged gradient is that of the mean over the whole batch;
* BatchNorm normalises with the statistics of the whole global batch (:class:`DistributedBatchNorm2d`).

Random augmentation and dropout draw from each rank's own global RNG, so they match one process in
distribution, not sample for sample.

Resuming a torchrun run's ``last.pt`` (which holds the world size and every rank's RNG states):

* with the same number of ranks continues exactly (the same weights as a run that was never stopped);
* with another number of ranks (or in a plain process) restores weights, optimiser, schedule, step, curve and
  the selected best exactly; the shared sampling generator continues where it was between torchrun jobs (the
  same global batches follow, since they do not depend on N), while each rank's augmentation and dropout
  streams start again from :func:`rank_seed` ``(seed, rank, step)``.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

__all__ = [
    "DistContext",
    "DistributedBatchNorm2d",
    "all_gather_objects",
    "all_reduce_sum",
    "convert_batchnorm",
    "data_parallel",
    "env_context",
    "init_process_group",
    "per_rank_batch",
    "rank_seed",
]

log = logging.getLogger(__name__)

_ENV = ("RANK", "WORLD_SIZE", "LOCAL_RANK")


@dataclass(frozen=True)
class DistContext:
    """This process's place in a torchrun job."""

    rank: int
    world_size: int
    local_rank: int

    @property
    def is_main(self) -> bool:
        """Rank 0: the one process that writes checkpoints, logs and model files."""
        return self.rank == 0


def env_context() -> DistContext | None:
    """The torchrun job this process belongs to (from ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``), or None."""
    if not all(name in os.environ for name in _ENV):
        return None
    try:
        rank, world, local = (int(os.environ[name]) for name in _ENV)
    except ValueError as e:
        raise ValueError(f"torchrun variables must be integers, got {[os.environ[n] for n in _ENV]}") from e
    if not 0 <= rank < world:
        raise ValueError(f"RANK={rank} is outside WORLD_SIZE={world}")
    return DistContext(rank, world, local)


def init_process_group(device: torch.device) -> DistContext | None:
    """Join this torchrun job's process group (once): NCCL when ``device`` is CUDA, else gloo. None in a
    plain process. The process group's rendezvous is torchrun's (``MASTER_ADDR`` / ``MASTER_PORT``)."""
    ctx = env_context()
    if ctx is None:
        return None
    if not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        kwargs: dict[str, Any] = {"backend": backend, "timeout": timedelta(minutes=30)}
        if device.type == "cuda":
            torch.cuda.set_device(device)
            kwargs["device_id"] = device
        dist.init_process_group(rank=ctx.rank, world_size=ctx.world_size, **kwargs)
        log.info("rank %d of %d joined the %s process group", ctx.rank, ctx.world_size, backend)
    return ctx


def per_rank_batch(global_batch: int, world_size: int) -> int:
    """The batch of one rank when ``world_size`` ranks share a global batch of ``global_batch`` windows."""
    if global_batch % world_size:
        raise ValueError(
            f"batch_size={global_batch} does not split over {world_size} ranks; use a batch size divisible "
            f"by the number of processes (--set batch_size={world_size * max(1, global_batch // world_size)})"
        )
    return global_batch // world_size


def rank_seed(seed: int, rank: int, step: int = 0) -> int:
    """A seed for the private random streams (augmentation, dropout) of ``rank`` from ``step`` on."""
    return int(np.random.SeedSequence([int(seed), int(rank), int(step)]).generate_state(1)[0])


def all_reduce_sum(values: torch.Tensor) -> torch.Tensor:
    """``values`` summed over the ranks (unchanged without a process group); for metrics and counts."""
    if not (dist.is_initialized() and dist.get_world_size() > 1):
        return values
    device = torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" else "cpu"
    out = values.detach().to(device, torch.float64, copy=True)
    dist.all_reduce(out)
    return out.to(values.device)


def all_gather_objects(obj: Any) -> list[Any]:
    """Every rank's ``obj``, in rank order ([obj] without a process group)."""
    if not (dist.is_initialized() and dist.get_world_size() > 1):
        return [obj]
    out: list[Any] = [None] * dist.get_world_size()
    dist.all_gather_object(out, obj)
    return out


# ------------------------------------------------------------------------------------------ BatchNorm
class DistributedBatchNorm2d(nn.BatchNorm2d):
    """A ``BatchNorm2d`` that, in training mode inside a process group of several ranks, normalises with the
    mean and variance of the whole global batch (and updates its running statistics from them).

    Why not ``torch.nn.SyncBatchNorm``: its kernels run on CUDA only (it refuses CPU tensors, so a gloo job
    could not use it), and it is not a ``BatchNorm2d``, so the inference copy that folds BatchNorm into
    the convolutions (:mod:`viola_rl.fusion`) would no longer fold it. Here the per-channel count, sum and
    sum of squares go through torch's functional ``all_reduce``, which is differentiable (its backward is an
    all-reduce of the gradients), so the backward pass is that of BatchNorm over the global batch. The state
    dict is BatchNorm2d's.
    Outside training, or alone, it is plain ``BatchNorm2d``.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        # torch's recommended replacement for the deprecated torch.distributed.nn.functional.all_reduce
        from torch.distributed._functional_collectives import all_reduce

        xf = x.float()
        count = torch.tensor([x.numel() / x.shape[1]], device=x.device, dtype=torch.float32)
        local = torch.cat([xf.sum((0, 2, 3)), (xf * xf).sum((0, 2, 3)), count])
        total = all_reduce(local, "sum", dist.group.WORLD)
        c = x.shape[1]
        n = total[-1]
        mean = total[:c] / n
        var = (total[c : 2 * c] / n - mean * mean).clamp_min(0.0)
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                self.running_mean.lerp_(mean.detach().to(self.running_mean.dtype), m)
                unbiased = var.detach() * (n / (n - 1).clamp_min(1.0))
                self.running_var.lerp_(unbiased.to(self.running_var.dtype), m)
        shape = (1, c, 1, 1)
        y = (xf - mean.view(shape)) * torch.rsqrt(var.view(shape) + self.eps)
        if self.affine:
            y = y * self.weight.view(shape) + self.bias.view(shape)
        return y.to(x.dtype) if x.dtype != y.dtype else y


def convert_batchnorm(module: nn.Module) -> int:
    """Replace every ``BatchNorm2d`` inside ``module`` by a :class:`DistributedBatchNorm2d` holding the same
    parameter and buffer tensors (so optimisers and state dicts are unchanged); returns how many."""
    count = 0
    for child in module.modules():
        if type(child) is nn.BatchNorm2d:
            # a class change only: the same Parameters, buffers and hooks stay in place
            child.__class__ = DistributedBatchNorm2d
            count += 1
    return count


def data_parallel(
    module: nn.Module, device: torch.device, probe_loss: Callable[[], torch.Tensor]
) -> nn.Module:
    """``module`` inside ``DistributedDataParallel`` (rank 0's weights and buffers broadcast to all).

    ``probe_loss()`` computes one loss of ``module`` (run here once in eval mode, no update): the trainable
    parameters it gives no gradient turn on DDP's unused-parameter search, which costs a graph walk per step,
    only where there are some."""
    from torch.nn.parallel import DistributedDataParallel

    named = [(n, p) for n, p in module.named_parameters() if p.requires_grad]
    was_training = module.training
    module.eval()
    try:
        grads = torch.autograd.grad(probe_loss(), [p for _, p in named], allow_unused=True)
    finally:
        module.train(was_training)
    unused = [n for (n, _), g in zip(named, grads) if g is None]
    if unused:
        log.warning("%d parameter(s) get no gradient (%s ...): DDP looks for them every step", len(unused),
                    ", ".join(unused[:3]))  # fmt: skip
    device_ids = [device.index] if device.type == "cuda" else None
    return DistributedDataParallel(module, device_ids=device_ids, find_unused_parameters=bool(unused))
