"""Open-loop check of a trained policy: replay demonstrations through ``predict`` and compare actions.

No simulator: each demo's recorded frames go through the agent's closed-loop path (``predict`` with its
per-step cache and history, as in a rollout) and the predicted action is compared with the demonstrated one
at every step. Cheap (seconds per demo) and it catches what a loss curve hides: a policy whose NLL falls
while its most probable mode still picks the wrong gripper command (an un-normalised gripper signal did
exactly that here, see :class:`viola_rl.modules.ProprioNorm`).

    viola-rl open-loop MODEL --dataset PATH [--split valid] [--demos 5]

Reports per action dimension the mean squared error and, for the last dimension (the binary gripper of
OSC_POSITION / OSC_POSE), the fraction of steps with the demonstrated sign. As a reference it reports the
gripper accuracy of the best threshold rule on the finger opening (what proprioception alone can reach).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from viola_rl.keys import OBS_KEYS

__all__ = ["open_loop_errors"]


def _finger_rule_accuracy(opening: np.ndarray, grip: np.ndarray) -> float:
    """Best accuracy of ``sign = close if opening < threshold`` over thresholds (either direction).

    One sort and a cumulative count: the rule with threshold ``o[i]`` (sorted) predicts "close" for exactly
    the first ``i`` steps, so its hits are the closes among them plus the opens after them."""
    order = np.argsort(opening, kind="stable")
    o, target = opening[order], (grip > 0)[order]
    n = len(target)
    closes_before = np.concatenate([[0], np.cumsum(target)])
    split = np.flatnonzero(np.r_[True, o[1:] != o[:-1]])  # first index of each distinct opening
    acc = (closes_before[split] + (n - split) - (closes_before[-1] - closes_before[split])) / n
    return float(max(acc.max(), (1.0 - acc).max(), target.mean(), 1.0 - target.mean()))


def open_loop_errors(
    agent: Any,
    dataset: str,
    *,
    split: str | Sequence[str] | None = "valid",
    max_demos: int | None = None,
    deterministic: bool = True,
) -> dict[str, Any]:
    """Replay demos of ``dataset`` through ``agent.predict`` and compare with the demonstrated actions.

    ``split``: a mask name of the file (``"train"``, ``"valid"``), explicit demo names, or None for all.
    Returns ``{"demos": [...per demo...], "mse_per_dim", "gripper_sign_accuracy", "finger_rule_accuracy",
    "steps"}``; the means are over all steps of all replayed demos.
    """
    from viola_rl.data.hdf5 import demo_names, open_dataset
    from viola_rl.data.inputs import load_policy_inputs
    from viola_rl.keys import ObsKeys

    with open_dataset(dataset) as f:
        names = demo_names(f, split)[:max_demos]
    if not names:
        raise ValueError(f"{dataset}: no demos in split {split!r}")
    cfg = agent.policy_config
    keys = list(OBS_KEYS) + (["proposals"] if agent.uses_proposals else [])
    obs_keys = getattr(agent, "obs_keys", None) or ObsKeys()
    per_demo, all_err, all_hit, all_open, all_grip = [], [], [], [], []
    for name in names:
        # the training path: the file's keys mapped, frames resized to the policy's size, boxes scaled
        td = load_policy_inputs(dataset, [name], obs_keys, cfg.image_size, proposals=agent.uses_proposals)
        obs = {k: td[k].numpy() for k in keys}
        if "proposals" in obs:
            obs["proposals"] = obs["proposals"][:, : cfg.num_proposals]
        actions = td["action"].numpy().astype(np.float32)
        state = None
        pred = np.empty_like(actions)
        for t in range(len(actions)):
            frame = {k: v[t : t + 1] for k, v in obs.items()}
            a, state = agent.predict(frame, state=state, episode_start=np.array([t == 0]),
                                     deterministic=deterministic)  # fmt: skip
            pred[t] = a[0]
        err = (pred - actions) ** 2
        hit = np.sign(pred[:, -1]) == np.sign(actions[:, -1])
        per_demo.append({"demo": name, "steps": len(actions), "mse_per_dim": err.mean(0).tolist(),
                         "gripper_sign_accuracy": float(hit.mean())})  # fmt: skip
        all_err.append(err)
        all_hit.append(hit)
        q = obs["robot0_gripper_qpos"].astype(np.float64)
        all_open.append(np.abs(q[:, 0] - q[:, -1]))
        all_grip.append(actions[:, -1])
    err, hit = np.concatenate(all_err), np.concatenate(all_hit)
    return {
        "dataset": str(dataset),
        "split": split if isinstance(split, str) or split is None else list(split),
        "deterministic": deterministic,
        "steps": int(len(err)),
        "mse_per_dim": err.mean(0).tolist(),
        "gripper_sign_accuracy": float(hit.mean()),
        "finger_rule_accuracy": _finger_rule_accuracy(np.concatenate(all_open), np.concatenate(all_grip)),
        "demos": per_demo,
    }
