"""Gaussian-mixture action head and distribution (robomimic / VIOLA style).

TorchRL has no mixture distribution. ``GMM`` subclasses ``torch.distributions.MixtureSameFamily``
(Categorical x Independent(Normal, 1)) and is built from the keyword arguments that
``tensordict.nn.ProbabilisticTensorDictModule`` passes (one per ``in_keys`` entry): ``loc`` (..., M, A),
``scale`` (..., M, A), ``logits`` (..., M). Under ``InteractionType.DETERMINISTIC`` tensordict reads
``deterministic_sample``; for a mixture the mean would average the modes, so it is the mean of the most
probable component instead. There is no ``rsample`` (reparameterised losses cannot use it).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import distributions as D
from torch import nn

__all__ = ["GMM", "GMMHead"]


class GMM(D.MixtureSameFamily):
    """Mixture of diagonal Gaussians over the last dimension.

    Args:
        loc: (..., M, A) component means.
        scale: (..., M, A) component standard deviations (> 0).
        logits: (..., M) unnormalised mixture weights.
        low_noise: if True, every std is replaced by ``low_noise_std`` (robomimic's "low noise" evaluation).
        low_noise_std: the std used when ``low_noise`` is True.
    """

    def __init__(
        self,
        loc: torch.Tensor,
        scale: torch.Tensor,
        logits: torch.Tensor,
        *,
        low_noise: bool = False,
        low_noise_std: float = 1e-4,
        validate_args: bool | None = None,
    ) -> None:
        if loc.shape != scale.shape or loc.shape[:-1] != logits.shape:
            raise ValueError(
                "GMM expects loc and scale (..., M, A) and logits (..., M); got "
                f"loc {tuple(loc.shape)}, scale {tuple(scale.shape)}, logits {tuple(logits.shape)}"
            )
        if low_noise:
            scale = torch.full_like(scale, low_noise_std)
        self.loc, self.scale, self.logits = loc, scale, logits
        components = D.Independent(D.Normal(loc, scale, validate_args=validate_args), 1)
        mixture = D.Categorical(logits=logits, validate_args=validate_args)
        super().__init__(mixture, components, validate_args=validate_args)

    def expand(self, batch_shape: torch.Size | tuple[int, ...], _instance: GMM | None = None) -> GMM:
        shape = torch.Size(batch_shape)
        m, a = self.loc.shape[-2:]
        return GMM(
            self.loc.expand(*shape, m, a), self.scale.expand(*shape, m, a), self.logits.expand(*shape, m)
        )

    @property
    def deterministic_sample(self) -> torch.Tensor:
        """Mean of the most probable component: (..., A)."""
        idx = self.logits.argmax(-1)  # (...)
        index = idx[..., None, None].expand(*idx.shape, 1, self.loc.shape[-1])
        return self.loc.gather(-2, index).squeeze(-2)

    @property
    def mode(self) -> torch.Tensor:  # the component-mode approximation used for acting
        return self.deterministic_sample


class GMMHead(nn.Module):
    """MLP (ReLU) -> 5-mode GMM parameters.

    ``forward(x (..., F))`` -> ``(loc (..., M, A) in (-1, 1) via tanh, scale = softplus + min_std, logits (..., M))``.
    ``hidden=()`` gives the linear head BC-RNN uses.
    """

    def __init__(
        self,
        in_dim: int,
        action_dim: int,
        *,
        num_modes: int = 5,
        hidden: Sequence[int] = (1024, 1024),
        min_std: float = 1e-4,
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        prev = in_dim
        for h in hidden:
            layers += [nn.Linear(prev, h), nn.ReLU()]
            prev = h
        self.mlp = nn.Sequential(*layers)
        self.num_modes, self.action_dim, self.min_std = num_modes, action_dim, min_std
        self.out = nn.Linear(prev, num_modes * (2 * action_dim + 1))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        m, a = self.num_modes, self.action_dim
        out = self.out(self.mlp(x.float()))
        loc, scale, logits = out.split([m * a, m * a, m], dim=-1)
        loc = torch.tanh(loc.unflatten(-1, (m, a)))
        scale = F.softplus(scale.unflatten(-1, (m, a))) + self.min_std
        return loc, scale, logits
