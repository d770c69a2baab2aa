"""The dock's results: the parameter table with sigmas and t-tests, the summary and the
geometry check's verdict, and the run's layers in the StripCal group (overlap rasters
before/after with one colour scale, the tie planes, corrected clouds), the report one
click away.

A part of :class:`~.dock.StripCalDock` (the Planes and Results tabs)."""

import html
import os

from qgis.core import Qgis
from qgis.PyQt.QtCore import Qt, QUrl
from qgis.PyQt.QtGui import QDesktopServices
from qgis.PyQt.QtWidgets import QTableWidgetItem

from ..core.config import DEFAULT_ESTIMATE
from ..core.errors import StripCalError
from . import layers
from .messages import PARAMETER_LABELS

MAX_WARNINGS_SHOWN = 3
#: what the effective roll is, in its row's tooltip (the label stays short enough for a narrow dock)
EFFECTIVE_ROLL_TIP = ("the bore-sight roll minus the scan-angle offset: with the offset fixed, only their "
                      "difference is determined")
#: a warning longer than this is cut at a word in the summary (whole in its tooltip and the Log tab)
MAX_WARNING_CHARS = 160
QC_GROUPS = {"before": "Overlap dz before calibration", "after": "Overlap dz after calibration"}


def short_warning(text, limit=MAX_WARNING_CHARS):
    """``text`` cut at the last word boundary before ``limit`` characters, with an ellipsis."""
    if len(text) <= limit:
        return text
    cut = text.rfind(" ", 0, limit)
    return text[:cut if cut > 0 else limit].rstrip(" ,;:(") + " …"


def result_label(key):
    """A calibration.json parameter key (e.g. boresight_roll_deg) -> (label, unit, factor)."""
    if key == "boresight_roll_effective_deg":   # only roll - scan-angle offset is determined (EFFECTIVE_ROLL_TIP)
        return "Effective bore-sight roll", "°", 1.0
    for suffix, unit in (("_deg", "°"), ("_m", "m")):
        if key.endswith(suffix):
            base = key[: -len(suffix)]
            return PARAMETER_LABELS.get(base, (base.replace("_", " "), unit))[0], unit, 1.0
    if key == "range_scale":
        return "Range scale", "ppm", 1e6
    return key.replace("_", " "), "", 1.0


def format_value(value, unit):
    if value is None:
        return "–"
    digits = {"°": 5, "m": 4, "ppm": 1}.get(unit, 6)
    return f"{value:+.{digits}f} {unit}".rstrip()


def fixed_reason(reason, mode=None, default=None):
    """Why a parameter was held fixed, in the Estimate tab's words (a default is not the user's)."""
    if not reason:
        return "held at its a priori value"
    if reason.startswith("fixed by the user"):
        who = "fixed by default (Estimate tab)" if mode == default == "fixed" else "fixed on the Estimate tab"
        return who + reason[len("fixed by the user"):]
    return reason


def control_line(cal):
    """The weighted control after the adjustment in a line: how many planes and points, their
    offsets from the strips (cm) and the largest in their own sigmas; "" without control."""
    checks = [p["control"] for p in (cal.get("adjustment") or {}).get("planes", []) if p.get("control")]
    if not checks:
        return ""
    n_points = sum(bool(c.get("point")) for c in checks)
    kinds = [f"{n} control {word}{'' if n == 1 else 's'}"
             for n, word in ((len(checks) - n_points, "plane"), (n_points, "point")) if n]
    off = [100.0 * c["offset_m"] for c in checks]
    worst = max(abs(c["offset_sigmas"]) for c in checks)
    return (f"{' and '.join(kinds)}: the strips {min(off):+.1f} to {max(off):+.1f} cm from them, "
            f"at most {worst:.1f} σ")


class ResultsPart:
    """Results tab, verdict and result layers."""

    def show_planes(self, result):
        """The planes found (layer coloured by sigma0) and the geometry check's verdict."""
        gc = result.get("geometry_check") or {}
        self.show_verdict(gc, result.get("n_planes"))
        if result.get("path"):
            self._add_planes(result["path"], "Tie planes (check)")
        self.tabs.setCurrentWidget(self.tabPlanes)

    def show_verdict(self, gc, n_planes=None):
        lines = []
        if n_planes is not None:
            lines.append(f"<b>{n_planes} tie planes.</b>")
        if gc.get("verdict"):
            lines.append(html.escape(gc["verdict"]))
        lines += [f"⚠ {html.escape(w)}" for w in gc.get("warnings", [])]
        self.verdictLabel.setText("<br>".join(lines) or "No geometry check in the result.")

    def _add_planes(self, path, name):
        try:
            lyr = layers.planes_layer(path, name)
        except StripCalError as exc:
            self.log(str(exc))
            return None
        return layers.add_layer(lyr, "planes")

    def show_results(self, result):
        """Fill the results tab from a calibrate result."""
        self._result = result
        cal = result.get("calibration", {})
        params = cal.get("parameters", {})
        t = self.resultsTable
        t.setRowCount(len(params))
        for row, (key, p) in enumerate(params.items()):
            label, unit, factor = result_label(key)
            value = p.get("value")
            value = None if value is None else value * factor
            sigma = p.get("sigma")
            if p.get("fixed"):
                sigma_text, test = "fixed", "–"
                base = key.rsplit("_", 1)[0] if key.endswith(("_deg", "_m")) else key
                mode = ((result.get("calibration") or {}).get("config") or {}).get("estimate", {}).get(base)
                tip = fixed_reason(p.get("reason"), mode, DEFAULT_ESTIMATE.get(base))
            else:
                sigma_text = format_value(None if sigma is None else sigma * factor, unit).lstrip("+")
                tval, sig = p.get("t"), p.get("significant")
                test = ("" if tval is None else f"{tval:.1f}") + (" ✓" if sig else "")
                tip = ("" if tval is None else f"t = {tval:.2f}: ") + (
                    "significantly different from the a priori value" if sig else
                    "not significantly different from the a priori value" if sig is not None else "")
            if key == "boresight_roll_effective_deg":
                tip = EFFECTIVE_ROLL_TIP + (f"; {tip}" if tip else "")
            cells = (label, format_value(value, unit), sigma_text, test)
            for col, text in enumerate(cells):
                item = QTableWidgetItem(text)
                item.setToolTip(tip)
                if col > 0:
                    item.setTextAlignment(Qt.AlignmentFlag.AlignRight | Qt.AlignmentFlag.AlignVCenter)
                t.setItem(row, col, item)
        t.resizeColumnsToContents()
        parts = []
        if "sigma0" in cal:
            parts.append(f"σ0 = {cal['sigma0']:.3f}")
        if "n_planes" in cal:
            parts.append(f"{cal['n_planes']} planes")
        if "n_points" in cal:
            parts.append(f"{cal['n_points']:,} points")
        if "converged" in cal:
            parts.append("converged" if cal["converged"] else "<b>NOT converged</b>")
        self._summary_parts = [x.replace("<b>", "").replace("</b>", "") for x in parts
                               if not x.endswith(" points")]
        text = ", ".join(parts)
        control = control_line(cal)
        if control:
            text += "<br>" + html.escape(control)
        warnings = result.get("warnings", [])
        if warnings:
            shown = warnings[:MAX_WARNINGS_SHOWN]
            more = len(warnings) - len(shown)
            text += "<br>" + "<br>".join(f"⚠ {html.escape(short_warning(w))}" for w in shown)
            if more:
                text += f"<br>… and {more} more warnings (all in full: the tooltip, the Log tab, the report)"
            elif any(short_warning(w) != w for w in shown):
                text += "<br>(in full: the tooltip, the Log tab, the report)"
            for w in warnings:
                self.log(f"warning: {w}")
        for note in result.get("notes", []):     # what happened to the output folder (staging, recovery)
            self.log(note)
        self.summaryLabel.setText(text)
        self.summaryLabel.setToolTip("\n\n".join(warnings))
        if cal.get("geometry_check"):
            self.show_verdict(cal["geometry_check"], cal.get("n_planes"))
        outputs = result.get("outputs", {})
        self.openReportButton.setEnabled(bool(outputs.get("report")))
        self.openFolderButton.setEnabled(bool(result.get("out")))
        self.loadQcButton.setEnabled(bool(outputs.get("qc")))
        self.loadPlanesButton.setEnabled(bool(outputs.get("planes")))
        self.loadCorrectedButton.setEnabled(bool(outputs.get("corrected")))
        if outputs.get("corrected") and layers.point_cloud_provider() is None:
            self.pointCloudNote.setText(layers.no_point_cloud_message(
                os.path.dirname(outputs["corrected"][0])))
        self.tabs.setCurrentWidget(self.tabResults)
        self.log(f"calibration finished: {', '.join(parts)}; report {outputs.get('report')}".replace("<b>", "")
                 .replace("</b>", ""))

    def summary_line(self):
        """The last calibration in a few words (σ0, planes, points, convergence)."""
        return ", ".join(getattr(self, "_summary_parts", [])) or "no results"

    def add_run_layers(self):
        """A finished run's layers into the StripCal group: overlap rasters (before/after),
        tie planes and, where QGIS reads point clouds, the corrected strips."""
        added = list(self.load_qc_layers())
        planes = self.load_planes_layer()
        if planes is not None:
            added.append(planes)
        if layers.point_cloud_provider() is not None:
            added += self.load_corrected_layers()
        layers.group().setExpanded(True)
        return added

    # ------------------------------------------------------------------ result buttons
    def _outputs(self):
        return (self._result or {}).get("outputs", {})

    def open_report(self):
        path = self._outputs().get("report")
        if path:
            QDesktopServices.openUrl(QUrl.fromLocalFile(path))

    def open_folder(self):
        if self._result and self._result.get("out"):
            QDesktopServices.openUrl(QUrl.fromLocalFile(self._result["out"]))

    def load_qc_layers(self):
        """Before/after height-difference rasters, each pair's two on one symmetric diverging
        ramp (the report's: from the pair's typical "before" differences, so a few centimetres
        show even where another pair differs by decimetres)."""
        pairs = [q for q in self._outputs().get("qc", []) if q.get("before") or q.get("after")]
        if not pairs:
            return []
        limits = {tuple(q["pair"]): layers.symmetric_limit([q["before"]] if q.get("before") else [q["after"]])
                  for q in pairs}
        layers.remove_role("qc")
        added = []
        for k in ("before", "after"):  # one sub-group each, "after" on top: one checkbox compares
            for q in reversed(pairs):
                if q.get(k):
                    a, b = q["pair"]
                    limit = limits[tuple(q["pair"])]
                    lyr = layers.difference_layer(q[k], f"dz {k} {a} / {b} (±{100 * limit:g} cm)", limit)
                    added.append(layers.add_layer(lyr, "qc", subgroup=QC_GROUPS[k], replace=False))
                    layers.group().findLayer(lyr.id()).setExpanded(False)
        self.log("overlap rasters: colour limits " + ", ".join(f"{a}/{b} ±{100 * v:g} cm"
                                                                for (a, b), v in limits.items()))
        return added

    def load_planes_layer(self):
        path = self._outputs().get("planes")
        return self._add_planes(path, "Tie planes") if path else None

    def load_corrected_layers(self):
        paths = self._outputs().get("corrected", [])
        if layers.point_cloud_provider() is None:
            msg = layers.no_point_cloud_message(os.path.dirname(paths[0]) if paths else "")
            self.pointCloudNote.setText(msg)
            self.message(msg, Qgis.MessageLevel.Info)
            return []
        layers.remove_role("corrected")
        added = [layers.add_layer(layers.point_cloud_layer(p), "corrected", replace=False) for p in paths]
        return added
