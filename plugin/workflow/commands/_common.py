"""The command line of a command, made from the option schema (core/options.py): one flag per
option the command takes, and the set-up overrides they give."""

from ...core.errors import ConfigError
from ...core.options import Modes, for_command, put
from ...core.schema import Boolean, Choice, Integer, Invalid, Number, PathList, Vector, show


def _help(o):
    text = o.help
    if o.default is not None and isinstance(o.type, (Number, Integer, Choice)) and o.default != "":
        text += f" (default {o.default:g}{' ' + o.unit if o.unit else ''})" if isinstance(o.default, float) \
            else f" (default {o.default})"
    return text.replace("%", "%%")


def argument(o):
    """argparse's add_argument keywords for an option."""
    kw = {"dest": o.key, "default": None, "help": _help(o)}
    t = o.type
    if o.cli_const is not None:
        kw.update(action="store_const", const=o.cli_const)
        return kw
    if isinstance(t, Boolean):
        kw["action"] = "store_true"
        return kw
    if not isinstance(t, Choice):
        kw["metavar"] = o.metavar or o.cli.lstrip("-").upper().replace("-", "_")
    if isinstance(t, Vector):
        kw.update(nargs=t.n, type=float)
    elif isinstance(t, (PathList, Modes)):
        kw["nargs"] = "+"
    elif isinstance(t, Integer):
        kw["type"] = int
    elif isinstance(t, Number):
        kw["type"] = float
    elif isinstance(t, Choice):      # true/false/null choices are written as on the command line
        kw["choices"] = [_word(v) for v in t.values]
    return kw


def _word(value):
    """A choice as the command line writes it: true, false, null, 3, auto."""
    return value if isinstance(value, str) else show(value)


def add_options(parser, command):
    """The flags of every option ``command`` takes on the command line."""
    for o in for_command(command, "cli"):
        parser.add_argument(o.cli, **argument(o))


def options_from_args(args, command):
    """The set-up overrides of the flags given (flags not given are left out)."""
    out = {}
    for o in for_command(command, "cli"):
        v = getattr(args, o.key, None)
        if v is None:
            continue
        if isinstance(o.type, Modes):
            try:
                v = Modes.parse_cli(v)
            except Invalid as exc:
                raise ConfigError(exc.key, exc.message) from None
        elif isinstance(o.type, (Vector, PathList)):
            v = list(v)
        elif isinstance(o.type, Choice) and o.cli_const is None:
            v = next(c for c in o.type.values if _word(c) == v)
        put(out, o.key, v)
    return out


def given_flag(args, key):
    """The flag of ``key`` when it was given on this command line, else None."""
    from ...core.options import option

    try:
        o = option(key)
    except KeyError:
        return None
    return o.cli if o.cli and getattr(args, o.key, None) is not None else None


def add_arguments(mod, parser):
    """A command's flags: its own ``add_arguments(parser)`` when it has one (extra positional
    arguments), else every option the schema gives the command."""
    if hasattr(mod, "add_arguments"):
        mod.add_arguments(parser)
    else:
        add_options(parser, mod.NAME)


def config_from_args(mod, args):
    """A command's set-up overrides from its parsed flags (its own ``config_from_args`` when it
    has one)."""
    if hasattr(mod, "config_from_args"):
        return mod.config_from_args(args)
    return options_from_args(args, mod.NAME)
