"""Runs from the dock: what stops a run now (the status line's readiness), the footprint
preview, Detect planes / Run calibration as background tasks with progress and Cancel, and
their outcome (results on the map, or one sentence saying what went wrong).

A part of :class:`~.dock.StripCalDock`."""

import os

from qgis.core import Qgis, QgsCoordinateTransform, QgsProject, QgsRectangle
from qgis.PyQt import sip
from qgis.PyQt.QtCore import QTimer

from ..core.errors import StripCalError
from ..workflow import pipeline
from . import installer, layers
from .messages import OperatorMessage, operator_message, option_words
from .task import StripCalTask, start


#: what a calibration writes that a new one must not silently replace (calibrate.run refuses them too)
RESULT_FILES = ("calibration.json", "report.pdf", "planes.gpkg")


class RunsPart:
    """Preview, runs and the readiness of the set-up."""

    _preview_problem = None  # why the footprints of the chosen strips could not be drawn

    # ------------------------------------------------------------------ readiness
    def readiness(self, command="calibrate"):
        """The first thing that stops a run of ``command`` now (an OperatorMessage), or None."""
        missing = installer.missing_packages()
        if missing:
            return OperatorMessage(f"StripCal needs the Python packages {', '.join(missing)}: click "
                                   "“Install packages” at the top of the dock.")
        try:
            cfg = self.config(command)
        except StripCalError as exc:
            return operator_message(exc, tab_of=self.tab_of)
        if not cfg["strips"]:
            return OperatorMessage("Add the strips: the LAS/LAZ files of the flight (Data tab: Add…, From layers, "
                                   "or drop them on the list).")
        gone = [os.path.basename(p) for p in cfg["strips"] if not os.path.isfile(p)]
        if gone:
            return OperatorMessage(f"{len(gone)} strip file{'s' if len(gone) > 1 else ''} not found "
                                   f"({', '.join(gone[:3])}{' …' if len(gone) > 3 else ''}): remove "
                                   f"{'them' if len(gone) > 1 else 'it'} or add the files again (Data tab).")
        if self._preview_problem:  # the strips' footprints could not be read: the run would fail the same way
            return OperatorMessage(self._preview_problem)
        if command == "calibrate":
            if not cfg["trajectory"]:
                return OperatorMessage("Choose the trajectory file of the flight, SBET or ASCII (Data tab).")
            if not os.path.isfile(cfg["trajectory"]):
                return OperatorMessage(f"The trajectory file {cfg['trajectory']} does not exist: choose it again "
                                       "(Data tab).")
        if not cfg["out"]:
            return OperatorMessage("Choose the output folder (Data tab): a folder outside the folders of the inputs.")
        if command == "calibrate" and not cfg["overwrite"]:
            held = [f for f in RESULT_FILES if os.path.exists(os.path.join(cfg["out"], f))]
            if held:
                return OperatorMessage(f"The output folder {cfg['out']} already holds the results of an earlier run "
                                       f"({', '.join(held)}): tick {option_words('overwrite', self.tab_of)} or choose another "
                                       "output folder.")
        problem = self.regions_problem(cfg)
        if problem:
            return OperatorMessage(problem)
        control = cfg["planes"]["control"]
        if control and not os.path.isfile(control):
            return OperatorMessage(f"The control file {control} does not exist: choose it again or untick "
                                   f"{option_words('planes.control', self.tab_of)}.")
        return None

    def ready_text(self):
        strips = self.strips()
        traj = os.path.basename(self.trajectoryFile.filePath())
        return (f"Ready: {len(strips)} strip{'s' if len(strips) != 1 else ''}, trajectory {traj}; results go to "
                f"{self.outFolder.filePath()}.")

    # ------------------------------------------------------------------ preview
    def update_preview(self):
        """Footprints and flight lines of the chosen strips (background task, once the dock shows)."""
        if installer.missing_packages():
            return
        if not self.isVisible():
            self._preview_on_show = True
            return
        self._preview_on_show = False
        if self._preview_task is not None:
            self._preview_pending = True
            return
        try:
            cfg = self.config("check")
        except StripCalError as exc:  # the status line says what is wrong; the strips still show
            self.log(f"footprints: {operator_message(exc, tab_of=self.tab_of).text}")
            return
        if not cfg["strips"] or not all(os.path.isfile(p) for p in cfg["strips"]):
            self._preview_problem = None
            layers.remove_role("footprints")
            layers.remove_role("flight_lines")
            return
        self._preview_problem = None
        self._preview_task = StripCalTask(cfg, self._preview_finished, job=pipeline.preview,
                                          description="StripCal footprints")
        start(self._preview_task)

    def _preview_finished(self, task):
        if sip.isdeleted(self):
            return
        self._preview_task = None
        if task.error is not None and not task.cancelled:
            self._preview_problem = operator_message(task.error, tab_of=self.tab_of).text
            self.log(f"footprints: {self._preview_problem}")
            self.refresh_status()
        elif task.result is not None:
            self.show_preview(task.result)
            for w in task.result.get("warnings", []):
                self.log(f"footprints: {w}")
        if self._preview_pending:
            self._preview_pending = False
            self.update_preview()

    def showEvent(self, event):  # noqa: N802
        super().showEvent(event)
        if self._preview_on_show:
            self._preview_timer.start()

    def show_preview(self, preview):
        """Draw a ``pipeline.preview()`` result and zoom to it."""
        crs = layers.crs_from_wkt(preview.get("crs_wkt"))
        if crs.isValid():
            self._strip_crs = crs
        fp = layers.add_layer(layers.footprints_layer(preview), "footprints")
        layers.add_layer(layers.flight_lines_layer(preview), "flight_lines")
        project = QgsProject.instance()
        canvas = self.iface.mapCanvas()
        others = [lyr for lyr in project.mapLayers().values() if not lyr.customProperty(layers.ROLE)]
        if crs.isValid() and (not project.crs().isValid() or not others):
            project.setCrs(crs)
            canvas.setDestinationCrs(crs)
        extent = QgsRectangle(fp.extent())
        if not extent.isEmpty():
            if fp.crs().isValid() and canvas.mapSettings().destinationCrs().isValid():
                extent = QgsCoordinateTransform(fp.crs(), canvas.mapSettings().destinationCrs(),
                                                project).transformBoundingBox(extent)
            extent.scale(1.1)
            canvas.setExtent(extent)
            canvas.refresh()

    # ------------------------------------------------------------------ runs
    def detect_planes(self):
        return self._start("planes")

    def run_calibration(self):
        return self._start("calibrate")

    def _start(self, command):
        """Check, write the regions file and start the task; returns it (None on a bad set-up)."""
        if self._task is not None:
            return None
        problem = self.readiness(command)
        if problem is not None:
            action = ("Install packages", self.install_packages) if installer.missing_packages() else None
            self.error(problem, action=action)
            return None
        try:
            cfg = self.prepare(self.config(command))
        except (StripCalError, OSError) as exc:
            self.error(exc)
            return None
        if command == "planes":
            layers.remove_role("planes")  # release the GeoPackage it is about to replace
            cfg["out"] = os.path.join(cfg["out"], "planes_check")
            cfg["overwrite"] = True
        self.save_settings()
        self.log(f"{command}: {len(cfg['strips'])} strips -> {cfg['out']}")
        task = StripCalTask(cfg, self._task_finished)
        task.progressChanged.connect(lambda v: self.progressBar.setValue(int(v)))
        task.status.connect(self._task_status)
        task.logged.connect(self.log)
        self._task = task
        self._run_outcome = None
        self._set_running(True)
        self.set_status(f"{command}: starting…")
        start(task)
        return task

    def _task_status(self, text):
        self.set_status(text)
        self.log(text)

    def cancel(self):
        if self._task is not None:
            self._task.cancel()
            self.set_status("cancelling…")

    def _set_running(self, running):
        self.runButton.setEnabled(not running)
        self.detectPlanesButton.setEnabled(not running)
        self.cancelButton.setEnabled(running)
        if running:
            self.progressBar.setValue(0)

    def _task_finished(self, task):
        if sip.isdeleted(self):
            return
        self._task = None
        self._set_running(False)
        command = task.config["command"]
        if task.cancelled:
            self.progressBar.setValue(0)
            self.set_run_outcome(f"{command} cancelled")
            self.log(f"{command}: {task.message}")
            self.message(f"{command}: {task.message}", Qgis.MessageLevel.Warning)
        elif task.error is not None:
            self.progressBar.setValue(0)
            msg = self.error(task.error, command=command, details=task.details)
            if msg.bug:
                self.log("the details (traceback) are in QGIS's log panel, tab StripCal")
        else:
            self.progressBar.setValue(100)
            if command == "planes":
                self.show_planes(task.result)
                self.set_run_outcome(f"{command} finished")
            else:
                self.show_results(task.result)
                self.add_run_layers()
                self.set_run_outcome(f"{command} finished")
                report = (task.result.get("outputs") or {}).get("report")
                if report:  # after QGIS's own "Task complete", so that this one is on top
                    QTimer.singleShot(300, lambda: self.message(
                        f"Calibration finished: {self.summary_line()}.", Qgis.MessageLevel.Success,
                        action=("Open report", self.open_report)))
