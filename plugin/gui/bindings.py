"""The dock's widgets bound to the option schema (core/options.py): one option read from and
written to the widget(s) its ``dock`` names, by the widget's class and the option's type."""

from qgis.core import QgsCoordinateReferenceSystem
from qgis.gui import QgsFileWidget, QgsProjectionSelectionWidget
from qgis.PyQt.QtWidgets import QCheckBox, QComboBox, QDoubleSpinBox, QSpinBox

from ..core.options import OPTIONS
from ..core.schema import Boolean, Choice, Vector
from . import layers

#: the options the dock shows, in schema order
DOCK_OPTIONS = tuple(o for o in OPTIONS if o.dock)


def crs_setting(crs):
    """The config 'crs' value for a QgsCoordinateReferenceSystem (authority id when it has one)."""
    if not crs.isValid():
        return None
    return crs.authid() or crs.toWkt(QgsCoordinateReferenceSystem.WktVariant.WKT_PREFERRED)


def widgets(form, o):
    return [getattr(form, name) for name in o.dock_widgets]


def missing_widgets(form):
    """objectNames the schema binds that the form lacks."""
    return [name for o in DOCK_OPTIONS for name in (*o.dock_widgets, o.dock_check) if name and not hasattr(form, name)]


def fill_combos(form):
    """The combo boxes of choice options get the schema's choices (the front ends' words)."""
    for o in DOCK_OPTIONS:
        ws = widgets(form, o)
        if len(ws) == 1 and isinstance(ws[0], QComboBox) and isinstance(o.type, (Choice, Boolean)):
            for text, value in zip(o.type.labels, o.type.values):
                ws[0].addItem(text[:1].upper() + text[1:], value)


def set_combo(combo, data):
    """Select ``data``; a value the combo does not list is added, never replaced."""
    i = combo.findData(data)
    if i < 0:
        combo.addItem(str(data), data)
        i = combo.count() - 1
    combo.setCurrentIndex(i)


def _spin_value(spin, base):
    """Spin value, or the base value it shows (keeps the precision of a loaded set-up)."""
    v = spin.value()
    if base is not None and round(float(base), spin.decimals()) == round(v, spin.decimals()):
        return base
    return v


def _read_one(w, o, base):
    if isinstance(w, QCheckBox):
        if isinstance(o.type, Choice):   # a choice of true and others: ticked true, else the set-up's other or the default
            return True if w.isChecked() else (base if base is not None and base is not True else o.default)
        return w.isChecked()
    if isinstance(w, QComboBox):
        return w.currentData()
    if isinstance(w, QgsFileWidget):
        return w.filePath() or None
    if isinstance(w, QgsProjectionSelectionWidget):
        return crs_setting(w.crs())
    if isinstance(w, QDoubleSpinBox):
        scale = o.dock_scale
        shown = _spin_value(w, None if base is None else base * scale)
        value = base if base is not None and shown == base * scale else shown / scale
        return None if o.type.nullable and value == 0 else value
    if isinstance(w, QSpinBox):     # nullable: 0 is null, unless a check box says null (then 0 is a value)
        return (w.value() or None) if o.type.nullable and not o.dock_check else w.value()
    raise TypeError(f"option {o.key}: no binding for a {type(w).__name__}")


def _write_one(w, o, value):
    if isinstance(w, QCheckBox):
        w.setChecked(value is True if isinstance(o.type, Choice) else bool(value))
    elif isinstance(w, QComboBox):
        set_combo(w, value)
    elif isinstance(w, QgsFileWidget):
        w.setFilePath(value or "")
    elif isinstance(w, QgsProjectionSelectionWidget):
        w.setCrs(layers.crs_from_setting(value))
    elif isinstance(w, QDoubleSpinBox):
        w.setValue((value or 0.0) * o.dock_scale)
    elif isinstance(w, QSpinBox):
        w.setValue(value or 0)
    else:
        raise TypeError(f"option {o.key}: no binding for a {type(w).__name__}")


def read(form, o, base):
    """The option's value from its widget(s); ``base`` is the loaded set-up's value (kept when
    the widget still shows it). An unchecked ``dock_check`` box means null."""
    if o.dock_check and not getattr(form, o.dock_check).isChecked():
        return None
    ws = widgets(form, o)
    if isinstance(o.type, Vector):
        bases = base if isinstance(base, list) else [None] * len(ws)
        return [_read_one(w, o, b) for w, b in zip(ws, bases)]
    return _read_one(ws[0], o, base)


def write(form, o, value):
    """Show ``value`` in the option's widget(s) (and its check box, enabling the widgets)."""
    ws = widgets(form, o)
    if o.dock_check:
        on = value is not None and value != ""
        getattr(form, o.dock_check).setChecked(on)
        for w in ws:
            w.setEnabled(on)
    if isinstance(o.type, Vector):
        for w, v in zip(ws, value or ()):
            _write_one(w, o, v)
    else:
        _write_one(ws[0], o, value)
