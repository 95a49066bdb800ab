"""The replay data of online fine-tuning: the demonstrations and the online episodes, as n-step transitions.

Every method learns from the same three TorchRL buffers; which mix it samples is its own choice (IBRL and AWR
``replay``, filtered BC and self-imitation ``success_replay``).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, OfflineToOnlineReplayBuffer, ReplayBuffer

from viola_rl.agents.online.common import episode_transitions
from viola_rl.agents.online.config import OnlineConfig
from viola_rl.keys import IMAGE_KEYS, PROPRIO_KEYS
from viola_rl.modules.actor_critic import FRAME_TOKENS_KEY
from viola_rl.modules.encoder import ObjectCentricEncoder

__all__ = ["OnlineReplay"]

log = logging.getLogger(__name__)


class OnlineReplay:
    """``demo_buffer`` (the demonstrations, sized to them), ``replay`` (demos mixed with every online episode,
    ``offline_fraction`` of each batch from the demos) and ``success_replay`` (the same mix with the successful
    episodes only).

    Args:
        config: the fine-tuner's settings (batch size, capacities, n-step, gamma, what is stored).
        encoder: the BC policy's encoder: its CNNs give each frame's tokens, and with the frozen encoder its
            temporal transformer gives the stored embeddings.
        history: the policy's window of steps.

    The frames of a VIOLA policy carry ``proposals``: the demos' from the HDF5 (``obs/proposals``), the online
    episodes' from the collector envs' :class:`~viola_rl.envs.ProposalTransform` (the final next observation's
    included), so both buffers hold the same keys, made by the same proposal weights.
    """

    def __init__(
        self,
        config: OnlineConfig,
        encoder: ObjectCentricEncoder,
        history: int,
    ) -> None:
        self.config, self.encoder, self.history = config, encoder, history
        self.store = "tokens" if config.finetune_encoder else "embedding"
        # the Monte-Carlo return: AWR's target and Cal-QL's floor (this rule also wrote the format-1 buffers,
        # so a resumed run's new transitions have the keys of the stored ones)
        self.mc_return = (config.cql_alpha > 0 and config.cql_calibrated) or config.method == "awr"
        self.reset()

    def reset(self, demo_capacity: int = 1) -> None:
        """Empty buffers, the demo buffer holding ``demo_capacity`` transitions."""
        cfg = self.config
        self.demo_capacity = int(demo_capacity)
        self.demo_buffer = ReplayBuffer(
            storage=LazyTensorStorage(self.demo_capacity), batch_size=cfg.batch_size
        )
        self.replay, self.success_replay = (
            OfflineToOnlineReplayBuffer(
                self.demo_buffer,
                online_storage=LazyTensorStorage(cfg.online_capacity),
                offline_fraction=cfg.offline_fraction,
                batch_size=cfg.batch_size,
            )  # fmt: skip
            for _ in range(2)
        )

    def buffers(self) -> tuple[Any, Any, Any]:
        """The buffers a checkpoint saves: demos, all online episodes, successful online episodes."""
        return self.demo_buffer, self.replay.online_buffer, self.success_replay.online_buffer

    @torch.no_grad()
    def frame_tokens(self, obs: TensorDictBase) -> torch.Tensor:
        """(L, N_tok, D) per-frame tokens of L observations (with ``proposals`` for a VIOLA encoder)."""
        return torch.cat([self.encoder.encode_frames(obs[i : i + 64]) for i in range(0, obs.shape[0], 64)])

    def transitions(self, tokens, actions, rewards, terminated: bool) -> TensorDict:  # noqa: ANN001
        """:func:`episode_transitions` with this configuration's n-step, gamma and storage."""
        cfg = self.config
        return episode_transitions(
            tokens, actions, rewards, terminated, encoder=self.encoder, history=self.history,
            n_step=cfg.n_step, gamma=cfg.gamma, store=self.store, mc_return=self.mc_return,
        )  # fmt: skip

    def load_demos(self, path: str | os.PathLike, num_proposals: int) -> int:
        """Encode the demonstrations of ``path`` once (their first ``num_proposals`` boxes) into a fresh demo
        buffer; returns the transitions added."""
        from viola_rl.data.hdf5 import iter_demos

        if len(self.replay.online_buffer) or len(self.success_replay.online_buffer):
            raise RuntimeError(
                "load_demos() must run before online data is collected (it rebuilds the buffers)"
            )
        keys = [*IMAGE_KEYS, *PROPRIO_KEYS]
        keys += ["proposals"] if self.encoder.uses_proposals else []
        parts = []
        for i, (_, demo) in enumerate(iter_demos(Path(path), keys)):
            if self.config.num_demos is not None and i >= self.config.num_demos:
                break
            if "proposals" in demo.keys():
                demo.set("proposals", demo.get("proposals")[:, :num_proposals].contiguous())
            tokens = self.frame_tokens(demo)
            reward = torch.zeros(demo.shape[0])
            reward[-1] = 1.0  # demos end in success; sparse reward as online
            tokens = torch.cat([tokens, tokens[-1:]])  # the demo ends in success: its next obs is never used
            parts.append(self.transitions(tokens, demo.get("action"), reward, True))
        demos = torch.cat(parts)
        self.reset(demos.shape[0])
        self.demo_buffer.extend(demos)
        log.info("loaded %d demo transitions from %s", demos.shape[0], path)
        return demos.shape[0]

    def add_episode(self, steps: TensorDictBase, final: TensorDictBase) -> bool:
        """Add one complete collected episode (its rows in time order, ``final`` its last next observation, batch
        [1]); returns whether it succeeded."""
        terminated = bool(steps[-1].get(("next", "terminated")).any())
        final_tokens = self.frame_tokens(final) if not terminated else steps[-1:].get(FRAME_TOKENS_KEY)
        tokens = torch.cat([steps.get(FRAME_TOKENS_KEY), final_tokens])
        rewards = steps.get(("next", "reward")).reshape(-1)
        td = self.transitions(tokens, steps.get("action"), rewards, terminated)
        self.replay.extend(td)
        if terminated:
            self.success_replay.extend(td)
        return terminated

    def ingest(
        self, batch: TensorDictBase, pending: dict[int, list[TensorDictBase]]
    ) -> tuple[int, list[tuple[int, bool]]]:
        """Split a collector batch into per-trajectory pieces (unfinished ones wait in ``pending``, without their
        observations: the stored features are their frame tokens) and add the finished episodes; returns the
        rows read and each finished episode's (length, success)."""
        keep = ["action", FRAME_TOKENS_KEY, ("collector", "traj_ids"), ("next", "reward"), ("next", "done"),
                ("next", "terminated")]  # fmt: skip
        rows = batch.select(*keep, strict=False).reshape(-1)
        obs = batch.get("next").select(*self.encoder.in_keys, strict=False).reshape(-1)
        ids = rows.get(("collector", "traj_ids")).reshape(-1)
        done = rows.get(("next", "done")).reshape(-1)
        start, finished = 0, []
        for i in range(len(rows)):
            if i + 1 == len(rows) or ids[i + 1] != ids[i] or done[i]:
                tid = int(ids[i])
                pending.setdefault(tid, []).append(rows[start : i + 1])
                if done[i]:
                    steps = torch.cat(pending.pop(tid))
                    finished.append((steps.shape[0], self.add_episode(steps, obs[i : i + 1])))
                start = i + 1
        return len(rows), finished
