"""Static scans for the precision tests, simulated once per session (read-only!)."""

import os

import pytest

DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data")
SEED_TABLE = os.path.join(DATA, "seed_table1.csv")


@pytest.fixture(scope="session")
def static_scan(tmp_path_factory):
    """The seed's laboratory test simulated (preset static: its nine targets, their Table 1 noise,
    1,355 samples each, outliers, 1 mm / 0.0001 deg resolution): a StaticSimResult."""
    from plugin.core.sim.static import simulate_static

    return simulate_static(str(tmp_path_factory.mktemp("static_seed")), preset="static", seed=1)


@pytest.fixture(scope="session")
def static_range_scan(tmp_path_factory):
    """Eight targets from 80 to 1,600 m whose range noise follows the instrument's SNR model."""
    from plugin.core.sim.static import simulate_static

    return simulate_static(str(tmp_path_factory.mktemp("static_range")), preset="static-range", seed=2)
