"""Synthetic calibration flights with known errors, the data of the tests and the demo: presets,
:func:`simulate` and its outputs (docs/ARCHITECTURE.md, Simulator)."""

import copy
import datetime
import glob
import json
import os
from dataclasses import dataclass

import numpy as np

from ..adjustment.trajectory import ATTITUDE_FRAMES
from ..config import DEFAULTS as CONFIG_DEFAULTS
from ..atomic import atomic_write, atomic_write_json
from ..errors import ConfigError
from ..geo.crs import CrsTransformer
from ..geo.frames import LocalFrame
from ..geo.sensor import SensorModel
from ..progress import ensure
from .flight import (
    DRIFT_RMS,
    ERROR_PROFILES,
    FIRST_LINE_S,
    TRAJECTORY_NOISE,
    _make_lines,
    _realistic_errors,
    _roughen,
    _sbet_records,
    _smrmsg_records,
    flight_states,
    frame_from_truth,
    true_trajectory_correction,
)
from .scan import _simulate_strip, scan_chunks
from .scene import _KIND_TERRAIN, _add_patches, _make_buildings, _make_terrain, _Terrain
from .survey import CONTROL_FILE, CONTROL_SURVEYS, POINTS_PER_PLANE, choose_control_planes, control_csv, survey_points

SMRMSG_FILE = "smrmsg_trajectory.out"     # the SBET's accuracy file (not for the "drift" profile)

ORIGIN_DEG = (47.4, 8.5, 400.0)          # lat, lon (deg), ellipsoidal height (m) of frame L
EPSG = 32632                              # WGS 84 / UTM zone 32N
GPS_WEEK = 2300                           # Sunday 2024-02-04


# line = (azimuth_deg, centre_x_m, centre_y_m, height above z_L = 0 (m), crab_deg)
# (the opposite pair sees the block from both sides, up to 19 deg off nadir: heading and range bias)
_SMALL_LINES = ((90.0, 0.0, 90.0, 550.0, 2.5), (270.0, 0.0, -90.0, 550.0, -1.8),
                (90.0, 0.0, 0.0, 850.0, 3.0), (180.0, -40.0, 0.0, 650.0, 0.1))

_BASE = {
    "pulse_rate_hz": 12000.0,
    "scan_rate_hz": 40.0,
    "half_fov_deg": 20.0,
    "speed_m_s": 60.0,
    "block_half_m": (75.0, 90.0),    # buildings and planar terrain facets in |x|, |y| <= these
    "line_extra_m": 30.0,             # lines run this far beyond the block
    "lines": _SMALL_LINES,
    "n_buildings": 40,                # at most: placement stops when the block is full
    "n_patches": 2,
    "flat": False,
    "terrain_max_slope_deg": 12.0,
    "roof_slope_deg": (15.0, 45.0),
    "boresight_deg": (0.05, -0.08, 0.12),
    "range_bias_m": 0.06,
    "scan_angle_bias_deg": 0.01,
    "lever_arm_m": (0.2, 0.0, -0.3),
    "mounting_deg": (0.0, 0.0, 0.0),
    "range_noise_m": 0.025,
    "scan_angle_noise_deg": 0.00067,
    # slowly varying trajectory errors per line (SBET = truth + these): sinusoids of the periods
    # below (nearly constant over one strip, different between strips), a constant height offset
    "trajectory_drift_m": 0.015,                # east, north, up amplitude
    "trajectory_height_offset_m": 0.02,         # sigma of the constant height offset
    "trajectory_drift_deg": 0.002,              # roll, pitch amplitude (heading 1.5 times)
    "trajectory_drift_period_s": (120.0, 600.0),
    # the trajectory-error profile (flight.ERROR_PROFILES); the error_* keys are the "realistic"
    # and "constant" profiles' (a pair is a range: each flight draws its value in it)
    "trajectory_errors": "drift",
    "error_constant_m": (0.01, 0.02),           # sigma of the per-line constant offsets (east, north, up)
    "error_constant_deg": (0.0003, 0.0005),     # roll, pitch; heading times error_heading_factor
    "error_constant_horizontal_factor": 1.0,    # east, north constants: this times the up one's sigma
    "error_wander_m": (0.01, 0.015),            # RMS of each of the two Gauss-Markov wanders
    "error_wander_deg": (0.0015, 0.0025),
    "error_wander_periods_s": ((3.0, 30.0), (60.0, 600.0)),   # their correlation times
    "error_white_m": 0.002,                     # white noise per SBET epoch ("realistic" only)
    "error_white_deg": 0.0003,
    "error_heading_factor": 1.5,
    # the frame of the realistic profile's attitude wander (adjustment.trajectory.ATTITUDE_FRAMES):
    # "navigation", a GNSS/INS's tilt about north and east and an azimuth error, which a line
    # flown the other way sees with the opposite roll and pitch (flight.line_errors), or "body",
    # roll, pitch and heading errors whatever the heading; the per-line constants are drawn
    # anew for every line as roll, pitch and heading errors either way
    "error_attitude_frame": "navigation",
    # std of the second difference of the recorded 200 Hz roll, pitch, heading (deg): the true
    # motion's turbulence and vibration, which the points follow; None: the smooth motion only
    "attitude_roughness_deg": None,
    "n_control_planes": 0,                      # surveyed roofs/terrain facets written to control.csv
    "control_sigma_m": 0.01,                    # their survey points' accuracy
    # "planes": each surveyed by POINTS_PER_PLANE points; "points": flat faces only, one point
    # each at its centre (ground control points, GCPs)
    "control_survey": "planes",
}

#: a flight as hard as a real one: 5 strips of 5-10 s (an opposite pair, a higher line and two
#: opposite cross lines), attitude as rough as a real 200 Hz SBET, GNSS/INS errors that wander
_REALISTIC_LINES = ((90.0, 0.0, 70.0, 600.0, 2.5), (270.0, 0.0, -70.0, 600.0, -1.8),
                    (90.0, 0.0, 0.0, 900.0, 3.0), (0.0, -140.0, 0.0, 650.0, 0.1),
                    (180.0, 140.0, 0.0, 650.0, -1.2))
REAL_SBET_ROUGHNESS_DEG = (0.008, 0.002, 0.0009)

PRESETS = {
    "small": dict(_BASE),
    "medium": dict(_BASE, pulse_rate_hz=25000.0, block_half_m=(130.0, 130.0), n_buildings=100, n_patches=5,
                   lines=((90.0, 0.0, 60.0, 550.0, 2.5), (270.0, 0.0, -60.0, 550.0, -1.8),
                          (90.0, 0.0, 0.0, 850.0, 3.0), (180.0, -60.0, 0.0, 550.0, 0.1),
                          (0.0, 60.0, 0.0, 550.0, -2.2))),
    "flat": dict(_BASE, flat=True, n_patches=0),
    "realistic": dict(_BASE, pulse_rate_hz=15000.0, block_half_m=(280.0, 120.0), n_buildings=80, n_patches=4,
                      lines=_REALISTIC_LINES, trajectory_errors="realistic",
                      attitude_roughness_deg=REAL_SBET_ROUGHNESS_DEG),
}


def sensor_from_truth(truth, which="true"):
    """SensorModel of the truth file: ``which`` is "true" or "apriori"."""
    q = truth[which]
    return SensorModel.from_degrees(
        lever_arm=truth["lever_arm_m"], mounting_deg=truth["mounting_deg"],
        boresight_deg=(q["boresight_roll_deg"], q["boresight_pitch_deg"], q["boresight_heading_deg"]),
        range_bias=q["range_bias_m"], range_scale=q.get("range_scale", 0.0),
        scan_angle_bias_deg=q["scan_angle_bias_deg"])


def _las_header(wkt, date, offsets):
    """LAS 1.2, point format 1, scale 1 mm, GPS seconds of week, OGC WKT VLR."""
    import laspy
    from laspy.vlrs.known import WktCoordinateSystemVlr

    header = laspy.LasHeader(point_format=1, version="1.2")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.asarray(offsets, dtype=float)
    header.creation_date = date
    header.system_identifier = "StripCal simulator"
    header.generating_software = "StripCal simulate"
    header.vlrs.append(WktCoordinateSystemVlr(wkt))
    return header


def _fill(rec, pts, psid, header):
    """The point record fields of the simulated pulses ``pts``."""
    xyz = np.column_stack([pts["x_las"], pts["y_las"], pts["z_las"]])
    ints = np.round((xyz - header.offsets) / header.scales).astype(np.int32)
    rec.X, rec.Y, rec.Z = ints[:, 0], ints[:, 1], ints[:, 2]
    n = pts["time"].size
    rec.gps_time = pts["time"]
    rec.intensity = pts["intensity"]
    rec.return_number = np.ones(n, dtype=np.uint8)
    rec.number_of_returns = np.ones(n, dtype=np.uint8)
    rec.scan_angle_rank = np.clip(np.round(np.degrees(pts["theta_measured"])), -90, 90).astype(np.int8)
    rec.classification = np.where(pts["kind"] == _KIND_TERRAIN, 2, 6).astype(np.uint8)
    rec.point_source_id = np.full(n, psid, dtype=np.uint16)


def _write_las(path, pts, psid, wkt, date):
    """One strip's points in one piece; offsets from the coordinates' minima."""
    import laspy

    xy = np.column_stack([pts["x_las"], pts["y_las"]])
    header = _las_header(wkt, date, np.r_[np.floor(xy.min(axis=0) / 1000.0) * 1000.0, 0.0])
    las = laspy.LasData(header)
    _fill(las, pts, psid, header)
    las.update_header()
    atomic_write(path, lambda fh: las.write(fh, do_compress=path.lower().endswith(".laz")))


def _write_las_chunks(path, chunks, psid, wkt, date, line, p):
    """One strip written chunk by chunk (memory bounded); offsets from the flight line's ends
    less a swath's width. Returns the number of points."""
    import laspy

    swath = line["altitude_l_m"] * np.tan(np.radians(p["half_fov_deg"])) + 500.0
    ends = np.array([line["start_utm"][:2], line["end_utm"][:2]])
    header = _las_header(wkt, date, np.r_[np.floor((ends.min(axis=0) - swath) / 1000.0) * 1000.0, 0.0])
    count = [0]

    def write(fh):
        with laspy.open(fh, mode="w", header=header, closefd=False) as writer:
            for pts in chunks:
                rec = laspy.ScaleAwarePointRecord.zeros(pts["time"].size, header=header)
                _fill(rec, pts, psid, header)
                writer.write_points(rec)
                count[0] += pts["time"].size

    atomic_write(path, write)
    return count[0]


# --- the result ----------------------------------------------------------------------------------
@dataclass
class SimResult:
    """Paths of a simulated data set, its frame L and the loaded truth.json (``truth_data``)."""

    out_dir: str
    strips: list
    trajectory: str
    truth: str
    truth_points: str
    config: str
    frame: LocalFrame
    truth_data: dict
    control: str | None = None              # the surveyed control planes (n_control_planes > 0)
    trajectory_accuracy: str | None = None  # the SBET's smrmsg accuracy file (not for "drift")

    def sensor(self, which="true"):
        """The "true" or "apriori" SensorModel."""
        return sensor_from_truth(self.truth_data, which)

    def points(self, strip):
        """The truth_points arrays of strip ``strip`` (0-based), keys without the prefix."""
        if self.truth_points is None:
            raise ConfigError("truth_points", f"{self.out_dir} was simulated without truth_points.npz "
                              "(simulate(..., truth_points=False))")
        name = self.truth_data["flight_lines"][strip]["name"] + "_"
        with np.load(self.truth_points) as z:
            return {k[len(name):]: z[k] for k in z.files if k.startswith(name)}

    def states(self, strip, t, measured=False):
        """True (or measured) trajectory states at times t; see :func:`flight_states`."""
        return flight_states(self.truth_data, strip, t, measured)

    def true_correction(self, strip):
        """The TrajectoryCorrection that takes strip ``strip``'s (0-based) recorded trajectory to the
        true one (truth.json's "true_correction"; the white noise is no part of it)."""
        from ..geo.trajectory_correction import TrajectoryCorrection

        return TrajectoryCorrection.from_json(self.truth_data["flight_lines"][strip]["true_correction"])

    @property
    def files(self):
        """Every file of the simulation."""
        return [*self.strips, self.trajectory, self.truth, self.truth_points, self.config,
                *(f for f in (self.control, self.trajectory_accuracy) if f)]


def open_simulation(out_dir):
    """The SimResult of a simulation already written to out_dir."""
    path = os.path.join(out_dir, "truth.json")
    with open(path, encoding="utf-8") as fh:
        truth = json.load(fh)
    j = lambda name: os.path.join(out_dir, name)  # noqa: E731
    return SimResult(out_dir=out_dir, strips=[j(f) for f in truth["strips"]], trajectory=j(truth["trajectory"]),
                     truth=path, truth_points=j(truth["truth_points"]) if truth["truth_points"] else None,
                     config=j(truth["config"]), frame=frame_from_truth(truth), truth_data=truth,
                     control=j(truth["control"]["file"]) if "control" in truth else None,
                     trajectory_accuracy=j(truth["trajectory_accuracy"]) if "trajectory_accuracy" in truth else None)


def config_sigmas(p, trajectory_errors=None):
    """config.json's sigmas for preset parameters p: the simulated pulse noise, the trajectory
    accuracy and the per-pulse remainder. "drift": the drift's RMS (nearly constant over a strip),
    a small wander and a small remainder; the other profiles: the RMS of their slow errors (constant and
    wandering: ``trajectory_errors``, truth.json's) and their white noise, and where they do not wander
    (constant errors per strip) no wander (the defaults are a real GNSS/INS's).

    Only keys the configuration schema knows are given (the schema decides what the adjustment
    models)."""
    if trajectory_errors is None or trajectory_errors["profile"] in ("drift", "none"):
        pos = DRIFT_RMS * p["trajectory_drift_m"]
        att = DRIFT_RMS * p["trajectory_drift_deg"]
        vertical = np.hypot(pos, p["trajectory_height_offset_m"])
        # periods of 120-600 s: within a strip the drift hardly wanders (what the variance
        # components of the demo's flights find: about 0.2 and 0.25 of the drift's RMS)
        noise = dict(TRAJECTORY_NOISE, position_wander_m=0.2 * pos, attitude_wander_deg=0.25 * att)
    else:
        slow = np.sqrt(np.square(trajectory_errors["total_sigma"]) - np.square(trajectory_errors["white_sigma"]))
        pos, vertical, att, head = float(np.hypot(slow[0], slow[1]) / np.sqrt(2.0)), slow[2], slow[3], slow[5]
        white = trajectory_errors["white_sigma"]
        noise = {"position_noise_m": max(white[0], 1e-4), "attitude_noise_deg": max(white[3], 1e-5)}
        if not trajectory_errors.get("wander"):     # errors constant per strip: no wander to model
            noise.update(position_wander_m=1e-4, attitude_wander_deg=1e-5)
    values = {"position_m": max(pos, 1e-4), "position_vertical_m": max(vertical, 1e-4),
              "attitude_deg": max(att, 1e-5),
              "heading_deg": max(1.5 * att if trajectory_errors is None or trajectory_errors["profile"]
                                 in ("drift", "none") else head, 1e-5),
              "range_m": p["range_noise_m"], "scan_angle_deg": p["scan_angle_noise_deg"], **noise}
    return {k: float(v) for k, v in values.items() if k in CONFIG_DEFAULTS["sigmas"]}


def _preset(preset, overrides):
    if preset not in PRESETS:
        raise ConfigError("preset", f"{preset!r} is not one of {', '.join(sorted(PRESETS))}")
    p = copy.deepcopy(PRESETS[preset])
    for k, v in (overrides or {}).items():
        if k not in p:
            raise ConfigError(f"overrides.{k}", f"unknown simulator parameter; known: {', '.join(sorted(p))}")
        p[k] = v
    if p["error_attitude_frame"] not in ATTITUDE_FRAMES:
        raise ConfigError("overrides.error_attitude_frame",
                          f"{p['error_attitude_frame']!r} is not one of {', '.join(ATTITUDE_FRAMES)}")
    if p["trajectory_errors"] not in ERROR_PROFILES:
        raise ConfigError("overrides.trajectory_errors",
                          f"{p['trajectory_errors']!r} is not one of {', '.join(ERROR_PROFILES)}")
    rough = p["attitude_roughness_deg"]
    if rough is not None and (len(rough) != 3 or not all(0.0 <= float(r) < 1.0 for r in rough)):
        raise ConfigError("overrides.attitude_roughness_deg",
                          f"{rough!r}: expected null or three second-difference stds in degrees (0 to 1), "
                          "e.g. [0.008, 0.002, 0.0009]")
    if not isinstance(p["n_control_planes"], int) or not 0 <= p["n_control_planes"] <= 50:
        raise ConfigError("overrides.n_control_planes", f"{p['n_control_planes']!r}: expected an integer 0..50")
    if p["control_survey"] not in CONTROL_SURVEYS:
        raise ConfigError("overrides.control_survey", f"{p['control_survey']!r} is not one of {', '.join(CONTROL_SURVEYS)}")
    return p


def simulate(out_dir, preset="small", seed=0, progress=None, overrides=None, config_out=None, truth_points=True,
             workers=1):
    """Simulate a calibration flight into out_dir (see the module docstring); returns SimResult.

    ``overrides`` replaces preset parameters (keys of PRESETS[preset]). ``config_out`` is the
    calibration output folder written into config.json, relative to out_dir (default: the
    sibling ``../<out_dir name>_calibration``, since calibrate never writes into an input
    folder). Deterministic for a seed. On cancel or error the files written so far are removed.
    ``truth_points=False`` writes no truth_points.npz and streams each strip to its file chunk
    by chunk (memory bounded: for big flights; the same points, LAS offsets from the flight
    line instead of the points' minima); a tuple of field names streams too and keeps only
    those fields in truth_points.npz (e.g. ("plane_id",)). ``workers`` > 1 simulates the strips
    in that many processes (the same files)."""
    progress = ensure(progress)
    p = _preset(preset, overrides)
    if config_out is None:
        config_out = os.path.join("..", os.path.basename(os.path.abspath(out_dir)) + "_calibration")
    os.makedirs(out_dir, exist_ok=True)
    written = []
    try:
        return _simulate(out_dir, preset, p, int(seed), progress, written, config_out, truth_points, int(workers))
    except BaseException:
        for f in written:
            if os.path.exists(f):
                os.unlink(f)
        raise


_TRUTH_FIELDS = ("x", "y", "z", "x_las", "y_las", "z_las", "time", "rho_true", "theta_true",
                 "rho_measured", "theta_measured", "plane_id")


def _strip_job(k, line, path, scan, progress=None, ct=None):
    """Simulate strip k into ``path``: (number of points, its truth arrays of the kept fields).
    A function of picklable arguments, so strips can run in parallel processes."""
    wkt, date, p, seed, frame, terrain, solids, true_sensor, apriori, streamed, keep = scan
    progress = ensure(progress)
    ct = ct or CrsTransformer(wkt)
    if streamed:
        parts = []

        def chunks():
            for c in scan_chunks(k, line, p, seed, frame, ct, terrain, solids, true_sensor, apriori, progress):
                parts.append({f: c[f] for f in keep})
                yield c

        count = _write_las_chunks(path, chunks(), line["point_source_id"], wkt, date, line, p)
        return count, {f: np.concatenate([c[f] for c in parts]) for f in keep} if parts else {}
    pts = _simulate_strip(k, line, p, seed, frame, ct, terrain, solids, true_sensor, apriori, progress)
    _write_las(path, pts, line["point_source_id"], wkt, date)
    return int(pts["time"].size), {f: pts[f] for f in keep}


def _simulate(out_dir, preset, p, seed, progress, written, config_out, with_truth_points=True, workers=1):
    from osgeo import osr

    srs = osr.SpatialReference()
    srs.ImportFromEPSG(EPSG)
    wkt = srs.ExportToWkt()
    ct = CrsTransformer(wkt)
    lat0, lon0, h0 = ORIGIN_DEG
    frame = LocalFrame(np.radians(lat0), np.radians(lon0), h0)
    rng = np.random.default_rng([seed, 1])
    extent = max(p["block_half_m"]) + p["line_extra_m"] + 500.0
    terrain_spec, planes = _make_terrain(rng, p, extent)
    taken = []
    planes += _add_patches(rng, p, terrain_spec, taken)
    terrain = _Terrain(terrain_spec)
    buildings, bplanes, solids = _make_buildings(rng, p, terrain, taken, len(planes))
    planes += bplanes
    lines = _make_lines(np.random.default_rng([seed, 2]), p, frame, ct)
    profile = p["trajectory_errors"]
    _roughen(np.random.default_rng([seed, 5]), p, lines, p["error_white_deg"] if profile == "realistic" else 0.0)
    trajectory_errors = {"profile": profile}
    if profile in ("realistic", "constant"):
        trajectory_errors = _realistic_errors(np.random.default_rng([seed, 7]), p, lines, seed)
    date = datetime.date(1980, 1, 6) + datetime.timedelta(days=7 * GPS_WEEK + int(FIRST_LINE_S // 86400))
    q_true = {"boresight_roll_deg": p["boresight_deg"][0], "boresight_pitch_deg": p["boresight_deg"][1],
              "boresight_heading_deg": p["boresight_deg"][2], "range_bias_m": p["range_bias_m"],
              "scan_angle_bias_deg": p["scan_angle_bias_deg"], "range_scale": 0.0}
    q_apriori = {k: 0.0 for k in q_true}
    truth = {
        "preset": preset, "seed": seed, "parameters": {k: (list(v) if isinstance(v, tuple) else v)
                                                       for k, v in p.items() if k != "lines"},
        "true": q_true, "apriori": q_apriori,
        "lever_arm_m": list(p["lever_arm_m"]), "mounting_deg": list(p["mounting_deg"]),
        "noise": {"range_m": p["range_noise_m"], "scan_angle_deg": p["scan_angle_noise_deg"]},
        "gps_week": GPS_WEEK, "time_system": "week_seconds", "creation_date": date.isoformat(),
        "frame": {"lat0_deg": lat0, "lon0_deg": lon0, "h0_m": h0},
        "crs": f"EPSG:{EPSG}", "crs_wkt": wkt,
        "scanner": {"pulse_rate_hz": p["pulse_rate_hz"], "scan_rate_hz": p["scan_rate_hz"],
                    "half_fov_deg": p["half_fov_deg"], "pattern": "triangle"},
        "scene": {"terrain": terrain_spec, "buildings": buildings, "walls_absorb": bool(p["flat"])},
        "planes": planes, "flight_lines": lines, "trajectory_errors": trajectory_errors,
        "strips": [ln["file"] for ln in lines], "trajectory": "trajectory.out",
        "truth_points": "truth_points.npz" if with_truth_points else None, "config": "config.json",
    }
    for line in lines:
        line["true_correction"] = true_trajectory_correction(line).to_json()
    if profile not in ("drift", "none"):
        truth["trajectory_accuracy"] = SMRMSG_FILE
    true_sensor = sensor_from_truth(truth, "true")
    apriori = sensor_from_truth(truth, "apriori")
    arrays = {}
    sbet = []
    n_lines = len(lines)
    keep = _TRUTH_FIELDS if with_truth_points is True else tuple(with_truth_points or ())
    if p["n_control_planes"] and "plane_id" not in keep:      # the control planes are chosen from what is seen
        keep += ("plane_id",)
    streamed = with_truth_points is not True
    scan = (wkt, date, p, seed, frame, terrain, solids, true_sensor, apriori, streamed, keep)
    if workers > 1 and n_lines > 1:
        from concurrent.futures import ProcessPoolExecutor

        progress.update(0.0, f"ray casting {n_lines} strips on {workers} processes")
        with ProcessPoolExecutor(min(workers, n_lines)) as ex:
            futs = [ex.submit(_strip_job, k, line, os.path.join(out_dir, line["file"]), scan)
                    for k, line in enumerate(lines)]
            written.extend(os.path.join(out_dir, line["file"]) for line in lines)
            results = [f.result() for f in futs]
    else:
        results = []
        for k, line in enumerate(lines):
            path = os.path.join(out_dir, line["file"])
            written.append(path)
            results.append(_strip_job(k, line, path, scan, progress.sub(0.95 * k / n_lines,
                                                                         0.95 * (k + 1) / n_lines), ct))
            progress.check()
    for line, (count, kept) in zip(lines, results):
        line["n_points"] = count
        arrays.update({f"{line['name']}_{key}": v for key, v in kept.items()})
        sbet.append(_sbet_records(line, frame))
    progress.update(0.96, "writing trajectory, truth and config")
    files = {k: os.path.join(out_dir, truth[k]) for k in ("trajectory", "truth_points", "config") if truth[k]}
    files["truth"] = os.path.join(out_dir, "truth.json")
    if "trajectory_accuracy" in truth:
        files["trajectory_accuracy"] = os.path.join(out_dir, truth["trajectory_accuracy"])
    as_points = p["control_survey"] == "points"
    control_ids = choose_control_planes(planes, [arrays[f"{ln['name']}_plane_id"] for ln in lines],
                                        p["n_control_planes"], flat_only=as_points) if p["n_control_planes"] else []
    if control_ids:
        files["control"] = os.path.join(out_dir, CONTROL_FILE)
        truth["control"] = {"file": CONTROL_FILE, "plane_ids": control_ids, "sigma_m": p["control_sigma_m"],
                            "points_per_plane": 0, "survey": p["control_survey"]}
    written.extend(files.values())
    records = np.concatenate(sbet).astype("<f8")
    atomic_write(files["trajectory"], lambda fh: fh.write(records.tobytes()))
    if "trajectory_accuracy" in files:
        accuracy = np.concatenate([_smrmsg_records(ln, trajectory_errors) for ln in lines]).astype("<f8")
        atomic_write(files["trajectory_accuracy"], lambda fh: fh.write(accuracy.tobytes()))
    if control_ids:
        srng = np.random.default_rng([seed, 8])
        by_id = {q["id"]: q for q in planes}
        rows = []
        for i in control_ids:
            pts = survey_points(srng, by_id[i], p["control_sigma_m"], n=1 if as_points else POINTS_PER_PLANE)
            xs, ys, zs = ct.from_ecef(frame.to_ecef(pts))
            rows += [(f"{'GCP' if as_points else 'CP'}{i}", x, y, z, p["control_sigma_m"]) for x, y, z in zip(xs, ys, zs)]
        truth["control"]["points_per_plane"] = len(rows) // len(control_ids)
        text = control_csv(rows)
        atomic_write(files["control"], lambda fh: fh.write(text.encode("utf-8")))
    if with_truth_points:
        atomic_write(files["truth_points"], lambda fh: np.savez(fh, **arrays))
    config = {
        "command": "calibrate", "strips": list(truth["strips"]), "trajectory": truth["trajectory"],
        "trajectory_format": "sbet", "time_system": "week_seconds", "gps_week": GPS_WEEK,
        "lever_arm": list(p["lever_arm_m"]), "mounting_deg": list(p["mounting_deg"]),
        "boresight_deg": [0.0, 0.0, 0.0], "range_bias_m": 0.0, "scan_angle_bias_deg": 0.0,
        "sigmas": config_sigmas(p, trajectory_errors),
        "out": config_out, "seed": seed, "preset": preset,
    }
    if p["trajectory_errors"] in ("drift", "none") or p["error_attitude_frame"] == "body":
        # its attitude errors are not an INS's tilt shared over the flight (the drift: slow sines
        # of each line's own roll, pitch and heading): said as an operator says what made the SBET
        config["trajectory_model"] = {"attitude_frame": "body"}
    if trajectory_errors is not None and trajectory_errors["profile"] == "constant":
        # its slow errors are an offset per strip, nothing drifts (and nothing wanders: the sigmas)
        config.setdefault("trajectory_model", {}).update(position_offset_share=0.99, attitude_offset_share=0.99)
    if control_ids:
        config["planes"] = {"control": CONTROL_FILE}
    atomic_write_json(files["config"], config, indent=2)
    atomic_write_json(files["truth"], truth, indent=1)
    progress.update(1.0, f"simulated {n_lines} strips, {sum(ln['n_points'] for ln in lines)} points")
    return open_simulation(out_dir)


def existing_outputs(out_dir):
    """Simulator outputs already present in out_dir."""
    names = ["truth.json", "trajectory.out", SMRMSG_FILE, CONTROL_FILE, "truth_points.npz", "config.json"]
    found = [os.path.join(out_dir, n) for n in names if os.path.exists(os.path.join(out_dir, n))]
    return found + sorted(glob.glob(os.path.join(out_dir, "strip_*.las")))
