"""The simulator's static mode: the scanner standing still with its mirror fixed, ranging again
and again to targets (the seed's laboratory experiment, section 4.1), with the instrument's
noise model, outliers and resolution; written as an observation CSV and as a LAS strip with its
(static) SBET, with the expected statistics in truth.json."""

import copy
import datetime
import json
import math
import os
from dataclasses import asdict, dataclass
from typing import Optional

import numpy as np

from ..atomic import atomic_write, atomic_write_json
from ..errors import ConfigError
from ..geo.crs import CrsTransformer
from ..geo.sensor import SensorModel, forward_ecef
from ..io.las import write_las
from ..io.trajectory import Trajectory, write_sbet
from ..progress import ensure
from .flight import FIRST_LINE_S
from .simulator import EPSG, GPS_WEEK, ORIGIN_DEG

#: the seed's Tables 1 and 2: target, Rmean (m), STD_R (m), Amean (deg), STD_A (deg)
SEED_TABLE = ((1, 165.465, 0.187, 1.400, 0.00063), (2, 161.197, 0.196, 2.499, 0.00071),
              (3, 154.194, 0.182, 3.699, 0.00068), (4, 151.420, 0.177, 4.699, 0.00069),
              (5, 167.131, 0.185, 1.399, 0.00067), (6, 162.247, 0.182, 2.299, 0.00063),
              (7, 156.708, 0.173, 3.599, 0.00068), (8, 153.229, 0.171, 4.699, 0.00069),
              (9, 230.783, 0.230, -3.099, 0.00064))
SEED_SAMPLES = 1355                   # samples per target in the seed
#: the scanner on its stand: level, looking horizontally along the heading (mounting pitch 90 deg
#: turns the beam of scan angle 0 from the body's z axis onto its x axis)
STAND_ATTITUDE_DEG = (0.0, 0.0, 30.0)
STAND_MOUNTING_DEG = (0.0, 90.0, 0.0)
STAND_LEVER_ARM_M = (0.12, 0.0, -0.25)
STAND_HEIGHT_M = 1.5
TARGET_GAP_S = 2.0                    # between the end of one target's samples and the next target
SBET_RATE_HZ = 200.0


@dataclass
class StaticTarget:
    """A target at ``range_m`` seen at scan angle ``angle_deg``; its noise from the instrument's
    model unless ``range_sigma_m`` / ``angle_sigma_deg`` are given."""

    id: object
    range_m: float
    angle_deg: float
    reflectance: float = 0.5
    range_sigma_m: Optional[float] = None
    angle_sigma_deg: Optional[float] = None


@dataclass
class StaticInstrument:
    """The noise model: range sigma ``range_sigma_m`` at ``reference_intensity``, growing as
    (reference_intensity / intensity) ** snr_exponent (weaker echoes, noisier ranges); intensity =
    intensity_100m * reflectance * (100 m / range)^2 (5 % noise); scan-angle noise
    ``angle_sigma_deg``; both quantised to their resolution; range outliers (multipath, mixed
    echoes) of ``outlier_range_m`` either way at ``outlier_rate``, scan-angle glitches likewise;
    pulses without an echo at ``dropout_rate``."""

    pulse_rate_hz: float = 35000.0
    range_sigma_m: float = 0.025
    reference_intensity: float = 500.0
    snr_exponent: float = 0.5
    intensity_100m: float = 4000.0
    angle_sigma_deg: float = 0.00067
    range_resolution_m: float = 0.001
    angle_resolution_deg: float = 0.0001
    outlier_rate: float = 0.003
    outlier_range_m: tuple = (1.5, 30.0)
    angle_outlier_rate: float = 0.0005
    angle_outlier_deg: tuple = (0.01, 0.2)
    dropout_rate: float = 0.05


def seed_targets():
    """The seed's nine targets with their Table 1 / Table 2 means and standard deviations."""
    refl = (0.55, 0.35, 0.8, 0.6, 0.45, 0.7, 0.5, 0.65, 0.4)
    return [StaticTarget(id=t, range_m=r, angle_deg=a, reflectance=f, range_sigma_m=sr, angle_sigma_deg=sa)
            for (t, r, sr, a, sa), f in zip(SEED_TABLE, refl)]


def range_targets():
    """Eight targets from 80 to 1,600 m whose range noise follows the instrument's model."""
    ranges = (80.0, 150.0, 250.0, 400.0, 600.0, 850.0, 1200.0, 1600.0)
    angles = (-12.0, -8.5, -5.0, -1.5, 2.0, 5.5, 9.0, 12.5)
    refl = (0.3, 0.8, 0.5, 0.9, 0.4, 0.7, 0.6, 0.85)
    return [StaticTarget(id=f"T{k + 1}", range_m=r, angle_deg=a, reflectance=f)
            for k, (r, a, f) in enumerate(zip(ranges, angles, refl))]


STATIC_PRESETS = {
    "static": {"targets": seed_targets, "samples": SEED_SAMPLES},
    "static-range": {"targets": range_targets, "samples": SEED_SAMPLES},
}


def quantised_std(mean, sigma, step):
    """The standard deviation of N(mean, sigma) rounded to multiples of ``step`` (exact sum over
    the steps; Sheppard's sqrt(sigma^2 + step^2 / 12) when the steps are too many to sum)."""
    from scipy.stats import norm

    if step <= 0:
        return float(sigma)
    if sigma <= 0:
        return 0.0
    if sigma / step > 2000:
        return math.sqrt(sigma * sigma + step * step / 12.0)
    k = np.arange(math.floor((mean - 12 * sigma) / step), math.ceil((mean + 12 * sigma) / step) + 1)
    p = norm.cdf((k * step + step / 2 - mean) / sigma) - norm.cdf((k * step - step / 2 - mean) / sigma)
    p /= p.sum()
    m = float((k * step * p).sum())
    return float(math.sqrt(max(((k * step - m) ** 2 * p).sum(), 0.0)))


@dataclass
class StaticSimResult:
    """Paths of a simulated static scan and its truth (``truth_data``)."""

    out_dir: str
    observations: str
    las: str
    trajectory: str
    truth: str
    config: str
    config_las: str
    truth_data: dict


def _intensity(inst, target):
    return inst.intensity_100m * target.reflectance * (100.0 / target.range_m) ** 2


def _sigma_r(inst, target):
    if target.range_sigma_m is not None:
        return float(target.range_sigma_m)
    return inst.range_sigma_m * (inst.reference_intensity / _intensity(inst, target)) ** inst.snr_exponent


def _quantise(v, step):
    return np.round(v / step) * step if step > 0 else v


def _offsets(rng, n, lo_hi):
    lo, hi = lo_hi
    return rng.choice((-1.0, 1.0), n) * rng.uniform(lo, hi, n)


def _decimals(step, default):
    return max(0, int(math.ceil(-math.log10(step))) + 1) if step > 0 else default


def static_samples(targets, instrument, samples, seed=0, t0=float(FIRST_LINE_S)):
    """The samples of every target (dict of arrays in time order, ``target`` the index into
    ``targets``) and the truth per target (expected std without outliers, outlier rows)."""
    rng = np.random.default_rng([seed, 7])
    cols = {k: [] for k in ("time", "range_m", "angle_deg", "intensity", "target", "outlier")}
    truth = []
    t = t0
    row = 0
    for k, tg in enumerate(targets):
        sr = _sigma_r(instrument, tg)
        sa = float(tg.angle_sigma_deg if tg.angle_sigma_deg is not None else instrument.angle_sigma_deg)
        n_p = int(math.ceil(samples / max(1.0 - instrument.dropout_rate, 0.05) * 1.3)) + 50
        echo = np.flatnonzero(rng.random(n_p) >= instrument.dropout_rate)[:samples]
        time = t + echo / instrument.pulse_rate_hz
        r = tg.range_m + rng.normal(0.0, sr, samples)
        a = tg.angle_deg + rng.normal(0.0, sa, samples)
        out_r = rng.random(samples) < instrument.outlier_rate
        out_a = rng.random(samples) < instrument.angle_outlier_rate
        r[out_r] += _offsets(rng, int(out_r.sum()), instrument.outlier_range_m)
        a[out_a] += _offsets(rng, int(out_a.sum()), instrument.angle_outlier_deg)
        r = _quantise(r, instrument.range_resolution_m)
        a = _quantise(a, instrument.angle_resolution_deg)
        inten = _intensity(instrument, tg) * (1.0 + rng.normal(0.0, 0.05, samples))
        outlier = out_r | out_a
        for key, v in (("time", time), ("range_m", r), ("angle_deg", a), ("intensity", np.clip(inten, 1, 65535)),
                       ("target", np.full(samples, k)), ("outlier", outlier)):
            cols[key].append(v)
        truth.append({
            "id": tg.id, "n": samples, "range_m": tg.range_m, "angle_deg": tg.angle_deg,
            "reflectance": tg.reflectance, "range_sigma_m": sr, "angle_sigma_deg": sa,
            "range_std_m": quantised_std(tg.range_m, sr, instrument.range_resolution_m),
            "angle_std_deg": quantised_std(tg.angle_deg, sa, instrument.angle_resolution_deg),
            "intensity": _intensity(instrument, tg),
            "outliers": int(outlier.sum()), "range_outliers": int(out_r.sum()), "angle_outliers": int(out_a.sum()),
            "outlier_rows": (row + np.flatnonzero(outlier)).tolist(),
            "time_start_s": float(time[0]), "time_end_s": float(time[-1]),
        })
        row += samples
        t = float(time[-1]) + TARGET_GAP_S
    return {k: np.concatenate(v) for k, v in cols.items()}, truth


def _write_csv(path, s, targets, inst):
    dr = _decimals(inst.range_resolution_m, 4)
    da = _decimals(inst.angle_resolution_deg, 6)
    ids = [str(t.id) for t in targets]
    lines = ["time,range_m,scan_angle_deg,intensity,target"]
    for t, r, a, i, k in zip(s["time"], s["range_m"], s["angle_deg"], s["intensity"], s["target"]):
        lines.append(f"{t:.7f},{r:.{dr}f},{a:.{da}f},{int(round(i))},{ids[k]}")
    text = "\n".join(lines) + "\n"
    atomic_write(path, lambda fh: fh.write(text.encode("ascii")))


def stand_sensor():
    return SensorModel.from_degrees(lever_arm=STAND_LEVER_ARM_M, mounting_deg=STAND_MOUNTING_DEG)


def _stand_trajectory(t0, t1):
    lat0, lon0, h0 = ORIGIN_DEG
    n = int(math.ceil((t1 - t0) * SBET_RATE_HZ)) + 1
    time = t0 + np.arange(n) / SBET_RATE_HZ
    one = np.ones(n)
    roll, pitch, heading = np.radians(STAND_ATTITUDE_DEG)
    return Trajectory(time=time, lat=math.radians(lat0) * one, lon=math.radians(lon0) * one,
                      h=(h0 + STAND_HEIGHT_M) * one, roll=roll * one, pitch=pitch * one, heading=heading * one,
                      vel_ned=np.zeros((n, 3)), source="static stand")


def simulate_static(out_dir, preset="static", seed=0, samples=None, targets=None, instrument=None,
                    las_scale_m=0.001, progress=None, config_out=None):
    """Simulate a static scan into out_dir: observations.csv (time, range_m, scan_angle_deg,
    intensity, target), static.las with trajectory.out (the same samples as points, UTM 32N, scale
    ``las_scale_m``), truth.json and set-ups for ``precision --config`` (config.json: the CSV,
    config_las.json: the LAS with its trajectory and mounting). ``targets`` / ``instrument`` /
    ``samples`` replace the preset's; ``config_out``: the set-ups' output folder, relative to out_dir
    (default the sibling ``../<out_dir name>_precision``). Deterministic for a seed."""
    progress = ensure(progress)
    if preset not in STATIC_PRESETS:
        raise ConfigError("preset", f"{preset!r} is not one of {', '.join(sorted(STATIC_PRESETS))}")
    spec = STATIC_PRESETS[preset]
    targets = list(targets) if targets is not None else spec["targets"]()
    inst = copy.deepcopy(instrument) if instrument is not None else StaticInstrument()
    samples = int(samples or spec["samples"])
    os.makedirs(out_dir, exist_ok=True)
    s, truth_targets = static_samples(targets, inst, samples, seed)
    progress.update(0.3, f"static scan: {len(targets)} targets, {s['time'].size:,} samples")
    files = {k: os.path.join(out_dir, v) for k, v in (
        ("observations", "observations.csv"), ("las", "static.las"), ("trajectory", "trajectory.out"),
        ("truth", "truth.json"), ("config", "config.json"), ("config_las", "config_las.json"))}
    _write_csv(files["observations"], s, targets, inst)
    progress.update(0.5, "writing the LAS strip and its trajectory")
    traj = _stand_trajectory(s["time"][0] - 2.0, s["time"][-1] + 2.0)
    st = traj.interpolate(s["time"])
    sensor = stand_sensor()
    pts = forward_ecef(st.pos_ecef, st.lat, st.lon, st.roll, st.pitch, st.heading, s["range_m"],
                       np.radians(s["angle_deg"]), sensor)
    from osgeo import osr

    srs = osr.SpatialReference()
    srs.ImportFromEPSG(EPSG)
    wkt = srs.ExportToWkt()
    x, y, z = CrsTransformer(wkt).from_ecef(pts)
    date = datetime.date(1980, 1, 6) + datetime.timedelta(days=7 * GPS_WEEK + int(FIRST_LINE_S // 86400))
    write_las(files["las"], x, y, z, s["time"], s["angle_deg"], crs_wkt=wkt,
              scales=(las_scale_m,) * 3, creation=(date.year, date.timetuple().tm_yday),
              extra={"intensity": np.round(s["intensity"]).astype(np.uint16),
                     "point_source_id": np.ones(s["time"].size, dtype=np.uint16)})
    write_sbet(files["trajectory"], traj)
    progress.update(0.9, "writing the truth")
    means = {"range_std_m": float(np.mean([t["range_std_m"] for t in truth_targets])),
             "angle_std_deg": float(np.mean([t["angle_std_deg"] for t in truth_targets]))}
    truth = {"preset": preset, "seed": int(seed), "samples_per_target": samples, "instrument": asdict(inst),
             "targets": truth_targets, "mean": means, "n_samples": int(s["time"].size),
             "n_outliers": int(s["outlier"].sum()), "gps_week": GPS_WEEK, "crs": f"EPSG:{EPSG}",
             "las_scale_m": las_scale_m, "stand": {"origin_deg": list(ORIGIN_DEG), "height_m": STAND_HEIGHT_M,
                                                   "attitude_deg": list(STAND_ATTITUDE_DEG),
                                                   "mounting_deg": list(STAND_MOUNTING_DEG),
                                                   "lever_arm_m": list(STAND_LEVER_ARM_M)},
             "files": {k: os.path.basename(v) for k, v in files.items()}}
    out = config_out or os.path.join("..", os.path.basename(os.path.abspath(out_dir)) + "_precision")
    atomic_write_json(files["config"], {"command": "precision", "precision": {"inputs": ["observations.csv"]},
                                        "out": out}, indent=2)
    atomic_write_json(files["config_las"], {
        "command": "precision", "precision": {"inputs": ["static.las"]}, "trajectory": "trajectory.out",
        "trajectory_format": "sbet", "time_system": "week_seconds", "gps_week": GPS_WEEK,
        "lever_arm": list(STAND_LEVER_ARM_M), "mounting_deg": list(STAND_MOUNTING_DEG), "out": out + "_las"},
        indent=2)
    atomic_write_json(files["truth"], truth, indent=1)
    progress.update(1.0, f"simulated a static scan of {len(targets)} targets")
    return open_static(out_dir)


def open_static(out_dir):
    """The StaticSimResult of a static scan already written to out_dir."""
    path = os.path.join(out_dir, "truth.json")
    with open(path, encoding="utf-8") as fh:
        truth = json.load(fh)
    j = lambda k: os.path.join(out_dir, truth["files"][k])  # noqa: E731
    return StaticSimResult(out_dir=out_dir, observations=j("observations"), las=j("las"), trajectory=j("trajectory"),
                           truth=path, config=j("config"), config_las=j("config_las"), truth_data=truth)


def existing_static_outputs(out_dir):
    names = ["observations.csv", "static.las", "trajectory.out", "truth.json", "config.json", "config_las.json"]
    return [os.path.join(out_dir, n) for n in names if os.path.exists(os.path.join(out_dir, n))]
