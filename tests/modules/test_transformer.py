from __future__ import annotations

import torch

from viola_rl.modules import TemporalCode, TemporalTransformer, block_causal_mask, sinusoidal_code


def test_block_causal_mask_structure() -> None:
    m = block_causal_mask(3, 2)
    assert m.shape == (6, 6)
    assert m[0, 1] and m[1, 0] and m[2, 1] and not m[1, 2] and m[5, 0]
    cur = block_causal_mask(3, 2, causal=False)
    assert cur[3, 2] and not cur[3, 1]
    pad = block_causal_mask(3, 2, torch.tensor([[False, True, True]]))
    assert pad.shape == (1, 1, 6, 6)
    assert not pad[0, 0, 2, 0] and pad[0, 0, 0, 1] and pad[0, 0, 4, 2]


def test_transformer_is_causal_and_shapes() -> None:
    torch.manual_seed(0)
    net = TemporalTransformer(16, 2, 2, 8, 32).eval()
    x = torch.randn(2, 4, 3, 16)
    y = net(x)
    assert y.shape == x.shape and torch.isfinite(y).all()
    x2 = x.clone()
    x2[:, 2:] += 1.0
    y2 = net(x2)
    torch.testing.assert_close(y[:, :2], y2[:, :2])
    assert not torch.allclose(y[:, 2], y2[:, 2])


def test_temporal_code() -> None:
    code = sinusoidal_code(torch.arange(3), 8)
    assert code.shape == (3, 8)
    torch.testing.assert_close(code[0], torch.cat([torch.zeros(4), torch.ones(4)]))
    torch.testing.assert_close(code[1, 0], torch.sin(torch.tensor(1.0)))  # base-10 frequency 10^0
    torch.testing.assert_close(code[1, 1], torch.sin(torch.tensor(10 ** (-2 / 8))))
    tc = TemporalCode(8)
    out = tc(torch.zeros(1, 3, 2, 8))
    torch.testing.assert_close(out[0, :, 1], code)
