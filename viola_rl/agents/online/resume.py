"""The episodes in flight at a checkpoint, and how :meth:`OnlineFinetuner.learn` puts them back on resume.

The online buffers take whole episodes only (n-step targets and the final bootstrap need the episode's end), so
at a checkpoint between collector batches the steps of each unfinished episode exist only in ``learn``'s
``pending`` rows and in the collector: its env's simulator and controllers, its current observation (the
collector's carrier) and the policy's token history. A resume that started fresh episodes would lose them and
then play other scenes and actions than the uninterrupted run.

Why replay rather than move the commit point to episode boundaries: a checkpoint is taken after a batch's
updates, which do not line up with episode ends (an episode spans batches, a batch holds several episodes), so
a state saved at an episode end would need the weights and optimisers of a moment that never exists between
batches. Instead the checkpoint keeps, per env (:func:`snapshot`, in ``online.pt``'s ``"collection"``):

- ``env``: what the env's last reset started from (:meth:`viola_rl.envs.ViolaEnv.reset_state`: its scene
  generator before it drew the episode's seed);
- ``steps``: the pending rows (actions, frame tokens, rewards, done flags) of that episode;
- ``observation``: the carrier without the policy's outputs (the current observation, ``is_init`` and flags);
- ``history``: the acting policy's token window; ``rng``: the global RNG states of the process that acts
  (the policy samples its actions from them) at that moment.

:meth:`ResumableCollector.continue_episode` (after the new collector is built: its construction resets the env
and runs the policy once) repeats that reset, replays the stored actions (the project's tasks are deterministic
given the scene seed and the actions), checks that the replayed observation equals the stored one bit for bit
(a clear error if not: another simulator or rendering build), puts it in the carrier, gives the policy its
window back and sets the RNG states, so collection goes on as if never stopped.

Every collector of :func:`viola_rl.agents.online.common.make_collector` runs :class:`ResumableCollector` s: the
in-process one (``num_workers=1``) is one itself, ``MultiSyncCollector`` (``num_workers > 1``) runs one in each
worker process and TorchRL's ``RayCollector`` (``collector="ray"``) one in each Ray actor (their
``collector_class``). For workers and actors :func:`snapshot` and :func:`restore` call the two methods in each
of them through the collector's ``map_fn``, TorchRL's own request to them (``cascade_execute``: a pipe message
to a worker process, a remote call to a Ray actor), so the states travel the collector's own channels;
``collection`` is then ``{"workers": [state of worker 0, ...]}``. ``RayCollector`` in sync mode asks its actors
for the next batch only when the learner asks for it, so between two batches they too stand still.
A checkpoint taken between batches is of a consistent moment: ``MultiSyncCollector`` sends its workers
``"continue"`` only when the next batch is asked for and a worker waits for a message after sending its part,
so between two batches no worker steps its env, and the workers of the resumed run collect the next batch from
the same states with the weights of the checkpoint (the learner's, which the uninterrupted run had sent them
with ``update_policy_weights_()`` before that batch). Each worker seeds its own RNGs at start
(``rng_seed``, from the collector's seed and the worker's index): unseeded, a spawned worker's torch RNG
starts from a random seed, and no two runs would act alike. The workers of ``MultiSyncCollector`` draw
trajectory ids from one shared counter; each Ray actor has its own, so each starts at its own offset
(``traj_id_start``), else two actors' episodes would carry the same ids and ``learn`` would join them.

Why not TorchRL's ``state_dict()`` / ``load_state_dict()`` of the collectors (torchrl 0.15.0): a collector's
``state_dict`` holds its env's *transform* state only (``env.transform.state_dict()`` for a ``TransformedEnv``,
never the base env's), the policy's parameters (not its token window, which is no buffer) and counters, and
``load_state_dict`` starts a new trajectory id in the carrier without touching the current observation; the
episode in flight needs the env stepped again and the carrier replaced, which is what ``continue_episode`` does.

The restored env's scene generator replaces the one ``_make_collector`` seeded (``seed + 1000 * episodes``,
which only old checkpoints without ``collection`` still go by). Where the envs cannot be put back, the
checkpoint records only how many pending steps it drops (``{"dropped_steps": n}``, as older versions wrote
for worker processes and for Ray, and for a collector of another class) and a resume logs a warning that
they are not replayed (the frames stay counted; those envs start fresh episodes); so does a resume with
another number of workers than wrote the checkpoint, or with the in-process collector from workers' (or
back). Worker processes' and Ray actors' states are alike: either kind resumes the other's.

On Ray actors the env is built (and first rendered) in the actor's main thread and stepped in a concurrency
group's thread, so its GL context changes threads (``ViolaTableEnv._release_render_context``); where the
replayed frames still differ from the stored ones (another rendering build, say), the resume stops with the
``ResumeError`` above rather than go on with a wrong episode.
"""

from __future__ import annotations

import logging
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector, MultiSyncCollector

from viola_rl.agents.rng import get_rng_state, seed_all, set_rng_state
from viola_rl.distributed import rank_seed

__all__ = ["MAX_RAY_ACTORS", "TRAJ_IDS_PER_ACTOR", "ResumableCollector", "ResumeError", "restore", "snapshot"]

log = logging.getLogger(__name__)


class ResumeError(RuntimeError):
    """The episode in flight at a checkpoint could not be put back exactly."""


class ResumableCollector(Collector):
    """TorchRL's :class:`~torchrl.collectors.Collector` (one env, the acting policy in this process) that hands
    out its episode in flight between two batches and takes it back in a new collector (module docstring).

    Args:
        rng_seed: for a worker process or Ray actor: seed this process's global RNGs (the policy samples from
            them) with a stream of the worker's own, from ``rng_seed`` and ``worker_idx``, before anything is
            built. None (the in-process collector): leave them, they are the learner's.
        traj_id_start: the first trajectory id of a collector with its own counter (a Ray actor: ``worker_idx *
            TRAJ_IDS_PER_ACTOR``); None: TorchRL's (0, or the ``traj_pool`` a ``MultiSyncCollector`` shares).
        args, kwargs: the ``Collector``'s.
    """

    def __init__(
        self, *args: Any, rng_seed: int | None = None, traj_id_start: int | None = None, **kwargs: Any
    ) -> None:
        # a stream other than the learner's (seeded with config.seed) and the other workers'
        if rng_seed is not None:
            seed_all(rank_seed(rng_seed, int(kwargs.get("worker_idx") or 0), 1))
        if traj_id_start is not None:
            # torchrl 0.15 has no public argument for it: Collector takes a private ``traj_pool`` (what
            # MultiSyncCollector hands its workers), and _TrajectoryPool's counter is int32
            from torchrl.collectors.utils import _TrajectoryPool

            pool = _TrajectoryPool()
            pool.load_state_dict({"traj_id": torch.tensor(int(traj_id_start), dtype=torch.int)})
            kwargs["traj_pool"] = pool
        super().__init__(*args, **kwargs)

    def in_flight_state(self) -> dict[str, Any]:
        """The episode in flight (the learner holds its steps): ``traj_id`` (the carrier's trajectory), ``env``,
        ``observation``, ``history`` and ``rng`` as the module docstring describes them."""
        carrier = self._carrier  # torchrl 0.15: the rollout state kept between batches
        return {  # nested dicts of tensors: torch.load(weights_only=True) reads them
            "traj_id": int(carrier.get(("collector", "traj_ids")).reshape(-1)[0]),
            "env": self.env.base_env.reset_state(),
            "observation": carrier.exclude("collector", *self.policy.out_keys).to_dict(),
            "history": self.policy.history_state(),
            "rng": get_rng_state(),
        }

    def continue_episode(self, state: dict[str, Any], actions: torch.Tensor | None) -> int:
        """Put :meth:`in_flight_state`'s episode back into this freshly built collector, replaying ``actions``
        (its steps' actions, None for none) in the env; returns the carrier's trajectory id, which the learner
        gives the episode's stored steps."""
        env = self.env
        env.base_env.repeat_reset(state["env"])
        td = env.reset()
        actions = () if actions is None else actions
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
        self._carrier.update(td.select(*want.keys(True, True)))
        self.policy.load_history_state(state["history"])
        set_rng_state(state["rng"])
        return int(self._carrier.get(("collector", "traj_ids")).reshape(-1)[0])


#: trajectory ids each Ray actor may use, and so the most actors (TorchRL's counter is int32)
TRAJ_IDS_PER_ACTOR = 2**24
MAX_RAY_ACTORS = 2**31 // TRAJ_IDS_PER_ACTOR - 1


def _resumable_workers(collector: Any) -> bool:
    """A ``MultiSyncCollector`` or ``RayCollector`` whose workers (actors) run :class:`ResumableCollector` s."""
    cls = getattr(collector, "collector_class", None)
    # make_collector passes functools.partial(ResumableCollector, rng_seed=...) to MultiSyncCollector
    cls = getattr(cls, "func", cls)
    workers = isinstance(collector, MultiSyncCollector) or hasattr(collector, "remote_collectors")
    return workers and isinstance(cls, type) and issubclass(cls, ResumableCollector)


def snapshot(collector: Any, pending: dict[int, list[TensorDictBase]]) -> dict[str, Any] | None:
    """The in-flight state between two batches of ``collector`` (see the module docstring): one env's state
    for the in-process collector, ``{"workers": [...]}`` for worker processes or Ray actors, else (a collector
    of another class) the count of the steps it drops, or None if none is pending."""
    if isinstance(collector, ResumableCollector):
        states = [collector.in_flight_state()]
    elif _resumable_workers(collector):
        states = collector.map_fn("in_flight_state")  # every worker's, through the collector's channels
    else:
        rows = sum(int(p.shape[0]) for pieces in pending.values() for p in pieces)
        return {"dropped_steps": rows} if rows else None
    ids = [s.pop("traj_id") for s in states]
    if set(pending) - set(ids):
        raise ResumeError(f"pending rows of trajectories {sorted(pending)}, the collector is on {ids}")
    # (the collector's trajectory ids are its own numbering: a new collector counts afresh)
    for s, tid in zip(states, ids):
        steps = torch.cat(pending[tid]).exclude("collector") if pending.get(tid) else None
        s["steps"] = None if steps is None else steps.to_dict()
    return states[0] if isinstance(collector, ResumableCollector) else {"workers": states}


def restore(collector: Any, state: dict[str, Any] | None) -> dict[int, list[TensorDictBase]]:
    """Put :func:`snapshot`'s episodes back into a freshly built ``collector``; returns the ``pending`` rows
    ``learn`` goes on with (empty when nothing is restored)."""
    if not state:
        return {}
    if "env" not in state and "workers" not in state:
        log.warning(
            "the checkpoint's %d collected steps of unfinished episodes are not replayed (it was written by an "
            "older version with collector worker processes or Ray, or with another collector class, and holds "
            "no envs); their envs start fresh episodes", int(state.get("dropped_steps", 0)),
        )  # fmt: skip
        return {}
    saved = state["workers"] if "workers" in state else [state]
    args = [({k: v for k, v in s.items() if k != "steps"}, _actions(s)) for s in saved]
    if isinstance(collector, ResumableCollector) and "env" in state:
        ids = [collector.continue_episode(*args[0])]
    elif _resumable_workers(collector) and len(saved) == collector.num_workers and "workers" in state:
        ids = collector.map_fn("continue_episode", list_of_args=args)
    else:
        log.warning(
            "the checkpoint's episodes in flight (%d steps, of %s) are not continued: this run collects with "
            "a %s; resume with num_workers=%d to continue them",
            sum(_length(a) for _, a in args), _written_with(state), type(collector).__name__,
            len(saved),
        )  # fmt: skip
        return {}
    log.info("resumed %d episodes in flight: %s steps replayed", len(ids), [_length(a) for _, a in args])
    pending = {}
    for s, tid in zip(saved, ids):
        if s["steps"] is not None:
            steps = TensorDict.from_dict(s["steps"], auto_batch_size=True, batch_dims=1)
            ids_ = torch.full((steps.shape[0],), int(tid), dtype=torch.int64)
            pending[int(tid)] = [steps.set(("collector", "traj_ids"), ids_)]
    return pending


def _actions(state: dict[str, Any]) -> torch.Tensor | None:
    return None if state["steps"] is None else state["steps"]["action"]


def _length(actions: torch.Tensor | None) -> int:
    return 0 if actions is None else len(actions)


def _written_with(state: dict[str, Any]) -> str:
    if "workers" in state:
        return f"{len(state['workers'])} collector worker processes"
    return "the in-process collector"


def _fix() -> str:
    return (
        "the env did not play the stored actions back the same way (other env settings, such as the horizon "
        "or image size, or another MuJoCo, robosuite or renderer than the run that wrote the checkpoint); "
        "resume with the settings and install that wrote it"
    )
