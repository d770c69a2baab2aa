"""Where the set-up persists: QgsSettings (per user, absolute paths), the QGIS project (paths
as the project stores its layers', relative by default) and set-up files (paths relative to
the file where they lie below its folder; the drawn regions always).

All hold the same JSON as a set-up file written by ``core.config.save_config``.
"""

import copy
import json
import os

from qgis.core import QgsProject, QgsSettings

from ..core.config import load_config
from ..core.errors import StripCalError

PREFIX = "StripCal/"
PROJECT_SCOPE = "StripCal"
PROJECT_KEY = "/setup"


class Settings:
    """Per-user settings of the plugin (QgsSettings under ``StripCal/``)."""

    def __init__(self, settings=None):
        self._s = settings or QgsSettings()

    def value(self, key, default=None, type_=None):
        if type_ is None:
            return self._s.value(PREFIX + key, default)
        return self._s.value(PREFIX + key, default, type=type_)

    def set_value(self, key, value):
        self._s.setValue(PREFIX + key, value)

    @property
    def last_dir(self):
        return self.value("last_dir", "", str)

    @last_dir.setter
    def last_dir(self, path):
        self.set_value("last_dir", path)

    def setup(self):
        """The last set-up (validated dict) or None when none was stored or it no longer validates."""
        return parse_setup(self.value("setup", "", str))

    def set_setup(self, cfg):
        self.set_value("setup", json.dumps(cfg, sort_keys=True))


def parse_setup(text):
    """JSON text -> validated config dict, or None for empty or invalid text."""
    if not text:
        return None
    try:
        return load_config(json.loads(text))
    except (ValueError, StripCalError):  # a stale set-up must never break start-up
        return None


def map_paths(cfg, fn, keys=None):
    """A copy of the set-up with ``fn`` applied to its file paths (those named in ``keys``
    when given: "strips", "trajectory", "calibration", "out", "planes.regions", "planes.control")."""
    out = copy.deepcopy(cfg)

    def want(key):
        return keys is None or key in keys

    if want("strips") and isinstance(out.get("strips"), list):
        out["strips"] = [fn(p) if isinstance(p, str) else p for p in out["strips"]]
    for k in ("trajectory", "calibration", "out"):
        if want(k) and isinstance(out.get(k), str) and out[k]:
            out[k] = fn(out[k])
    planes = out.get("planes") or {}
    for k in ("regions", "control"):
        if want(f"planes.{k}") and isinstance(planes.get(k), str) and planes[k]:
            planes[k] = fn(planes[k])
    return out


def relative_setup(cfg, folder):
    """The set-up for a file in ``folder``: paths below it relative, the regions file relative
    wherever it is (it lives beside the user's data: a copied folder keeps them together),
    other paths absolute. ``load_config`` resolves them against the file's folder."""
    folder = os.path.abspath(folder)

    def below(p):
        rel = os.path.relpath(os.path.abspath(p), folder) if _same_drive(p, folder) else None
        return rel if rel is not None and not rel.startswith("..") else p

    def always(p):
        return os.path.relpath(os.path.abspath(p), folder) if _same_drive(p, folder) else p

    out = map_paths(cfg, below, keys=("strips", "trajectory", "calibration", "out", "planes.control"))
    return map_paths(out, always, keys=("planes.regions",))


def _same_drive(a, b):
    return os.path.splitdrive(os.path.abspath(a))[0].lower() == os.path.splitdrive(os.path.abspath(b))[0].lower()


def write_project_setup(cfg, project=None):
    """Store the set-up in the project (saved with the .qgz), its paths written the way the
    project writes its layers' (relative to the project file unless the user chose absolute)."""
    project = project or QgsProject.instance()
    stored = map_paths(cfg, project.writePath)
    project.writeEntry(PROJECT_SCOPE, PROJECT_KEY, json.dumps(stored, sort_keys=True))


def read_project_setup(project=None):
    """The set-up stored in the project (paths resolved against the project file), or None."""
    project = project or QgsProject.instance()
    text, ok = project.readEntry(PROJECT_SCOPE, PROJECT_KEY, "")
    if not ok or not text:
        return None
    try:
        raw = json.loads(text)
    except ValueError:
        return None
    return parse_setup(json.dumps(map_paths(raw, project.readPath)) if isinstance(raw, dict) else "")
