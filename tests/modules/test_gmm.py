from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, ProbabilisticTensorDictModule, set_interaction_type

from viola_rl.modules import GMM, GMMHead


def _params(gen: torch.Generator):
    loc = torch.rand(3, 2, 5, 4, generator=gen) * 2 - 1
    scale = torch.rand(3, 2, 5, 4, generator=gen) + 0.1
    logits = torch.randn(3, 2, 5, generator=gen) * 2
    return loc, scale, logits


def test_deterministic_sample_is_most_probable_component_mean() -> None:
    loc, scale, logits = _params(torch.Generator().manual_seed(0))
    dist = GMM(loc, scale, logits)
    det = dist.deterministic_sample
    best = logits.argmax(-1)
    for i in range(3):
        for j in range(2):
            torch.testing.assert_close(det[i, j], loc[i, j, best[i, j]])
    assert not torch.allclose(det, dist.mean)  # not the mixture mean


def test_log_prob_matches_manual_computation() -> None:
    gen = torch.Generator().manual_seed(1)
    loc, scale, logits = _params(gen)
    x = torch.rand(3, 2, 4, generator=gen) * 2 - 1
    dist = GMM(loc, scale, logits)
    comp = (-0.5 * ((x[..., None, :] - loc) / scale) ** 2 - scale.log() - 0.5 * math.log(2 * math.pi)).sum(-1)
    manual = torch.logsumexp(comp + torch.log_softmax(logits, -1), dim=-1)
    torch.testing.assert_close(dist.log_prob(x), manual)
    assert dist.sample().shape == (3, 2, 4)
    assert dist.sample((6,)).shape == (6, 3, 2, 4)
    big = dist.expand((4, 3, 2))
    torch.testing.assert_close(big.log_prob(x)[1], dist.log_prob(x))


def test_low_noise_and_shape_errors() -> None:
    loc, scale, logits = _params(torch.Generator().manual_seed(2))
    assert torch.all(GMM(loc, scale, logits, low_noise=True).component_distribution.base_dist.scale == 1e-4)
    with pytest.raises(ValueError, match="logits"):
        GMM(loc, scale, logits[..., :3])


def test_head_ranges_and_probabilistic_module() -> None:
    torch.manual_seed(0)
    head = GMMHead(8, 4, num_modes=5, hidden=(16,))
    loc, scale, logits = head(torch.randn(3, 2, 8) * 10)
    assert loc.shape == scale.shape == (3, 2, 5, 4) and logits.shape == (3, 2, 5)
    assert loc.abs().max() <= 1 and scale.min() >= 1e-4
    module = ProbabilisticTensorDictModule(
        in_keys=["loc", "scale", "logits"], out_keys=["action"], distribution_class=GMM
    )
    td = TensorDict(loc=loc, scale=scale, logits=logits, batch_size=[3, 2])
    with set_interaction_type(InteractionType.DETERMINISTIC):
        out = module(td.clone())
    torch.testing.assert_close(out["action"], GMM(loc, scale, logits).deterministic_sample)
