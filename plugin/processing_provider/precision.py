"""Processing algorithm: Range and scan-angle precision (the seed's laboratory test, issue 19)."""

from qgis.core import (
    QgsProcessingException,
    QgsProcessingOutputFile,
    QgsProcessingOutputNumber,
    QgsProcessingOutputString,
    QgsProcessingUtils,
)

from ..core.options import option
from ..gui import layers
from .algorithms import _NOT_GIVEN, StripCalAlgorithm


class PrecisionAlgorithm(StripCalAlgorithm):
    COMMAND = "precision"
    DISPLAY = "Range and scan-angle precision"
    HELP = ("The seed's laboratory test: the scanner's mirror fixed, repeated measurements of fixed targets. Per "
            "target the maximum, minimum, mean and standard deviation of range and scan angle (with sigma-MAD and "
            "outliers), the means over targets, STD_R against range and intensity, the comparison with the "
            "specified precision and what follows for the calibration. Input: observation CSVs (header: time, "
            "range_m, scan_angle_deg, optional intensity and target), a table of per-target results, or LAS/LAZ "
            "static scans with the trajectory and the scanner's mounting. Writes OUTPUT/precision.json, "
            "precision_report.pdf and precision_setup.json (the calibration's a priori sigmas).")

    def group(self):
        return self.tr("Sensor tests")

    def groupId(self):  # noqa: N802
        return "sensor_tests"

    def init_outputs(self):
        self.addOutput(QgsProcessingOutputFile("PRECISION", self.tr("Precision per target (JSON)")))
        self.addOutput(QgsProcessingOutputFile("REPORT", self.tr("Report (PDF)")))
        self.addOutput(QgsProcessingOutputFile("SETUP_FRAGMENT",
                                               self.tr("Set-up fragment: the a priori sigmas (JSON)")))
        self.addOutput(QgsProcessingOutputNumber("MEAN_RANGE_STD_M", self.tr("Mean STD_R (m)")))
        self.addOutput(QgsProcessingOutputNumber("MEAN_ANGLE_STD_DEG", self.tr("Mean STD_A (degrees)")))
        self.addOutput(QgsProcessingOutputString("CONCLUSION", self.tr("What follows for the calibration")))
        self.addOutput(QgsProcessingOutputString("WARNINGS", self.tr("Warnings")))

    def _value(self, o, parameters, context, base, given):
        if o.key == "precision.polygons":
            return self._polygons_file(parameters, context, given, base)
        return super()._value(o, parameters, context, base, given)

    def _polygons_file(self, parameters, context, given, base):
        """The target polygons written to a GeoPackage in the LAS inputs' CRS (or the CRS given)."""
        from ..core.io import las as lasio

        name = option("precision.polygons").processing
        if not self._given(parameters, name):
            return _NOT_GIVEN
        layer = self.parameterAsSource(parameters, name, context)
        if layer is None:
            raise QgsProcessingException(self.invalidSourceError(parameters, name))
        inputs = (given.get("precision") or {}).get("inputs") or base["precision"]["inputs"]
        las = [p for p in inputs if p.lower().endswith((".las", ".laz"))]
        wkt = given.get("crs") or base["crs"] or (lasio.read_info(las[0]).crs_wkt if las else None)
        return layers.export_regions(layer, QgsProcessingUtils.generateTempFilename("targets.gpkg"),
                                     layers.crs_from_setting(wkt), names=True)

    def build_config(self, parameters, context, feedback):
        cfg = self.load_setup(parameters, context, feedback)
        if not cfg["precision"]["inputs"]:
            raise QgsProcessingException("INPUT: give the observation files (CSV, a table of per-target results, or "
                                         "LAS/LAZ static scans) or a set-up file that lists them")
        las = [p for p in cfg["precision"]["inputs"] if p.lower().endswith((".las", ".laz"))]
        if las and not cfg["trajectory"]:
            raise QgsProcessingException("TRAJECTORY: LAS/LAZ inputs need the trajectory (SBET or ASCII) to "
                                         "reconstruct range and scan angle")
        return cfg

    def describe(self, cfg):
        return f"{len(cfg['precision']['inputs'])} input file(s) -> {cfg['out']}"

    def results(self, result, cfg, context):
        doc, outputs = result["precision"], result["outputs"]
        c = doc["conclusion"]
        return {"PRECISION": outputs["json"], "REPORT": outputs["report"], "SETUP_FRAGMENT": outputs["setup_fragment"],
                "MEAN_RANGE_STD_M": doc["mean_range_std_m"], "MEAN_ANGLE_STD_DEG": doc["mean_angle_std_deg"],
                "CONCLUSION": "\n".join([c["range"], c["scan_angle"], *c["dependence"]]),
                "WARNINGS": "\n".join(result.get("warnings", []))}
