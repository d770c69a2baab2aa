"""pytest plugin (pyproject.toml: ``-p tests.qgis_profile``): the tests' QGIS profile in a temporary
folder, never in the repository.

pytest-qgis puts the profile in ``<rootdir>/.qgis-settings`` (QGIS_CUSTOM_CONFIG_PATH) before
any conftest is imported, so this is loaded as a plugin with -p and hands pytest-qgis a
temporary root instead; the folder is removed when the test session's process ends.
"""

import atexit
import os
import shutil
import tempfile

try:
    import pytest_qgis.plugin as _pytest_qgis
except ImportError:  # without pytest-qgis there is no QGIS profile to place
    _pytest_qgis = None

PROFILE_ROOT = tempfile.mkdtemp(prefix="stripcal-qgis-profile-")
atexit.register(shutil.rmtree, PROFILE_ROOT, True)


class _TemporaryRoot:
    """The pytest config as pytest-qgis sees it, with rootpath in the temporary folder."""

    def __init__(self, config):
        self._config = config

    @property
    def rootpath(self):
        import pathlib

        return pathlib.Path(PROFILE_ROOT)

    def __getattr__(self, name):
        return getattr(self._config, name)


if _pytest_qgis is not None:
    _load_in_repository = _pytest_qgis._load_qgis_settings

    def _load_in_temporary_folder(config):
        settings = os.path.join(str(config.rootpath), "qgis_settings.ini")   # the project's own ini, if any
        if os.path.exists(settings):
            shutil.copyfile(settings, os.path.join(PROFILE_ROOT, "qgis_settings.ini"))
        _load_in_repository(_TemporaryRoot(config))

    _pytest_qgis._load_qgis_settings = _load_in_temporary_folder
