"""calibrate's QC reads the corrected files only at the points it compares."""

import numpy as np
import pytest

from plugin.core.io.las import read_strips, write_las
from plugin.core.io.thin import GridThinner
from plugin.workflow import stages


@pytest.fixture()
def two_lines(tmp_path):
    """One file holding two flight lines (point source ids 1 and 2), and its 'corrected' copy
    with every height raised by 1 m plus a millimetre per point of the file (so that a point
    read at the wrong place shows)."""
    rng = np.random.default_rng(3)
    n = 40_000
    x, y = rng.uniform(0, 200, n), rng.uniform(0, 100, n)
    z = 0.01 * x + rng.normal(0, 0.02, n)
    t = np.sort(rng.uniform(1000, 1100, n))
    ids = np.where(np.arange(n) < n // 2, 1, 2).astype(np.uint16)
    src, dst = tmp_path / "in.las", tmp_path / "out.las"
    write_las(src, x, y, z, t, extra={"point_source_id": ids}, offsets=(0, 0, 0))
    write_las(dst, x, y, z + 1.0 + 0.001 * np.arange(n), t, extra={"point_source_id": ids}, offsets=(0, 0, 0))
    strips = read_strips([str(src)], split_by_point_source=True, thin=GridThinner(0.5))
    return strips, str(dst), z


def test_corrected_points_are_the_corrected_files_at_the_rows_asked(two_lines):
    strips, dst, _ = two_lines
    assert len(strips) == 2 and all(s.n > 1000 for s in strips)
    cfg = {"crs": None, "vertical_crs": None, "qc": {"cell_size_m": 4.0}}
    rows = stages.qc_rows(cfg, strips)
    assert all(0 < r.size < s.n / 2 for r, s in zip(rows, strips))    # one point per 2 m cell
    got = stages.read_for_qc([dst], strips, rows)
    for k, s in enumerate(strips):
        before, after = got.at(k, rows[k])
        assert before is got.before[k] and after is got.after[k]      # all rows read: no copy
        np.testing.assert_array_equal(before.z, s.z[rows[k]])
        np.testing.assert_allclose(after.z - before.z, 1.0 + 0.001 * s.index[rows[k]], atol=1e-6)
        np.testing.assert_array_equal(after.x, before.x)
        assert after.name == before.name == s.name and after.n == rows[k].size   # only the rows asked
        b7, a7 = got.at(k, rows[k][::7])
        np.testing.assert_array_equal(a7.z, after.z[::7])
        np.testing.assert_array_equal(b7.y, s.y[rows[k][::7]])
    missing = np.setdiff1d(np.arange(strips[0].n), rows[0])[:3]
    with pytest.raises(ValueError, match="not read"):
        got.at(0, missing)
