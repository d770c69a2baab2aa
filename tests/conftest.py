"""Shared fixtures. pytest-qgis starts one session-wide QGIS application (headless: see
pytest.ini's qgis_gui_enabled = false and QT_QPA_PLATFORM=offscreen from scripts/env.sh)."""

import os
import sys

import pytest

os.environ.setdefault("PROJ_DATA", "/usr/share/proj")
os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
os.environ.setdefault("MPLBACKEND", "Agg")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)


#: examples per fuzz test (tests/io/test_fuzz.py explains): STRIPCAL_FUZZ_EXAMPLES overrides
FUZZ_EXAMPLES = int(os.environ.get("STRIPCAL_FUZZ_EXAMPLES", "0"))


def fuzz_settings(n):
    """Hypothesis settings of a fuzz test: n examples in the suite (STRIPCAL_FUZZ_EXAMPLES
    overrides), no deadline, no example database in the project folder."""
    from hypothesis import HealthCheck, settings

    return settings(max_examples=FUZZ_EXAMPLES or n, deadline=None, database=None, print_blob=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                           HealthCheck.data_too_large])


@pytest.fixture(scope="session")
def sim_small(tmp_path_factory):
    """The simulator's small calibration flight, made once per test session (read-only!).

    Returns the SimResult (paths of strips, SBET, truth, config)."""
    from plugin.core.sim.simulator import simulate

    out = tmp_path_factory.mktemp("sim_small")
    return simulate(str(out), preset="small", seed=1)


def sha256(path):
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def recording_progress(stop_after=None):
    """A Progress that records the fractions it is given and asks to cancel after
    ``stop_after`` of them (never when None)."""
    from plugin.core.progress import Progress

    class RecordingProgress(Progress):
        def __init__(self):
            super().__init__()
            self.fractions = []

        def report(self, fraction, message):
            self.fractions.append(fraction)

        def is_canceled(self):
            return stop_after is not None and len(self.fractions) >= stop_after

    return RecordingProgress()
