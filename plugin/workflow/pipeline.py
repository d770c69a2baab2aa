"""One entry point for every front end: ``run(config, progress) -> dict``.

The CLI (``plugin/cli.py``), the QGIS background task and the Processing algorithms all call
:func:`run` with a config dict (see ``core/config.py``) whose ``command`` names the job:
info, check, simulate, planes, calibrate, apply, qc, demo or precision. Each job lives in
``plugin/commands/<command>.py``; results are JSON-able dicts.
"""

import importlib

from ..core.config import load_config
from ..core.errors import ConfigError
from ..core.progress import ensure

COMMANDS = ("info", "check", "simulate", "planes", "calibrate", "apply", "qc", "demo", "precision")


def command_module(name):
    if name not in COMMANDS:
        raise ConfigError("command", f"{name!r} is not one of {', '.join(COMMANDS)}")
    return importlib.import_module(f".commands.{name}", __package__)


def run(config, progress=None):
    """Validate ``config`` (dict or JSON path) and run its command; returns the result dict."""
    cfg = load_config(config)
    return command_module(cfg["command"]).run(cfg, ensure(progress))


def preview(config, progress=None):
    """Footprints and flight lines of the configured strips (for the map, before any run)."""
    from .inputs import preview as _preview

    return _preview(load_config(config), ensure(progress))
