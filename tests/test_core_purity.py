"""plugin.core must never depend on qgis or Qt: import it with both made unimportable."""

import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = r"""
import builtins, importlib, pkgutil, sys
real_import = builtins.__import__
BLOCKED = ("qgis", "PyQt5", "PyQt6", "PySide2", "PySide6", "sip")
def guard(name, *a, **k):
    if name.split(".")[0] in BLOCKED:
        raise ImportError("blocked for the purity test: " + name)
    return real_import(name, *a, **k)
builtins.__import__ = guard
for mod in list(sys.modules):
    if mod.split(".")[0] in BLOCKED:
        del sys.modules[mod]
import plugin.core as core
names = []
for info in pkgutil.walk_packages(core.__path__, "plugin.core."):
    importlib.import_module(info.name)
    names.append(info.name[len("plugin.core."):])
leaked = [m for m in sys.modules if m.split(".")[0] in BLOCKED]
assert not leaked, leaked
print(" ".join(sorted(names)))
"""


def test_core_imports_without_qgis_and_qt():
    env = dict(os.environ, PYTHONPATH=ROOT)
    proc = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    modules = proc.stdout.split()
    for expected in ("geo.sensor", "config", "errors", "progress", "io.pointcloud", "adjustment.solve"):
        assert expected in modules


def test_core_sources_do_not_mention_qt_imports():
    core = os.path.join(ROOT, "plugin", "core")
    for folder, _dirs, files in os.walk(core):
        for name in (f for f in files if f.endswith(".py")):
            text = open(os.path.join(folder, name), encoding="utf-8").read()
            for bad in ("import qgis", "from qgis", "PyQt5", "qgis.PyQt"):
                assert bad not in text, f"{name} mentions {bad}"
