"""Where VIOLA looks: the top-3 regions by the action token's attention, drawn on the agentview frames.

::

    viola-rl attention sorting_viola.pt --variant canonical --episode 0 --steps 200 --out results/attention

writes ``<task>_<variant>_run<r>_ep<e>_attention.png`` (a strip of evenly spaced frames) and ``..._attention.mp4``
(every policy step). Boxes are ranked red, orange, yellow, each labelled with its attention weight.

Which attention: the last transformer layer, the row of the NEWEST step's action token (the one the action is
decoded from), averaged over heads, restricted to the K region tokens of that newest step (the proposals of the
frame drawn). :class:`viola_rl.modules.TemporalTransformer` does not return attention weights
(``F.scaled_dot_product_attention`` is fused), so :class:`AttentionRecorder` puts a forward pre-hook on the last
block, keeps its inputs (tokens and mask) and recomputes q and k from that block's own ``norm1`` and ``qkv``
weights: ``softmax(q k^T / sqrt(head_dim))`` with the same boolean mask (dropout is off in eval mode).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from viola_rl.atomic import atomic_write_image
from viola_rl.evaluation.engine import WARMUP_STEPS, warmup

__all__ = ["AttentionRecorder", "draw_regions", "rollout_attention", "TOP_K"]

log = logging.getLogger(__name__)

TOP_K = 3
RANK_COLOURS = [(255, 40, 40), (255, 150, 0), (255, 235, 0)]  # RGB: 1st, 2nd, 3rd
FIRST_REGION = 2  # token order: [action, global, K regions, eye, joint, gripper]


class AttentionRecorder:
    """Captures the last block's inputs during ``encoder.aggregate`` and turns them into attention weights.

    ``AttentionRecorder(encoder_net)`` with a :class:`viola_rl.modules.ViolaEncoderNet`; after a forward,
    :meth:`action_attention` -> (B, T, N_tok): the newest step's action-token attention over every token of the
    window (head-averaged, rows sum to 1). Use as a context manager to remove the hook.
    """

    def __init__(self, encoder_net: nn.Module) -> None:
        self.net = encoder_net
        self.block = encoder_net.transformer.blocks[-1]
        self.tokens_per_step = int(encoder_net.tokens_per_step)
        self._inputs: tuple[torch.Tensor, torch.Tensor] | None = None
        self._handle = self.block.register_forward_pre_hook(self._hook)

    def _hook(self, module: nn.Module, args: tuple) -> None:
        x, mask = args[0], args[1]
        self._inputs = (x.detach(), mask.detach())

    def close(self) -> None:
        self._handle.remove()

    def __enter__(self) -> AttentionRecorder:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @torch.no_grad()
    def action_attention(self) -> torch.Tensor:
        if self._inputs is None:
            raise RuntimeError("no forward pass recorded yet: call the policy (predict / aggregate) first")
        x, mask = self._inputs
        blk = self.block
        b, n_all, _ = x.shape
        qkv = blk.qkv(blk.norm1(x)).view(b, n_all, 3, blk.heads, blk.head_dim).permute(2, 0, 3, 1, 4)
        row = n_all - self.tokens_per_step  # the newest step's action token
        q, k = qkv[0][:, :, row : row + 1], qkv[1]  # (B, H, 1, hd), (B, H, L, hd)
        scores = (q @ k.transpose(-1, -2)) / blk.head_dim**0.5  # (B, H, 1, L)
        allowed = mask[..., row : row + 1, :] if mask.ndim == 4 else mask[row : row + 1][None, None]
        scores = scores.masked_fill(~allowed.to(torch.bool), float("-inf"))
        attn = scores.softmax(-1).mean(1)[:, 0]  # (B, L)
        return attn.reshape(b, -1, self.tokens_per_step)


def draw_regions(
    image: np.ndarray, boxes: np.ndarray, weights: np.ndarray, *, top_k: int = TOP_K, scale: int = 4
) -> np.ndarray:
    """The (H, W, 3) RGB frame, upscaled ``scale`` times, with the ``top_k`` boxes (XYXY pixels) of highest
    ``weights`` drawn in rank colours and labelled with their weight."""
    import cv2

    img = cv2.resize(np.ascontiguousarray(image), None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    order = np.argsort(-np.asarray(weights))[:top_k]
    for rank, i in reversed(list(enumerate(order))):  # draw the first rank last (on top)
        x1, y1, x2, y2 = (np.asarray(boxes[i], dtype=np.float64) * scale).round().astype(int).tolist()
        colour = RANK_COLOURS[rank % len(RANK_COLOURS)]
        cv2.rectangle(img, (x1, y1), (x2, y2), colour, 2)
        cv2.putText(
            img, f"{rank + 1}:{weights[i]:.2f}", (x1 + 2, max(12, y1 + 12)), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
            colour, 1, cv2.LINE_AA,
        )  # fmt: skip
    return img


def _region_boxes(agent: Any, td: Any) -> np.ndarray:
    fixed = getattr(agent.encoder.net, "fixed_boxes", None)
    if fixed is not None:  # VIOLA-Patch: the grid
        return fixed.cpu().numpy()
    return td.get("proposals")[0].cpu().numpy()


@torch.no_grad()
def rollout_attention(
    agent: Any,
    env: Any,
    steps: int,
    *,
    initial_state: np.ndarray | None = None,
    episode_index: int | None = None,
    deterministic: bool = False,
    scale: int = 4,
) -> dict[str, Any]:
    """Run one episode (paper protocol: reset, warm-up, policy until success or ``steps``) and draw the top-3
    regions at every policy step. ``env``: a ``viola_envs`` TaskEnv (or a ViolaEnv, whose task env is used).

    Returns ``{"frames": [annotated RGB], "weights": (steps, K) region attention, "top": (steps, 3) indices,
    "success": bool}``."""
    if agent.encoder is None or not agent.encoder.net.has_regions:
        raise ValueError(
            f"attention maps need region tokens: policy {agent.config.policy!r} with region_visual/"
            f"region_position off has none (use a VIOLA or VIOLA-Patch model)"
        )
    task = getattr(env, "task_env", env)
    kwargs = {} if episode_index is None else {"episode_index": int(episode_index)}
    obs = (
        task.reset(initial_state=initial_state, **kwargs)
        if initial_state is not None
        else task.reset(**kwargs)
    )
    obs, success = warmup(task, obs, WARMUP_STEPS)
    k = agent.encoder.net.num_boxes
    frames, weights, state = [], [], None
    with AttentionRecorder(agent.encoder.net) as rec:
        for t in range(steps):
            if success:
                break
            td = agent.prepare_observation(obs)
            action, state = agent.predict(td, state=state, episode_start=t == 0, deterministic=deterministic)
            w = rec.action_attention()[0, -1, FIRST_REGION : FIRST_REGION + k].cpu().numpy()
            weights.append(w)
            frames.append(draw_regions(obs["agentview_image"], _region_boxes(agent, td), w, scale=scale))
            obs, _, terminated, truncated, info = task.step(np.asarray(action[0], dtype=np.float64))
            success = bool(terminated or info.get("success", False))
            if truncated:
                break
    w = np.stack(weights) if weights else np.zeros((0, k), np.float32)
    return {"frames": frames, "weights": w, "top": np.argsort(-w, axis=1)[:, :TOP_K], "success": success}


def write_strip(frames: Sequence[np.ndarray], path: str | os.PathLike, n: int = 8) -> Path:
    """``n`` evenly spaced frames side by side as one PNG (written atomically)."""
    import cv2

    if not frames:
        raise ValueError("no frames to write (the episode ended during the warm-up?)")
    idx = np.unique(np.linspace(0, len(frames) - 1, min(n, len(frames))).round().astype(int))
    strip = np.concatenate([frames[i] for i in idx], axis=1)
    return atomic_write_image(path, cv2.cvtColor(strip, cv2.COLOR_RGB2BGR))
