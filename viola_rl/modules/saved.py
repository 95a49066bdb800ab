"""The tag and reader of a model file (what :meth:`viola_rl.VIOLA.save` writes), at the networks' layer, so the
encoder can be loaded from one (:func:`viola_rl.modules.compose.load_encoder`) without the agent. The writer and
the rest of the layout are in :mod:`viola_rl.agents.model_file`.

:func:`load_weights_only` is the one reader of every torch file the library saves (model files, trainer and
fine-tuner checkpoints): ``torch.load(weights_only=True)``, with a missing, corrupt or code-carrying file
turned into a one-line error that names the file and what to do.
"""

from __future__ import annotations

import os
import pickle
import re
import warnings
from pathlib import Path
from typing import Any

import torch

from viola_rl.modules.config import check_known_fields, policy_config_class

__all__ = [
    "FORMAT",
    "FORMAT_V1",
    "CheckpointError",
    "load_weights_only",
    "newer_format",
    "read_model_file",
    "refuse_newer_format",
]

#: the ``"format"`` entry of every model file. 2: ``policy_config`` is the family's config
#: (:meth:`viola_rl.modules.PolicyConfig.to_dict`: its own fields and ``"type"``).
FORMAT = "viola_rl.VIOLA/2"
#: 1: ``policy_config`` was one dict of every family's fields (no ``"type"``; the family was
#: ``train_config["policy"]``); :func:`read_model_file` reads it as format 2
FORMAT_V1 = "viola_rl.VIOLA/1"
_REMAKE = "pass the model file written by `VIOLA.save` / `viola-rl train`"


class CheckpointError(ValueError):
    """A saved file is corrupt, refused by ``weights_only=True``, of another kind, or of a newer format."""


def _refusal(err: BaseException) -> str:
    """The reason torch's weights-only unpickler gave, in a few words."""
    m = re.search(
        r"WeightsUnpickler error:\s*(.+?)(?: was not an allowed global|\.? Please|\n\n|$)", str(err)
    )
    reason = " ".join(m.group(1).split()) if m else type(err).__name__
    if reason.startswith("Unsupported global"):
        return f"it holds pickled Python objects ({reason.split(':', 1)[1].strip()})"
    return f"not a torch.save file of tensors ({reason})"


def load_weights_only(path: str | os.PathLike, what: str, fix: str, map_location: Any = "cpu") -> Any:
    """``torch.load(path, weights_only=True)``, on the CPU unless ``map_location`` says otherwise. ``what``
    names the kind of file (``"model file"``) and ``fix`` says what to do; both go into the errors:
    ``FileNotFoundError`` (no such file), ``IsADirectoryError`` (a folder), :class:`CheckpointError` (refused
    by the weights-only unpickler, so nothing in the file ran; or truncated / corrupt)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{what} {path} does not exist; {fix}")
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a folder, not a {what}; {fix}")
    try:
        with warnings.catch_warnings():
            # bytes that are not a torch file often start with a byte that reads as a pickle protocol number;
            # torch warns about it before failing, and the error below says more
            warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
            return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        raise CheckpointError(
            f"{path} is not a viola_rl {what}: torch.load(weights_only=True) refused it ({_refusal(e)}) and "
            f"nothing in it was run; {fix}"
        ) from e
    except MemoryError:
        raise
    except Exception as e:
        # The weights-only unpickler runs no code from the file, so whatever else it raises (EOFError,
        # RuntimeError from the zip reader, and on random bytes IndexError or struct.error from its own
        # stack and opcode reading) means the bytes are not a complete torch.save file.
        reason = " ".join(str(e).split())[:120] or type(e).__name__
        raise CheckpointError(
            f"{path} is not a viola_rl {what}: it is truncated or corrupt ({type(e).__name__}: {reason}); {fix}"
        ) from e


def newer_format(found: Any, expected: str) -> bool:
    """True when ``found`` names a later version of ``expected``'s format (``"x/2"`` for ``"x/1"``)."""
    if not isinstance(found, str):
        return False
    name, _, version = expected.rpartition("/")
    found_name, _, found_version = found.rpartition("/")
    return found_name == name and found_version.isdigit() and int(found_version) > int(version)


def refuse_newer_format(found: Any, where: str, *reads: str) -> None:
    """The one refusal of a file of a later format than this version ``reads`` (the first is the current)."""
    if newer_format(found, reads[0]):
        names = [repr(r) for r in reads]
        known = names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]
        raise CheckpointError(
            f"{where} was written by a newer viola_rl (format {found!r}; this version reads {known}); "
            "upgrade viola_rl (`pip install -U viola_rl`) to load it"
        )


def read_model_file(path: str | os.PathLike) -> dict[str, Any]:
    """The payload of a model file (``weights_only=True``); ``ValueError`` for any other file."""
    path = Path(path)
    if path.is_dir() and (path / "online.pt").exists():
        raise IsADirectoryError(
            f"{path} is an OnlineFinetuner.save() folder, not a model file; load it with "
            f"OnlineFinetuner.load({str(path)!r}) (its BC agent alone: ImitationAgent.load of {path / 'bc.pt'})"
        )
    data = load_weights_only(path, "model file", _REMAKE)
    fmt = data.get("format") if isinstance(data, dict) else None
    if fmt in (FORMAT, FORMAT_V1):
        return _family_config(data, path)
    refuse_newer_format(fmt, str(path), FORMAT, FORMAT_V1)
    if isinstance(fmt, str) and fmt.startswith("viola_rl.online/"):
        raise CheckpointError(
            f"{path} is an OnlineFinetuner checkpoint, not a model file; load its folder with "
            f"OnlineFinetuner.load({str(path.parent)!r})"
        )
    if isinstance(data, dict) and "policy" in data and "extra" in data:
        raise CheckpointError(
            f"{path} is a Trainer checkpoint (best.pt / last.pt / step_<N>.pt), not a model file; load the "
            "run's model file, then agent.load_weights(path)"
        )
    raise CheckpointError(
        f"{path} is not a VIOLA.save() file (format {fmt!r}, expected {FORMAT!r} or {FORMAT_V1!r}); {_REMAKE}"
    )


def _family_config(data: dict[str, Any], path: Path) -> dict[str, Any]:
    """``data`` with its ``policy_config`` in format 2's layout: the family's fields and ``"type"``. A format 1
    file's one dict of every family's fields keeps the fields of its family (``train_config["policy"]``) only;
    the other families' fields were never read by its network. The values are not changed."""
    config = dict(data.get("policy_config") or {})
    family = dict(data.get("train_config") or {}).get("policy", "viola")
    kind = config.pop("type", None) or family
    if kind != family:
        raise CheckpointError(
            f"{path} is inconsistent: its policy_config is of type {kind!r} but its train_config trains "
            f"policy={family!r}; {_REMAKE}"
        )
    try:
        cls = policy_config_class(kind)
        check_known_fields(config, f"{path}'s policy_config")
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{e}; {_REMAKE}") from e
    return {**data, "policy_config": {"type": kind, **cls.own_values(config)}}
