"""The episode in flight at a checkpoint, and how :meth:`OnlineFinetuner.learn` puts it back on resume.

The online buffers take whole episodes only (n-step targets and the final bootstrap need the episode's end), so
at a checkpoint between collector batches the steps of the unfinished episode exist only in ``learn``'s
``pending`` rows and in the collector: its env's simulator and controllers, its current observation (the
collector's carrier) and the policy's token history. A resume that started a fresh episode would lose them and
then play other scenes and actions than the uninterrupted run.

Why replay rather than move the commit point to episode boundaries: a checkpoint is taken after a batch's
updates, which do not line up with episode ends (an episode spans batches, a batch holds several episodes), so
a state saved at an episode end would need the weights and optimisers of a moment that never exists between
batches. Instead the checkpoint keeps (:func:`snapshot`, in ``online.pt``'s ``"collection"``):

- ``env``: what the env's last reset started from (:meth:`viola_rl.envs.ViolaEnv.reset_state`: its scene
  generator before it drew the episode's seed);
- ``steps``: the pending rows (actions, frame tokens, rewards, done flags) of that episode;
- ``observation``: the carrier without the policy's outputs (the current observation, ``is_init`` and flags);
- ``history``: the policy's token window; ``rng``: the global RNG states at that moment.

:func:`restore` (after the new collector is built: its construction resets the env and runs the policy once)
repeats that reset, replays the stored actions (the project's tasks are deterministic given the scene seed and
the actions), checks that the replayed observation equals the stored one bit for bit (a clear error if not:
another simulator or rendering build), puts it in the carrier, gives the policy its window back and sets the
RNG states, so collection goes on as if never stopped.

The restored env's scene generator replaces the one ``_make_collector`` seeded (``seed + 1000 * episodes``,
which only old checkpoints without ``collection`` still go by). Only the in-process ``Collector``
(``num_workers=1``, ``collector="local"``) exposes its env, carrier and policy; with worker processes
(``MultiSyncCollector``) or Ray actors the envs and the acting policies' RNGs live elsewhere, so there the
checkpoint records only how many pending steps it drops, and a resume logs a warning that they are not
replayed (the frames stay counted; those envs start fresh episodes), as it does for a checkpoint of the
in-process collector resumed with workers.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDict, TensorDictBase

from viola_rl.agents.rng import get_rng_state, set_rng_state

if TYPE_CHECKING:
    from viola_rl.modules.actor_critic import IBRLPolicy

__all__ = ["ResumeError", "restore", "snapshot"]

log = logging.getLogger(__name__)


class ResumeError(RuntimeError):
    """The episode in flight at a checkpoint could not be put back exactly."""


def _exact(collector: Any) -> bool:
    from torchrl.collectors import Collector

    return isinstance(collector, Collector)


def snapshot(
    collector: Any, policy: IBRLPolicy, pending: dict[int, list[TensorDictBase]]
) -> dict[str, Any] | None:
    """The in-flight state between two batches of ``collector`` (see the module docstring); None if no step
    is pending and the collector cannot be restored anyway."""
    rows = sum(int(p.shape[0]) for pieces in pending.values() for p in pieces)
    if not _exact(collector):
        return {"dropped_steps": rows} if rows else None
    carrier = collector._carrier  # torchrl 0.15: the rollout state kept between batches
    tid = int(carrier.get(("collector", "traj_ids")).reshape(-1)[0])
    if set(pending) - {tid}:
        raise ResumeError(
            f"pending rows of trajectories {sorted(pending)}, the collector is on trajectory {tid}"
        )
    # (the collector's trajectory ids are its own numbering: a new collector counts afresh)
    steps = torch.cat(pending[tid]).exclude("collector") if pending.get(tid) else None
    observation = carrier.exclude("collector", *policy.out_keys)
    return {  # nested dicts of tensors: torch.load(weights_only=True) reads them
        "env": collector.env.base_env.reset_state(),
        "steps": None if steps is None else steps.to_dict(),
        "observation": observation.to_dict(),
        "history": policy.history_state(),
        "rng": get_rng_state(),
    }


def restore(
    collector: Any, policy: IBRLPolicy, state: dict[str, Any] | None
) -> dict[int, list[TensorDictBase]]:
    """Put :func:`snapshot`'s episode back into a freshly built ``collector`` and ``policy``; returns the
    ``pending`` rows ``learn`` goes on with (empty when nothing is restored)."""
    if not state:
        return {}
    if "env" not in state:
        log.warning(
            "the checkpoint's %d collected steps of unfinished episodes are not replayed (it was written with "
            "collector worker processes or Ray, whose envs a checkpoint does not hold); their envs start "
            "fresh episodes", int(state.get("dropped_steps", 0)),
        )  # fmt: skip
        return {}
    if not _exact(collector):
        log.warning(
            "the checkpoint's episode in flight (%d steps, of the in-process collector) is not continued: a %s "
            "holds its envs elsewhere; resume with num_workers=1 and collector='local' to continue it",
            0 if state["steps"] is None else len(state["steps"]["action"]), type(collector).__name__,
        )  # fmt: skip
        return {}
    env = collector.env
    steps = state["steps"]
    steps = None if steps is None else TensorDict.from_dict(steps, auto_batch_size=True, batch_dims=1)
    env.base_env.repeat_reset(state["env"])
    td = env.reset()
    actions = () if steps is None else steps.get("action")
    for t, action in enumerate(actions):
        td = env.step(td.set("action", action.clone()))
        if bool(td.get(("next", "done")).any()):
            raise ResumeError(f"the replayed episode ended at step {t + 1} of {len(actions)}: {_fix()}")
        td = td.get("next").clone()
    want = TensorDict.from_dict(state["observation"], auto_batch_size=False)
    for key in want.keys(True, True):
        got = td.get(key, None)
        if got is None or got.dtype != want.get(key).dtype or not torch.equal(got, want.get(key)):
            raise ResumeError(
                f"the replayed episode's observation {key!r} differs from the stored one: {_fix()}"
            )
    collector._carrier.update(td.select(*want.keys(True, True)))
    policy.load_history_state(state["history"])
    set_rng_state(state["rng"])
    log.info("resumed the episode in flight: %d steps replayed", len(actions))
    if steps is None:
        return {}
    tid = collector._carrier.get(("collector", "traj_ids")).reshape(-1)[:1]
    return {int(tid): [steps.set(("collector", "traj_ids"), tid.expand(len(actions)).clone())]}


def _fix() -> str:
    return (
        "the env did not play the stored actions back the same way (other env settings, such as the horizon "
        "or image size, or another MuJoCo, robosuite or renderer than the run that wrote the checkpoint); "
        "resume with the settings and install that wrote it"
    )
