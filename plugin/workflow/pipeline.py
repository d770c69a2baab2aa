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


def command_help(name):
    """A command's HELP read from its module's source without importing it (start-up), or from
    the module when the source is not at hand."""
    import ast
    import os

    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "commands", f"{name}.py")
    try:
        with open(path, encoding="utf-8") as fh:
            tree = ast.parse(fh.read(), path)
    except (OSError, SyntaxError):
        return command_module(name).HELP
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "HELP" for t in node.targets):
            try:
                return ast.literal_eval(node.value)
            except ValueError:
                break
    return command_module(name).HELP


def run(config, progress=None):
    """Validate ``config`` (dict or JSON path) and run its command; returns the result dict."""
    cfg = load_config(config)
    return command_module(cfg["command"]).run(cfg, ensure(progress))


def preview(config, progress=None):
    """Footprints and flight lines of the configured strips (for the map, before any run)."""
    from .inputs import preview as _preview

    return _preview(load_config(config), ensure(progress))
