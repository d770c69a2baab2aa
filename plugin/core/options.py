"""The one option schema: every set-up option once, with its type, default, words and bindings.

The defaults and the validation (core/config.py), the command line (workflow/commands/_common.py),
the Processing parameters (processing_provider/algorithms.py), the dock's load/save
(gui/bindings.py) and the report's set-up table (workflow/reporting.py) are all made from
:data:`OPTIONS`. Adding an option is one entry here (docs/ARCHITECTURE.md, "The option schema").
"""

from dataclasses import dataclass

from .schema import (
    Boolean,
    Choice,
    Integer,
    Invalid,
    Number,
    Path,
    PathList,
    Text,
    Type,
    Vector,
    did_you_mean,
    is_int,
    show,
)

#: the calibration parameters, in the adjustment's order
PARAMETERS = (
    "boresight_roll", "boresight_pitch", "boresight_heading", "range_bias", "scan_angle_bias",
    "lever_x", "lever_y", "lever_z", "range_scale",
)
#: the key of the bore-sight roll when the scan-angle offset is held: only omega - offset is determined
EFFECTIVE_ROLL_KEY = "boresight_roll_effective_deg"

#: default estimation modes: "free", "fixed", or {"prior": value, "sigma": s}
DEFAULT_ESTIMATE = {
    "boresight_roll": "free",
    "boresight_pitch": "free",
    "boresight_heading": "free",
    "range_bias": "free",
    "scan_angle_bias": "fixed",
    "lever_x": "fixed",
    "lever_y": "fixed",
    "lever_z": "fixed",
    "range_scale": "fixed",
}

#: options of an ASCII trajectory (trajectory.read_ascii's keywords) and their JSON types
ASCII_OPTIONS = {"columns": (dict,), "angle_units": (str,), "position": (str,), "crs": (str, type(None)),
                 "delimiter": (str, type(None)), "skip_rows": (int,), "heading_is": (str,)}


# --- types of their own ------------------------------------------------------------------------
class Crs(Text):
    """A CRS as the user gives it (EPSG:XXXX, WKT); PROJ reads it when the strips are loaded."""

    def __init__(self):
        super().__init__(nullable=True, expected="a string")


class Modes(Type):
    """The estimation mode of each calibration parameter ("estimate"): free, fixed or a prior."""

    expected = "an object of parameter modes"

    def convert(self, key, value):
        out = dict(DEFAULT_ESTIMATE)
        if not isinstance(value, dict):
            raise Invalid(key, f"expected an object of parameter modes, got {show(value)}")
        for name, mode in value.items():
            sub = f"{key}.{name}"
            if name not in DEFAULT_ESTIMATE:
                raise Invalid(sub, f"unknown parameter; known: {', '.join(PARAMETERS)}{did_you_mean(name, PARAMETERS)}")
            if isinstance(mode, str) and mode in ("free", "fixed"):
                out[name] = mode
            elif isinstance(mode, dict):
                if set(mode) - {"prior", "sigma"} or "sigma" not in mode:
                    raise Invalid(sub, "a prior is {\"prior\": value, \"sigma\": s} "
                                       "(value optional: the a priori value)")
                sigma = Number(0.0, positive=True).check(sub + ".sigma", mode["sigma"])
                prior = Number(nullable=True).check(sub + ".prior", mode.get("prior"))
                out[name] = {"prior": prior, "sigma": sigma}
            else:
                raise Invalid(sub, f"expected 'free', 'fixed' or {{'prior': v, 'sigma': s}}, got {show(mode)}")
        return out

    @staticmethod
    def parse_cli(items):
        """``--estimate PARAM=MODE ...`` (MODE: free, fixed or prior:VALUE:SIGMA) -> modes."""
        out = {}
        for item in items or []:
            if "=" not in item:
                raise Invalid("estimate", f"{item!r}: expected PARAM=free|fixed|prior:VALUE:SIGMA")
            name, mode = item.split("=", 1)
            if mode.startswith("prior:"):
                parts = mode.split(":")
                try:
                    value = float(parts[1]) if parts[1] else None
                    sigma = float(parts[2])
                except (IndexError, ValueError):
                    raise Invalid(f"estimate.{name}", f"{mode!r}: expected prior:VALUE:SIGMA") from None
                out[name] = {"prior": value, "sigma": sigma}
            else:
                out[name] = mode
        return out

    def text(self, value):
        groups = {}
        for name, mode in value.items():
            groups.setdefault(mode if isinstance(mode, str) else "prior", []).append(
                name if isinstance(mode, str) else f"{name} (σ {mode['sigma']:g})")
        return "; ".join(f"{mode}: {', '.join(names)}" for mode, names in groups.items())


class AsciiOptions(Type):
    """trajectory_ascii: known keys of the right JSON types (the values are checked by the reader)."""

    expected = "an object of ASCII trajectory options"

    def convert(self, key, value):
        if value is None:
            return {}
        if not isinstance(value, dict):
            self.fail(key, value)
        for k, v in value.items():
            sub = f"{key}.{k}"
            if k not in ASCII_OPTIONS:
                raise Invalid(sub, f"unknown key{did_you_mean(k, ASCII_OPTIONS)}; known keys: "
                                   f"{', '.join(sorted(ASCII_OPTIONS))}")
            types = ASCII_OPTIONS[k]
            if not isinstance(v, types) or isinstance(v, bool):
                names = " or ".join("null" if t is type(None) else {dict: "an object", str: "a string",
                                                                    int: "an integer"}[t] for t in types)
                raise Invalid(sub, f"expected {names}, got {show(v)}")
        if "skip_rows" in value and value["skip_rows"] < 0:
            raise Invalid(f"{key}.skip_rows", f"expected an integer >= 0, got {show(value['skip_rows'])}")
        if value.get("delimiter") == "":
            raise Invalid(f"{key}.delimiter", "an empty delimiter: use null to detect it")
        for field_name, col in (value.get("columns") or {}).items():
            if not is_int(col) and not isinstance(col, str):
                raise Invalid(f"{key}.columns.{field_name}",
                              f"expected a column index (0-based) or a header name, got {show(col)}")
        return dict(value)

    def text(self, value):
        return ", ".join(f"{k} {v}" for k, v in value.items()) or "–"


class Scheduler(Text):
    """A Dask distributed scheduler's address (tcp://host:port), or null."""

    def __init__(self):
        super().__init__(nullable=True, expected="a Dask scheduler address such as tcp://host:8786, or null")

    def convert(self, key, value):
        value = super().convert(key, value)
        if value is not None and "://" not in value:
            raise Invalid(key, f"expected a Dask scheduler address such as tcp://host:8786, got {show(value)}")
        return value


# --- the option ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Option:
    """One set-up option.

    ``key``: dotted for sections ("sigmas.range_m"); ``type``: its values, range/choices and
    unit; ``label``: the dock's, Processing's and the report's words; ``help``: one phrase for
    the command line and tooltips; ``commands``: the commands whose front ends take it;
    ``cli``: the flag (``metavar`` for its values); ``processing``: the parameter name (one
    per component of a vector), ``advanced`` in the dialog; ``dock``: the objectName(s) of
    its dock widget(s), ``dock_check`` a check box that switches it on (off: null),
    ``dock_scale`` the factor the widget shows it with (1e6: ppm); ``report``: a row of the
    report's set-up table; ``none_text``: what null means, in words; ``cli_const``: the value
    a flag that takes no value sets (true/false options: true)."""

    key: str
    type: Type
    default: object
    label: str
    help: str
    commands: tuple = ()
    cli: str | None = None
    metavar: object = None
    processing: object = None
    advanced: bool = False
    dock: object = None
    dock_check: str | None = None
    dock_scale: float = 1.0
    report: bool = False
    none_text: str = ""
    cli_const: object = None

    @property
    def unit(self):
        return self.type.unit

    @property
    def processing_names(self):
        p = self.processing
        return () if p is None else (p,) if isinstance(p, str) else tuple(p)

    @property
    def dock_widgets(self):
        d = self.dock
        return () if d is None else (d,) if isinstance(d, str) else tuple(d)

    def text(self, value):
        """The value in words (the report's set-up table)."""
        if value is None and self.none_text:
            return self.none_text
        return self.type.text(value)


READ = ("check", "planes", "calibrate", "apply", "qc")          # commands that read the strips
TRAJECTORY = ("check", "planes", "calibrate", "apply", "precision")
SENSOR = ("check", "planes", "calibrate", "precision")
PLANES = ("planes", "calibrate")
CALIBRATE = ("calibrate",)
CORRECT = ("calibrate", "apply")
PRECISION = ("precision",)
WRITE = ("planes", "calibrate", "apply", "qc", "simulate", "demo", "precision")

_DEG_ABOVE_360 = (360, "{value} has an angle beyond 360: angles are in degrees")
_IMPLAUSIBLE_ATTITUDE = (1.0, "{value} deg is implausible for an attitude accuracy: the unit is degrees, "
                              "not arc-seconds or radians*1000")
_SIGMA_M = dict(lo=0.0, hi=100.0, unit="m", positive=True)
_SIGMA_DEG = dict(lo=0.0, hi=100.0, unit="deg", positive=True)

OPTIONS = (
    Option("command", Text(nullable=False, expected="the name of a command"), "calibrate",
           "Command", "the job: info, check, simulate, planes, calibrate, apply, qc, demo or precision (the sub-command)"),
    Option("calibration", Path(extension="json"), None, "Calibration (calibration.json)",
           "calibration.json written by calibrate", ("apply",), cli="--calibration", metavar="JSON",
           processing="CALIBRATION"),
    Option("strips", PathList(), [], "Strips (LAS/LAZ files)",
           "LAS/LAZ strips (one file per strip, or one strip per point source ID)", READ,
           cli="--strips", metavar="LAS", processing="STRIPS", dock="stripsList"),
    Option("split_by_point_source", Choice(("auto", True, False), ("files of several flight lines", "every file",
                                                                  "no (each file one strip)")), "auto",
           "Split files by point source ID",
           "one strip per point source ID: auto splits the files that hold several flight lines (and says so), "
           "true every file, false none (each file one strip; in the set-up file)", READ,
           cli="--split-by-point-source", cli_const=True, processing="SPLIT_BY_POINT_SOURCE", advanced=True,
           dock="splitPsidCheck", report=True),
    Option("split_by_time_gap_s", Number(0.001, 86400.0, "s", nullable=True), None, "Split at time gaps",
           "files whose point source IDs are all 0 split into flight lines at time gaps longer than this, seconds",
           READ, cli="--split-by-time-gap", metavar="SECONDS", processing="SPLIT_BY_TIME_GAP", advanced=True,
           report=True, none_text="no"),
    Option("scanner_channel", Integer(0, 3, nullable=True, expected="a scanner channel 0..3"), None,
           "Scanner channel",
           "the scanner channel whose points are read and corrected (LAS 1.4 point formats 6-10 name it: each channel "
           "of a multi-channel scanner is a scanner of its own); none: every point, files of several channels refused",
           READ, cli="--scanner-channel", metavar="N", processing="SCANNER_CHANNEL", advanced=True,
           dock="channelSpin", dock_check="channelCheck", report=True, none_text="every point (one channel a file)"),
    Option("vertical_crs", Crs(), None, "Datum of the heights",
           "datum of the strips' heights when the files do not say it or say it wrong: a vertical CRS (EPSG:5703 "
           "NAVD88, EPSG:6360 NAVD88 ftUS, EPSG:5773 EGM96...) or 'ellipsoidal'", READ + ("info",) + PRECISION,
           cli="--vertical-crs", metavar="CRS", processing="VERTICAL_CRS", advanced=True, report=True,
           none_text="as the files' CRS says"),
    Option("crs", Crs(), None, "CRS of the strips (overrides the files')",
           "CRS of the strips (EPSG:XXXX or WKT), overriding the files'", READ + ("info",) + PRECISION,
           cli="--crs", processing="CRS", advanced=True, dock="crsWidget", dock_check="crsCheck",
           none_text="from the files"),
    Option("trajectory", Path(), None, "Trajectory (SBET, TerraScan TRJ or ASCII)",
           "SBET (.out/.sbet; its smrmsg beside it is read too), TerraScan .trj or ASCII trajectory",
           TRAJECTORY, cli="--trajectory", metavar="FILE", processing="TRAJECTORY", dock="trajectoryFile"),
    Option("trajectory_format", Choice(("auto", "sbet", "trj", "ascii"),
                                       ("automatic", "SBET (binary)", "TerraScan TRJ (binary)", "ASCII")), "auto",
           "Trajectory format", "trajectory file format", TRAJECTORY,
           cli="--trajectory-format", processing="TRAJECTORY_FORMAT", dock="trajectoryFormatCombo"),
    Option("trajectory_ascii", AsciiOptions(), {}, "ASCII trajectory",
           "columns, angle_units, position, crs, delimiter, skip_rows, heading_is of an ASCII trajectory",
           TRAJECTORY, dock=("asciiColumnsEdit", "asciiAnglesCombo")),
    Option("time_system", Choice(("auto", "week_seconds", "adjusted_standard"),
                                 ("from the LAS header", "GPS seconds of week", "adjusted standard GPS time")), "auto",
           "LAS time system", "time system of the LAS GPS time (auto: header global-encoding bit 0)", TRAJECTORY,
           cli="--time-system", processing="TIME_SYSTEM", advanced=True, dock="timeSystemCombo", report=True),
    Option("gps_week", Integer(1, 9999, nullable=True, expected="a GPS week number (e.g. 2400)"), None,
           "GPS week", "GPS week of week-second LAS times when it matters (adjusted standard times carry their own)",
           TRAJECTORY, cli="--gps-week", processing="GPS_WEEK", advanced=True, dock="gpsWeekSpin", report=True,
           none_text="from the LAS header"),
    Option("time_offset_s", Number(-1e6, 1e6, "s"), 0.0, "Time offset",
           "seconds added to the LAS times before they meet the trajectory", TRAJECTORY,
           cli="--time-offset", processing="TIME_OFFSET", advanced=True, dock="timeOffsetSpin"),
    Option("max_gap_s", Number(0.0, 3600.0, "s"), 1.0, "Longest trajectory gap",
           "longest trajectory gap inside a strip, seconds", TRAJECTORY,
           cli="--max-gap", processing="MAX_GAP", advanced=True, dock="maxGapSpin"),
    Option("lever_arm", Vector(3, "m", components=("x", "y", "z"),
                               limits=((50, "{value} has a component beyond 50 m: the lever arm is in metres"),)),
           [0.0, 0.0, 0.0], "Lever arm (x forward, y right, z down)",
           "lever arm, body frame (x fwd, y right, z down), metres", SENSOR, cli="--lever-arm",
           metavar=("X", "Y", "Z"), processing=("LEVER_X", "LEVER_Y", "LEVER_Z"),
           dock=("leverXSpin", "leverYSpin", "leverZSpin"), report=True),
    Option("mounting_deg", Vector(3, "deg", components=("roll", "pitch", "heading"), limits=(_DEG_ABOVE_360,)),
           [0.0, 0.0, 0.0], "Scanner mounting (roll, pitch, heading)",
           "a priori scanner mounting roll pitch heading, degrees", SENSOR, cli="--mounting",
           metavar=("R", "P", "H"), processing=("MOUNTING_ROLL", "MOUNTING_PITCH", "MOUNTING_HEADING"), advanced=True,
           dock=("mountRollSpin", "mountPitchSpin", "mountHeadingSpin"), report=True),
    Option("boresight_deg", Vector(3, "deg", components=("roll", "pitch", "heading"), limits=(
               _DEG_ABOVE_360,
               (5, "{value}: a bore-sight angle beyond 5 deg is a mounting; put it in mounting_deg"))),
           [0.0, 0.0, 0.0], "Bore-sight, a priori (roll, pitch, heading)",
           "a priori bore-sight roll pitch heading, degrees", SENSOR, cli="--boresight",
           metavar=("R", "P", "H"), processing=("BORESIGHT_ROLL", "BORESIGHT_PITCH", "BORESIGHT_HEADING"),
           dock=("boreRollSpin", "borePitchSpin", "boreHeadingSpin"), report=True),
    Option("range_bias_m", Number(-10, 10, "m"), 0.0, "Range bias, a priori",
           "a priori range bias (a positive value lengthens every range), metres", SENSOR,
           dock="rangeBiasSpin", report=True),
    Option("scan_angle_bias_deg", Number(-5, 5, "deg"), 0.0, "Scan-angle offset, a priori",
           "a priori scan-angle offset (added to the measured scan angle), degrees", SENSOR,
           dock="scanBiasSpin", report=True),
    Option("range_scale", Number(-0.01, 0.01), 0.0, "Range scale, a priori",
           "a priori range scale error (1e-6: 1 ppm)", SENSOR, dock="rangeScaleSpin", dock_scale=1e6, report=True),
    Option("estimate", Modes(), dict(DEFAULT_ESTIMATE), "Parameters to estimate",
           "parameter modes, e.g. scan_angle_bias=prior:0:0.001 lever_z=free range_bias=fixed "
           "(prior:VALUE:SIGMA in degrees/metres)", CALIBRATE, cli="--estimate", metavar="PARAM=MODE",
           processing="ESTIMATE", dock="paramTable", report=True),
    # the trajectory's errors, estimated per strip as functions of time (docs/ARCHITECTURE.md, Adjustment)
    Option("strip_offsets", Choice(("none", "z", "xyz", "full"), ("none", "height (z)", "x, y, z",
                                                                  "x, y, z and attitude")), "full",
           "Per-strip trajectory corrections",
           "per-strip trajectory corrections, functions of time (full: position and attitude; xyz, z: position "
           "only)", CALIBRATE, cli="--strip-offsets", processing="STRIP_OFFSETS", advanced=True,
           dock="stripOffsetsCombo", report=True),
    Option("strip_offsets_free", Boolean(), False, "Trajectory corrections without priors",
           "the trajectory corrections free (no priors from the trajectory accuracy; minimal constraints)",
           CALIBRATE, report=True),
    Option("trajectory_model.knot_spacing_s", Number(0.05, 3600.0, "s", nullable=True), 1.0,
           "Knot spacing of the trajectory corrections",
           "seconds between the knots of the trajectory corrections, linear between (constant per strip: null "
           "in a set-up file)",
           CALIBRATE, cli="--knot-spacing", metavar="S", report=True, none_text="constant per strip"),
    Option("trajectory_model.drift_time_s", Number(0.01, 1e6, "s"), 300.0, "Correlation time of the drift",
           "correlation time of the trajectory's slow drift (part of sigmas.position_m, attitude_deg), s", CALIBRATE),
    Option("trajectory_model.wander_time_s", Number(0.01, 1e6, "s"), 10.0, "Correlation time of the wander",
           "correlation time of the trajectory's wander (sigmas.position_wander_m, attitude_wander_deg), s",
           CALIBRATE),
    Option("trajectory_model.position_offset_share", Number(0.0, 0.99), 0.5, "Position: offset share",
           "share of the slow position error's variance that is a constant offset per strip (the rest drifts)",
           CALIBRATE),
    Option("trajectory_model.attitude_offset_share", Number(0.0, 0.99), 0.1, "Attitude: offset share",
           "share of the slow attitude error's variance that is a constant offset per strip (the rest drifts)",
           CALIBRATE),
    Option("trajectory_model.attitude_frame", Choice(("navigation", "body"),
                                                     ("navigation frame (an INS's tilt)", "each strip's own")),
           "navigation", "Frame of the attitude errors",
           "roll's and pitch's slow errors: one tilt of the navigation frame seen along each strip's heading (an "
           "INS's), or each strip's own roll and pitch", CALIBRATE, report=True),
    Option("trajectory_model.min_planes_per_interval", Integer(1, 1000), 3, "Planes between two knots",
           "fewest planes between two knots (else the interval grows)", CALIBRATE),
    Option("trajectory_model.max_parameters", Integer(10, 100000), 4000, "Most trajectory parameters",
           "most trajectory-correction parameters (above: the knot spacing grows)", CALIBRATE),
    # trajectory accuracy (GNSS/INS, e.g. POSPAC): the slow error (offset and drift over minutes)
    # and the wander within a strip, the priors of the trajectory corrections
    Option("sigmas.position_m", Number(**_SIGMA_M), 0.02, "Position accuracy",
           "GNSS/INS position error, offset and slow drift, m", PLANES, cli="--sigma-position",
           processing="SIGMA_POSITION", advanced=True, dock="sigPosSpin", report=True),
    Option("sigmas.position_vertical_m", Number(0.0, 100.0, "m", nullable=True), None, "Position accuracy, vertical",
           "GNSS vertical position std, m", PLANES, dock="sigPosVSpin", report=True, none_text="same as position"),
    Option("sigmas.attitude_deg", Number(**_SIGMA_DEG, limits=(_IMPLAUSIBLE_ATTITUDE,)), 0.002,
           "Attitude accuracy (roll, pitch)", "attitude error, offset and slow drift, deg", PLANES,
           cli="--sigma-attitude", processing="SIGMA_ATTITUDE", advanced=True, dock="sigAttSpin", report=True),
    Option("sigmas.heading_deg", Number(0.0, 100.0, "deg", nullable=True), None, "Heading accuracy",
           "heading std, deg", PLANES, dock="sigHeadSpin", report=True, none_text="same as roll, pitch"),
    Option("sigmas.position_wander_m", Number(0.0, 100.0, "m"), 0.0125, "Position wander",
           "trajectory position error wandering within a strip (seconds), m", CALIBRATE, report=True),
    Option("sigmas.attitude_wander_deg", Number(0.0, 100.0, "deg", limits=(_IMPLAUSIBLE_ATTITUDE,)), 0.002,
           "Attitude wander", "trajectory attitude error wandering within a strip (seconds), deg; the heading's "
           "is scaled as heading / attitude accuracy", CALIBRATE, report=True),
    Option("sigmas.plane_strip_m", Number(0.0, 1.0, "m"), 0.003, "Offset of a strip on a plane",
           "how far one strip's points on a plane may sit off it beyond their noise (surfaces not quite planar, "
           "trajectory jitter between the knots), m; its variance is estimated with the variance components; 0: none",
           CALIBRATE, report=True),
    # per-pulse random errors (white noise)
    Option("sigmas.range_m", Number(**_SIGMA_M), 0.025, "Range accuracy", "range std, m", PLANES,
           cli="--sigma-range", processing="SIGMA_RANGE", advanced=True, dock="sigRangeSpin", report=True),
    Option("sigmas.scan_angle_deg", Number(**_SIGMA_DEG), 0.00067, "Scan-angle accuracy", "scan angle std, deg",
           PLANES, cli="--sigma-scan-angle", processing="SIGMA_SCAN_ANGLE", advanced=True, dock="sigScanSpin",
           report=True),
    Option("sigmas.position_noise_m", Number(**_SIGMA_M), 0.005, "Position noise (per pulse)",
           "high-frequency trajectory position noise, m", PLANES),
    Option("sigmas.attitude_noise_deg", Number(**_SIGMA_DEG, limits=(_IMPLAUSIBLE_ATTITUDE,)), 0.0005,
           "Attitude noise (per pulse)", "high-frequency attitude noise, deg", PLANES),
    Option("planes.source", Choice(("auto", "regions", "both", "none"),
                                   ("automatic", "regions", "automatic and regions", "control planes only")), "auto",
           "Tie-plane source", "where the tie planes come from (a regions file given alone adds regions)", PLANES,
           cli="--planes", processing="PLANE_SOURCE", dock=("autoPlanesCheck", "regionsCheck"), report=True),
    Option("planes.regions", Path("polygons"), None, "Candidate plane regions (polygons)",
           "polygons (GeoPackage/shapefile/GeoJSON) around planar surfaces", PLANES,
           cli="--regions", metavar="FILE", processing="REGIONS",
           dock=("drawnRadio", "layerRadio", "regionsLayerCombo")),
    Option("planes.height_range", Vector(2, "m", components=("min", "max"), nullable=True, increasing=True,
                                         expected="[zmin, zmax] with zmin < zmax"), None,
           "Height range of region points", "only region points between these heights (strip CRS), m", PLANES,
           cli="--height-range", metavar=("ZMIN", "ZMAX"), dock=("zMinSpin", "zMaxSpin"),
           dock_check="heightRangeCheck", none_text="all heights"),
    Option("planes.control", Path(), None, "Control planes or points (JSON/CSV)",
           "control planes or ground control points file (JSON/CSV)", PLANES,
           cli="--control", metavar="FILE", processing="CONTROL", dock="controlFile", dock_check="controlCheck",
           report=True, none_text="none"),
    Option("planes.control_mode", Choice(("weighted", "fixed")), "weighted", "Control planes are",
           "hold control planes fixed or weight them", PLANES, cli="--control-mode", processing="CONTROL_MODE",
           advanced=True, dock="controlModeCombo"),
    Option("planes.max_sigma_m", Number(0.001, 5.0, "m"), 0.15, "Plane acceptance: max. sigma0",
           "largest plane sigma0, m", PLANES, cli="--max-sigma", processing="MAX_SIGMA", advanced=True,
           dock="maxSigmaSpin", report=True),
    Option("planes.min_points", Integer(3), 30, "Plane acceptance: min. points",
           "fewest points of a plane per strip", PLANES, cli="--min-points", processing="MIN_POINTS",
           advanced=True, dock="minPointsSpin", report=True),
    Option("planes.min_extent_m", Number(0.0, 1000.0, "m"), 2.0, "Plane acceptance: min. extent",
           "smallest plane width, m", PLANES, cli="--min-extent", processing="MIN_EXTENT", advanced=True,
           dock="minExtentSpin"),
    Option("planes.max_points_per_plane_strip", Integer(3), 400, "Points per plane and strip",
           "points of each plane and strip used in the adjustment", CALIBRATE, dock="maxPointsSpin"),
    Option("planes.thin_cell_m", Number(0.0, 10.0, "m"), 0.5, "Thinning cell",
           "the strips are read thinned to one point per square cell of this size, m (0: every point): the "
           "plane search then sees about the same density from 1 to 500 points per square metre",
           PLANES + ("qc",), cli="--thin-cell", advanced=True),
    Option("planes.max_adjustment_points", Integer(1000), 600_000, "Points in the adjustment (at most)",
           "most points that reach the adjustment: with more tie planes than that allows at the points per "
           "plane and strip, each plane's sample gets smaller", CALIBRATE, cli="--max-adjustment-points",
           advanced=True),
    Option("adjustment.max_iterations", Integer(1, 1000), 20, "Max. iterations",
           "most Gauss-Helmert iterations", CALIBRATE, dock="maxIterSpin"),
    Option("adjustment.tolerance", Number(0.0, 1.0), 1e-10, "Convergence tolerance",
           "relative change of v'Pv at convergence", CALIBRATE),
    Option("adjustment.snooping", Boolean(), True, "Reject blunders (data snooping)",
           "data snooping: reject blunders by their w-tests", CALIBRATE, dock="snoopingCheck", report=True),
    Option("adjustment.alpha", Number(1e-9, 0.5), 0.001, "Test level alpha", "test level of the blunder tests",
           CALIBRATE, dock="alphaSpin", report=True),
    Option("adjustment.max_rejection_rounds", Integer(0, 1000), 10, "Max. rejection rounds",
           "most rounds of data snooping", CALIBRATE),
    Option("adjustment.variance_components", Boolean(), True, "Variance components",
           "a variance factor per observation group (each strip's points, the trajectory priors): the sigmas "
           "are the data's", CALIBRATE, report=True),
    Option("qc.cell_size_m", Number(0.05, 1000.0, "m"), 2.0, "QC raster cell size",
           "raster cell size, m (metres whatever the CRS unit)",
           ("qc", "calibrate"), cli="--cell-size", processing="CELL_SIZE", dock="qcCellSpin", report=True),
    Option("output.laz", Boolean(nullable=True, labels=("as each input", "LAS", "LAZ"),
                                 expected="true, false or null (keep each input's)"), None,
           "Write corrected strips as", "write the corrected strips as LAZ (default: as each input)", CORRECT,
           cli="--laz", processing="LAZ", advanced=True, dock="lazCombo", none_text="as each input"),
    Option("output.chunk_size", Integer(1000, 10 ** 9), 1_000_000, "Points per chunk",
           "points read, corrected and written at a time", CORRECT),
    # the calibration flight's corrected strips also take out each strip's estimated trajectory
    # corrections (apply, on other flights, uses the sensor parameters only)
    Option("output.apply_strip_offsets", Boolean(), True, "Corrected strips without the trajectory errors",
           "the corrected strips of calibrate also take out each strip's estimated trajectory corrections",
           CALIBRATE),
    Option("output.correction_method", Choice(("fast", "exact"), ("local model (fast)", "exact chain"), expected=(
               "\"fast\" (the local model, within a micrometre of the exact chain) or \"exact\"")), "fast",
           "Point correction", "fast: the local model (within a micrometre of the exact chain); exact: the "
           "exact chain per point", CORRECT, cli="--correction-method", processing="CORRECTION_METHOD",
           advanced=True, dock="methodCombo", report=True),
    Option("output.correction_kernel", Choice(("auto", "numpy", "numba"),
                                              ("auto (numba for large jobs when installed)", "numpy",
                                               "numba (compiled)")), "auto",
           "Point correction kernel", "the fast method's per-point chain: numpy, numba (compiled: pip install "
           "numba) or auto (numba when it is installed: from 200 k points once compiled on Linux x86-64, 500 k "
           "elsewhere; compiling once from 4 M); "
           "the same points either way", CORRECT,
           cli="--kernel", advanced=True, report=True),
    Option("output.workers", Integer(0, 256), 0, "Cores",
           "cores correcting the files: that many processes, one file each at a time (with fewer files than "
           "cores, each file's blocks on threads; 0: every core; inside QGIS one process on that many threads)",
           ("apply",), cli="--workers", metavar="N"),
    Option("output.scheduler", Scheduler(), None, "Dask scheduler",
           "run the corrections on an existing Dask distributed cluster (tcp://host:8786); the inputs and the "
           "output folder on storage its workers share", ("apply",), cli="--scheduler", metavar="ADDRESS",
           none_text="none (this machine)"),
    # the laboratory test of range and scan-angle precision (issue 19; the seed's section 4.1)
    Option("precision.inputs", PathList(), [], "Static-scan observations",
           "observation CSVs (time, range_m, scan_angle_deg, optional intensity and target), a table of "
           "per-target results, or LAS/LAZ static scans (with the trajectory)", PRECISION,
           cli="--input", metavar="FILE", processing="INPUT"),
    Option("precision.targets", Choice(("auto", "column", "polygons", "cluster"),
                                       ("target column, else clusters", "target column", "polygons",
                                        "clusters in range and scan angle")), "auto",
           "Targets from", "how the targets are found", PRECISION, cli="--targets", processing="TARGETS", report=True,
           dock="precisionTargetsCombo"),
    Option("precision.polygons", Path("polygons"), None, "Target polygons",
           "one polygon around each target's points (LAS input; named by a name, label or id field)", PRECISION,
           cli="--polygons", metavar="FILE", processing="POLYGONS", none_text="none"),
    Option("precision.range_spec_m", Number(1e-6, 100.0, "m", nullable=True), 0.025,
           "Specified range precision (1 sigma)", "the instrument's specified range precision, 1 sigma, m",
           PRECISION, cli="--range-spec", processing="RANGE_SPEC", report=True, none_text="none stated",
           dock="precisionRangeSpecSpin"),
    Option("precision.angle_spec_deg", Number(1e-9, 10.0, "deg", nullable=True), None,
           "Specified scan-angle precision (1 sigma)", "the instrument's specified scan-angle precision, 1 sigma, "
           "degrees", PRECISION, cli="--angle-spec", processing="ANGLE_SPEC", advanced=True, report=True,
           none_text="none stated", dock="precisionAngleSpecSpin"),
    Option("precision.operating_range_m", Number(0.1, 1e5, "m", nullable=True), None, "Operating range",
           "range at which the scan-angle noise is judged against the range noise, m", PRECISION,
           cli="--operating-range", processing="OPERATING_RANGE", advanced=True, report=True,
           none_text="the largest target range", dock="precisionOperatingRangeSpin"),
    Option("precision.outlier_alpha", Number(1e-9, 0.5), 0.01, "Outlier test level",
           "probability that a target of clean noise shows a false outlier", PRECISION,
           cli="--outlier-alpha", processing="OUTLIER_ALPHA", advanced=True, report=True),
    Option("precision.min_samples", Integer(3, 10_000_000), 30, "Min. samples per target",
           "fewer samples make no target", PRECISION, cli="--min-samples", processing="MIN_SAMPLES", advanced=True,
           dock="precisionMinSamplesSpin"),
    Option("precision.cluster_range_m", Number(1e-6, 1000.0, "m", nullable=True), None, "Cluster cell in range",
           "the clustering's cell in range, m", PRECISION, cli="--cluster-range", processing="CLUSTER_RANGE",
           advanced=True, none_text="the noise of consecutive samples"),
    Option("precision.cluster_angle_deg", Number(1e-9, 90.0, "deg", nullable=True), None,
           "Cluster cell in scan angle", "the clustering's cell in scan angle, degrees", PRECISION,
           cli="--cluster-angle", processing="CLUSTER_ANGLE", advanced=True, none_text="the noise of consecutive samples"),
    Option("precision.setup", Path(extension="json"), None, "Calibration set-up to carry the sigmas into",
           "a calibration set-up (JSON): written again with the measured range and scan-angle sigmas", PRECISION,
           cli="--setup", metavar="JSON", processing="SETUP", none_text="none"),
    Option("out", Path("folder"), None, "Output folder", "output folder (must not contain inputs)", WRITE,
           cli="--out", metavar="DIR", processing="OUTPUT", dock="outFolder"),
    Option("overwrite", Boolean(), False, "Replace earlier results",
           "replace the results of an earlier run in the output folder", WRITE,
           cli="--overwrite", processing="OVERWRITE", dock="overwriteCheck"),
    Option("preset", Choice(("small", "medium", "flat", "realistic", "static", "static-range")), "medium", "Simulated data set",
           "small (tests), medium (demo), flat (flat terrain and roofs only) or realistic (5 strips as hard as a "
           "real flight: attitude as rough as a 200 Hz SBET, GNSS/INS errors that wander within and between "
           "strips); static: the seed's laboratory test (fixed mirror, its nine targets, 1,355 samples each), "
           "static-range: eight targets from 80 to 1,600 m", ("simulate", "demo"), cli="--preset"),
    Option("sim_trajectory_errors", Choice(("preset", "drift", "realistic", "constant", "none")), "preset",
           "Simulated trajectory errors",
           "the trajectory-error profile: preset (the preset's), drift, realistic (constant offsets per strip, "
           "wanders of 3-30 s and 60-600 s, white noise; with an smrmsg accuracy file), constant or none",
           ("simulate",), cli="--trajectory-errors"),
    Option("sim_control_planes", Integer(0, 50, nullable=True), None, "Simulated control planes",
           "surveyed control planes written to control.csv, which config.json then names", ("simulate",),
           cli="--control-planes", metavar="N", none_text="the preset's (0)"),
    Option("sim_control_survey", Choice(("planes", "points")), "planes", "Simulated control survey",
           "how the control is surveyed: planes (6 points on each roof or terrain facet) or points (one ground "
           "control point at the centre of each flat face, a GCP)", ("simulate",), cli="--control-survey"),
    Option("seed", Integer(0, 2 ** 32 - 1), 0, "Random seed", "random seed; same seed, same files",
           ("simulate", "demo"),
           cli="--seed"),
)

BY_KEY = {o.key: o for o in OPTIONS}


def option(key):
    """The option of ``key``, or of the closest key above it ("estimate.range_bias.sigma" ->
    "estimate"); KeyError when none."""
    parts = str(key).split(".")
    for n in range(len(parts), 0, -1):
        o = BY_KEY.get(".".join(parts[:n]))
        if o is not None:
            return o
    raise KeyError(key)


def sections():
    """The set-up's sections (objects of options): "sigmas", "planes", ..."""
    return tuple(dict.fromkeys(o.key.split(".")[0] for o in OPTIONS if "." in o.key))


def get(cfg, key):
    for part in key.split("."):
        cfg = cfg[part]
    return cfg


def put(cfg, key, value):
    *path, last = key.split(".")
    for part in path:
        cfg = cfg.setdefault(part, {})
    cfg[last] = value


def defaults():
    """A new nested dict of every option's default."""
    import copy

    out = {}
    for o in OPTIONS:
        put(out, o.key, copy.deepcopy(o.default))
    return out


def for_command(command, front_end=None):
    """The options ``command`` takes, in schema order; with ``front_end`` ("cli", "processing",
    "dock") only those that front end shows."""
    attr = {None: None, "cli": "cli", "processing": "processing", "dock": "dock"}[front_end]
    return tuple(o for o in OPTIONS if command in o.commands and (attr is None or getattr(o, attr) is not None))


def label(key, front_end="config"):
    """An option named in a front end's own words: ``"cli"`` its flag ("--overwrite"), ``"dock"``
    its label ("Replace earlier results"), ``"processing"`` its parameter ("Replace earlier
    results (OVERWRITE)"), ``"config"`` (or "report") its key / label. An option a front end
    does not show is named by its set-up key."""
    try:
        o = option(key)
    except KeyError:
        return str(key)
    if front_end == "cli":
        return o.cli or f"'{key}' in the --config file"
    if front_end == "dock":
        return o.label if o.dock else f"'{key}' (in a saved set-up)"
    if front_end == "processing":
        return f"{o.label} ({'/'.join(o.processing_names)})" if o.processing else f"'{key}' in the set-up file (CONFIG)"
    if front_end == "report":
        return o.label
    return str(key)


# --- rules across options --------------------------------------------------------------------
def _regions_need_a_file(cfg):
    p = cfg["planes"]
    if p["source"] in ("regions", "both") and not p["regions"]:
        return "planes.regions", f"planes.source is {p['source']!r} but no regions file is given"
    return None


#: checks of a validated set-up that involve several options: (key, message) or None
RULES = (_regions_need_a_file,)


def _regions_join_the_sources(given, base):
    """A regions file given without a source adds regions to the base's sources (auto -> both,
    none -> regions)."""
    planes = given.get("planes")
    if isinstance(planes, dict) and planes.get("regions") is not None and planes.get("source") is None:
        source = base.get("planes", {}).get("source") if isinstance(base.get("planes"), dict) else None
        return {"planes.source": {"auto": "both", "none": "regions"}.get(source, source)}
    return {}


#: what front-end overrides imply for other options, given the base set-up: {key: value}
OVERRIDE_RULES = (_regions_join_the_sources,)
