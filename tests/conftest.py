"""Shared fixtures. pytest-qgis starts one session-wide QGIS application (headless: see
pyproject.toml's qgis_gui_enabled = false and QT_QPA_PLATFORM=offscreen from scripts/env.sh)."""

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


@pytest.fixture(scope="session")
def static_scan(tmp_path_factory):
    """The seed's laboratory test simulated once per session (read-only!): preset static, its nine
    targets with their Table 1 noise, 1,355 samples each, outliers; a StaticSimResult."""
    from plugin.core.sim.static import simulate_static

    return simulate_static(str(tmp_path_factory.mktemp("static_seed")), preset="static", seed=1)


def sha256(path):
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def recording_progress(stop_after=None, stop_when=None):
    """A Progress that records the fractions and messages it is given and asks to cancel after
    ``stop_after`` of them, or once ``stop_when(progress)`` is true (never when both are None)."""
    from plugin.core.progress import Progress

    class RecordingProgress(Progress):
        def __init__(self):
            super().__init__()
            self.fractions = []
            self.messages = []

        def report(self, fraction, message):
            self.fractions.append(fraction)
            self.messages.append(message)

        def is_canceled(self):
            if stop_when is not None:
                return bool(stop_when(self))
            return stop_after is not None and len(self.fractions) >= stop_after

    return RecordingProgress()


# --- SBET files (17 little-endian doubles a record) ---------------------------------------------
SBET_FIELDS = 17


def sbet_records(path):
    """The (N, 17) records of an SBET file."""
    import numpy as np

    return np.fromfile(path, dtype="<f8").reshape(-1, SBET_FIELDS)


def write_sbet_records(rec, dst):
    """Records written as an SBET file; returns its path as a string."""
    rec.astype("<f8").tofile(dst)
    return str(dst)


def bad_sbet(src, dst, kind):
    """A copy of the SBET ``src`` spoilt one way: "truncated" (40 bytes short), "nan" (h of
    record 501), "inf" (roll of record 901), "non_monotonic" (records 701/702 swapped) or
    "degrees" (the angles in degrees); returns its path as a string."""
    import numpy as np

    rec = sbet_records(src)
    if kind == "truncated":
        write_sbet_records(rec, dst)
        with open(dst, "r+b") as fh:
            fh.truncate(os.path.getsize(dst) - 40)
        return str(dst)
    if kind == "nan":
        rec[500, 3] = np.nan
    elif kind == "inf":
        rec[900, 7] = np.inf
    elif kind == "non_monotonic":
        rec[[700, 701], 0] = rec[[701, 700], 0]
    elif kind == "degrees":
        rec[:, 7:10] = np.degrees(rec[:, 7:10])
    else:
        raise ValueError(f"bad_sbet: unknown kind {kind!r}")
    return write_sbet_records(rec, dst)
