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

from ..core.config import load_config
from ..core.options import PARAMETERS, Crs, Modes, for_command, get, option, put
from ..core.schema import Boolean, Choice, Integer, Number, Path, PathList, Vector
from ..core.errors import Cancelled, StripCalError
from ..core.progress import Progress
from ..gui import layers
from ..gui.messages import processing_text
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


_NOT_GIVEN = object()
_UNIT_WORDS = {"deg": "degrees"}


def _is_destination(o):
    return isinstance(o.type, Path) and o.type.kind == "folder"


def _number(name, label, integer, lo, hi):
    kind = QgsProcessingParameterNumber.Type.Integer if integer else QgsProcessingParameterNumber.Type.Double
    p = QgsProcessingParameterNumber(name, label, kind, None, True)
    if lo is not None:
        p.setMinimum(lo)
    if hi is not None:
        p.setMaximum(hi)
    return p


class StripCalAlgorithm(QgsProcessingAlgorithm):
    """The parameters (one per option of the schema the command takes, core/options.py) and
    the run; subclasses set COMMAND and the texts."""

    COMMAND = ""
    DISPLAY = ""
    HELP = ""
    TRAJECTORY_REQUIRED = True
    CONFIG = "CONFIG"
    OUTPUT = "OUTPUT"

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
    def options(self):
        """The schema's options this algorithm shows, destinations last."""
        shown = for_command(self.COMMAND, "processing")
        return [o for o in shown if not _is_destination(o)] + [o for o in shown if _is_destination(o)]

    def initAlgorithm(self, config=None):  # noqa: N802
        self.addParameter(QgsProcessingParameterFile(
            self.CONFIG, self.tr("Set-up file (JSON; the parameters given here override it)"),
            extension="json", optional=True))
        for o in self.options():
            for param in self._definitions(o):
                if o.advanced:
                    param.setFlags(param.flags() | QgsProcessingParameterDefinition.Flag.FlagAdvanced)
                param.setHelp(self.tr(o.help))
                self.addParameter(param)
        self.init_outputs()

    def _definitions(self, o):
        """The Processing parameter(s) of an option, by its type."""
        t, names, label = o.type, o.processing_names, self.tr(o.label)
        if isinstance(t, Vector):
            bound = min((b for b, _m in t.limits), default=None)
            unit = _UNIT_WORDS.get(t.unit, t.unit)
            return [_number(name, self.tr(f"{o.label}: {c} ({unit})" if unit else f"{o.label}: {c}"), False,
                            -bound if bound else None, bound) for name, c in zip(names, t.components)]
        name = names[0]
        if isinstance(t, Modes):
            return [QgsProcessingParameterEnum(name, self.tr(f"{o.label} (unset: the set-up's; not selected: fixed)"),
                                               list(PARAMETERS), True, None, True)]
        if isinstance(t, PathList):
            return [QgsProcessingParameterMultipleLayers(name, label, QgsProcessing.SourceType.TypeFile, optional=True)]
        if isinstance(t, Crs):
            return [QgsProcessingParameterCrs(name, label, optional=True)]
        if isinstance(t, Path):
            if t.kind == "folder":
                return [QgsProcessingParameterFolderDestination(name, label)]
            if t.kind == "polygons":
                return [QgsProcessingParameterFeatureSource(name, label, [QgsProcessing.SourceType.TypeVectorPolygon],
                                                            optional=True)]
            if o.key == "trajectory" and not self.TRAJECTORY_REQUIRED:
                label = self.tr(f"{o.label} (optional, for per-point accuracies)")
            return [QgsProcessingParameterFile(name, label, extension=t.extension, optional=True)]
        if isinstance(t, Boolean) and not t.nullable:
            return [QgsProcessingParameterBoolean(name, label, optional=True)]
        if isinstance(t, (Choice, Boolean)):
            return [QgsProcessingParameterEnum(name, label, [self.tr(x) for x in t.labels], False, None, True)]
        if isinstance(t, (Number, Integer)):
            unit = _UNIT_WORDS.get(t.unit, t.unit)
            return [_number(name, self.tr(f"{o.label} ({unit})") if unit else label, isinstance(t, Integer),
                            t.lo, t.hi)]
        raise TypeError(f"option {o.key}: no Processing parameter for {type(t).__name__}")

    def init_outputs(self):
        """Add the algorithm's outputs (beyond the OUTPUT folder)."""

    # -- parameters -> config ----------------------------------------------------------
    @staticmethod
    def _given(parameters, name):
        v = parameters.get(name)
        return v is not None and v != "" and v != []

    def overrides(self, parameters, context, base, feedback):
        """Config keys set by the parameters that were given."""
        o = {"command": self.COMMAND}
        for opt in self.options():
            value = self._value(opt, parameters, context, base, o)
            if value is not _NOT_GIVEN:
                put(o, opt.key, value)
        return o

    def _value(self, o, parameters, context, base, given):
        """An option's value from its parameter(s), or _NOT_GIVEN."""
        t, names = o.type, o.processing_names
        if isinstance(t, Vector):
            values = [self.parameterAsDouble(parameters, n, context) if self._given(parameters, n) else None
                      for n in names]
            if all(v is None for v in values):
                return _NOT_GIVEN
            return [b if v is None else v for v, b in zip(values, get(base, o.key) or [0.0] * t.n)]
        name = names[0]
        if isinstance(t, Path) and t.kind == "folder":
            return self.parameterAsString(parameters, name, context)
        if not self._given(parameters, name):
            return _NOT_GIVEN
        if isinstance(t, Modes):
            free = {PARAMETERS[i] for i in self.parameterAsEnums(parameters, name, context)}
            modes = base["estimate"]
            return {n: (modes[n] if isinstance(modes[n], dict) else "free") if n in free else "fixed"
                    for n in PARAMETERS}
        if isinstance(t, PathList):
            return self.parameterAsFileList(parameters, name, context) or _NOT_GIVEN
        if isinstance(t, Crs):
            crs = self.parameterAsCrs(parameters, name, context)
            return (crs.authid() or crs.toWkt()) if crs.isValid() else _NOT_GIVEN
        if isinstance(t, Path) and t.kind == "polygons":
            return self._regions_file(parameters, context, given.get("crs") or base["crs"],
                                      given.get("strips") or base["strips"])
        if isinstance(t, Path):
            return self.parameterAsFile(parameters, name, context)
        if isinstance(t, Boolean) and not t.nullable:
            return self.parameterAsBoolean(parameters, name, context)
        if isinstance(t, (Choice, Boolean)):
            return t.values[self.parameterAsEnum(parameters, name, context)]
        if isinstance(t, Integer):
            return self.parameterAsInt(parameters, name, context)
        return self.parameterAsDouble(parameters, name, context)

    def _regions_file(self, parameters, context, crs_text, strips):
        """The REGIONS features written to a GeoPackage in the strips' CRS (for planes.regions);
        through the thread-safe feature source, as the algorithm may run in a worker thread."""
        from ..core.io import las as lasio

        name = option("planes.regions").processing
        layer = self.parameterAsSource(parameters, name, context)
        if layer is None:
            raise QgsProcessingException(self.invalidSourceError(parameters, name))
        wkt = crs_text or (lasio.read_info(strips[0]).crs_wkt if strips else None)
        return layers.export_regions(layer, QgsProcessingUtils.generateTempFilename("regions.gpkg"),
                                     layers.crs_from_setting(wkt))

    def load_setup(self, parameters, context, feedback):
        """The set-up file (CONFIG) with the parameters given over it, validated."""
        try:
            source = self.parameterAsFile(parameters, self.CONFIG, context) if self._given(parameters, self.CONFIG) \
                else None
            base = load_config(source)
            over = self.overrides(parameters, context, base, feedback)
            return load_config(source, **{k: v for k, v in over.items() if v is not None})
        except StripCalError as exc:
            raise QgsProcessingException(processing_text(exc)) from exc

    def build_config(self, parameters, context, feedback):
        cfg = self.load_setup(parameters, context, feedback)
        if not cfg["strips"]:
            raise QgsProcessingException("STRIPS: give the strips (LAS/LAZ files) or a set-up file that lists them")
        if self.COMMAND in option("trajectory").commands and self.TRAJECTORY_REQUIRED and not cfg["trajectory"]:
            raise QgsProcessingException("TRAJECTORY: give the trajectory file (SBET or ASCII)")
        if self.COMMAND in option("calibration").commands and not cfg["calibration"]:
            raise QgsProcessingException("CALIBRATION: give the calibration.json written by Calibrate strips")
        return cfg

    # -- run -------------------------------------------------------------------------
    def processAlgorithm(self, parameters, context, feedback):  # noqa: N802
        cfg = self.build_config(parameters, context, feedback)
        feedback.pushInfo(f"StripCal {self.COMMAND}: {self.describe(cfg)}")
        try:
            result = pipeline.run(cfg, FeedbackProgress(feedback))
        except Cancelled as exc:
            raise QgsProcessingException(f"{self.COMMAND}: cancelled; no partial output was kept") from exc
        except StripCalError as exc:
            raise QgsProcessingException(f"{self.COMMAND}: {processing_text(exc)}") from exc
        for w in result.get("warnings", []):
            feedback.pushWarning(w)
        for note in result.get("notes", []):     # what happened to the output folder (staging, recovery)
            feedback.pushInfo(note)
        out = {self.OUTPUT: result.get("out", cfg["out"])}
        out.update(self.results(result, cfg, context))
        return out

    def describe(self, cfg):
        """What the run reads and where it writes, for the log."""
        return f"{len(cfg['strips'])} strips -> {cfg['out']}"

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
        from ..workflow.calibration_file import parameter_entry

        for name, key in self.PARAMETER_OUTPUTS.items():
            out[name] = parameter_entry(cal["parameters"], key).get("value")
        out.update(self._qc_outputs(outputs.get("qc", []), context))
        return out


class ApplyAlgorithm(StripCalAlgorithm):
    COMMAND = "apply"
    DISPLAY = "Apply calibration"
    HELP = ("Re-georeferences every point of the strips with a finished calibration (calibration.json of "
            "Calibrate strips): the production step for the other strips of a project. Writes the corrected "
            "LAS/LAZ files into OUTPUT/corrected/.")

    def init_outputs(self):
        self.addOutput(QgsProcessingOutputMultipleLayers("CORRECTED", self.tr("Corrected strips")))

    def results(self, result, cfg, context):
        return {"CORRECTED": result["outputs"]["corrected"]}


class QcAlgorithm(StripCalAlgorithm):
    COMMAND = "qc"
    DISPLAY = "Overlap QC"
    HELP = ("Height differences between every pair of overlapping strips: one GeoTIFF per pair in OUTPUT/qc/ "
            "with its mean, RMS and sigma-MAD (no trajectory needed).")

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
