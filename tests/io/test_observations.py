"""Observation CSVs and per-target tables (core/io/observations.py): the forms files come in, and
errors that name the file, the line and the value."""

import numpy as np
import pytest

from plugin.core.errors import InputError
from plugin.core.io.observations import concat, csv_kind, read_observations, read_target_table


def _write(tmp_path, text, name="obs.csv", encoding="utf-8"):
    p = tmp_path / name
    p.write_bytes(text.encode(encoding))
    return str(p)


def test_the_forms_a_file_comes_in(tmp_path):
    plain = _write(tmp_path, "time,range_m,scan_angle_deg,intensity,target\n1.0,100.5,2.0,300,A\n1.1,100.6,2.1,310,A\n"
                             "1.2,,2.0,0,A\n1.3,0,2.0,0,B\n1.4,99.0,-1.0,200,7\n")
    obs = read_observations(plain)
    assert obs.n == 3 and obs.n_missing == 2            # an empty and a zero range: no return
    assert obs.target_ids == ["A", "B", 7] and obs.target.tolist() == [0, 0, 2]     # B: no return at all
    assert "2 line(s) without a return" in obs.notes[0]
    # Excel in a comma-decimal locale: semicolons, decimal commas, a BOM, upper-case names, extra columns
    excel = _write(tmp_path, "\ufeffTIME;Range_m;Scan_Angle_Deg;quality\n1,5;100,25;2,5;ok\n# a remark\n2,5;101,75;-2,5;ok\n",
                   "excel.csv")
    e = read_observations(excel)
    assert e.range_m.tolist() == [100.25, 101.75] and e.scan_angle_deg.tolist() == [2.5, -2.5]
    assert e.target is None and e.intensity is None
    blanks = _write(tmp_path, "# instrument log\n\ntime range_m scan_angle_deg\n0 150.0 1.4\n0.001   150.2  1.4\n", "b.txt")
    assert read_observations(blanks).range_m.tolist() == [150.0, 150.2]
    tabs = _write(tmp_path, "time\trange_m\tscan_angle_deg\n0\t150\t1.4\n", "t.tsv")
    assert read_observations(tabs).n == 1
    both = concat([read_observations(plain), read_observations(plain)])
    assert both.n == 6 and both.target_ids == ["A", "B", 7] and both.file_index.tolist() == [0, 0, 0, 1, 1, 1]


@pytest.mark.parametrize("text, words", [
    ("time,range,scan_angle_deg\n1,2,3\n", ["lacks the column(s) range_m", "'range' for 'range_m'"]),
    ("t,r,a\n1,2,3\n", ["lacks the column(s) time, range_m, scan_angle_deg", "range in metres"]),
    ("time,range_m,scan_angle_deg\n1,100,2\n2,1o1,2\n", ["line 3: range_m is '1o1', not a number"]),
    ("time,range_m,scan_angle_deg\n1,165465,2\n", ["line 2: range_m 165465 is beyond 100000 m", "millimetres"]),
    ("time,range_m,scan_angle_deg\n1,165,720\n", ["scan_angle_deg 720 is beyond +-360", "degrees"]),
    ("time,range_m,scan_angle_deg\n,165,2\n", ["line 2: time is empty"]),
    ("time,range_m,scan_angle_deg,target\n1,165,2,A\n2,165,2,\n", ["line 3 has no target id"]),
    ("time,range_m,scan_angle_deg\n1,165\n", ["line 2 has 2 field(s) where the header line needs 3"]),
    ("time,range_m,scan_angle_deg\n", ["no data lines after the header line"]),
    ("", ["the file is empty (no header line)"]),
])
def test_errors_name_the_file_the_line_and_the_value(tmp_path, text, words):
    path = _write(tmp_path, text)
    with pytest.raises(InputError) as exc:
        read_observations(path)
    msg = str(exc.value)
    assert path in msg
    for w in words:
        assert w in msg, msg


def test_not_a_text_file(tmp_path):
    path = _write(tmp_path, "LASF\0\0\0binary", "scan.csv")
    with pytest.raises(InputError, match="not a text file"):
        read_observations(path)
    with pytest.raises(InputError, match="no such file"):
        read_observations(str(tmp_path / "missing.csv"))


def test_target_tables(tmp_path):
    ours = _write(tmp_path, "id,n,range_mean_m,range_std_m,angle_mean_deg,angle_std_deg\nT1,100,50.0,0.01,1.0,0.001\n"
                            "T2,100,60.0,0.02,,\n", "ours.csv")
    assert csv_kind(ours) == "targets"
    t = read_target_table(ours)
    assert t.ids == ["T1", "T2"] and t.columns["range_std_m"].tolist() == [0.01, 0.02]
    assert np.isnan(t.columns["angle_std_deg"][1])
    mm = _write(tmp_path, "Target,STD_R (mm)\n1,187\n", "mm.csv")
    with pytest.raises(InputError, match="'STD_R \\(mm\\)' is in 'mm'"):
        read_target_table(mm)
    twice = _write(tmp_path, "Target,STD_R\n1,0.1\n1,0.2\n", "twice.csv")
    with pytest.raises(InputError, match="target 1 appears twice"):
        read_target_table(twice)
    negative = _write(tmp_path, "Target,STD_A\n1,-0.1\n", "neg.csv")
    with pytest.raises(InputError, match="line 2: STD_A is -0.1"):
        read_target_table(negative)
    with pytest.raises(InputError, match="lacks the column"):
        csv_kind(_write(tmp_path, "a,b\n1,2\n", "other.csv"))
