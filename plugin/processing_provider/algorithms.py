"""Processing algorithms: Calibrate strips, Apply calibration, Overlap QC, Detect tie planes.

Each is a thin shell over ``pipeline.run`` (layout of QGIS's processing/script/
ScriptTemplate.py): parameter-name constants, a config built from the parameters (an
optional set-up file ``CONFIG`` first, the parameters given override it), progress and
cancel through :class:`FeedbackProgress`, StripCalError -> QgsProcessingException, and the
results as a dict. Optional parameters left unset keep the set-up's (or the default) value.
"""

import json
import os

from qgis.core import (
    QgsProcessing,
    QgsProcessingAlgorithm,
    QgsProcessingContext,
    QgsProcessingException,
    QgsProcessingLayerPostProcessorInterface,
    QgsProcessingOutputBoolean,
    QgsProcessingOutputFile,
    QgsProcessingOutputMultipleLayers,
    QgsProcessingOutputNumber,
    QgsProcessingOutputString,
    QgsProcessingOutputVectorLayer,
    QgsProcessingParameterBoolean,
    QgsProcessingParameterCrs,
    QgsProcessingParameterDefinition,
    QgsProcessingParameterEnum,
    QgsProcessingParameterFeatureSource,
    QgsProcessingParameterFile,
    QgsProcessingParameterFolderDestination,
    QgsProcessingParameterMultipleLayers,
    QgsProcessingParameterNumber,
    QgsProcessingUtils,
)
from qgis.PyQt.QtCore import QCoreApplication
from qgis.PyQt.QtGui import QIcon

from ..core.config import PARAMETERS, load_config
from ..core.errors import Cancelled, StripCalError
from ..core.progress import Progress
from ..gui import layers
from ..workflow import pipeline

ICON = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))),
                    "resources", "icons", "stripcal.svg")


class FeedbackProgress(Progress):
    """Progress sink of the core that drives a QgsProcessingFeedback."""

    def __init__(self, feedback):
        super().__init__()
        self._feedback = feedback
        self._message = None

    def report(self, fraction, message):
        self._feedback.setProgress(100.0 * fraction)
        if message and message != self._message:
            self._message = message
            self._feedback.setProgressText(message)

    def log(self, message):
        self._feedback.pushInfo(message)

    def is_canceled(self):
        return self._feedback.isCanceled()


class _Styler(QgsProcessingLayerPostProcessorInterface):
    """Applies a StripCal style to a layer loaded after the algorithm (GUI runs only).

    Instances are kept in ``_KEEP``: QGIS holds only a C++ pointer to them."""

    _KEEP = []

    def __init__(self, style):
        super().__init__()
        self.style = style

    def postProcessLayer(self, layer, context, feedback):  # noqa: N802
        self.style(layer)

    @classmethod
    def create(cls, style):
        obj = cls(style)
        cls._KEEP.append(obj)
        return obj


def _style_planes(layer):
    layer.setRenderer(layers.planes_layer(layer.source().split("|")[0]).renderer().clone())


def _style_difference(limit):
    def style(layer):
        layer.setRenderer(layers.diverging_renderer(layer.dataProvider(), limit))
    return style


class StripCalAlgorithm(QgsProcessingAlgorithm):
    """Shared parameters and the run; subclasses set COMMAND, GROUPS and the texts."""

    COMMAND = ""
    DISPLAY = ""
    HELP = ""
    #: which parameter groups the algorithm has, in dialog order
    GROUPS = ()
    TRAJECTORY_REQUIRED = True

    CONFIG = "CONFIG"
    STRIPS = "STRIPS"
    SPLIT = "SPLIT_BY_POINT_SOURCE"
    CRS = "CRS"
    CALIBRATION = "CALIBRATION"
    TRAJECTORY = "TRAJECTORY"
    TRAJECTORY_FORMAT = "TRAJECTORY_FORMAT"
    TIME_SYSTEM = "TIME_SYSTEM"
    GPS_WEEK = "GPS_WEEK"
    LEVER = ("LEVER_X", "LEVER_Y", "LEVER_Z")
    MOUNTING = ("MOUNTING_ROLL", "MOUNTING_PITCH", "MOUNTING_HEADING")
    BORESIGHT = ("BORESIGHT_ROLL", "BORESIGHT_PITCH", "BORESIGHT_HEADING")
    ESTIMATE = "ESTIMATE"
    SIGMAS = {"SIGMA_POSITION": "position_m", "SIGMA_ATTITUDE": "attitude_deg", "SIGMA_RANGE": "range_m",
              "SIGMA_SCAN_ANGLE": "scan_angle_deg"}
    STRIP_OFFSETS = "STRIP_OFFSETS"
    PLANE_SOURCE = "PLANE_SOURCE"
    REGIONS = "REGIONS"
    CONTROL = "CONTROL"
    CONTROL_MODE = "CONTROL_MODE"
    MAX_SIGMA = "MAX_SIGMA"
    MIN_POINTS = "MIN_POINTS"
    CELL_SIZE = "CELL_SIZE"
    LAZ = "LAZ"
    CORRECTION_METHOD = "CORRECTION_METHOD"
    OUTPUT = "OUTPUT"
    OVERWRITE = "OVERWRITE"

    FORMATS = ("auto", "sbet", "ascii")
    TIME_SYSTEMS = ("auto", "week_seconds", "adjusted_standard")
    PLANE_SOURCES = ("auto", "regions", "both", "none")
    CONTROL_MODES = ("weighted", "fixed")
    OFFSET_MODES = ("none", "z", "xyz", "full")
    LAZ_MODES = (None, False, True)
    CORRECTION_METHODS = ("fast", "exact")

    # -- identity --------------------------------------------------------------------
    def tr(self, text):
        return QCoreApplication.translate("StripCal", text)

    def createInstance(self):  # noqa: N802
        return type(self)()

    def name(self):
        return self.COMMAND

    def displayName(self):  # noqa: N802
        return self.tr(self.DISPLAY)

    def group(self):
        return self.tr("Calibration")

    def groupId(self):  # noqa: N802
        return "calibration"

    def shortHelpString(self):  # noqa: N802
        return self.tr(self.HELP + "\n\nOptional parameters left unset take their value from the set-up file "
                       "(CONFIG, e.g. saved from the StripCal dock) or the defaults.")

    def icon(self):
        return QIcon(ICON)

    # -- parameters ------------------------------------------------------------------
    def _add(self, param, advanced=False):
        if advanced:
            param.setFlags(param.flags() | QgsProcessingParameterDefinition.Flag.FlagAdvanced)
        self.addParameter(param)

    def _number(self, name, label, lo=None, hi=None, advanced=False, integer=False):
        kind = QgsProcessingParameterNumber.Type.Integer if integer else QgsProcessingParameterNumber.Type.Double
        p = QgsProcessingParameterNumber(name, self.tr(label), kind, None, True)
        if lo is not None:
            p.setMinimum(lo)
        if hi is not None:
            p.setMaximum(hi)
        self._add(p, advanced)

    def _enum(self, name, label, options, advanced=False, multiple=False):
        self._add(QgsProcessingParameterEnum(name, self.tr(label), list(options), multiple, None, True), advanced)

    def initAlgorithm(self, config=None):  # noqa: N802
        self._add(QgsProcessingParameterFile(
            self.CONFIG, self.tr("Set-up file (JSON; the parameters given here override it)"),
            extension="json", optional=True))
        if "calibration" in self.GROUPS:
            self._add(QgsProcessingParameterFile(self.CALIBRATION, self.tr("Calibration (calibration.json)"),
                                                 extension="json", optional=True))
        self._add(QgsProcessingParameterMultipleLayers(self.STRIPS, self.tr("Strips (LAS/LAZ files)"),
                                                       QgsProcessing.SourceType.TypeFile, optional=True))
        self._add(QgsProcessingParameterBoolean(self.SPLIT, self.tr("Split files by point source ID"),
                                                optional=True), advanced=True)
        self._add(QgsProcessingParameterCrs(self.CRS, self.tr("CRS of the strips (overrides the files')"),
                                            optional=True), advanced=True)
        if "trajectory" in self.GROUPS:
            label = "Trajectory (SBET or ASCII)" if self.TRAJECTORY_REQUIRED else \
                "Trajectory (SBET or ASCII; optional, for per-point accuracies)"
            self._add(QgsProcessingParameterFile(self.TRAJECTORY, self.tr(label), optional=True))
            self._enum(self.TRAJECTORY_FORMAT, "Trajectory format", ("automatic", "SBET", "ASCII"))
            self._enum(self.TIME_SYSTEM, "LAS time system",
                       ("from the LAS header", "GPS seconds of week", "adjusted standard GPS time"), advanced=True)
            self._number(self.GPS_WEEK, "GPS week (else from the LAS header date)", 1, 9999, True, integer=True)
        if "sensor" in self.GROUPS:
            for name, axis in zip(self.LEVER, "xyz"):
                self._number(name, f"Lever arm {axis} (m, body frame x fwd, y right, z down)", -50, 50)
            for name, angle in zip(self.BORESIGHT, ("roll", "pitch", "heading")):
                self._number(name, f"A priori bore-sight {angle} (degrees)", -5, 5)
            for name, angle in zip(self.MOUNTING, ("roll", "pitch", "heading")):
                self._number(name, f"Scanner mounting {angle} (degrees)", -360, 360, advanced=True)
        if "estimate" in self.GROUPS:
            self._enum(self.ESTIMATE, "Parameters to estimate (unset: the set-up's; not selected: fixed)",
                       PARAMETERS, multiple=True)
            self._enum(self.STRIP_OFFSETS, "Per-strip trajectory offsets", self.OFFSET_MODES, advanced=True)
        if "sigmas" in self.GROUPS:
            for name, label in (("SIGMA_POSITION", "Position accuracy (m)"),
                                ("SIGMA_ATTITUDE", "Attitude accuracy (degrees)"),
                                ("SIGMA_RANGE", "Range accuracy (m)"),
                                ("SIGMA_SCAN_ANGLE", "Scan-angle accuracy (degrees)")):
                self._number(name, label, 1e-9, 100, advanced=True)
        if "planes" in self.GROUPS:
            self._enum(self.PLANE_SOURCE, "Tie-plane source",
                       ("automatic", "regions", "automatic and regions", "control planes only"))
            self._add(QgsProcessingParameterFeatureSource(
                self.REGIONS, self.tr("Candidate plane regions (polygons)"),
                [QgsProcessing.SourceType.TypeVectorPolygon], optional=True))
            self._add(QgsProcessingParameterFile(self.CONTROL, self.tr("Control planes (JSON/CSV)"),
                                                 optional=True))
            self._enum(self.CONTROL_MODE, "Control planes are", self.CONTROL_MODES, advanced=True)
            self._number(self.MAX_SIGMA, "Plane acceptance: max. sigma0 (m)", 0.001, 5, advanced=True)
            self._number(self.MIN_POINTS, "Plane acceptance: min. points", 3, 10 ** 7, advanced=True, integer=True)
        if "qc" in self.GROUPS:
            self._number(self.CELL_SIZE, "QC raster cell size (m)", 0.05, 1000)
        if "laz" in self.GROUPS:
            self._enum(self.LAZ, "Write corrected strips as", ("as each input", "LAS", "LAZ"), advanced=True)
            self._enum(self.CORRECTION_METHOD, "Point correction",
                       ("shift model (fast; within 15 micrometres of the exact chain)", "exact chain"), advanced=True)
        self._add(QgsProcessingParameterBoolean(self.OVERWRITE, self.tr("Replace earlier results in the folder"),
                                                optional=True))
        self._add(QgsProcessingParameterFolderDestination(self.OUTPUT, self.tr("Output folder")))
        self.init_outputs()

    def init_outputs(self):
        """Add the algorithm's outputs (beyond the OUTPUT folder)."""

    # -- parameters -> config ----------------------------------------------------------
    @staticmethod
    def _given(parameters, name):
        v = parameters.get(name)
        return v is not None and v != "" and v != []

    def _opt_number(self, parameters, name, context, integer=False):
        if not self._given(parameters, name):
            return None
        return (self.parameterAsInt if integer else self.parameterAsDouble)(parameters, name, context)

    def _opt_enum(self, parameters, name, context, values):
        if not self._given(parameters, name):
            return None
        return values[self.parameterAsEnum(parameters, name, context)]

    def _vec3(self, parameters, names, context, base):
        given = [self._opt_number(parameters, n, context) for n in names]
        if all(v is None for v in given):
            return None
        return [b if v is None else v for v, b in zip(given, base)]

    def overrides(self, parameters, context, base, feedback):
        """Config keys set by the parameters that were given."""
        o = {"command": self.COMMAND}
        strips = self.parameterAsFileList(parameters, self.STRIPS, context) if self._given(parameters, self.STRIPS) else []
        if strips:
            o["strips"] = strips
        if self._given(parameters, self.SPLIT):
            o["split_by_point_source"] = self.parameterAsBoolean(parameters, self.SPLIT, context)
        if self._given(parameters, self.CRS):
            crs = self.parameterAsCrs(parameters, self.CRS, context)
            if crs.isValid():
                o["crs"] = crs.authid() or crs.toWkt()
        if self._given(parameters, self.OVERWRITE):
            o["overwrite"] = self.parameterAsBoolean(parameters, self.OVERWRITE, context)
        o["out"] = self.parameterAsString(parameters, self.OUTPUT, context)
        g = self.GROUPS
        if "calibration" in g and self._given(parameters, self.CALIBRATION):
            o["calibration"] = self.parameterAsFile(parameters, self.CALIBRATION, context)
        if "trajectory" in g:
            if self._given(parameters, self.TRAJECTORY):
                o["trajectory"] = self.parameterAsFile(parameters, self.TRAJECTORY, context)
            o["trajectory_format"] = self._opt_enum(parameters, self.TRAJECTORY_FORMAT, context, self.FORMATS)
            o["time_system"] = self._opt_enum(parameters, self.TIME_SYSTEM, context, self.TIME_SYSTEMS)
            o["gps_week"] = self._opt_number(parameters, self.GPS_WEEK, context, integer=True)
        if "sensor" in g:
            o["lever_arm"] = self._vec3(parameters, self.LEVER, context, base["lever_arm"])
            o["boresight_deg"] = self._vec3(parameters, self.BORESIGHT, context, base["boresight_deg"])
            o["mounting_deg"] = self._vec3(parameters, self.MOUNTING, context, base["mounting_deg"])
        if "estimate" in g:
            if self._given(parameters, self.ESTIMATE):
                free = {PARAMETERS[i] for i in self.parameterAsEnums(parameters, self.ESTIMATE, context)}
                o["estimate"] = {n: (base["estimate"][n] if isinstance(base["estimate"][n], dict) else "free")
                                 if n in free else "fixed" for n in PARAMETERS}
            o["strip_offsets"] = self._opt_enum(parameters, self.STRIP_OFFSETS, context, self.OFFSET_MODES)
        if "sigmas" in g:
            sig = {key: self._opt_number(parameters, name, context) for name, key in self.SIGMAS.items()}
            sig = {k: v for k, v in sig.items() if v is not None}
            if sig:
                o["sigmas"] = sig
        if "planes" in g:
            planes = {
                "source": self._opt_enum(parameters, self.PLANE_SOURCE, context, self.PLANE_SOURCES),
                "control_mode": self._opt_enum(parameters, self.CONTROL_MODE, context, self.CONTROL_MODES),
                "max_sigma_m": self._opt_number(parameters, self.MAX_SIGMA, context),
                "min_points": self._opt_number(parameters, self.MIN_POINTS, context, integer=True),
            }
            if self._given(parameters, self.CONTROL):
                planes["control"] = self.parameterAsFile(parameters, self.CONTROL, context)
            if self._given(parameters, self.REGIONS):
                planes["regions"] = self._regions_file(parameters, context, o.get("crs") or base["crs"],
                                                       o.get("strips") or base["strips"])
                if planes["source"] is None and base["planes"]["source"] == "auto":
                    planes["source"] = "both"
            o["planes"] = {k: v for k, v in planes.items() if v is not None}
        if "qc" in g:
            cell = self._opt_number(parameters, self.CELL_SIZE, context)
            if cell is not None:
                o["qc"] = {"cell_size_m": cell}
        if "laz" in g and self._given(parameters, self.LAZ):
            o.setdefault("output", {})["laz"] = self.LAZ_MODES[self.parameterAsEnum(parameters, self.LAZ, context)]
        if "laz" in g and self._given(parameters, self.CORRECTION_METHOD):
            o.setdefault("output", {})["correction_method"] = self.CORRECTION_METHODS[
                self.parameterAsEnum(parameters, self.CORRECTION_METHOD, context)]
        return o

    def _regions_file(self, parameters, context, crs_text, strips):
        """The REGIONS features written to a GeoPackage in the strips' CRS (for planes.regions);
        through the thread-safe feature source, as the algorithm may run in a worker thread."""
        from ..core.io import las as lasio

        layer = self.parameterAsSource(parameters, self.REGIONS, context)
        if layer is None:
            raise QgsProcessingException(self.invalidSourceError(parameters, self.REGIONS))
        wkt = crs_text or (lasio.read_info(strips[0]).crs_wkt if strips else None)
        return layers.export_regions(layer, QgsProcessingUtils.generateTempFilename("regions.gpkg"),
                                     layers.crs_from_setting(wkt))

    def build_config(self, parameters, context, feedback):
        try:
            source = self.parameterAsFile(parameters, self.CONFIG, context) if self._given(parameters, self.CONFIG) \
                else None
            base = load_config(source)
            over = self.overrides(parameters, context, base, feedback)
            cfg = load_config(source, **{k: v for k, v in over.items() if v is not None})
        except StripCalError as exc:
            raise QgsProcessingException(str(exc)) from exc
        if not cfg["strips"]:
            raise QgsProcessingException("STRIPS: give the strips (LAS/LAZ files) or a set-up file that lists them")
        if "trajectory" in self.GROUPS and self.TRAJECTORY_REQUIRED and not cfg["trajectory"]:
            raise QgsProcessingException("TRAJECTORY: give the trajectory file (SBET or ASCII)")
        if "calibration" in self.GROUPS and not cfg["calibration"]:
            raise QgsProcessingException("CALIBRATION: give the calibration.json written by Calibrate strips")
        return cfg

    # -- run -------------------------------------------------------------------------
    def processAlgorithm(self, parameters, context, feedback):  # noqa: N802
        cfg = self.build_config(parameters, context, feedback)
        feedback.pushInfo(f"StripCal {self.COMMAND}: {len(cfg['strips'])} strips -> {cfg['out']}")
        try:
            result = pipeline.run(cfg, FeedbackProgress(feedback))
        except Cancelled as exc:
            raise QgsProcessingException(f"{self.COMMAND}: cancelled; no partial output was kept") from exc
        except StripCalError as exc:
            raise QgsProcessingException(f"{self.COMMAND}: {exc}") from exc
        for w in result.get("warnings", []):
            feedback.pushWarning(w)
        out = {self.OUTPUT: result.get("out", cfg["out"])}
        out.update(self.results(result, cfg, context))
        return out

    def results(self, result, cfg, context):
        """The algorithm's outputs from the pipeline's result dict."""
        return {}

    def _load_on_completion(self, context, source, name, output, style):
        if context.project() is None:
            return
        details = QgsProcessingContext.LayerDetails(name, context.project(), output)
        details.setPostProcessor(_Styler.create(style))
        context.addLayerToLoadOnCompletion(source, details)

    def _qc_outputs(self, pairs, context):
        rasters = [q[k] for q in pairs for k in ("before", "after") if q.get(k)]
        for q in pairs:  # each pair's before and after on one ramp, as in the dock and the report
            given = [q[k] for k in ("before", "after") if q.get(k)]
            if not given:
                continue
            limit = layers.symmetric_limit(given[:1])
            for k in ("before", "after"):
                if q.get(k):
                    self._load_on_completion(context, q[k], f"dz {k} {q['pair'][0]} / {q['pair'][1]}",
                                             "QC_RASTERS", _style_difference(limit))
        stats = [{k: v for k, v in q.items() if k not in ("before", "after")} for q in pairs]
        return {"QC_RASTERS": rasters, "QC_STATISTICS": json.dumps(stats)}

    def _add_qc_outputs(self):
        self.addOutput(QgsProcessingOutputMultipleLayers("QC_RASTERS", self.tr("Overlap height-difference rasters")))
        self.addOutput(QgsProcessingOutputString("QC_STATISTICS", self.tr("Overlap statistics (JSON)")))


class CalibrateAlgorithm(StripCalAlgorithm):
    COMMAND = "calibrate"
    DISPLAY = "Calibrate strips"
    HELP = ("Estimates the bore-sight angles, range bias and scan-angle offset of an airborne laser scanner "
            "from overlapping strips (Gauss-Helmert adjustment on tie planes) and writes calibration.json, "
            "the corrected strips, the tie planes, before/after overlap rasters and a PDF report.")
    GROUPS = ("trajectory", "sensor", "estimate", "sigmas", "planes", "laz")
    PARAMETER_OUTPUTS = {
        "BORESIGHT_ROLL_DEG": "boresight_roll_deg", "BORESIGHT_PITCH_DEG": "boresight_pitch_deg",
        "BORESIGHT_HEADING_DEG": "boresight_heading_deg", "RANGE_BIAS_M": "range_bias_m",
        "SCAN_ANGLE_BIAS_DEG": "scan_angle_bias_deg",
    }

    def init_outputs(self):
        self.addOutput(QgsProcessingOutputFile("CALIBRATION", self.tr("Calibration (JSON)")))
        self.addOutput(QgsProcessingOutputFile("REPORT", self.tr("Report (PDF)")))
        self.addOutput(QgsProcessingOutputVectorLayer("PLANES", self.tr("Tie planes"),
                                                      QgsProcessing.SourceType.TypeVectorPolygon))
        self.addOutput(QgsProcessingOutputMultipleLayers("CORRECTED", self.tr("Corrected strips")))
        self._add_qc_outputs()
        self.addOutput(QgsProcessingOutputNumber("SIGMA0", self.tr("sigma0 (a posteriori)")))
        self.addOutput(QgsProcessingOutputNumber("N_PLANES", self.tr("Number of tie planes")))
        self.addOutput(QgsProcessingOutputBoolean("CONVERGED", self.tr("Adjustment converged")))
        for name, key in self.PARAMETER_OUTPUTS.items():
            self.addOutput(QgsProcessingOutputNumber(name, self.tr(f"Estimated {key}")))
        self.addOutput(QgsProcessingOutputString("WARNINGS", self.tr("Warnings")))

    def results(self, result, cfg, context):
        cal, outputs = result["calibration"], result["outputs"]
        planes = f"{outputs['planes']}|layername=tie_planes"
        self._load_on_completion(context, planes, "Tie planes", "PLANES", _style_planes)
        out = {"CALIBRATION": outputs["calibration"], "REPORT": outputs["report"], "PLANES": planes,
               "CORRECTED": outputs["corrected"], "SIGMA0": cal["sigma0"], "N_PLANES": cal["n_planes"],
               "CONVERGED": cal["converged"], "WARNINGS": "\n".join(result.get("warnings", []))}
        for name, key in self.PARAMETER_OUTPUTS.items():
            out[name] = cal["parameters"].get(key, {}).get("value")
        out.update(self._qc_outputs(outputs.get("qc", []), context))
        return out


class ApplyAlgorithm(StripCalAlgorithm):
    COMMAND = "apply"
    DISPLAY = "Apply calibration"
    HELP = ("Re-georeferences every point of the strips with a finished calibration (calibration.json of "
            "Calibrate strips): the production step for the other strips of a project. Writes the corrected "
            "LAS/LAZ files into OUTPUT/corrected/.")
    GROUPS = ("calibration", "trajectory", "laz")

    def init_outputs(self):
        self.addOutput(QgsProcessingOutputMultipleLayers("CORRECTED", self.tr("Corrected strips")))

    def results(self, result, cfg, context):
        return {"CORRECTED": result["outputs"]["corrected"]}


class QcAlgorithm(StripCalAlgorithm):
    COMMAND = "qc"
    DISPLAY = "Overlap QC"
    HELP = ("Height differences between every pair of overlapping strips: one GeoTIFF per pair in OUTPUT/qc/ "
            "with its mean, RMS and sigma-MAD (no trajectory needed).")
    GROUPS = ("qc",)

    def init_outputs(self):
        self._add_qc_outputs()

    def results(self, result, cfg, context):
        return self._qc_outputs(result["outputs"]["qc"], context)


class PlanesAlgorithm(StripCalAlgorithm):
    COMMAND = "planes"
    DISPLAY = "Detect tie planes"
    HELP = ("Finds the tie planes seen by two or more strips (automatically, in candidate regions, and control "
            "planes) and checks which calibration parameters they can determine. Writes OUTPUT/planes.gpkg "
            "(layer tie_planes).")
    GROUPS = ("trajectory", "sensor", "sigmas", "planes")
    TRAJECTORY_REQUIRED = False

    def init_outputs(self):
        self.addOutput(QgsProcessingOutputVectorLayer("PLANES", self.tr("Tie planes"),
                                                      QgsProcessing.SourceType.TypeVectorPolygon))
        self.addOutput(QgsProcessingOutputNumber("N_PLANES", self.tr("Number of tie planes")))
        self.addOutput(QgsProcessingOutputString("VERDICT", self.tr("Geometry check verdict")))
        self.addOutput(QgsProcessingOutputString("GEOMETRY_WARNINGS", self.tr("Geometry check warnings")))

    def results(self, result, cfg, context):
        planes = f"{result['path']}|layername=tie_planes"
        self._load_on_completion(context, planes, "Tie planes", "PLANES", _style_planes)
        gc = result.get("geometry_check") or {}
        return {"PLANES": planes, "N_PLANES": result["n_planes"], "VERDICT": gc.get("verdict", ""),
                "GEOMETRY_WARNINGS": "\n".join(gc.get("warnings", []))}


ALGORITHMS = (CalibrateAlgorithm, ApplyAlgorithm, QcAlgorithm, PlanesAlgorithm)
