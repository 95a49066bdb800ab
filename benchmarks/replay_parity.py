"""Do a policy's evaluation inputs equal its training inputs? Replay stored demos in the env and compare.

For each demo (the un-jittered held-out ones by default: ``mask/valid`` keeps its original colours), the env of
the dataset's ``env_args`` is loaded at the demo's first state and stepped with the demo's own actions. At every
step it compares what evaluation would feed the policy with what training read from the file:

- the frames (mean absolute pixel difference, 0-255) and proprioception (largest absolute difference);
- the joint positions (qpos) of the flat MuJoCo state against the stored ones (replay drift);
- the proposals the policy's own RPN makes on the env's frame against the stored ones (mean best IoU);
- the policy's action (most probable mode, each with its own history) on the env's inputs and on the stored
  ones, and both against the demo's action.

If evaluation saw other inputs than training (an image flipped, resized another way, other proposals, another
render quality), the first three columns show it, and the last shows what it does to the actions. A policy that
fails in closed loop while these agree fails for its own reasons (compounding error, too little training), not
for a pipeline mismatch.

    python benchmarks/replay_parity.py MODEL --dataset DEMOS.hdf5 --out results/replay_parity_stacking

Writes ``OUT.json`` and ``OUT.md``. The project's tasks only (``env_args`` with a ``task``).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

IMAGE_KEYS = ("agentview_image", "robot0_eye_in_hand_image")
PROPRIO_KEYS = ("robot0_joint_pos", "robot0_gripper_qpos")


def _joint_of(model, qpos_index: int) -> str:  # noqa: ANN001
    """Name of the joint whose qpos holds ``qpos_index`` (robosuite's MjModel wrapper)."""
    adr = list(model.jnt_qposadr)
    joint = max(j for j, a in enumerate(adr) if a <= qpos_index)
    return str(model.joint_id2name(joint))


def _mad(a: np.ndarray, b: np.ndarray) -> float:
    """Mean absolute difference of two uint8 frames, in pixel levels."""
    return float(np.abs(a.astype(np.int16) - b.astype(np.int16)).mean())


def _best_iou(stored: np.ndarray, made: np.ndarray) -> float:
    """Mean over the stored boxes of their best IoU with any made box (XYXY pixels)."""
    import torch
    from torchvision.ops import box_iou

    a, b = torch.as_tensor(stored, dtype=torch.float32), torch.as_tensor(made, dtype=torch.float32)
    if len(a) == 0 or len(b) == 0:
        return float("nan")
    return float(box_iou(a, b).max(1).values.mean())


def replay_demo(agent, env, demo, k: int, max_steps: int | None) -> dict:  # noqa: ANN001
    """Per-step comparisons for one demo group (see the module docstring); returns the summary of the demo."""
    states, actions = demo["states"][()], demo["actions"][()].astype(np.float32)
    stored = {key: demo["obs"][key] for key in (*IMAGE_KEYS, *PROPRIO_KEYS, "proposals")}
    n = len(actions) if max_steps is None else min(len(actions), int(max_steps))
    obs = env.reset_to(states[0])
    nq = int(env.env.sim.model.nq)
    worst = (0.0, 0, 0)  # (drift, step, qpos index) of the largest joint-position difference
    hist_env = hist_file = None
    rows: dict[str, list[float]] = {key: [] for key in ("frame", "eye", "proprio", "iou")}
    act_env, act_file = np.empty_like(actions[:n]), np.empty_like(actions[:n])
    for t in range(n):
        file_obs = {key: np.asarray(stored[key][t])[None] for key in (*IMAGE_KEYS, *PROPRIO_KEYS)}
        file_obs["proposals"] = np.asarray(stored["proposals"][t])[None, :k]
        env_obs = {key: obs[key][None] for key in (*IMAGE_KEYS, *PROPRIO_KEYS)}
        made = agent.prepare_observation(env_obs)["proposals"][0].cpu().numpy()
        env_obs["proposals"] = made[None]
        rows["frame"].append(_mad(env_obs[IMAGE_KEYS[0]], file_obs[IMAGE_KEYS[0]]))
        rows["eye"].append(_mad(env_obs[IMAGE_KEYS[1]], file_obs[IMAGE_KEYS[1]]))
        rows["proprio"].append(max(float(np.abs(env_obs[key] - file_obs[key]).max()) for key in PROPRIO_KEYS))
        # positions only ([0] is time; velocities follow qpos): robosuite's gripper command is incremental and
        # not in the flat state, so the fingers' velocities differ for a few steps after a load
        drift = np.abs(env.get_state()[1 : 1 + nq] - states[t][1 : 1 + nq])
        if drift.max() > worst[0]:
            worst = (float(drift.max()), t, int(drift.argmax()))
        rows["iou"].append(_best_iou(file_obs["proposals"][0], made))
        start = np.array([t == 0])
        a, hist_env = agent.predict(env_obs, state=hist_env, episode_start=start, deterministic=True)
        b, hist_file = agent.predict(file_obs, state=hist_file, episode_start=start, deterministic=True)
        act_env[t], act_file[t] = a[0], b[0]
        obs, _, _, _, _ = env.step(actions[t])
    demo_a = actions[:n]
    return {
        "steps": n,
        "demo_steps": len(actions),
        "frame_mad_mean": float(np.mean(rows["frame"])),
        "frame_mad_max": float(np.max(rows["frame"])),
        "eye_in_hand_mad_mean": float(np.mean(rows["eye"])),
        "proprio_max_abs": float(np.max(rows["proprio"])),
        "state_max_abs": worst[0],
        "state_max_joint": _joint_of(env.env.sim.model, worst[2]),
        "state_max_step": worst[1],
        "proposal_iou_mean": float(np.nanmean(rows["iou"])),
        "proposal_iou_min": float(np.nanmin(rows["iou"])),
        "mse_env_vs_demo": ((act_env - demo_a) ** 2).mean(0).tolist(),
        "mse_file_vs_demo": ((act_file - demo_a) ** 2).mean(0).tolist(),
        "mse_env_vs_file": ((act_env - act_file) ** 2).mean(0).tolist(),
        "gripper_sign_agree_env_file": float(np.mean(np.sign(act_env[:, -1]) == np.sign(act_file[:, -1]))),
        "replay_success": bool(env.is_success()) if n == len(actions) else None,
    }


def _fmt(v: list[float]) -> str:
    return " / ".join(f"{x:.4f}" for x in v)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("model", help="model file (viola-rl train or an agent's save())")
    p.add_argument("--dataset", required=True, help="the robomimic-layout HDF5 file the model was trained on")
    p.add_argument(
        "--split", default="valid", help="mask of the demos to replay (default valid: un-jittered)"
    )
    p.add_argument("--demos", type=int, default=2, help="first N demos of the split")
    p.add_argument("--max-steps", type=int, default=None, help="replay at most this many steps of each demo")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", required=True, help="results path without extension (writes .json and .md)")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    import h5py
    import torch

    from viola_envs import make_task
    from viola_rl.agents.imitation import ImitationAgent
    from viola_rl.data.hdf5 import demo_names, open_dataset
    from viola_rl.hardware import machine_info, machine_line

    torch.set_num_threads(a.threads)
    agent = ImitationAgent.load(a.model)
    if not agent.uses_proposals:
        p.error(f"{a.model}: this policy reads no proposals; the check compares a proposal policy's inputs")
    with open_dataset(a.dataset) as f:
        names = demo_names(f, a.split)[: a.demos]
        kwargs = json.loads(f["data"].attrs["env_args"]).get("env_kwargs") or {}
    if not kwargs.get("task"):
        p.error(f"{a.dataset}: env_args name no task of this project (env_kwargs.task); nothing to replay in")
    env = make_task(
        kwargs["task"], kwargs.get("variant", "canonical"), controller=kwargs.get("controller", "OSC_POSITION"),
        image_size=int(kwargs.get("image_size", 128)), render_quality=kwargs.get("render_quality", "fast"),
    )  # fmt: skip
    k = int(agent.policy_config.num_proposals)
    demos, t0 = {}, time.perf_counter()
    with h5py.File(a.dataset, "r") as f:
        for name in names:
            demos[name] = replay_demo(agent, env, f[f"data/{name}"], k, a.max_steps)
            logging.getLogger("replay_parity").warning("%s: %s", name, demos[name])
    machine = machine_info()
    record = {
        "model": str(a.model),
        "dataset": str(a.dataset),
        "task": kwargs["task"],
        "render_quality": kwargs.get("render_quality", "fast"),
        "split": a.split,
        "demos": demos,
        "seconds": round(time.perf_counter() - t0, 1),
        "commit": machine["git_commit"] or "unknown",
        "machine": machine,
        "command": "python benchmarks/replay_parity.py " + " ".join(sys.argv[1:] if argv is None else argv),
    }
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    from viola_rl.atomic import atomic_write_json, atomic_write_text

    atomic_write_json(f"{out}.json", record, indent=2, sort_keys=True)
    lines = [
        f"# Replay parity: {kwargs['task']}, evaluation inputs vs training inputs on stored demos",
        "",
        f"`{record['command']}` (commit {record['commit']}; {machine_line(record['machine'])}).",
        "",
        "Each demo's first state loaded in the env, stepped with the demo's actions; at every step the env's "
        "inputs to the policy against the file's. Frames: mean absolute pixel difference (0-255). Proposals: "
        "mean best IoU of the stored boxes with the ones the policy's RPN makes on the env's frame. Actions: "
        "the most probable mode, mean squared error per action dimension (x / y / z / gripper).",
        "",
        "| demo | steps | frame MAD (max) | eye-in-hand MAD | proprio max diff | qpos drift max (joint, step) | proposal IoU "
        "mean (min) | MSE env inputs vs file inputs | MSE env inputs vs demo | MSE file inputs vs demo | "
        "gripper sign agrees | replay succeeds |",
        "|---|---:|---:|---:|---:|---:|---:|---|---|---|---:|---|",
    ]
    for name, d in demos.items():
        lines.append(
            f"| {name} | {d['steps']} | {d['frame_mad_mean']:.2f} ({d['frame_mad_max']:.2f}) | "
            f"{d['eye_in_hand_mad_mean']:.2f} | {d['proprio_max_abs']:.1e} | {d['state_max_abs']:.1e} "
            f"({d['state_max_joint']}, step {d['state_max_step']}) | "
            f"{d['proposal_iou_mean']:.3f} ({d['proposal_iou_min']:.3f}) | {_fmt(d['mse_env_vs_file'])} | "
            f"{_fmt(d['mse_env_vs_demo'])} | {_fmt(d['mse_file_vs_demo'])} | "
            f"{100 * d['gripper_sign_agree_env_file']:.1f} % | {d['replay_success']} |"
        )
    atomic_write_text(f"{out}.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
