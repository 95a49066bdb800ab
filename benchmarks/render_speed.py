"""Render cost and image equivalence of ``render_quality="full"`` vs ``"fast"``, side by side in one process.

    python benchmarks/render_speed.py --task sorting --sizes 64 128 --rounds 4 --renders 40 --scenes 8

Speed: both envs sit at the same state; rounds alternate full / fast (so both see the same load) and each
round times ``--renders`` two-camera renders (agentview + eye-in-hand), and as many ground-truth box passes.

Equivalence, at the same stored states (fixed Canonical scenes of run 0, ``val``, plus the states an
expert's episode from each passes through, every 20th step, so the arm is seen in many poses): mean
absolute pixel difference and SSIM per camera, IoU of every ground-truth instance box either quality
finds, and the number of instance boxes one quality finds and the other does not. Physics: the expert's
episodes without cameras in both qualities (state after every step compared bit for bit, and the outcomes).

Writes ``results/render_speed_<task>.json`` and ``.md`` (atomically), with the machine and the commit.
"""

from __future__ import annotations

import argparse
import logging
import os
import shlex
import statistics
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

import viola_envs  # noqa: E402
from viola_envs import initial_states  # noqa: E402
from viola_envs.experts import make_expert  # noqa: E402
from viola_envs.meshes import DEFAULT_FACE_BUDGET  # noqa: E402
from viola_rl.atomic import atomic_write_json, atomic_write_text  # noqa: E402
from viola_rl.hardware import machine_info, machine_line  # noqa: E402

log = logging.getLogger("render_speed")
QUALITIES = ("full", "fast")


def ssim(a: np.ndarray, b: np.ndarray) -> float:
    """Mean SSIM of two uint8 images (Wang et al. 2004: 11x11 Gaussian window, sigma 1.5, on luminance)."""
    x, y = (cv2.cvtColor(im, cv2.COLOR_RGB2GRAY).astype(np.float64) for im in (a, b))
    blur = lambda im: cv2.GaussianBlur(im, (11, 11), 1.5)  # noqa: E731
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    mx, my = blur(x), blur(y)
    vx, vy, cxy = blur(x * x) - mx**2, blur(y * y) - my**2, blur(x * y) - mx * my
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
    return float(s.mean())


def iou(a: np.ndarray, b: np.ndarray) -> float:
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 1.0


def time_renders(envs: dict[str, Any], rounds: int, renders: int) -> dict[str, dict[str, list[float]]]:
    """ms per two-camera render and per gt-box pass, per quality; rounds alternate the order."""
    out = {q: {"render_ms": [], "gt_boxes_ms": []} for q in envs}
    for env in envs.values():
        env.render_obs()  # warm-up: first frame uploads meshes and textures
    for r in range(rounds):
        for q in QUALITIES if r % 2 == 0 else QUALITIES[::-1]:
            base = envs[q].env
            t0 = time.perf_counter()
            for _ in range(renders):
                base.render_images()
            t1 = time.perf_counter()
            for _ in range(renders):
                base.render_gt_boxes()
            t2 = time.perf_counter()
            out[q]["render_ms"].append(1000 * (t1 - t0) / renders)
            out[q]["gt_boxes_ms"].append(1000 * (t2 - t1) / renders)
    return out


def equivalence_states(task: str, scenes: int, seed: int) -> list[np.ndarray]:
    """Stored Canonical scenes (run 0 = val) and every 20th state of an expert episode from each."""
    stored = initial_states.load(task, "canonical").run(0)
    env = viola_envs.make_task(task, camera_obs=False)
    states = []
    for i in range(scenes):
        obs = env.reset(initial_state=stored.states[0, i])
        states.append(env.get_state())
        expert = make_expert(env, noise=0.0, seed=seed + i)
        for t in range(400):
            obs, _, term, trunc, _ = env.step(expert.act(obs))
            if t % 20 == 19:
                states.append(env.get_state())
            if term or trunc:
                break
    env.close()
    return states


def compare_images(envs: dict[str, Any], states: list[np.ndarray]) -> dict[str, Any]:
    mad: dict[str, list[float]] = {}
    sim: dict[str, list[float]] = {}
    ious: dict[str, list[float]] = {}
    only = {"full": 0, "fast": 0}
    for state in states:
        obs = {q: envs[q].reset(initial_state=state) for q in QUALITIES}
        for key in ("agentview_image", "robot0_eye_in_hand_image"):
            a, b = obs["full"][key], obs["fast"][key]
            mad.setdefault(key, []).append(float(np.abs(a.astype(np.int16) - b.astype(np.int16)).mean()))
            sim.setdefault(key, []).append(ssim(a, b))
        names = envs["full"].env.box_instance_names
        vf, vq = obs["full"]["gt_boxes_valid"], obs["fast"]["gt_boxes_valid"]
        for i, name in enumerate(names):
            if vf[i] and vq[i]:
                ious.setdefault(name, []).append(iou(obs["full"]["gt_boxes"][i], obs["fast"]["gt_boxes"][i]))
            elif vf[i] or vq[i]:
                only["full" if vf[i] else "fast"] += 1
                ious.setdefault(name, []).append(0.0)
    summary = lambda xs: {"mean": float(np.mean(xs)), "min": float(np.min(xs)), "max": float(np.max(xs))}  # noqa: E731
    return {
        "states": len(states),
        "mad": {k: summary(v) for k, v in mad.items()},
        "ssim": {k: summary(v) for k, v in sim.items()},
        "box_iou": {
            k: {**summary(v), "n": len(v), "below_0.95": int(np.sum(np.array(v) < 0.95))}
            for k, v in ious.items()
        },
        "boxes_in_one_quality_only": only,
    }


def compare_physics(task: str, scenes: int, seed: int) -> dict[str, Any]:
    """Expert episodes without cameras in both qualities: identical states after every step, same outcomes."""
    stored = initial_states.load(task, "canonical").run(0)
    traces: dict[str, list] = {}
    for q in QUALITIES:
        env = viola_envs.make_task(task, camera_obs=False, render_quality=q)
        for i in range(scenes):
            obs = env.reset(initial_state=stored.states[0, i])
            expert = make_expert(env, noise=0.05, seed=seed + i)
            states, success = [], False
            while True:
                obs, _, term, trunc, info = env.step(expert.act(obs))
                states.append(env.get_state())
                if term or trunc:
                    success = bool(info["success"])
                    break
            traces.setdefault(q, []).append((np.stack(states), success))
        env.close()
    same = [
        a[0].shape == b[0].shape and np.array_equal(a[0], b[0]) and a[1] == b[1]
        for a, b in zip(traces["full"], traces["fast"])
    ]
    return {
        "episodes": scenes,
        "identical_episodes": int(sum(same)),
        "successes": {q: int(sum(s for _, s in traces[q])) for q in QUALITIES},
        "steps": int(sum(len(s) for s, _ in traces["full"])),
    }


def markdown(report: dict[str, Any]) -> str:
    m = report["machine"]
    lines = [
        f"# Render cost and equivalence: `render_quality` full vs fast ({report['task']})",
        "",
        f"Command: `{report['command']}` at commit `{m.get('git_commit')}`. {machine_line(m)}; "
        f"MUJOCO_GL={report['mujoco_gl']}, "
        f"load average at the end {', '.join(f'{x:.1f}' for x in m['load_average'])}. "
        f"Fast quality: visual meshes over {report['face_budget']} faces decimated, geoms outside a camera's view "
        "not drawn, coarser primitives (`viola_envs.meshes`, `viola_envs.base`).",
        "",
        "## Speed (median over alternating rounds; ms per two-camera frame, and per ground-truth box pass)",
        "",
        "| size | full render | fast render | ratio | full gt boxes | fast gt boxes | ratio |",
        "|---|---|---|---|---|---|---|",
    ]
    for size, row in report["speed"].items():
        f, q = row["full"], row["fast"]
        lines.append(
            f"| {size} px | {f['render_ms']:.1f} | {q['render_ms']:.1f} | **{row['render_ratio']:.2f}x** | "
            f"{f['gt_boxes_ms']:.1f} | {q['gt_boxes_ms']:.1f} | {row['gt_boxes_ratio']:.2f}x |"
        )
    lines += ["", "## Scene geometry", "", "| | full | fast |", "|---|---|---|"]
    g = report["geometry"]
    lines.append(
        f"| mesh faces in the model (collision meshes included) | {g['full_faces']} | {g['fast_faces']} |"
    )
    lines.append(f"| visual meshes swapped for a decimated copy | - | {g['swapped']} |")
    e = report["equivalence"]
    lines += [
        "",
        f"## Equivalence at {e['states']} stored states ({report['equivalence_size']} px; Canonical run 0 = `val` "
        "scenes and expert-episode states)",
        "",
        "| camera | mean abs pixel diff (0-255): mean / max | SSIM: mean / min |",
        "|---|---|---|",
    ]
    for key in e["mad"]:
        lines.append(
            f"| {key} | {e['mad'][key]['mean']:.2f} / {e['mad'][key]['max']:.2f} | "
            f"{e['ssim'][key]['mean']:.4f} / {e['ssim'][key]['min']:.4f} |"
        )
    lines += [
        "",
        "| ground-truth instance | boxes | IoU mean | IoU min | boxes below IoU 0.95 |",
        "|---|---|---|---|---|",
    ]
    for name, s in e["box_iou"].items():
        lines.append(f"| {name} | {s['n']} | {s['mean']:.3f} | {s['min']:.3f} | {s['below_0.95']} |")
    only = e["boxes_in_one_quality_only"]
    lines += [
        "",
        f"Instance boxes found in one quality only (counted as IoU 0 above): full {only['full']}, fast {only['fast']}.",
        "",
        "## Physics",
        "",
    ]
    p = report["physics"]
    lines.append(
        f"Scripted expert (noise 0.05) on {p['episodes']} Canonical `val` scenes, no cameras, in both qualities: "
        f"{p['identical_episodes']}/{p['episodes']} episodes with bit-identical states after every one of "
        f"{p['steps']} steps; successes full {p['successes']['full']}, fast {p['successes']['fast']}."
    )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="sorting", help="sorting, stacking or kitchen (default: sorting)")
    p.add_argument("--sizes", type=int, nargs="+", default=[64, 128], help="image sizes (default: 64 128)")
    p.add_argument("--rounds", type=int, default=4, help="alternating timing rounds (default: 4)")
    p.add_argument("--renders", type=int, default=40, help="renders per round (default: 40)")
    p.add_argument(
        "--scenes", type=int, default=8, help="val scenes for equivalence and physics (default: 8)"
    )
    p.add_argument(
        "--equivalence-size", type=int, default=128, help="image size of the comparison (default: 128)"
    )
    p.add_argument("--seed", type=int, default=0, help="expert seed (default: 0)")
    p.add_argument("--out", default="results", help="output folder (default: results)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    speed: dict[str, Any] = {}
    geometry: dict[str, Any] = {}
    for size in args.sizes:
        envs = {
            q: viola_envs.make_task(args.task, image_size=size, gt_boxes=True, render_quality=q)
            for q in QUALITIES
        }
        for env in envs.values():
            env.reset(seed=args.seed)
        state = envs["full"].get_state()
        envs["fast"].reset(initial_state=state)
        times = time_renders(envs, args.rounds, args.renders)
        row = {q: {k: statistics.median(v) for k, v in times[q].items()} for q in QUALITIES}
        row["raw"] = times
        row["render_ratio"] = row["full"]["render_ms"] / row["fast"]["render_ms"]
        row["gt_boxes_ratio"] = row["full"]["gt_boxes_ms"] / row["fast"]["gt_boxes_ms"]
        speed[str(size)] = row
        log.info("%d px: %s", size, {q: row[q] for q in QUALITIES})
        geometry = {
            "full_faces": int(envs["full"].env.sim.model.mesh_facenum.sum()),
            "fast_faces": int(envs["fast"].env.sim.model.mesh_facenum.sum()),
            "swapped": len(envs["fast"].env.low_poly.swapped),
        }
        for env in envs.values():
            env.close()
    states = equivalence_states(args.task, args.scenes, args.seed)
    envs = {
        q: viola_envs.make_task(args.task, image_size=args.equivalence_size, gt_boxes=True, render_quality=q)
        for q in QUALITIES
    }
    equivalence = compare_images(envs, states)
    for env in envs.values():
        env.close()
    log.info("equivalence: %s", equivalence)
    physics = compare_physics(args.task, args.scenes, args.seed)
    log.info("physics: %s", physics)
    report = {
        "task": args.task,
        "command": "python benchmarks/render_speed.py "
        + shlex.join(argv if argv is not None else sys.argv[1:]),
        "face_budget": DEFAULT_FACE_BUDGET,
        "mujoco_gl": os.environ.get("MUJOCO_GL"),
        "scenes": "canonical run 0 (val)",
        "equivalence_size": args.equivalence_size,
        "speed": speed,
        "geometry": geometry,
        "equivalence": equivalence,
        "physics": physics,
        "machine": machine_info(),
    }
    out = Path(args.out)
    atomic_write_json(out / f"render_speed_{args.task}.json", report, indent=1)
    atomic_write_text(out / f"render_speed_{args.task}.md", markdown(report))
    log.info("wrote %s", out / f"render_speed_{args.task}.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
