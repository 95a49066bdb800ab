"""The tag and reader of a model file (what :meth:`viola_rl.VIOLA.save` writes), at the networks' layer, so the
encoder can be loaded from one (:func:`viola_rl.modules.compose.load_encoder`) without the agent. The writer and
the rest of the layout are in :mod:`viola_rl.agents.model_file`."""

from __future__ import annotations

import os
from typing import Any

import torch

__all__ = ["FORMAT", "read_model_file"]

#: the ``"format"`` entry of every model file
FORMAT = "viola_rl.VIOLA/1"


def read_model_file(path: str | os.PathLike) -> dict[str, Any]:
    """The payload of a model file (``weights_only=True``); ``ValueError`` for any other file."""
    data = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ValueError(
            f"{path} is not a VIOLA.save() file (format {FORMAT!r}); pass the model file written by "
            "`VIOLA.save` / `viola-rl train`, or an OnlineFinetuner.save() directory"
        )
    return data
