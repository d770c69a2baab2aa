"""Where the set-up persists: QgsSettings (per user) and the QGIS project (per project).

Both hold the same JSON text as a set-up file written by ``core.config.save_config``.
"""

import json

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


def write_project_setup(cfg, project=None):
    """Store the set-up in the project (saved with the .qgz)."""
    project = project or QgsProject.instance()
    project.writeEntry(PROJECT_SCOPE, PROJECT_KEY, json.dumps(cfg, sort_keys=True))


def read_project_setup(project=None):
    """The set-up stored in the project, or None."""
    project = project or QgsProject.instance()
    text, ok = project.readEntry(PROJECT_SCOPE, PROJECT_KEY, "")
    return parse_setup(text) if ok else None
