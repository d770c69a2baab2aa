"""What the report shows: typed records filled by the workflow (no computation here)."""

from dataclasses import dataclass, field
from typing import Optional

import numpy as np


# --- what the report shows -------------------------------------------------------------
@dataclass
class InputFile:
    """One input: path, role ("strip", "trajectory", "configuration", "regions", "control
    planes"), SHA-256 hex digest, number of points (strips), CRS name and a free note
    (e.g. "LAS 1.4 format 6, adjusted standard GPS time")."""

    path: str
    role: str = "strip"
    sha256: str = ""
    n_points: Optional[int] = None
    crs: str = ""
    note: str = ""


@dataclass
class ParameterRow:
    """One row of the parameter table, values in ``unit`` ("deg", "m", "ppm", ...).

    estimate is the value used (the total: a priori plus correction; the fixed value when
    fixed). sigma: a posteriori standard deviation, None when fixed. t_statistic:
    (estimate - apriori) / sigma. significant: the t-test's decision (None: not tested).
    reason: why a fixed parameter is fixed (by the user, or the geometry cannot determine
    it)."""

    name: str
    unit: str
    apriori: float
    estimate: float
    sigma: Optional[float] = None
    t_statistic: Optional[float] = None
    significant: Optional[bool] = None
    fixed: bool = False
    reason: str = ""


@dataclass
class GlobalTest:
    """The chi-square test of the a posteriori variance factor: statistic
    (dof * sigma0_post^2 / sigma0_prior^2), acceptance interval [lower, upper] at level alpha,
    passed, and a sentence saying what a failure means for these data (optional)."""

    statistic: float
    lower: float
    upper: float
    alpha: float
    passed: bool
    note: str = ""


@dataclass
class QcPair:
    """Overlap QC of strips a and b: the GeoTIFFs of height(a) - height(b) before and after
    the correction and their statistics (``qc.difference_stats`` dicts, metres)."""

    name_a: str
    name_b: str
    before_tif: str
    after_tif: str
    stats_before: dict
    stats_after: dict


@dataclass
class SectionProfile:
    """One strip's points along the cross-section: (N, 2) arrays of (distance along the
    section in m, height in m), before and after the correction; heading_deg: the strip's
    flight direction (clockwise from north) for the legend, or None."""

    strip: str
    before: np.ndarray
    after: np.ndarray
    heading_deg: Optional[float] = None


@dataclass
class CrossSection:
    """A profile through a roof seen by strips of different directions (seed Fig. 2):
    description (where: e.g. "building at E 512340 N 5231760, across the ridge, 1 m wide"),
    the profiles, and optionally a reference (M, 2) line (distance m, height m) such as the
    adjusted planes."""

    description: str
    profiles: list
    reference: Optional[np.ndarray] = None


@dataclass
class PlaneFootprint:
    """A tie plane for the map: footprint polygon (K, 2) in the strip CRS, slope (deg),
    sigma0 of its points' fit (m), number of points, source ("auto", "region", "control")
    and whether it was flagged (drawn outlined in red)."""

    plane_id: int
    polygon: np.ndarray
    slope_deg: float
    sigma0_m: float
    n_points: int = 0
    source: str = "auto"
    flagged: bool = False


@dataclass
class FlightLine:
    """A strip's trajectory over the block, (M, 2) x, y in the strip CRS, in flight order."""

    name: str
    xy: np.ndarray


@dataclass
class Blunder:
    """An observation rejected by data snooping: strip name, point index in its file,
    plane id, normalised residual (w-statistic) and residual (m)."""

    strip: str
    point: int
    plane_id: int
    w_statistic: float
    residual_m: float


@dataclass
class TrajectorySeries:
    """One strip's estimated trajectory correction: knot times (s after the strip's first
    knot), position east, north, up (K, 3, m) and attitude roll, pitch, heading (K, 3, deg)
    with their sigmas; components: the names of the estimated ones."""

    strip: str
    time_s: np.ndarray
    position_m: np.ndarray
    position_sigma_m: np.ndarray
    attitude_deg: np.ndarray
    attitude_sigma_deg: np.ndarray
    components: list


@dataclass
class VarianceRow:
    """One observation group's variance component: name, observations, redundancy, the factor
    of its a priori sigmas, whether it was estimated, and the test against the other groups."""

    name: str
    n: int
    redundancy: float
    sigma_factor: float
    estimated: bool
    p_value: Optional[float] = None


@dataclass
class ControlCheck:
    """A weighted control plane after the adjustment: its name, slope (deg), points and strips
    on it, how far the strips' plane lies above the control where it was surveyed (m) and its
    tilt from the control (deg), each also in the control's own sigmas (the tilt None for a
    control point: its surface's tilt was not surveyed)."""

    name: str
    slope_deg: float
    n_points: int
    n_strips: int
    offset_m: float
    offset_sigmas: float
    tilt_deg: float | None
    tilt_sigmas: float | None
    radius_m: float | None = None       # a control point's: the strips' points within it were held


@dataclass
class ReportContext:
    """Everything the report shows. Units: as each field says; angles in degrees."""

    #: report title and project name (title page and every page header)
    title: str = "Laser scanner calibration report"
    project: str = ""
    #: free text on the title page: operator, aircraft, scanner, date of flight...
    description: str = ""
    #: creation time, ISO 8601 (empty: now)
    created: str = ""
    #: {"StripCal": "0.1.0", "Python": ..., "numpy": ...}: see :func:`library_versions`
    software: dict = field(default_factory=dict)
    #: list of InputFile
    inputs: list = field(default_factory=list)
    #: (name, value with unit) rows of the set-up: lever arm, mounting, sigmas, plane options
    settings: list = field(default_factory=list)
    #: list of ParameterRow, in display order
    parameters: list = field(default_factory=list)
    #: how significance was decided, e.g. "two-sided t-test, alpha = 0.05, |t| > 1.96"
    significance_note: str = ""
    #: (k, k) correlation matrix of the estimated parameters and their k names
    correlation: Optional[np.ndarray] = None
    correlation_names: list = field(default_factory=list)
    #: a priori and a posteriori variance factor (unitless), redundancy
    sigma0_apriori: float = 1.0
    sigma0_aposteriori: float = float("nan")
    dof: int = 0
    global_test: Optional[GlobalTest] = None
    #: Gauss-Helmert iterations and whether they converged
    iterations: int = 0
    converged: bool = False
    #: counts: tie planes, tie points (observations), strips
    n_planes: int = 0
    n_points: int = 0
    n_strips: int = 0
    #: plane-orthogonal residuals of the tie points (m), with the a priori and the estimated
    #: parameters
    residuals_before: Optional[np.ndarray] = None
    residuals_after: Optional[np.ndarray] = None
    #: list of QcPair; qc_cell_size_m: their cell size
    qc: list = field(default_factory=list)
    qc_cell_size_m: Optional[float] = None
    #: CrossSection or None (the page then says why there is none)
    cross_section: Optional[CrossSection] = None
    cross_section_missing: str = "no roof seen by two strips of different directions was found"
    #: list of PlaneFootprint and FlightLine; plane_colour: "slope" or "sigma0"
    planes: list = field(default_factory=list)
    flight_lines: list = field(default_factory=list)
    plane_colour: str = "slope"
    #: name of the strips' CRS (map axes, QC maps)
    crs_name: str = ""
    #: list of Blunder (the largest |w| first; may be shortened) and n_rejected, how many
    #: observations were rejected in all (None: len(blunders)); plane_flags: (plane_id, text) rows
    blunders: list = field(default_factory=list)
    n_rejected: Optional[int] = None
    #: (strip, rejected, observations) of every strip with observations: which strip the
    #: rejections come from
    rejected_by_strip: list = field(default_factory=list)
    plane_flags: list = field(default_factory=list)
    #: estimability and other warnings (the roll / scan-angle degeneracy note among them)
    warnings: list = field(default_factory=list)
    #: extra (label, value) rows for the title page's results summary
    summary_extra: list = field(default_factory=list)
    #: list of TrajectorySeries (one per strip) and VarianceRow; stochastic_notes: sentences on
    #: the a priori sigmas' test, the datum and the range bias
    trajectory_corrections: list = field(default_factory=list)
    variance_components: list = field(default_factory=list)
    stochastic_notes: list = field(default_factory=list)
    #: list of ControlCheck (weighted control planes)
    control_checks: list = field(default_factory=list)


def library_versions():
    """{name: version} of StripCal, Python and the libraries the core uses."""
    import platform
    from importlib import metadata

    from ..version import __version__

    out = {"StripCal": __version__, "Python": platform.python_version()}
    for name, dist in (("numpy", "numpy"), ("SciPy", "scipy"), ("matplotlib", "matplotlib"),
                       ("laspy", "laspy"), ("lazrs", "lazrs")):
        try:
            out[name] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    try:
        from osgeo import gdal

        out["GDAL"] = gdal.__version__
    except ImportError:
        out["GDAL"] = "not installed"
    return out
