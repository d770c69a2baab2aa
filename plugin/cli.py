"""Command line: ``python3 -m plugin.cli <command> ...`` from the project root.

Each sub-command is defined in ``plugin/commands/<name>.py``; every one also takes
``--config FILE`` (JSON, the same set-up the GUI saves) whose values the options override.
Exit status: 0 success, 1 data inconsistent (check), 2 a StripCal error with its message,
3 an internal error (a bug: the traceback is printed), 130 cancelled or interrupted (Ctrl-C,
SIGTERM, SIGHUP: the outputs are left as the message says).
"""

import argparse
import contextlib
import os
import signal
import sys
import threading

from .core.errors import StripCalError
from .core.progress import PrintProgress
from .workflow import pipeline
from .workflow.commands._common import add_arguments, config_from_args


ALL = "*"


def build_parser(command=ALL, listed=True):
    """The parser with every command's options, or (``command`` a command's name, or None for
    none) only that command's: the others' help lines are then read from their sources without
    importing them (start-up: ``--help`` imports no scientific package), or with ``listed``
    False left out (a run of one command prints no list of the commands: reading the sources
    cost 0.05 s of every run)."""
    parser = argparse.ArgumentParser(
        prog="python3 -m plugin.cli",
        description="StripCal: calibrate airborne laser scanners from overlapping strips.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in pipeline.COMMANDS:
        if command != ALL and name != command:
            text = pipeline.command_help(name) if listed else None
            sub.add_parser(name, help=text, description=text)
            continue
        mod = pipeline.command_module(name)
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        p.add_argument("--config", help="JSON set-up file; options given here override it")
        p.add_argument("--quiet", action="store_true", help="no progress lines")
        add_arguments(mod, p)
    return parser


def _reexec_in_venv():
    """``python3 -m plugin.cli`` from the project root works with any python3: when the
    scientific stack is missing (pyenv's python3), re-run under the project's .venv."""
    import importlib.util

    missing = [m for m in ("laspy", "numpy", "osgeo") if importlib.util.find_spec(m) is None]
    if missing:
        exc = f"No module named {missing[0]!r}"
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        venv_py = os.path.join(root, ".venv", "bin", "python")
        if os.path.exists(venv_py) and os.path.realpath(sys.prefix) != os.path.realpath(os.path.join(root, ".venv")):
            os.execv(venv_py, [venv_py, "-m", "plugin.cli"] + sys.argv[1:])
        sys.stderr.write(f"stripcal: {exc}; run `bash scripts/setup.sh` first (installs QGIS, GDAL, laspy)\n")
        sys.exit(2)


class Interrupted(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised like Ctrl-C's KeyboardInterrupt (the outputs are handled alike)."""


def _interrupt(signum, _frame):
    raise Interrupted(signal.Signals(signum).name)


@contextlib.contextmanager
def _signals_interrupt():
    """SIGTERM and SIGHUP interrupt the command as SIGINT (Ctrl-C) does; the handlers are
    restored afterwards (main() also runs in-process, in tests)."""
    saved = {}
    if threading.current_thread() is threading.main_thread():
        for name in ("SIGINT", "SIGTERM", "SIGHUP"):
            sig = getattr(signal, name, None)
            if sig is not None and signal.getsignal(sig) not in (None, signal.SIG_IGN):
                saved[sig] = signal.signal(sig, _interrupt)
    try:
        yield
    finally:
        for sig, old in saved.items():
            signal.signal(sig, old)


def _outputs_note(committed):
    """What the interrupted or failed run left, in true words."""
    if committed:
        return f"the results in {', '.join(committed)} were complete before it stopped and are kept"
    return "nothing of this run was written: the output folder holds what it held before"


def _in_cli_words(exc, args):
    """A set-up error about an option given on this command line names its flag too."""
    from .core.errors import ConfigError
    from .workflow.commands._common import given_flag

    flag = given_flag(args, exc.key) if isinstance(exc, ConfigError) else None
    return f"{flag} (config key '{exc.key}'): {exc.detail}" if flag else str(exc)


def main(argv=None):
    os.environ.setdefault("PROJ_DATA", "/usr/share/proj")
    if argv is None:
        _reexec_in_venv()
    words = sys.argv[1:] if argv is None else list(argv)
    command = next((w for w in words if w in pipeline.COMMANDS), None)
    parser = build_parser(command, listed=command is None or any(w in ("-h", "--help") for w in words))
    args = parser.parse_args(argv)
    mod = pipeline.command_module(args.command)
    progress = None if args.quiet else PrintProgress()
    from .core.io import staging

    done_before = len(staging.committed_folders())
    try:
        with _signals_interrupt():
            from .core.config import load_config

            overrides = config_from_args(mod, args)
            overrides["command"] = args.command
            cfg = load_config(args.config, **overrides)
            result = mod.run(cfg, progress or PrintProgress(open(os.devnull, "w")))
    except StripCalError as exc:
        committed = staging.committed_folders()[done_before:]
        note = f" ({_outputs_note(committed)})" if committed else ""
        sys.stderr.write(f"stripcal {args.command}: error: {_in_cli_words(exc, args)}{note}\n")
        return exc.exit_code
    except KeyboardInterrupt as exc:
        how = f" ({exc.args[0]})" if isinstance(exc, Interrupted) and exc.args else ""
        committed = staging.committed_folders()[done_before:]
        sys.stderr.write(f"stripcal {args.command}: interrupted{how}; {_outputs_note(committed)}\n")
        return 130
    except Exception:  # a bug, not the user's input: say so, with the traceback to report
        import traceback

        committed = staging.committed_folders()[done_before:]
        sys.stderr.write(f"stripcal {args.command}: internal error; {_outputs_note(committed)}; "
                         "please report it with this traceback:\n" + traceback.format_exc())
        return 3
    text = mod.json_output(result) if getattr(args, "json", False) and hasattr(mod, "json_output") else mod.summary(result)
    if text:
        sys.stdout.write(text.rstrip("\n") + "\n")
    for note in (result.get("notes") or []) if isinstance(result, dict) else []:
        sys.stdout.write(f"note: {note}\n")
    return int(result.get("exit_code", 0)) if isinstance(result, dict) else 0


def _exit(code):
    """End the process with ``code`` once the command is done: the streams flushed and the
    exit handlers run as at a normal exit, without Python's teardown of every module and object
    (0.05-0.15 s after a correction, most of it numba's). Where another thread still runs,
    the normal exit (which waits for it)."""
    if threading.active_count() > 1:
        sys.exit(code)
    import atexit

    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):   # a closed pipe: what a normal exit would also lose
            pass
    getattr(atexit, "_run_exitfuncs", lambda: None)()
    os._exit(code)


if __name__ == "__main__":
    _exit(main())
