"""The Python packages StripCal needs beyond QGIS (laspy, lazrs), installed from the dock with
pip ``--target`` into a folder of the plugin in the QGIS profile, put on ``sys.path`` at plugin
start (docs/ARCHITECTURE.md, "The QGIS dock"; README, "In QGIS")."""

import importlib
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import urllib.parse
import urllib.request
from dataclasses import dataclass, field

#: (module, pip requirement) StripCal cannot run without
REQUIRED = (("laspy", "laspy>=2.4,<3"), ("lazrs", "lazrs>=0.5,<1"), ("scipy", "scipy"))
#: (module, pip requirement) that make it faster or read more when present, installed with the
#: required ones: numba (the correction's compiled kernel; llvmlite is its compiler, listed because
#: pip runs with --no-deps) and laszip (LASzip 1.x point-wise LAZ, which lazrs cannot decode)
OPTIONAL = (("numba", "numba"), ("llvmlite", "llvmlite"), ("laszip", "laszip"))
#: modules QGIS itself must bring (a numpy from pip would not match QGIS's GDAL)
FROM_QGIS = ("numpy",)

PIP_WHEEL_INDEX = "https://pypi.org/pypi/pip/json"


def packages_dir(profile_dir):
    """The plugin's own package folder in a QGIS profile, one per Python version (the
    compiled wheels, lazrs, are built for one)."""
    v = sys.version_info
    return os.path.join(profile_dir, "stripcal", f"python{v[0]}.{v[1]}")


def activate(folder):
    """Put the package folder on sys.path (first, so a broken older copy elsewhere loses)."""
    if folder and os.path.isdir(folder) and folder not in sys.path:
        sys.path.insert(0, folder)
    importlib.invalidate_caches()


def missing_packages(include_optional=False):
    """pip requirements of the packages QGIS's Python cannot import (numpy is QGIS's: not listed)."""
    wanted = REQUIRED + (OPTIONAL if include_optional else ())
    return [pip.split(">")[0].split("=")[0].split("<")[0] for module, pip in wanted
            if importlib.util.find_spec(module) is None]


#: (numpy below this version, the SciPy releases that still run with it): --no-deps does not check
SCIPY_FOR_NUMPY = (((1, 23, 5), "scipy>=1.9,<1.12"), ((1, 25, 2), "scipy>=1.10,<1.16"))


def _version(text):
    return tuple(int(x) for x in re.findall(r"\d+", text)[:3])


def requirements(names):
    """pip requirements for ``names``; SciPy pinned to a release that runs with QGIS's numpy."""
    table = dict((pip.split(">")[0].split("=")[0].split("<")[0], pip) for _m, pip in REQUIRED + OPTIONAL)
    try:
        from importlib import metadata

        numpy = _version(metadata.version("numpy"))
    except Exception:  # noqa: BLE001 - no numpy metadata: leave SciPy unpinned
        numpy = None
    for below, spec in SCIPY_FOR_NUMPY:
        if numpy is not None and numpy < below:
            table["scipy"] = spec
            break
    return [table.get(n, n) for n in names]


def python_candidates():
    """Paths that may be QGIS's own Python interpreter, most likely first."""
    v = f"{sys.version_info[0]}.{sys.version_info[1]}"
    exe = sys.executable or ""
    here = os.path.dirname(exe)
    out = []
    if os.path.basename(exe).lower().startswith("python"):
        out.append(exe)
    for prefix in dict.fromkeys((sys.exec_prefix, sys.base_exec_prefix)):
        if os.name == "nt":
            out.append(os.path.join(prefix, "python.exe"))
        else:
            out += [os.path.join(prefix, "bin", f"python{v}"), os.path.join(prefix, "bin", "python3")]
    if os.name == "nt":
        out += [os.path.join(here, "python3.exe"), os.path.join(here, "python.exe")]
    else:  # macOS QGIS.app/Contents/MacOS/bin/python3
        out += [os.path.join(here, "bin", f"python{v}"), os.path.join(here, "bin", "python3")]
        out += [shutil.which(f"python{v}") or "", shutil.which("python3") or ""]
    return [p for p in dict.fromkeys(out) if p and os.path.isfile(p)]


def _run_quiet(cmd, timeout=60):
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=_pip_env(),
                              **_no_window())
    except (OSError, subprocess.SubprocessError):
        return None


def _no_window():
    return {"creationflags": 0x08000000} if os.name == "nt" else {}  # CREATE_NO_WINDOW


def _pip_env():
    env = dict(os.environ)
    for k in ("PIP_REQUIRE_VIRTUALENV", "PIP_USER", "PIP_TARGET", "PIP_PREFIX"):
        env.pop(k, None)
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    return env


def find_python():
    """(interpreter, has_pip) of the interpreter of this very Python version, or (None, False)."""
    want = f"{sys.version_info[0]}.{sys.version_info[1]}"
    for cand in python_candidates():
        r = _run_quiet([cand, "-c", "import sys; print('%d.%d' % sys.version_info[:2])"])
        if r is None or r.returncode != 0 or r.stdout.strip() != want:
            continue
        pip = _run_quiet([cand, "-m", "pip", "--version"])
        return cand, bool(pip is not None and pip.returncode == 0)
    return None, False


def fetch_pip_wheel(folder):
    """pip's own wheel from PyPI (for a Python without pip); returns its path."""
    with urllib.request.urlopen(PIP_WHEEL_INDEX, timeout=60) as fh:  # noqa: S310 - fixed https URL
        info = json.load(fh)
    url = urllib.parse.urljoin(PIP_WHEEL_INDEX, next(u["url"] for u in info["urls"]
                                                     if u["filename"].endswith("-py3-none-any.whl")))
    path = os.path.join(folder, url.rsplit("/", 1)[-1])
    with urllib.request.urlopen(url, timeout=120) as src, open(path, "wb") as dst:  # noqa: S310
        shutil.copyfileobj(src, dst)
    return path


def pip_command(python, target, names, pip_wheel=None):
    """The pip command line that installs ``names`` into ``target``."""
    runner = [python, os.path.join(pip_wheel, "pip")] if pip_wheel else [python, "-m", "pip"]
    return runner + ["install", "--target", target, "--no-deps", "--only-binary", ":all:", "--upgrade",
                     "--no-input", "--progress-bar", "off", *requirements(names)]


@dataclass
class InstallResult:
    """What an installation did: ``ok``, ``installed`` ("laspy 2.7.0"...), ``target`` folder,
    ``message`` (one sentence for the operator) and pip's ``output``."""

    ok: bool
    target: str
    installed: list = field(default_factory=list)
    message: str = ""
    output: str = ""


_STEP = re.compile(r"^(Collecting|Downloading|Installing collected packages|Successfully installed)\b")


def install(names, target, on_line=None, is_cancelled=None):
    """Install the pip packages ``names`` into ``target``; ``on_line(fraction, line)`` follows
    pip's output, ``is_cancelled()`` stops it. Returns an InstallResult (never raises)."""
    on_line = on_line or (lambda f, s: None)
    is_cancelled = is_cancelled or (lambda: False)
    python, has_pip = find_python()
    if python is None:
        return InstallResult(False, target, message=(
            f"QGIS's Python {sys.version_info[0]}.{sys.version_info[1]} was not found as a program beside QGIS "
            f"(looked in {sys.exec_prefix}); install {', '.join(names)} by hand: see the README, section "
            "“Installing the Python packages”."))
    lines = []
    tmp = tempfile.mkdtemp(prefix="stripcal-pip-")
    try:
        wheel = None
        if not has_pip:
            on_line(0.05, "this Python has no pip: fetching pip from PyPI")
            try:
                wheel = fetch_pip_wheel(tmp)
            except (OSError, ValueError, StopIteration) as exc:
                return InstallResult(False, target, message=(
                    f"{python} has no pip and pip could not be fetched from PyPI ({exc}); on Debian/Ubuntu install "
                    "it with “sudo apt install python3-pip”, then click “Install packages” again."))
        os.makedirs(target, exist_ok=True)
        cmd = pip_command(python, target, names, wheel)
        lines.append("$ " + " ".join(cmd))
        steps = 2 * len(names) + 2
        done = 0
        try:
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                    env=_pip_env(), **_no_window())
        except OSError as exc:
            return InstallResult(False, target, message=f"pip could not be started ({exc}).")
        for line in proc.stdout:
            line = line.rstrip()
            lines.append(line)
            if _STEP.match(line):
                done += 1
            on_line(min(0.95, 0.1 + 0.85 * done / steps), line)
            if is_cancelled():
                proc.terminate()
                proc.wait(30)
                return InstallResult(False, target, message="Installation cancelled.", output="\n".join(lines))
        code = proc.wait()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    output = "\n".join(lines)
    if code != 0:
        last = next((ln for ln in reversed(lines) if ln.startswith("ERROR")), lines[-1] if lines else "")
        return InstallResult(False, target, message=(
            f"pip could not install {', '.join(names)}: {last.replace('ERROR: ', '')} (the whole output is in the "
            "Log tab); check the internet connection or install them by hand (README)."), output=output)
    done_line = next((ln for ln in lines if ln.startswith("Successfully installed")), "")
    installed = [re.sub(r"-(?=\d)", " ", p, count=1) for p in done_line.split()[2:]]
    activate(target)
    still = [n for n in names if n in missing_packages(include_optional=True)]
    if still:
        return InstallResult(False, target, installed, message=(
            f"pip installed {', '.join(installed) or 'nothing'} into {target} but {', '.join(still)} still cannot "
            "be imported: restart QGIS and try again."), output=output)
    return InstallResult(True, target, installed, message=(
        f"Installed {' and '.join(installed)}: StripCal is ready."), output=output)


# --- in QGIS: the task and the dock's button -----------------------------------------------
def profile_packages_dir():
    from qgis.core import QgsApplication

    return packages_dir(QgsApplication.qgisSettingsDirPath())


def install_with_optional(names, target, on_line=None, is_cancelled=None):
    """Install the required ``names``, then, best effort, the OPTIONAL packages still missing
    (a platform without their wheels keeps StripCal working, a little slower: the message says so)."""
    result = install(names, target, on_line, is_cancelled)
    extra = [n for n in missing_packages(include_optional=True) if n not in names]
    if not result.ok or not extra:
        return result
    more = install(extra, target, None, is_cancelled)
    if more.ok:
        result.installed += more.installed
        result.message = f"Installed {' and '.join(result.installed)}: StripCal is ready."
    else:
        result.message += (f" The optional {', '.join(extra)} could not be installed ({more.message}): StripCal "
                           "works without them (the correction runs a little slower).")
    result.output += "\n" + more.output
    return result


def install_task(names, on_finished):
    """A QgsTask that installs ``names`` (and the optional packages: install_with_optional) into
    the profile's package folder; ``on_finished(result)`` is called on the main thread with the
    InstallResult."""
    from qgis.core import QgsTask

    class InstallTask(QgsTask):
        def __init__(self):
            super().__init__(f"StripCal: installing {', '.join(names)}", QgsTask.Flag.CanCancel)
            self.result = None
            self.target = profile_packages_dir()

        def run(self):
            self.result = install_with_optional(names, self.target, on_line=lambda f, _line: self.setProgress(100.0 * f),
                                  is_cancelled=self.isCanceled)
            return self.result.ok

        def finished(self, _ok):
            on_finished(self.result or InstallResult(False, self.target, message="Installation cancelled."))

    return InstallTask()


class InstallerPart:
    """The dock's “Install packages” strip, shown while a required package is missing."""

    _install_task = None

    def update_install_strip(self):
        missing = missing_packages()
        self.installFrame.setVisible(bool(missing))
        if missing:
            self.installLabel.setText(f"StripCal needs the Python packages <b>{', '.join(missing)}</b>, which this "
                                      "QGIS does not have yet.")
        return missing

    def install_packages(self):
        """Install the missing packages in the background (progress in the dock and the task bar)."""
        from .task import RUNNING

        missing = missing_packages()
        if not missing or self._install_task is not None:
            return self._install_task
        self.installButton.setEnabled(False)
        self.installButton.setText("Installing…")
        self.set_status(f"Installing {', '.join(missing)} with pip…")
        self.log(f"installing {', '.join(missing)} into {profile_packages_dir()}")
        task = install_task(missing, self._install_finished)
        task.progressChanged.connect(lambda v: self.progressBar.setValue(int(v)))
        self._install_task = task
        RUNNING.add(task)
        from qgis.core import QgsApplication

        QgsApplication.taskManager().addTask(task)
        return task

    def _install_finished(self, result):
        from qgis.core import Qgis
        from qgis.PyQt import sip

        from .task import RUNNING

        RUNNING.discard(self._install_task)
        self._install_task = None
        if sip.isdeleted(self):
            return
        self.installButton.setEnabled(True)
        self.installButton.setText("Install packages")
        for line in result.output.splitlines():
            self.log(f"pip: {line}")
        self.progressBar.setValue(100 if result.ok else 0)
        if result.ok:
            self.log(f"{result.message} (in {result.target}, put on Python's path at every start)")
            from qgis.PyQt.QtCore import QTimer

            # after QGIS's own "Task complete", so that this one is on top
            QTimer.singleShot(300, lambda: self.message(result.message, Qgis.MessageLevel.Success))
            self.update_install_strip()
            self._run_outcome = None
            self.refresh_status()
            self._preview_timer.start()
        else:
            self.error(result.message, action=("Try again", self.install_packages))
        self.install_result = result
