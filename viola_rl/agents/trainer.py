"""Behaviour-cloning training loop: AdamW, cosine schedule, clipping, mixed precision, checkpoints, resume.

The loop is deliberately small and framework-light: batches are TensorDicts of shape (B, T) as the data
sampler produces them, the objective is any TorchRL ``LossModule`` whose output holds ``loss_*`` entries
(summed into the training loss), and metrics go through a ``torchrl.record.loggers`` logger.

Checkpoints (``torch.load(path, weights_only=True)`` loads them):

* ``last.pt``: everything needed to resume exactly: policy, optimiser, scheduler and grad-scaler state,
  torch / CUDA / numpy / Python RNG states (as tensors), step, the selected best weights and its loss,
  the learning curve, the logger's state and the config as a plain dict.
* ``best.pt``: the policy weights with the lowest eval-mode loss over the training data (the paper's
  checkpoint choice), plus the config.

Both are written atomically (:func:`viola_rl.atomic.atomic_torch_save`: temporary file in the same folder, then
``os.replace``).

Under torchrun the loss module runs inside ``DistributedDataParallel``, rank 0 alone writes checkpoints and
logs, and ``last.pt`` also holds every rank's RNG states; what a resume with the same or another number of
ranks restores: :mod:`viola_rl.distributed`.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn

from viola_rl.agents.presets import TrainConfig
from viola_rl.agents.rng import get_rng_state, restore_rng_state, seed_all, seeded
from viola_rl.agents.runtime import resolve_device, resolve_precision
from viola_rl.atomic import atomic_torch_save
from viola_rl.distributed import (
    all_gather_objects,
    all_reduce_sum,
    convert_batchnorm,
    data_parallel,
    init_process_group,
    rank_seed,
)
from viola_rl.hardware import oversubscription_warning
from viola_rl.modules.saved import load_weights_only

__all__ = ["Trainer"]

log = logging.getLogger(__name__)

#: a callback gets the trainer and the step's metrics; returning False stops training.
Callback = Callable[["Trainer", dict[str, float]], "bool | None"]


def _sum_losses(out: TensorDictBase) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The sum of the ``loss_*`` entries, and every scalar entry (losses and metrics) for logging."""
    losses = [v for k, v in out.items() if isinstance(k, str) and k.startswith("loss")]
    if not losses:
        raise KeyError(f"the loss module returned no 'loss_*' entries (got keys {list(out.keys())})")
    total = sum(v.float().mean() for v in losses)
    scalars = {k: v for k, v in out.items() if isinstance(k, str) and torch.is_tensor(v) and v.numel() == 1}
    return total, scalars


# ----------------------------------------------------------------------------------------------- trainer
class Trainer:
    """Trains ``policy`` by minimising ``loss_module`` on batches drawn from ``sample()``.

    Args:
        policy: the module whose weights are checkpointed (the actor).
        loss_module: maps a (B, T) batch to a TensorDict with ``loss_*`` entries; holds ``policy``.
        sample: returns the next training batch (TensorDict, shape (B, T), with ``mask``).
        config: the run's settings.
        steps_per_epoch: optimiser steps that make one pass over the dataset's windows.
        augment: applied to each training batch on the device (not to the checkpoint-selection batches).
        channels_last: store the loss module's conv weights channels-last (the fast convolution layout on CPU;
            :func:`~viola_rl.agents.training.make_trainer` passes the policy config's ``channels_last``).
        logger: a ``torchrl.record.loggers`` logger, or None.
        checkpoint_dir: where ``last.pt`` / ``best.pt`` go; None keeps everything in memory.
        extra: plain data stored in every checkpoint (e.g. the model config for rebuilding).
        generators: private ``torch.Generator`` s the sampler or augmentation draw from (their states are
            checkpointed, and seeded for the checkpoint-selection pass); the global RNGs always are.
        heldout_sample: returns a batch of held-out windows (demos the run does not train on); when given, the
            eval-mode loss on ``checkpoint_batches`` fixed held-out windows is measured at every selection
            pass and snapshot (``curve["heldout_step"]`` / ``curve["heldout_loss"]``, logged as
            ``val/heldout_loss``). It is recorded, not used for the selection of ``best.pt``.
        mask_key: the loss is a mean over the batch's True entries of this key (``"mask"``: the real steps).
            With several ranks, each rank's loss is weighted by its share of them, so the averaged gradient
            is that of the mean over the global batch. None: the loss is a mean over equal-sized batches.
    """

    def __init__(
        self,
        policy: nn.Module,
        loss_module: nn.Module,
        sample: Callable[[], TensorDictBase],
        config: TrainConfig,
        *,
        steps_per_epoch: int,
        augment: Callable[[TensorDictBase], TensorDictBase] | None = None,
        channels_last: bool = True,
        logger: Any = None,
        checkpoint_dir: str | os.PathLike | None = None,
        extra: dict[str, Any] | None = None,
        generators: Sequence[torch.Generator] = (),
        heldout_sample: Callable[[], TensorDictBase] | None = None,
        mask_key: str | None = None,
    ) -> None:
        self.config = config
        self.mask_key = mask_key
        self.heldout_sample = heldout_sample
        self.generators = list(generators)
        self.device = resolve_device(config.device)
        #: this process's torchrun job (None: a plain process)
        self.dist = init_process_group(self.device)
        self.world_size = 1 if self.dist is None else self.dist.world_size
        self.is_main = self.dist is None or self.dist.is_main
        self.policy = policy
        self.loss_module = loss_module.to(self.device)
        if channels_last:
            self.loss_module.to(memory_format=torch.channels_last)
        if self.world_size > 1:
            n_bn = convert_batchnorm(self.loss_module)
            log.info("rank %d: %d BatchNorm layers use the global batch's statistics", self.dist.rank, n_bn)
        if self.dist is not None:  # every rank its own augmentation / dropout stream
            seed_all(rank_seed(config.seed, self.dist.rank))
        self.sample = sample
        self.augment = augment
        self.logger = logger if self.is_main else None
        self.checkpoint_dir = None if checkpoint_dir is None else Path(checkpoint_dir)
        self.extra = dict(extra or {})
        self.steps_per_epoch = max(1, int(steps_per_epoch))
        self.total_steps = self._total_steps()
        self.checkpoint_every = config.checkpoint_every or 5 * self.steps_per_epoch
        self.autocast_dtype = resolve_precision(config.precision, self.device)
        params = list(dict.fromkeys(p for p in self.loss_module.parameters() if p.requires_grad))
        self.optimizer = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
        self.scheduler = self._make_scheduler()
        use_scaler = self.autocast_dtype is torch.float16 and self.device.type == "cuda"
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=use_scaler)
        self._forward = torch.compile(self.loss_module) if config.compile else self.loss_module
        self._train_forward = self._forward
        if self.dist is not None:
            self._train_forward = self._data_parallel()
        self.step = 0
        self.best_loss = math.inf
        self.best_step = -1
        self.best_state: dict[str, torch.Tensor] | None = None
        self.curve: dict[str, list[float]] = {
            "step": [], "loss": [], "ckpt_step": [], "ckpt_loss": [], "heldout_step": [], "heldout_loss": []
        }  # fmt: skip

    # ---- configuration
    def _total_steps(self) -> int:
        if self.config.total_steps is not None:
            return int(self.config.total_steps)
        return max(1, math.ceil(float(self.config.epochs) * self.steps_per_epoch))

    def _make_scheduler(self) -> torch.optim.lr_scheduler.LRScheduler:
        cfg = self.config
        if cfg.lr_schedule == "cosine":
            return torch.optim.lr_scheduler.CosineAnnealingLR(
                self.optimizer, T_max=self.total_steps, eta_min=cfg.lr_min
            )
        if cfg.lr_schedule == "cosine_restarts":
            return torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(
                self.optimizer, T_0=self.steps_per_epoch, eta_min=cfg.lr_min
            )
        return torch.optim.lr_scheduler.LambdaLR(self.optimizer, lambda _: 1.0)

    def _data_parallel(self) -> nn.Module:
        """The loss module inside DDP; which parameters get no gradient is probed once on a fixed batch in
        eval mode (nothing is updated, every RNG is put back)."""

        def probe_loss() -> torch.Tensor:
            with seeded(self.config.seed + 3, self.generators):
                batch = self.sample().to(self.device)
                with self._autocast():
                    return _sum_losses(self.loss_module(batch))[0]

        ddp = data_parallel(self.loss_module, self.device, probe_loss)
        return torch.compile(ddp) if self.config.compile else ddp

    def _weight(self, batch: TensorDictBase) -> float:
        """How much this batch counts in a mean over batches: its real steps under ``mask_key``, else 1."""
        if self.mask_key is not None and self.mask_key in batch.keys():
            return float(batch[self.mask_key].sum())
        return 1.0

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.autocast_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=self.autocast_dtype)

    # ---- one step
    def train_step(self) -> dict[str, float]:
        """One optimiser step on a fresh batch; returns its metrics."""
        self.loss_module.train()
        t0 = time.perf_counter()
        batch = self.sample().to(self.device)
        if self.augment is not None:
            batch = self.augment(batch)
        with self._autocast():
            out = self._train_forward(batch)
        loss, parts = _sum_losses(out)
        n_pred = int(batch["mask"].sum()) if "mask" in batch.keys() else batch.numel()
        scale, global_loss, parts, n_pred = self._reduce_step(batch, loss, parts, n_pred)
        if not math.isfinite(global_loss):
            raise FloatingPointError(
                f"training loss is {global_loss} at step {self.step}; lower lr or grad_clip"
            )
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss * scale if scale != 1.0 else loss).backward()
        grad_norm = math.nan
        if self.config.grad_clip is not None:
            self.scaler.unscale_(self.optimizer)
            grad_norm = float(
                nn.utils.clip_grad_norm_(self.optimizer.param_groups[0]["params"], self.config.grad_clip)
            )
        self.scaler.step(self.optimizer)
        self.scaler.update()
        lr = self.optimizer.param_groups[0]["lr"]
        self.scheduler.step()
        self.step += 1
        dt = max(time.perf_counter() - t0, 1e-9)
        metrics = {f"train/{k}": v for k, v in parts.items()}
        metrics.update({"train/loss": global_loss, "train/lr": lr, "train/grad_norm": grad_norm})
        metrics["charts/predictions_per_s"] = n_pred / dt
        return metrics

    def _reduce_step(
        self, batch: TensorDictBase, loss: torch.Tensor, parts: dict[str, torch.Tensor], n_pred: int
    ) -> tuple[float, float, dict[str, float], int]:
        """(the factor on this rank's loss before backward, the global batch's loss, its metrics averaged
        over the ranks, its predictions). One small all-reduce under torchrun; none in a plain process."""
        values = {k: float(v.detach().float().mean()) for k, v in parts.items()}
        if self.dist is None:
            return 1.0, float(loss.detach()), values, n_pred
        w = self._weight(batch)
        names = sorted(values)
        local = torch.tensor([w, w * float(loss.detach()), float(n_pred), *(values[k] for k in names)])
        total = all_reduce_sum(local).tolist()
        averaged = {k: v / self.world_size for k, v in zip(names, total[3:])}
        return self.world_size * w / total[0], total[1] / total[0], averaged, int(total[2])

    # ---- checkpoint selection
    @torch.no_grad()
    def _fixed_windows_loss(self, sample: Callable[[], TensorDictBase], seed: int) -> float:
        was_training = self.loss_module.training
        self.loss_module.eval()
        per_batch: list[tuple[float, float]] = []  # (weight * loss, weight) of each batch on this rank
        try:
            with seeded(seed, self.generators):
                for _ in range(self.config.checkpoint_batches):
                    batch = sample().to(self.device)
                    with self._autocast():
                        loss, _ = _sum_losses(self._forward(batch))
                    w = self._weight(batch) if self.dist is not None else 1.0
                    per_batch.append((w * float(loss), w))
        finally:
            self.loss_module.train(was_training)
        # each batch's loss over the global batch (the ranks' shares summed), then the mean over batches
        totals = all_reduce_sum(torch.tensor(per_batch, dtype=torch.float64)).tolist()
        return sum(a / b for a, b in totals) / max(len(totals), 1)

    def selection_loss(self) -> float:
        """Eval-mode loss averaged over ``checkpoint_batches`` fixed windows of the training data."""
        return self._fixed_windows_loss(self.sample, self.config.seed + 1)

    def heldout_loss(self) -> float | None:
        """Eval-mode loss over ``checkpoint_batches`` fixed held-out windows (None without held-out data).

        The windows depend only on the config's seed, so every step (and every run of a tuning grid with the
        same seed and data) is measured on the same ones."""
        if self.heldout_sample is None:
            return None
        return self._fixed_windows_loss(self.heldout_sample, self.config.seed + 2)

    def _record_heldout(self) -> float | None:
        if self.curve["heldout_step"] and self.curve["heldout_step"][-1] == float(self.step):
            return self.curve["heldout_loss"][-1]
        loss = self.heldout_loss()
        if loss is None:
            return None
        self.curve["heldout_step"].append(float(self.step))
        self.curve["heldout_loss"].append(loss)
        if self.logger is not None:
            self.logger.log_scalar("val/heldout_loss", loss, step=self.step)
        return loss

    def snapshot_path(self, step: int) -> Path:
        if self.checkpoint_dir is None:
            raise ValueError("snapshots need a checkpoint_dir")
        return self.checkpoint_dir / f"step_{int(step):06d}.pt"

    def _snapshot(self) -> None:
        """Keep the current weights as ``checkpoints/step_<N>.pt`` (same layout as ``best.pt``)."""
        if self.checkpoint_dir is None:
            return
        heldout = self._record_heldout()  # every rank: the held-out pass is over the global batch
        if not self.is_main:
            return
        state = {k: v.detach().to("cpu", copy=True) for k, v in self.policy.state_dict().items()}
        payload = {
            "policy": state,
            "config": self.config.to_dict(),
            "step": self.step,
            "loss": heldout,
            "extra": copy.deepcopy(self.extra),
        }
        atomic_torch_save(payload, self.snapshot_path(self.step))

    def _select(self) -> float:
        loss = self.selection_loss()
        self._record_heldout()
        self.curve["ckpt_step"].append(float(self.step))
        self.curve["ckpt_loss"].append(loss)
        if loss < self.best_loss:
            self.best_loss, self.best_step = loss, self.step
            self.best_state = {
                k: v.detach().to("cpu", copy=True) for k, v in self.policy.state_dict().items()
            }
            if self.checkpoint_dir is not None and self.is_main:
                atomic_torch_save(self.best_checkpoint(), self.checkpoint_dir / "best.pt")
        if self.logger is not None:
            self.logger.log_scalar("train/selection_loss", loss, step=self.step)
        log.info(
            "step %d: selection loss %.4f (best %.4f at %d)", self.step, loss, self.best_loss, self.best_step
        )
        return loss

    # ---- the loop
    def fit(
        self,
        total_steps: int | None = None,
        callback: Callback | None = None,
        progress_bar: bool = True,
    ) -> dict[str, Any]:
        """Train until ``total_steps`` (default: the config's length); resumes from ``self.step``."""
        from tqdm.auto import tqdm

        end = self.total_steps if total_steps is None else int(total_steps)
        if self.device.type == "cpu" and self.step < end and (busy := oversubscription_warning()) is not None:
            log.warning(busy)
        show = progress_bar and self.is_main
        bar = tqdm(total=end, initial=self.step, disable=not show, desc="train", unit="step")
        metrics: dict[str, float] = {}
        try:
            while self.step < end:
                metrics = self.train_step()
                self.curve["step"].append(float(self.step))
                self.curve["loss"].append(metrics["train/loss"])
                if self.logger is not None and (self.step % self.config.log_every == 0 or self.step == end):
                    for name, value in metrics.items():
                        if math.isfinite(value):
                            self.logger.log_scalar(name, value, step=self.step)
                bar.update(1)
                bar.set_postfix(
                    loss=f"{metrics['train/loss']:.3f}",
                    lr=f"{metrics['train/lr']:.1e}",
                    pred_s=f"{metrics['charts/predictions_per_s']:.0f}",
                )
                snap = self.config.snapshot_every
                if snap and self.step % snap == 0:
                    self._snapshot()  # before last.pt: a resume from last.pt never misses a snapshot
                if self.step % self.checkpoint_every == 0 or self.step == end:
                    self._select()
                    if self.checkpoint_dir is not None:
                        state = self.state_dict()  # every rank: it gathers their RNG states
                        if self.is_main:
                            atomic_torch_save(state, self.checkpoint_dir / "last.pt")
                if callback is not None and callback(self, metrics) is False:
                    log.info("callback stopped training at step %d", self.step)
                    break
        finally:
            bar.close()
        return {"step": self.step, "best_loss": self.best_loss, "best_step": self.best_step, **metrics}

    def load_best_into_policy(self) -> bool:
        """Put the selected (lowest-loss) weights into the policy; False if none was selected yet."""
        if self.best_state is None:
            return False
        self.policy.load_state_dict(self.best_state)
        return True

    # ---- state
    def best_checkpoint(self) -> dict[str, Any]:
        return {
            "policy": self.best_state,
            "config": self.config.to_dict(),
            "step": self.best_step,
            "loss": self.best_loss,
            "extra": copy.deepcopy(self.extra),
        }

    def state_dict(self) -> dict[str, Any]:
        """Everything for an exact resume (plain containers and tensors only). Under torchrun every rank
        must call it (it gathers the ranks' RNG states)."""
        state = {
            "format": "viola_rl.trainer/1",
            "policy": self.policy.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "rng": get_rng_state(self.generators),
            "step": self.step,
            "best_loss": self.best_loss,
            "best_step": self.best_step,
            "best_state": self.best_state,
            "curve": copy.deepcopy(self.curve),
            "config": self.config.to_dict(),
            "logger": self.logger.state_dict() if hasattr(self.logger, "state_dict") else None,
            "extra": copy.deepcopy(self.extra),
            "world_size": self.world_size,
        }
        if self.dist is not None:
            state["rank_rng"] = all_gather_objects(get_rng_state())
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("format") != "viola_rl.trainer/1":
            raise ValueError("not a viola_rl trainer checkpoint (expected a 'last.pt' written by Trainer)")
        self.policy.load_state_dict(state["policy"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.scaler.load_state_dict(state["scaler"])
        self.step = int(state["step"])
        rank = None if self.dist is None else self.dist.rank
        restore_rng_state(state, self.generators, rank, self.world_size, self.config.seed, self.step)
        self.best_loss = float(state["best_loss"])
        self.best_step = int(state["best_step"])
        self.best_state = state["best_state"]
        self.curve = {k: list(v) for k, v in state["curve"].items()}
        for key in ("heldout_step", "heldout_loss"):  # checkpoints from before the held-out loss
            self.curve.setdefault(key, [])

    def save(self, path: str | os.PathLike) -> Path:
        return atomic_torch_save(self.state_dict(), path)

    def resume(self, path: str | os.PathLike) -> None:
        """Load ``last.pt`` (or any file :meth:`save` wrote) and continue from its step."""
        self.load_state_dict(
            load_weights_only(
                path, "training checkpoint", "pass a last.pt that Trainer.save wrote, or start afresh"
            )
        )
        log.info("resumed from %s at step %d", path, self.step)
