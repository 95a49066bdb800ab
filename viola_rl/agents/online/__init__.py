"""Online fine-tuning of a trained VIOLA policy: IBRL (RL on top of the frozen BC policy), AWR and filtered BC.

::

    bc = VIOLA.load("outputs/bc_sorting/cpu/model.pt")
    ft = OnlineFinetuner(bc, "sorting", dataset="outputs/bc_sorting/cpu/sorting_64px_30demos.hdf5", method="awr")
    ft.learn(total_frames=20_000)
    ft.save("runs/ft")                        # weights, optimisers, counters AND the replay buffers
    ft = OnlineFinetuner.load("runs/ft")      # ... and ft.learn(...) continues

One module per method, each building only its own networks and optimisers behind the interface of
:class:`~viola_rl.agents.online.base.OnlineFinetuner`:

- ``ibrl.py``: :class:`IBRLFinetuner` (RL actor, twin critics, targets, acting selector);
- ``awr.py``: :class:`AWRFinetuner` (advantage-weighted BC of the GMM head, a state-value critic);
- ``filtered_bc.py``: :class:`FilteredBCFinetuner` (BC on demos + successful episodes).

Beside them: ``config.py`` (:class:`OnlineConfig`, validated when built), ``base.py`` (the interface:
collection, updates, ``learn``, ``predict``, ``save``, ``load``), ``data.py`` (the demo and online replay
buffers), ``common.py`` (collector envs, :func:`episode_transitions`, the feature modules),
``checkpoint.py`` (the ``online.pt`` layout, and the reading of older ones) and ``cli.py`` (``viola-rl
finetune``).

Data: TorchRL collectors (``Collector``, or ``MultiSyncCollector`` with ``num_workers > 1``) over
``viola_rl.envs.make_env`` + ``InitTracker`` (+ a ``ProposalTransform`` with the BC agent's own proposal
module for a VIOLA policy, which reads ``proposals`` from the TensorDict); complete episodes are turned into
n-step transitions (own code, see :func:`episode_transitions`) and written to an ``OfflineToOnlineReplayBuffer`` whose offline part holds
the demonstrations. The filtered-BC baseline clones demos + successful online episodes with the same
acting budget and update-to-data ratio.
"""

from __future__ import annotations

# importing a method's module registers its class with OnlineFinetuner (base.py imports none of them)
from viola_rl.agents.online.awr import AWRFinetuner
from viola_rl.agents.online.base import OnlineFinetuner
from viola_rl.agents.online.checkpoint import FORMAT
from viola_rl.agents.online.cli import finetune_main
from viola_rl.agents.online.common import (
    WINDOW_KEY,
    WINDOW_MASK_KEY,
    episode_transitions,
    make_collector_env,
)
from viola_rl.agents.online.config import METHODS, OnlineConfig
from viola_rl.agents.online.filtered_bc import FilteredBCFinetuner
from viola_rl.agents.online.ibrl import IBRLFinetuner

__all__ = [
    "AWRFinetuner",
    "FORMAT",
    "FilteredBCFinetuner",
    "IBRLFinetuner",
    "METHODS",
    "OnlineConfig",
    "OnlineFinetuner",
    "WINDOW_KEY",
    "WINDOW_MASK_KEY",
    "episode_transitions",
    "finetune_main",
    "make_collector_env",
]
