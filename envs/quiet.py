"""Silence the notices robosuite logs when it is imported, which say nothing about these tasks.

robosuite 1.5 logs five warnings on import: three about a missing private macro file, one about the optional
``robosuite_models`` package and one about the optional mink IK (only its GR1 humanoid uses it), and a line
naming its controller file each time an env is built. They come
before every command's own output and bury it. :func:`quiet_robosuite_import` adds a filter for exactly those
messages to robosuite's logger before robosuite is imported; every other robosuite warning still shows.
``VIOLA_RL_VERBOSE=1`` (``viola-rl --verbose``) keeps them all. Worker processes inherit the variable and
import this package, so they are as quiet as their parent.
"""

from __future__ import annotations

import logging
import os

__all__ = ["IMPORT_NOTICES", "ROBOSUITE_LOGGER", "quiet_robosuite_import"]

#: the logger robosuite's ``DefaultLogger`` writes to
ROBOSUITE_LOGGER = "robosuite_logs"
#: how the import-time notices begin (robosuite/macros.py and robosuite/__init__.py)
IMPORT_NOTICES = (
    "No private macro file found",
    "It is recommended to use a private macro file",
    "To setup, run: python",
    "Could not import robosuite_models",
    "Could not load the mink-based whole-body IK",
    "Loading controller configuration from",  # logged (INFO) each time a robot is built, not only on import
)


def _not_an_import_notice(record: logging.LogRecord) -> bool:
    return not str(record.msg).startswith(IMPORT_NOTICES)


def quiet_robosuite_import() -> bool:
    """Install the filter (once) unless ``VIOLA_RL_VERBOSE`` is set; returns whether it is installed."""
    logger = logging.getLogger(ROBOSUITE_LOGGER)
    if os.environ.get("VIOLA_RL_VERBOSE", "").strip() not in ("", "0"):
        logger.removeFilter(_not_an_import_notice)
        return False
    if _not_an_import_notice not in logger.filters:
        logger.addFilter(_not_an_import_notice)
    return True
