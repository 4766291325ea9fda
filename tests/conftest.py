"""Shared fixtures. The suite is self-contained: it never reads ../shared."""

import numpy as np
import pytest

from flexarm import load_model


@pytest.fixture(scope="session")
def spherical():
    return load_model("spherical_rrp")


@pytest.fixture(scope="session")
def spherical_offset():
    return load_model("spherical_rrp", {"payload.offset": [-0.0707, -0.0707, 0.0]})


@pytest.fixture
def rng():
    return np.random.default_rng(20261212)
