"""Attention maps: the recomputed weights are the ones the block used; a short real rollout draws them."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from viola_rl.evaluation.attention import AttentionRecorder, draw_regions, rollout_attention, write_strip
from viola_rl.evaluation.rollout import write_video

from ._helpers import SIZE, K, make_agent


def test_recomputed_attention_reproduces_the_block_output(tmp_path):
    agent = make_agent(None, tmp_path)
    net = agent.encoder.net.eval()
    block = net.transformer.blocks[-1]
    captured = {}
    handle = block.out.register_forward_pre_hook(lambda m, a: captured.__setitem__("pre", a[0].detach()))
    n, t = 2, 3
    tokens = torch.randn(n, t, net.tokens_per_step, 64)
    mask = torch.tensor([[False, True, True], [True, True, True]])  # row 0: one padded step
    with AttentionRecorder(net) as rec, torch.no_grad():
        net.aggregate(tokens, mask)
        attn = rec.action_attention()  # (N, T, N_tok)
        x, _ = rec._inputs
        v = block.qkv(block.norm1(x)).view(n, -1, 3, block.heads, block.head_dim)[:, :, 2]  # (N, L, H, hd)
    handle.remove()
    assert attn.shape == (n, t, net.tokens_per_step)
    torch.testing.assert_close(attn.sum((1, 2)), torch.ones(n))
    assert torch.all(attn[0, 0] == 0)  # the padded step gets no attention
    # head-averaged weights x values equals the head-averaged attention output of the newest action token
    row = (t - 1) * net.tokens_per_step
    got = captured["pre"][:, row].view(n, block.heads, block.head_dim).mean(1)
    # per-head weights are needed for an exact check: recompute them as the recorder does, per head
    qkv = block.qkv(block.norm1(x)).view(n, -1, 3, block.heads, block.head_dim).permute(2, 0, 3, 1, 4)
    s = (qkv[0][:, :, row : row + 1] @ qkv[1].transpose(-1, -2)) / block.head_dim**0.5
    allowed = torch.tensor([[False, True, True], [True, True, True]]).repeat_interleave(
        net.tokens_per_step, 1
    )
    w = s.masked_fill(~allowed[:, None, None], float("-inf")).softmax(-1)  # (N, H, 1, L)
    expected = (w @ v.permute(0, 2, 1, 3))[:, :, 0].mean(1)
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(w.mean(1)[:, 0].reshape(n, t, -1), attn)


def test_draw_regions_marks_the_top3():
    img = np.zeros((SIZE, SIZE, 3), np.uint8)
    boxes = np.array([[0, 0, 8, 8], [10, 10, 20, 20], [20, 0, 30, 8], [0, 20, 8, 30]], np.float32)
    out = draw_regions(img, boxes, np.array([0.1, 0.5, 0.3, 0.05]), scale=2)
    assert out.shape == (2 * SIZE, 2 * SIZE, 3)
    assert tuple(out[20, 30]) == (255, 40, 40)  # rank 1 (box 1) drawn in red on its left edge (x=20)
    assert out[0:16, 0:16].sum() > 0 and out[40:60, 0:16].sum() == 0  # box 3 (lowest weight) not drawn


def test_rollout_attention_on_the_real_task(tmp_path):
    import viola_envs

    agent = make_agent(None, tmp_path)
    env = viola_envs.make_task("sorting", image_size=SIZE, horizon=20)
    out = rollout_attention(agent, env, 3, episode_index=0)
    assert len(out["frames"]) == 3 and out["weights"].shape == (3, K) and out["top"].shape == (3, 3)
    assert np.all(out["weights"] >= 0) and np.all(out["weights"].sum(1) <= 1.0 + 1e-5)
    png = write_strip(out["frames"], tmp_path / "a.png")
    assert cv2.imread(str(png)).shape == (4 * SIZE, 3 * 4 * SIZE, 3)
    assert write_video(out["frames"], tmp_path / "a.mp4").stat().st_size > 0
