"""Shared fixtures: Warp on the CPU, quiet; small models built in code."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

wp.config.log_level = wp.LOG_WARNING
wp.init()


@pytest.fixture(scope="session")
def device():
    """Tests run on the CPU, like CI."""
    return wp.get_device("cpu")
