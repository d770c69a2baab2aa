"""The tests' QGIS profile lives in a temporary folder (tests/qgis_profile.py), never in the
repository (issue 17: the repository tracked one, with qgis-auth.db)."""

import os

from qgis.core import QgsApplication

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_the_qgis_profile_is_outside_the_repository(qgis_app):
    from tests.qgis_profile import PROFILE_ROOT

    profile = os.path.realpath(QgsApplication.qgisSettingsDirPath())
    assert profile.startswith(os.path.realpath(PROFILE_ROOT) + os.sep), profile
    assert os.path.realpath(os.environ["QGIS_CUSTOM_CONFIG_PATH"]).startswith(os.path.realpath(PROFILE_ROOT))
    assert not os.path.exists(os.path.join(ROOT, ".qgis-settings"))
