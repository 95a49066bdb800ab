"""Datasets: robomimic-layout HDF5 demonstrations, sequence sampling, augmentation, collection.

Exports are loaded lazily so that light users (e.g. collector workers) do not import torchrl.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "DatasetError": "hdf5",
    "DemoWriter": "writer",
    "info": "validation",
    "info_main": "validation",
    "iter_demos": "hdf5",
    "load_demos": "hdf5",
    "validate": "validation",
    "write_synthetic": "synthetic",
    "SequenceDataset": "sampler",
    "EpisodeStartSliceSampler": "sampler",
    "make_augmentation": "augment",
    "ColorJitter": "augment",
    "RandomShift": "augment",
    "RandomErasing": "augment",
    "BoxNoise": "augment",
    "collect_demos": "collect",
    "CollectStats": "collect",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'viola_rl.data' has no attribute {name!r}")
    return getattr(importlib.import_module(f"viola_rl.data.{_EXPORTS[name]}"), name)
