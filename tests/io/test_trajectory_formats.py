"""The trajectory formats of the field beside the SBET: a TerraScan .trj (written here byte by
byte after TerraScan's published TrajHdr/TrajPos layout), the smrmsg accuracy file POSPac writes
beside an SBET, and ASCII exports whose header line names the columns."""

import os
import shutil
import struct

import numpy as np
import pytest

from plugin.core.errors import TrajectoryError
from plugin.core.geo.crs import CrsTransformer
from plugin.core.io.trajectory import (read_sbet, read_smrmsg, read_trajectory, read_trj, smrmsg_beside,
                                       sniff_columns)

WEEK = 604800


@pytest.fixture(scope="module")
def sbet(sim_small):
    return read_sbet(sim_small.trajectory)


def write_trj(path, time, x, y, z, heading, roll, pitch, quality=(0, 0, 0, 0), version=20010715):
    """A TerraScan TRJ: TrajHdr (1376 bytes: TSCANTRJ, version, header size, count, record size,
    description, ..., begin/end time) and 64-byte TrajPos records."""
    n = len(time)
    head = bytearray(1376)
    struct.pack_into("<8siiii", head, 0, b"TSCANTRJ", version, 1376, n, 64)
    head[24:24 + 16] = b"StripCal test".ljust(16, b"\0")
    struct.pack_into("<dd", head, 104, time[0], time[-1])
    rec = np.zeros(n, dtype=[("v", "<f8", 7), ("q", "u1", 4), ("m", "<i2"), ("f", "<i2")])
    rec["v"] = np.column_stack([time, x, y, z, heading, roll, pitch])
    rec["q"] = quality
    with open(path, "wb") as fh:
        fh.write(bytes(head))
        fh.write(rec.tobytes())
    return str(path)


def test_trj_gives_the_sbet_it_was_made_from(sbet, tmp_path):
    crs = CrsTransformer("EPSG:32632")
    x, y = crs.from_geodetic(sbet.lat, sbet.lon)
    deg = np.degrees
    path = write_trj(tmp_path / "line.trj", sbet.time, x, y, sbet.h, deg(sbet.heading), deg(sbet.roll),
                     deg(sbet.pitch), quality=(20, 30, 10, 8))
    for got in (read_trj(path, crs=crs), read_trajectory(path, strip_crs=crs)):   # by its signature
        assert np.array_equal(got.time, sbet.time)
        assert np.abs(got.lat - sbet.lat).max() * 6.4e6 < 1e-6 and np.abs(got.lon - sbet.lon).max() * 6.4e6 < 1e-6
        assert np.abs(got.h - sbet.h).max() < 1e-9
        for k in ("roll", "pitch", "heading"):
            assert np.abs(np.angle(np.exp(1j * (getattr(got, k) - getattr(sbet, k))))).max() < 1e-12, k
        np.testing.assert_allclose(got.accuracy.position[0], [20 ** 1.5 * 1e-3] * 2 + [30 ** 1.5 * 1e-3])
        np.testing.assert_allclose(np.degrees(got.accuracy.attitude[0]), [8 ** 1.5 * 1e-4] * 2 + [10 ** 1.5 * 1e-4])
    # heights on EGM96 in the TRJ, its CRS saying so: ellipsoidal again through the geoid
    geo = CrsTransformer("EPSG:32632+5773")
    z = geo.crs_height(sbet.lat, sbet.lon, sbet.h)
    assert 40 < np.mean(sbet.h - z) < 55
    path = write_trj(tmp_path / "egm.trj", sbet.time + 2300 * WEEK - 1e9, x, y, z, deg(sbet.heading),
                     deg(sbet.roll), deg(sbet.pitch))
    got = read_trj(path, crs=geo)
    assert np.abs(got.h - sbet.h).max() < 1e-6 and got.accuracy is None
    np.testing.assert_allclose(got.time, sbet.time, atol=1e-6)      # adjusted standard -> week seconds, said
    assert "adjusted standard GPS time" in got.warnings[0] and "week 2300" in got.warnings[0]


def test_bad_trj_files_are_refused_naming_the_file(sbet, tmp_path):
    crs = CrsTransformer("EPSG:32632")
    path = write_trj(tmp_path / "t.trj", sbet.time[:100], *(np.zeros(100),) * 6)
    data = open(path, "rb").read()
    open(path, "wb").write(data[:-10])
    with pytest.raises(TrajectoryError, match="truncated: the header says 100 records of 64 bytes"):
        read_trj(path, crs=crs)
    with pytest.raises(TrajectoryError, match="give it"):
        read_trj(path)


def write_smrmsg(path, t, pos=(0.02, 0.02, 0.04), att_arcmin=(0.3, 0.3, 0.9)):
    rec = np.zeros((t.size, 10))
    rec[:, 0] = t
    rec[:, 1:4] = pos
    rec[:, 4:7] = 0.005
    rec[:, 7:10] = att_arcmin
    rec.astype("<f8").tofile(path)
    return str(path)


def test_smrmsg_beside_an_sbet_fills_its_accuracy(sim_small, tmp_path, capsys):
    sb = str(shutil.copy(sim_small.trajectory, tmp_path / "sbet_mission.out"))
    t = read_sbet(sb).time[::200]
    acc_path = write_smrmsg(tmp_path / "SMRMSG_mission.out", t)
    assert smrmsg_beside(sb) == acc_path
    traj = read_sbet(sb)
    acc = traj.accuracy
    assert acc.source == acc_path and acc.time.size == t.size
    np.testing.assert_allclose(acc.position[5], [0.02, 0.02, 0.04])
    np.testing.assert_allclose(np.degrees(acc.attitude[5]) * 60, [0.3, 0.3, 0.9])   # arc minutes
    pos, att = acc.at([t[3] + 0.5])
    np.testing.assert_allclose(pos[0], [0.02, 0.02, 0.04])
    # shown by check
    from plugin import cli

    code = cli.main(["check", "--quiet", "--config", sim_small.config, "--trajectory", sb])
    text = capsys.readouterr().out
    assert code == 0 and "trajectory accuracy: " + acc_path in text
    assert "0.020/0.020/0.040 m" in text and "0.0050/0.0050/0.0150 deg" in text
    # a broken smrmsg is named
    open(acc_path, "wb").write(b"\0" * 79)
    with pytest.raises(TrajectoryError, match="smrmsg records"):
        read_sbet(sb)
    with pytest.raises(TrajectoryError, match="no such file"):
        read_smrmsg(tmp_path / "none.out")


def _ascii(path, header, rows, sep=","):
    with open(path, "w") as fh:
        fh.write("# exported by some GNSS/INS software\n" + sep.join(header) + "\n")
        for r in rows:
            fh.write(sep.join(f"{v:.10f}" for v in r) + "\n")
    return str(path)


def test_ascii_header_line_names_the_columns(sbet, tmp_path):
    k = slice(0, None, 20)
    d = np.degrees
    geo = _ascii(tmp_path / "geo.csv", ["GPS Time", "Roll", "Pitch", "Heading", "Latitude", "Longitude",
                                        "Ellipsoidal Height"],
                 np.column_stack([sbet.time[k], d(sbet.roll[k]), d(sbet.pitch[k]), d(sbet.heading[k]),
                                  d(sbet.lat[k]), d(sbet.lon[k]), sbet.h[k]]))
    got = read_trajectory(geo)
    assert np.abs(got.lat - sbet.lat[k]).max() < 1e-11 and np.abs(got.h - sbet.h[k]).max() < 1e-9
    assert np.abs(got.heading - sbet.heading[k]).max() < 1e-11
    crs = CrsTransformer("EPSG:32632")
    x, y = crs.from_geodetic(sbet.lat[k], sbet.lon[k])
    proj = _ascii(tmp_path / "proj.txt", ["time", "easting", "northing", "height", "roll(rad)", "pitch(rad)",
                                          "yaw(rad)"],
                  np.column_stack([sbet.time[k], x, y, sbet.h[k], sbet.roll[k], sbet.pitch[k], sbet.heading[k]]),
                  sep=" ")
    got = read_trajectory(proj, strip_crs=crs)          # projected: in the strips' CRS unless told otherwise
    assert np.abs(got.lat - sbet.lat[k]).max() * 6.4e6 < 1e-5 and np.abs(got.roll - sbet.roll[k]).max() < 1e-9
    with pytest.raises(TrajectoryError, match="names projected columns"):
        read_trajectory(proj)
    lines = open(proj).read().splitlines()
    s = sniff_columns(lines)
    assert s.position == "projected" and s.angle_units == "rad" and s.columns["heading"] == "yaw(rad)"
    assert sniff_columns(["1 2 3 4 5 6 7"]) is None            # no header line: the positional default
