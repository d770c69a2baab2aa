"""The dock made from the option schema: it binds every option the schema gives it a widget
for (and only those), each round trip touching only its own key (the Processing parameters:
tests/gui/test_processing.py)."""

import pytest
from qgis.core import QgsSettings
from qgis.PyQt.QtWidgets import QCheckBox, QComboBox, QDoubleSpinBox, QSpinBox

from plugin.core import options
from plugin.core.config import DEFAULTS, load_config
from plugin.core.options import OPTIONS, get, put
from plugin.core.schema import Boolean, Choice, Integer, Number, Path, Vector

pytestmark = pytest.mark.qgis


@pytest.fixture
def dock(qgis_iface, qgis_new_project, tmp_path):
    from plugin.gui.dock import StripCalDock

    QgsSettings().remove("StripCal")
    QgsSettings().setValue("StripCal/regions_dir", str(tmp_path / "regions"))
    d = StripCalDock(qgis_iface)
    yield d
    d.cleanup()
    d.deleteLater()
    QgsSettings().remove("StripCal")


def touch(path):
    path.write_bytes(b"x")
    return str(path)


#: values of the dock's options whose widgets are more than one spin, check or combo
SPECIAL = {
    "crs": lambda tmp: "EPSG:25832",
    "strips": lambda tmp: [touch(tmp / "s1.las"), touch(tmp / "s2.laz")],
    "trajectory_ascii": lambda tmp: {"columns": {"time": 0, "lat": 1, "lon": 2, "h": 3}, "angle_units": "rad"},
    "estimate": lambda tmp: dict(options.DEFAULT_ESTIMATE, lever_z="free",
                                 scan_angle_bias={"prior": 0.0, "sigma": 0.002}),
    "planes.source": lambda tmp: "none",
}


def dock_example(dock, o, tmp):
    """A value other than the default that the option's widgets can show exactly."""
    if o.key in SPECIAL:
        return SPECIAL[o.key](tmp)
    t = o.type
    widgets = [getattr(dock, n) for n in o.dock_widgets]
    if isinstance(t, Path):
        return touch(tmp / f"{o.key}.file")
    if isinstance(t, Boolean):
        return True if t.nullable else not o.default
    if isinstance(t, Choice):
        return next(v for v in reversed(t.values) if v != o.default)
    if isinstance(t, Vector):
        base = o.default or [0.0] * t.n
        return [b + (k + 1) * w.singleStep() / o.dock_scale for k, (b, w) in enumerate(zip(base, widgets))]
    (w,) = widgets
    if isinstance(t, Integer):
        return (o.default or 0) + w.singleStep()
    assert isinstance(t, Number) and isinstance(w, QDoubleSpinBox), o.key
    return round((o.default or 0.0) * o.dock_scale + w.singleStep(), w.decimals()) / o.dock_scale


def test_every_widget_the_schema_names_is_in_the_dock(dock):
    from plugin.gui.bindings import DOCK_OPTIONS, missing_widgets

    assert missing_widgets(dock) == []
    assert DOCK_OPTIONS == tuple(o for o in OPTIONS if o.dock)
    for o in DOCK_OPTIONS:     # the combos of choice options list the schema's choices
        w = getattr(dock, o.dock_widgets[0])
        if isinstance(w, QComboBox) and isinstance(o.type, (Choice, Boolean)):
            assert [w.itemData(i) for i in range(w.count())] == list(o.type.values), o.key


def test_each_dock_option_round_trips_and_touches_only_its_key(dock, tmp_path):
    """set_config with one option changed shows it; config() gives back exactly that change."""
    defaults = load_config({})
    for o in OPTIONS:
        if not o.dock or o.key == "planes.regions":   # regions: a drawn layer (test_qgis_plugin's region tool test)
            continue
        value = dock_example(dock, o, tmp_path)
        cfg = load_config({})
        put(cfg, o.key, value)
        cfg = load_config(cfg)
        dock.set_config(cfg, restore_layers=False)
        got = dock.config()
        assert get(got, o.key) == get(cfg, o.key), o.key
        changed = {p.key for p in OPTIONS if get(got, p.key) != get(defaults, p.key)}
        assert changed == {o.key}, (o.key, changed)
        dock.set_config(defaults, restore_layers=False)
        assert dock.config() == defaults, o.key


def test_options_without_a_dock_widget_are_kept_from_the_loaded_setup(dock, tmp_path):
    cfg = load_config({})
    for o in OPTIONS:
        if o.dock or o.key == "command":
            continue
        t = o.type
        if isinstance(t, Boolean):
            put(cfg, o.key, not o.default)
        elif isinstance(t, Integer):
            put(cfg, o.key, (o.default or 0) + 1)
        elif isinstance(t, Number):
            put(cfg, o.key, o.default * 0.5)
        elif isinstance(t, Choice):
            put(cfg, o.key, t.values[-1] if t.values[-1] != o.default else t.values[0])
        elif isinstance(t, Path):
            put(cfg, o.key, str(tmp_path / o.key))
    cfg = load_config(cfg)
    dock.set_config(cfg, restore_layers=False)
    assert dock.config() == cfg
    for o in OPTIONS:
        if not o.dock and o.key != "command":
            assert get(cfg, o.key) != get(DEFAULTS, o.key), f"{o.key}: not varied by this test"


def test_bound_widgets_are_spins_checks_combos_or_file_and_crs_widgets(dock):
    from qgis.gui import QgsFileWidget, QgsProjectionSelectionWidget

    from plugin.gui.bindings import DOCK_OPTIONS
    from plugin.gui.dock import StripCalDock

    kinds = (QDoubleSpinBox, QSpinBox, QCheckBox, QComboBox, QgsFileWidget, QgsProjectionSelectionWidget)
    for o in DOCK_OPTIONS:
        if o.key in StripCalDock._CUSTOM:
            continue
        for name in o.dock_widgets:
            assert isinstance(getattr(dock, name), kinds), (o.key, name)


def test_the_spins_range_lies_within_the_schemas(dock):
    """A spin box that allows what validation refuses is bound to the wrong option."""
    from plugin.gui.bindings import DOCK_OPTIONS

    for o in DOCK_OPTIONS:
        t = o.type
        bound = min((b for b, _m in getattr(t, "limits", ())), default=None)
        lo, hi = getattr(t, "lo", None), getattr(t, "hi", None)
        if bound is not None:
            lo, hi = -bound, bound
        for name in o.dock_widgets:
            w = getattr(dock, name)
            if not isinstance(w, (QSpinBox, QDoubleSpinBox)):
                continue
            wmin, wmax = w.minimum() / o.dock_scale, w.maximum() / o.dock_scale
            if lo is not None and not (t.nullable and wmin == 0):
                assert wmin >= lo - 1e-12, (o.key, name, wmin, lo)
            if hi is not None:
                assert wmax <= hi + 1e-12, (o.key, name, wmax, hi)
