"""Multi-channel scanners (LAS 1.4 point formats 6-10 name each point's scanner channel): a strip
of several channels refused unless one is chosen; each channel calibrated and corrected on its
own, the others' records kept; a dual-channel flight (two scanners tilted forward and back on
one trajectory) calibrated channel by channel."""

import json
import os
import shutil

import laspy
import numpy as np

from plugin.core.io import las as lasio
from tests.workflow.test_robustness import (  # noqa: F401 - fixtures
    apply_args,
    assert_no_output,
    calibrate,
    calibration_json,
    indir,
    run,
    tiny,
    unchanged,
    words_in,
)


def _channels(src, dst, channel):
    """``src`` as LAS 1.4 point format 6, each point's scanner channel from ``channel`` (an array,
    or a function of the point count)."""
    las = laspy.read(src)
    out = laspy.convert(las, point_format_id=6, file_version="1.4")
    out.scanner_channel = channel(len(out.points)) if callable(channel) else channel
    out.write(str(dst), do_compress=str(dst).endswith(".laz"))
    return str(dst)


def test_a_strip_of_two_scanner_channels_is_refused_by_name_with_the_way_to_split_it(tiny, tmp_path, indir, capsys,
                                                                                     unchanged):
    """A dual-channel scanner's strip (each channel its own mounting and bore-sight) would be
    calibrated as one scanner: refused by calibrate, check and apply before any work, naming its
    channels and how to split it; the channels interleaved or one after the other, LAS or LAZ."""
    interleaved = _channels(tiny.strips[0], indir / "dual.las", lambda n: np.arange(n) % 2)
    halves = _channels(tiny.strips[1], indir / "halves.laz", lambda n: (np.arange(n) >= n // 2).astype(np.uint8))
    cal = calibration_json(tmp_path)
    for bad, shares in ((interleaved, "channel 0: 50%, channel 1: 50%"), (halves, "channel 0: 50%, channel 1: 50%")):
        out = tmp_path / "out"
        code, err, _ = run(capsys, *apply_args(tiny, cal, out, [bad]))
        assert code == 2 and "Traceback" not in err
        words_in(err, bad, "2 scanner channels", shares, "one scanner at a time",
                 f"--filters.range.limits=\"ScannerChannel[0:0]\"")
        assert_no_output(out, tmp_path)
        for argv in (calibrate(tiny, out, "--strips", bad, tiny.strips[2]),
                     ("check", "--quiet", "--config", tiny.config, "--strips", bad, tiny.strips[2])):
            code, err, _ = run(capsys, *argv)
            assert code == 2 and "2 scanner channels" in err and "Traceback" not in err, (argv, err)
            assert_no_output(out, tmp_path)
    # info describes such a file (every point counted), it does not refuse it
    n = len(laspy.read(interleaved).points)
    code, err, text = run(capsys, "info", interleaved)
    assert code == 0, err
    words_in(text, f"scanner channels: 0: {(n + 1) // 2:,}, 1: {n // 2:,} (several scanners")


def test_a_strip_of_one_scanner_channel_is_read_and_corrected(tiny, tmp_path, indir, capsys, unchanged):
    """One channel (here channel 1, as a split leaves the second) is one scanner: read, its
    channel said in the header facts, and corrected; the correction's time probe reads the
    points the channel probe read."""
    one = _channels(tiny.strips[0], indir / "ch1.las", lambda n: np.ones(n, np.uint8))
    (info,) = lasio._checked([one], None)[2]
    n_probe = info.probe[1]["scanner_channel"].size
    assert info.scanner_channels == {1: n_probe} and n_probe == 2 * lasio.PROBE_POINTS
    t = np.asarray(laspy.read(one).gps_time)
    from plugin.core.correction.engine import time_probe
    assert list(time_probe(one, info=info)) == [t[:n_probe // 2].min(), t[-n_probe // 2:].max()]
    out = tmp_path / "out"
    code, err, _ = run(capsys, *apply_args(tiny, calibration_json(tmp_path), out, [one]))
    assert code == 0, err
    corrected = laspy.read(str(out / "corrected" / "ch1.las"))
    assert np.all(np.asarray(corrected.scanner_channel) == 1) and len(corrected.points) == t.size
    # point formats before 6 carry no channel
    assert lasio._checked([tiny.strips[0]], None)[2][0].scanner_channels is None


def test_each_channel_of_dual_channel_strips_is_calibrated_and_corrected_on_its_own(tiny, tmp_path, indir, capsys,
                                                                                    unchanged):
    """The strips of a dual-channel scanner (here the tiny flight's points dealt out to channels
    0 and 1 in turn) calibrated with --scanner-channel 0 and 1: each run reads its channel's
    points only and corrects only them, saying the other is as it was; apply of channel 1's
    calibration (its channel from the calibration) to channel 0's corrected files leaves
    channel 0 as it was; another channel asked for is refused by name."""
    duals = [_channels(s, indir / f"dual_{k}.las", lambda n: (np.arange(n) % 2).astype(np.uint8))
             for k, s in enumerate(tiny.strips)]
    outs = {}
    for ch in (0, 1):
        outs[ch] = tmp_path / f"cal{ch}"
        code, err, _ = run(capsys, *calibrate(tiny, outs[ch], "--strips", *duals, "--scanner-channel", ch))
        assert code == 0, err
        words_in(err + _, f"only its scanner channel {ch}'s points were corrected", f"channel {1 - ch} are as they were")
        with open(outs[ch] / "calibration.json", encoding="utf-8") as fh:
            doc = json.load(fh)
        assert doc["config"]["scanner_channel"] == ch
        for strip, dual in zip(doc["inputs"]["strips"], duals):
            n = len(laspy.read(dual).points)
            assert strip["n_points"] == (n + 1 - ch) // 2, strip
    for k, dual in enumerate(duals):
        a, b = laspy.read(dual), laspy.read(str(outs[0] / "corrected" / os.path.basename(dual)))
        one = np.asarray(a.scanner_channel) == 1
        assert np.array_equal(a.points.array[one], b.points.array[one])
        assert not np.array_equal(np.asarray(a.Z)[~one], np.asarray(b.Z)[~one])
    firsts = [str(outs[0] / "corrected" / os.path.basename(d)) for d in duals]
    final = tmp_path / "final"
    code, err, text = run(capsys, *apply_args(tiny, outs[1] / "calibration.json", final, firsts[:1]))
    assert code == 0, err
    words_in(err + text, "the calibration of scanner channel 1")
    a, b = laspy.read(firsts[0]), laspy.read(str(final / "corrected" / os.path.basename(firsts[0])))
    zero = np.asarray(a.scanner_channel) == 0
    assert np.array_equal(a.points.array[zero], b.points.array[zero])
    assert not np.array_equal(np.asarray(a.Z)[~zero], np.asarray(b.Z)[~zero])
    again = tmp_path / "again"
    code, err, _ = run(capsys, *apply_args(tiny, outs[1] / "calibration.json", again, firsts[:1],
                                           "--scanner-channel", 0))
    assert code == 2 and "scanner_channel" in err and "calibration of scanner channel 1" in err
    assert_no_output(again, tmp_path)


#: a dual-channel system: two scanners on one trajectory, tilted forward and back, each its own calibration
DUAL = {0: {"mounting_deg": (0.0, 14.0, 0.0), "boresight_deg": (0.04, -0.07, 0.10), "range_bias_m": 0.05},
        1: {"mounting_deg": (0.0, -14.0, 0.0), "boresight_deg": (-0.06, 0.05, -0.09), "range_bias_m": 0.03}}


def test_a_dual_channel_flight_is_calibrated_channel_by_channel(tmp_path):
    """The small flight flown by two scanners at once (channels 0 and 1 of one file per strip,
    mounted 14 deg forward and back, each with its own bore-sight): calibrated with
    --scanner-channel and each channel's mounting, each channel's effective bore-sight (the
    held scan-angle offset carried by the roll and the heading) within 4 sigma of its truth."""
    from plugin.core.geo.rotations import rpy_matrix
    from plugin.core.sim.simulator import simulate

    sims = {c: simulate(str(tmp_path / f"sim{c}"), "small", seed=7, truth_points=False, overrides=o)
            for c, o in DUAL.items()}
    with open(sims[0].trajectory, "rb") as a, open(sims[1].trajectory, "rb") as b:
        assert a.read() == b.read()           # one trajectory: the seed's, whatever the scanner
    (tmp_path / "in").mkdir()
    shutil.copy(sims[0].trajectory, tmp_path / "in" / "trajectory.out")
    strips = []
    for k, pair in enumerate(zip(sims[0].strips, sims[1].strips)):
        parts = []
        for c, path in enumerate(pair):
            las = laspy.convert(laspy.read(path), point_format_id=6, file_version="1.4")
            las.scanner_channel = np.full(len(las.points), c, np.uint8)
            parts.append(las)
        both = np.concatenate([p.points.array for p in parts])
        merged = laspy.LasData(parts[0].header)
        merged.points = laspy.PackedPointRecord(both[np.argsort(both["gps_time"], kind="stable")],
                                                parts[0].header.point_format)
        merged.update_header()
        strips.append(str(tmp_path / "in" / f"dual_{k + 1:02d}.las"))
        merged.write(strips[-1])
    with open(sims[0].config, encoding="utf-8") as fh:
        base = json.load(fh)
    for c, o in DUAL.items():
        cfg = dict(base, strips=strips, trajectory=str(tmp_path / "in" / "trajectory.out"),
                   mounting_deg=list(o["mounting_deg"]), scanner_channel=c)
        cfg.pop("out", None)
        config = tmp_path / f"channel{c}.json"
        config.write_text(json.dumps(cfg))
        out = tmp_path / f"cal{c}"
        code = run_cli("calibrate", "--quiet", "--config", config, "--out", out)
        assert code == 0
        with open(out / "calibration.json", encoding="utf-8") as fh:
            doc = json.load(fh)
        with open(tmp_path / f"sim{c}" / "truth.json", encoding="utf-8") as fh:
            true = json.load(fh)["true"]
        a = rpy_matrix(*np.radians(o["mounting_deg"]))[:, 0]
        p = doc["parameters"]
        assert "part of the held scan-angle offset" in p["boresight_heading_deg"]["meaning"]
        for key, name, axis in (("boresight_roll_effective_deg", "boresight_roll_deg", 0),
                                ("boresight_pitch_deg", "boresight_pitch_deg", 1),
                                ("boresight_heading_deg", "boresight_heading_deg", 2)):
            effective = true[name] - a[axis] * true["scan_angle_bias_deg"]
            assert abs(p[key]["value"] - effective) < 4 * p[key]["sigma"], (c, key, p[key], effective)
        assert abs(p["range_bias_m"]["value"] - true["range_bias_m"]) < 4 * p["range_bias_m"]["sigma"]


def run_cli(*argv):
    from plugin import cli

    return cli.main([str(a) for a in argv])
