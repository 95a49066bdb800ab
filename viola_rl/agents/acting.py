"""Acting memory: the per-environment state :meth:`viola_rl.VIOLA.predict` carries between calls, and one step.

Window policies (VIOLA, Patch) keep, per environment, the last ``history`` per-step token sets of their
encoder, so each call encodes only the new frame; a new episode's window is left-padded with its first frame
and masked, exactly as training windows are. BC acts on the current frame only. BC-RNN keeps its LSTM state and
a step count, and starts the state afresh every ``rnn_horizon`` steps, as robomimic does.

Each step function takes the prepared (N,) observation TensorDict, the previous :class:`PolicyState` and the
(N,) bool ``starts`` (environments whose episode begins now), and returns the embedding the GMM head reads and
the new state; the previous state is not modified.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict

from viola_rl.agents.observations import IMAGE_KEYS, PROPRIO_KEYS

__all__ = ["PolicyState", "ensure_eval", "step_frame", "step_rnn", "step_window"]


@dataclass
class PolicyState:
    """Per-environment acting memory (what ``predict`` returns as ``state``).

    ``tokens`` (N, T, N_tok, D): the cached per-step encodings of the last T frames (VIOLA / Patch / BC);
    ``length`` (N,): real frames in the window; ``rnn`` the LSTM state and ``count`` the per-env step count
    (BC-RNN, reset every ``rnn_horizon`` steps as robomimic does).
    """

    tokens: torch.Tensor | None = None
    length: torch.Tensor | None = None
    rnn: tuple[torch.Tensor, torch.Tensor] | None = None
    count: torch.Tensor | None = None

    @property
    def n_envs(self) -> int:
        ref = self.length if self.length is not None else self.count
        return 0 if ref is None else int(ref.shape[0])


def ensure_eval(module: torch.nn.Module) -> None:
    """``module.eval()`` unless every submodule is in eval mode already. Acting calls this on every step, and
    checking the flags is cheaper than ``eval()`` walking the module tree to set them again."""
    if any(m.training for m in module.modules()):
        module.eval()


def _obs(td: TensorDict) -> list[torch.Tensor]:
    return [td.get(k) for k in (*IMAGE_KEYS, *PROPRIO_KEYS)]


def step_frame(bc_net: torch.nn.Module, td: TensorDict) -> tuple[torch.Tensor, PolicyState]:
    """BC: the embedding of the current frame; the state only records the number of environments."""
    n = td.shape[0]
    emb = bc_net(*_obs(td))
    return emb, PolicyState(length=torch.ones(n, dtype=torch.long, device=emb.device))


def step_window(
    encoder: torch.nn.Module, history: int, td: TensorDict, st: PolicyState, starts: torch.Tensor
) -> tuple[torch.Tensor, PolicyState]:
    """VIOLA / Patch: encode the new frame, slide it into each environment's ``history``-step token window,
    and aggregate the window (masked to the frames the episode has had)."""
    t = history
    tokens = encoder.encode_frames(td)  # (N, N_tok, D): only the new frame runs the CNNs
    device = tokens.device
    if st.tokens is None:
        window = tokens[:, None].expand(-1, t, -1, -1).clone()
        length = torch.zeros(td.shape[0], dtype=torch.long, device=device)
    else:
        window = torch.cat([st.tokens[:, 1:], tokens[:, None]], dim=1)
        length = st.length.clone()
    # a new episode: pad the window with its first frame (as training windows are), masked out
    window[starts] = tokens[starts, None].expand(-1, t, -1, -1)
    length[starts] = 0
    length = (length + 1).clamp_max(t)
    mask = torch.arange(t, device=device)[None, :] >= (t - length[:, None])
    emb = encoder.aggregate(window, mask)
    return emb, PolicyState(tokens=window, length=length)


def step_rnn(
    rnn: torch.nn.Module, horizon: int, td: TensorDict, st: PolicyState, starts: torch.Tensor
) -> tuple[torch.Tensor, PolicyState]:
    """BC-RNN: one LSTM step per environment, from a zero state at episode starts and every ``horizon`` steps."""
    n = td.shape[0]
    count = torch.zeros(n, dtype=torch.long, device=starts.device) if st.count is None else st.count.clone()
    count[starts] = 0
    state = st.rnn
    reset = (count % horizon == 0) | starts
    if state is not None and reset.any():
        keep = (~reset).to(state[0].dtype)[None, :, None]
        state = (state[0] * keep, state[1] * keep)
    emb, state = rnn.step(*_obs(td), state=state)
    return emb, PolicyState(rnn=state, count=count + 1)
