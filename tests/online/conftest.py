"""Fixtures of the online tests: a small synthetic demo file (two episodes, 32 px, 4-D actions)."""

from __future__ import annotations

import pytest

from viola_rl.data.synthetic import write_synthetic


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("d") / "demos.hdf5", [12, 9], image_size=32, action_dim=4)


@pytest.fixture(scope="module")
def viola_demos(tmp_path_factory):
    """The same episodes with ``obs/proposals`` (K = 4), for a VIOLA (proposal-reading) BC agent."""
    return write_synthetic(
        tmp_path_factory.mktemp("d") / "demos.hdf5", [12, 9], image_size=32, action_dim=4, num_proposals=4
    )
