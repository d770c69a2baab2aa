"""The time probe: what deciding a file's time system reads before its correction."""

import glob
import os

import laspy
import numpy as np
import pytest

from plugin.core.correction.engine import PROBE_POINTS, time_probe
from plugin.core.errors import StripCalError
from plugin.core.io.las import laz_chunk_size, read_info
from tests.io.test_corpus import CORPUS


def _strip(path, n, compress):
    header = laspy.LasHeader(point_format=1, version="1.2")
    header.scales, header.offsets = [0.01] * 3, [0.0] * 3
    las = laspy.LasData(header)
    las.x = np.arange(n) * 0.01
    las.y = np.zeros(n)
    las.z = np.zeros(n)
    las.gps_time = 300000.0 + np.arange(n) * 1e-5
    las.write(path, do_compress=compress)
    return np.asarray(las.gps_time)


def test_a_laz_file_is_probed_in_its_first_and_last_chunk(tmp_path):
    t = _strip(str(tmp_path / "s.laz"), 130_000, True)
    header = laspy.open(str(tmp_path / "s.laz")).header
    chunk = laz_chunk_size(header)
    assert chunk == 50_000                       # laspy's (lazrs's) default
    lo, hi = time_probe(str(tmp_path / "s.laz"), info=read_info(str(tmp_path / "s.laz")))
    last = (t.size - 1) // chunk * chunk
    assert lo == t[0] and hi == t[last + PROBE_POINTS - 1]
    # uncompressed: the first and last points themselves
    t = _strip(str(tmp_path / "s.las"), 130_000, False)
    assert list(time_probe(str(tmp_path / "s.las"))) == [t[0], t[-1]]
    # a LAZ file of one chunk: its first and last points
    t = _strip(str(tmp_path / "one.laz"), 30_000, True)
    assert list(time_probe(str(tmp_path / "one.laz"))) == [t[0], t[-1]]


def test_the_corpus_laz_files_are_probed_within_their_times():
    files = sorted(glob.glob(os.path.join(CORPUS, "laz", "*.laz")))
    if not files:
        pytest.skip(f"the LAS corpus is not beside the repository ({CORPUS})")
    probed = 0
    for path in files:
        try:
            info = read_info(path)
        except StripCalError:
            continue
        with laspy.open(path, laz_backend=laspy.LazBackend.Laszip
                        if info.laz_backend == "laszip" else laspy.LazBackend.Lazrs) as reader:
            if "gps_time" not in reader.header.point_format.dimension_names:
                continue
            t = np.asarray(reader.read().gps_time, dtype=float)
        lo, hi = time_probe(path, info=info)
        assert t.min() <= lo <= hi <= t.max(), path
        assert lo == t[:PROBE_POINTS].min(), path
        probed += 1
    assert probed >= 2
