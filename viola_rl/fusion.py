"""Inference copies of conv nets: BatchNorm folded into the preceding convolution, channels-last weights.

At acting time a policy runs its CNNs on one frame per environment, in eval mode and without gradients. There
a ``Conv2d -> BatchNorm2d`` pair is one affine map, so the BatchNorm can be folded into the convolution's weight
and bias (``torch.nn.utils.fusion.fuse_conv_bn_eval``): the same function up to float rounding, one kernel less
per layer. :class:`InferenceCopy` keeps such a copy next to the trained module and rebuilds it whenever the
module's parameters or buffers change (an optimiser step, ``load_state_dict``, ``.to()``), detected through the
tensors' version counters and storage addresses, so training code never sees it and never has to invalidate it.
The trained module, its state dict and checkpoints are untouched.

The copy's convolutions also always take oneDNN's kernel on the CPU in fp32 (:class:`OneDNNConv2d`). PyTorch
sends a batch-1 fp32 convolution with a 3x3 kernel and fewer than 20,480 input elements to its native
im2col + GEMM kernel; acting on one frame, ResNet-18's ``layer1`` and ``layer2`` at 64 px are all such
convolutions, and oneDNN's kernel runs them faster (``benchmarks/inference_latency.py --native-conv-baseline``
measures what that changes in a closed-loop step). Batched inputs and bf16 take oneDNN anyway.
"""

from __future__ import annotations

import copy
import itertools

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval
from torchvision.models.resnet import BasicBlock, Bottleneck

__all__ = ["InferenceCopy", "OneDNNConv2d", "fold_batchnorm"]


class OneDNNConv2d(nn.Conv2d):
    """``nn.Conv2d`` whose fp32 CPU forward always runs oneDNN's convolution (``torch.mkldnn_convolution``),
    where PyTorch's own dispatch would pick its slower native kernel for small batch-1 inputs.

    Same parameters and state dict as ``nn.Conv2d``, the same function up to float rounding. Other devices and
    dtypes, string paddings (``"same"``), non-zero padding modes and builds without oneDNN take
    ``nn.Conv2d``'s own path, as every input does while the class attribute ``enabled`` is False (a switch for
    comparing the two kernels, as ``benchmarks/inference_latency.py --native-conv-baseline`` does)."""

    enabled: bool = True

    def _conv_forward(
        self, input: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None
    ) -> torch.Tensor:
        if (
            self.enabled
            and input.device.type == "cpu"
            and input.dtype == torch.float32
            and weight.dtype == torch.float32
            and self.padding_mode == "zeros"
            and not isinstance(self.padding, str)
            and torch.backends.mkldnn.is_available()
        ):
            return torch.mkldnn_convolution(
                input, weight, bias, self.padding, self.stride, self.dilation, self.groups
            )
        return super()._conv_forward(input, weight, bias)


def _fold_sequential(seq: nn.Sequential) -> None:
    children = list(seq.children())
    for i in range(len(children) - 1):
        conv, bn = children[i], children[i + 1]
        if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d) and bn.track_running_stats:
            seq[i] = fuse_conv_bn_eval(conv, bn)
            seq[i + 1] = nn.Identity()
            children[i + 1] = seq[i + 1]


def _fold_block(block: nn.Module) -> None:
    pairs = [("conv1", "bn1"), ("conv2", "bn2")] + (
        [("conv3", "bn3")] if isinstance(block, Bottleneck) else []
    )
    for conv_name, bn_name in pairs:
        setattr(block, conv_name, fuse_conv_bn_eval(getattr(block, conv_name), getattr(block, bn_name)))
        setattr(block, bn_name, nn.Identity())


def fold_batchnorm(module: nn.Module, channels_last: bool = True, onednn: bool = True) -> nn.Module:
    """An eval-mode deep copy of ``module`` with every BatchNorm2d that directly follows a Conv2d (in an
    ``nn.Sequential``, or inside a torchvision ResNet block) folded into it; optionally channels-last, and
    (``onednn``) with every plain ``nn.Conv2d`` made an :class:`OneDNNConv2d`.

    The copy computes the same function as ``module.eval()`` up to float rounding. BatchNorms that follow
    anything else are kept (and keep their running statistics)."""
    out = copy.deepcopy(module).eval()
    for m in list(out.modules()):
        if isinstance(m, (BasicBlock, Bottleneck)):
            _fold_block(m)
        elif isinstance(m, nn.Sequential):
            _fold_sequential(m)
    if onednn:
        for m in out.modules():
            if type(m) is nn.Conv2d:  # subclasses may override forward: left alone
                m.__class__ = OneDNNConv2d  # the same attributes; only the forward changes
    for p in out.parameters():
        p.requires_grad_(False)
    if channels_last:
        out = out.to(memory_format=torch.channels_last)
    return out


class InferenceCopy:
    """A lazily built, automatically refreshed :func:`fold_batchnorm` copy of a module.

    ``InferenceCopy()(module)`` returns the copy for ``module``'s current weights, building it on first use and
    again after any parameter or buffer has changed in place or been replaced. Not an ``nn.Module`` on purpose:
    stored as a plain attribute it stays out of ``state_dict``, ``parameters()`` and ``.to()``.
    """

    def __init__(self, channels_last: bool = True) -> None:
        self.channels_last = channels_last
        self._key: tuple | None = None
        self._copy: nn.Module | None = None

    @staticmethod
    def _fingerprint(module: nn.Module) -> tuple:
        tensors = itertools.chain(module.parameters(), module.buffers())
        return tuple((t.data_ptr(), t._version, t.dtype, t.device) for t in tensors)

    def __call__(self, module: nn.Module) -> nn.Module:
        key = self._fingerprint(module)
        if self._copy is None or key != self._key:
            self._copy = fold_batchnorm(module, self.channels_last)
            self._key = key
        return self._copy

    def __deepcopy__(self, memo: dict) -> InferenceCopy:  # a copied owner starts with an empty cache
        return InferenceCopy(self.channels_last)

    def __getstate__(self) -> dict:  # pickled (e.g. sent to a worker process) without the copy
        return {"channels_last": self.channels_last, "_key": None, "_copy": None}
