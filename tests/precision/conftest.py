"""The precision tests' data: the seed's Table 1 and a second static scan (the seed's own: tests/conftest.py's
static_scan)."""

import os

import pytest

DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data")
SEED_TABLE = os.path.join(DATA, "seed_table1.csv")


@pytest.fixture(scope="session")
def static_range_scan(tmp_path_factory):
    """Eight targets from 80 to 1,600 m whose range noise follows the instrument's SNR model."""
    from plugin.core.sim.static import simulate_static

    return simulate_static(str(tmp_path_factory.mktemp("static_range")), preset="static-range", seed=2)
