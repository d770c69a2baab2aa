"""The dock's Info button: the `info` command on the strip list, in the log panel."""

import pytest

from tests.gui.test_option_bindings import dock  # noqa: F401 - the fixture
from tests.gui.test_qgis_task import wait_until
from tests.io.test_corpus import corpus_file

pytestmark = pytest.mark.qgis


def test_info_button_reads_the_strips_into_the_log(dock):
    good, bad = corpus_file("las/4_6_crop.las"), corpus_file("las/bad_vlr_count.las")
    assert dock.infoStripsButton.parentWidget() is not None and dock.infoStripsButton.text() == "Info"
    dock.set_strips([good, bad])
    task = dock.show_strip_info()
    wait_until(lambda: dock._info_task is None)
    log = dock.logText.toPlainText()
    assert task.result is not None
    assert "NAD83(HARN) / New Mexico Central (ftUS)" in log and "23,875 points" in log
    assert "US survey foot" in log and "corrupt header" in log
    assert "1 unreadable" in dock.statusLabel.text()
