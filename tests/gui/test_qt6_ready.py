"""QGIS 4 (Qt 6) readiness while on QGIS 3.22: no Qt5-only idiom in the QGIS glue (checked
statically, each enum access resolved against the real classes), and the .ui files load with
PyQt6's uic (from PyPI; the test says so when PyQt6 is missing)."""

import ast
import glob
import importlib
import os
import re
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET

import pytest

from tests.conftest import ROOT

pytestmark = pytest.mark.qgis

GLUE = sorted(glob.glob(os.path.join(ROOT, "plugin", "gui", "*.py")) +
              glob.glob(os.path.join(ROOT, "plugin", "processing_provider", "*.py")) +
              [os.path.join(ROOT, "__init__.py")])
UI_FILES = sorted(glob.glob(os.path.join(ROOT, "ui", "*.ui")))

#: Qt5-only calls and modules, with what Qt 6 wants instead
QT5_ONLY = {
    r"\bexec_\(": "exec_() is gone in PyQt6: exec()",
    r"\bQRegExp\b": "QRegExp is gone in Qt 6: QRegularExpression",
    r"\bQDesktopWidget\b|\.desktop\(\)": "QDesktopWidget is gone in Qt 6: QScreen",
    r"\bfrom PyQt5\b|\bimport PyQt5\b|\bfrom PyQt4\b": "import through qgis.PyQt",
    r"\bQt\.MidButton\b": "Qt.MouseButton.MiddleButton",
    r"\.setMargin\(": "setContentsMargins()",
    r"\bQFontMetrics\b.*\.width\(": "horizontalAdvance()",
    r"\bQVariant\.": "QVariant's types are gone in PyQt6: QMetaType.Type (QVariant only in a qt5-compat line)",
    r"QtWidgets import[^\n]*\bQAction\b": "QAction is in QtGui in Qt 6 (import it in a try: from QtGui / except: QtWidgets)",
    r"\bQtCore\.pyqtSignal\(QVariant\)": "pyqtSignal(object)",
}


def _imported_classes(tree):
    """{local name: object} of names imported from qgis.core, qgis.gui and qgis.PyQt.*."""
    out = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and (
                node.module in ("qgis.core", "qgis.gui") or node.module.startswith("qgis.PyQt")):
            module = importlib.import_module(node.module)
            for alias in node.names:
                obj = getattr(module, alias.name, None)
                if isinstance(obj, type):
                    out[alias.asname or alias.name] = obj
    return out


def _unscoped(cls, attr):
    """True when cls.attr is an enum member reached without its enum's name (Qt 6 wants
    cls.Enum.Member)."""
    if attr.startswith("_") or not attr[:1].isupper() or issubclass(cls, int):  # cls is an enum itself
        return False
    obj = getattr(cls, attr, None)
    return isinstance(obj, int) and not isinstance(obj, bool) and type(obj) is not int and not isinstance(obj, type)


def qt5_idioms(path):
    """[(line, problem)] of a Python file."""
    text = open(path, encoding="utf-8").read()
    problems = []
    for pattern, fix in QT5_ONLY.items():
        for m in re.finditer(pattern, text):
            line = text.count("\n", 0, m.start()) + 1
            if "qt5-compat" not in text.splitlines()[line - 1]:
                problems.append((line, f"{m.group(0).strip()}: {fix}"))
    tree = ast.parse(text)
    classes = _imported_classes(tree)
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in classes:
            if _unscoped(classes[node.value.id], node.attr):
                enum = type(getattr(classes[node.value.id], node.attr)).__name__
                problems.append((node.lineno, f"{node.value.id}.{node.attr}: unscoped enum, write "
                                              f"{node.value.id}.{enum}.{node.attr}"))
    return sorted(problems)


def test_the_check_sees_unscoped_enums_and_qt5_calls(tmp_path):
    sample = tmp_path / "sample.py"
    sample.write_text(textwrap.dedent("""
        from qgis.core import Qgis, QgsTask
        from qgis.PyQt.QtCore import Qt
        from qgis.PyQt.QtWidgets import QAction, QDialog
        a = Qt.UserRole
        b = Qt.ItemDataRole.UserRole
        c = QgsTask.CanCancel
        d = Qgis.MessageLevel.Info
        e = Qgis.QGIS_VERSION
        QDialog().exec_()
    """))
    found = [p for _line, p in qt5_idioms(str(sample))]
    assert any(p.startswith("Qt.UserRole") for p in found)
    assert any(p.startswith("QgsTask.CanCancel") for p in found)
    assert any("exec_" in p for p in found) and any("QAction" in p for p in found)
    assert not any("ItemDataRole" in p.split(":")[0] or "MessageLevel" in p or "QGIS_VERSION" in p for p in found)


@pytest.mark.parametrize("path", GLUE, ids=lambda p: os.path.relpath(p, ROOT))
def test_the_qgis_glue_has_no_qt5_only_idiom(path):
    problems = qt5_idioms(path)
    assert not problems, "\n".join(f"{os.path.relpath(path, ROOT)}:{line}: {p}" for line, p in problems)


def test_the_ui_files_name_no_qt5_only_widget_or_property():
    for path in UI_FILES:
        root = ET.parse(path).getroot()
        classes = {w.get("class") for w in root.iter("widget")}
        assert not classes & {"QDesktopWidget", "QRegExpValidator", "Q3ListView"}, path
        assert not [p for p in root.iter("property") if p.get("name") == "margin"], path  # Qt 6: contentsMargins


PYQT6_LOAD = textwrap.dedent("""
    import sys, types
    from PyQt6 import QtWidgets, uic
    # QGIS's own widgets stand in as the Qt classes they extend (uic only needs the class)
    for mod, cls, base in (("qgsfilewidget", "QgsFileWidget", QtWidgets.QWidget),
                           ("qgsprojectionselectionwidget", "QgsProjectionSelectionWidget", QtWidgets.QWidget),
                           ("qgsmaplayercombobox", "QgsMapLayerComboBox", QtWidgets.QComboBox)):
        m = types.ModuleType(mod)
        setattr(m, cls, type(cls, (base,), {"setFilter": lambda self, f: None}))
        sys.modules[mod] = m
    app = QtWidgets.QApplication([sys.argv[0], "-platform", "offscreen"])
    for path in sys.argv[1:]:
        form, base = uic.loadUiType(path)
        widget = base()
        form().setupUi(widget)
        print(path, base.__name__, " ".join(sorted(w.objectName() for w in widget.findChildren(QtWidgets.QWidget)
                                                   if w.objectName() and not w.objectName().startswith("qt_"))))
""")


def test_the_ui_files_load_with_pyqt6s_uic():
    probe = subprocess.run([sys.executable, "-c", "import PyQt6.uic"], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip("PyQt6 is not installed (pip install PyQt6; requirements.txt lists it for CI)")
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen")
    run = subprocess.run([sys.executable, "-c", PYQT6_LOAD, *UI_FILES], capture_output=True, text=True, env=env,
                         timeout=120)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "Error" not in run.stderr and "Traceback" not in run.stderr, run.stderr[-3000:]
    for path, line in zip(UI_FILES, run.stdout.splitlines()):
        names = set(line.split()[2:])
        expected = {w.get("name") for w in ET.parse(path).getroot().iter("widget")} - {None}
        root_name = ET.parse(path).getroot().find("widget").get("name")
        assert expected - {root_name} <= names, sorted(expected - {root_name} - names)


def test_metadata_says_qt6_once_the_checks_pass():
    meta = open(os.path.join(ROOT, "metadata.txt"), encoding="utf-8").read()
    assert re.search(r"^supportsQt6=True$", meta, re.M)
