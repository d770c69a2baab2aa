"""The one option schema: every option complete and consistent, the command line made from it
exposes exactly its options (each flag reaching its key), and the front ends' words."""

import argparse
import re

import pytest

from plugin.core import options
from plugin.core.config import DEFAULTS, load_config
from plugin.core.errors import ConfigError
from plugin.core.options import OPTIONS, for_command, label, option
from plugin.core.schema import Boolean, Choice, Integer, Number, Path, PathList, Type, Vector
from plugin.workflow import pipeline
from plugin.workflow.commands._common import config_from_args

FRONT_ENDS = ("cli", "processing", "dock")


def test_every_option_has_all_its_fields():
    keys, flags, dock_names = set(), set(), set()
    for o in OPTIONS:
        assert re.fullmatch(r"[a-z0-9_]+(\.[a-z0-9_]+)?", o.key), o.key
        assert o.key not in keys, f"{o.key} twice"
        keys.add(o.key)
        assert isinstance(o.type, Type), o.key
        assert o.type.check(o.key, o.default) == o.default, f"{o.key}: the default does not validate"
        assert o.label and o.label[0].isupper(), f"{o.key}: no label"
        assert o.help and not o.help.endswith("."), f"{o.key}: no help (a phrase, no full stop)"
        assert "--" not in o.help, f"{o.key}: the help is shown by every front end: no flags in it"
        assert set(o.commands) <= set(pipeline.COMMANDS), o.key
        assert o.text(o.default), f"{o.key}: no words for its default"
        if o.cli:
            assert re.fullmatch(r"--[a-z][a-z0-9-]*", o.cli) and o.cli not in flags, o.cli
            flags.add(o.cli)
        if o.cli or o.processing:
            assert o.commands, f"{o.key}: a front end shows it but no command takes it"
        for name in o.processing_names:
            assert re.fullmatch(r"[A-Z][A-Z0-9_]*", name), name
        if isinstance(o.type, Vector) and o.processing:
            assert len(o.processing_names) == o.type.n, o.key
        for name in o.dock_widgets + ((o.dock_check,) if o.dock_check else ()):
            assert re.fullmatch(r"[a-z][A-Za-z0-9]*", name) and name not in dock_names, name
            dock_names.add(name)
        if o.none_text:
            assert o.type.nullable or isinstance(o.type, Path) or o.dock_check, o.key
        if o.dock_scale != 1.0:
            assert isinstance(o.type, Number), o.key
    assert "command" in keys and "out" in keys


def test_processing_names_are_unique_within_each_command():
    for command in pipeline.COMMANDS:
        names = [n for o in for_command(command, "processing") for n in o.processing_names]
        assert len(names) == len(set(names)), command
        assert "CONFIG" not in names


def test_the_simulator_presets_are_the_schemas_choices():
    from plugin.core.sim.simulator import PRESETS
    from plugin.core.sim.static import STATIC_PRESETS

    assert set(option("preset").type.values) == set(PRESETS) | set(STATIC_PRESETS)


def test_defaults_are_made_from_the_schema():
    assert options.defaults() == DEFAULTS
    assert DEFAULTS["sigmas"]["range_m"] == 0.025 and DEFAULTS["estimate"]["scan_angle_bias"] == "fixed"
    assert set(DEFAULTS) == {o.key.split(".")[0] for o in OPTIONS}


# --- the command line ---------------------------------------------------------------------------
def example(o):
    """A value for an option's flag other than its default, as argv words and as the set-up value."""
    t = o.type
    if o.key == "estimate":
        return ["range_bias=fixed", "lever_z=prior:0.1:0.02"], dict(
            options.DEFAULT_ESTIMATE, range_bias="fixed", lever_z={"prior": 0.1, "sigma": 0.02})
    if o.cli_const is not None:          # a flag without a value
        return [], o.cli_const
    if isinstance(t, Boolean):
        return [], True
    if isinstance(t, PathList):
        return ["a.las", "b.las"], ["a.las", "b.las"]
    if isinstance(t, Vector):
        values = [float(k + 1) for k in range(t.n)]
        return [str(v) for v in values], values
    if isinstance(t, Choice):
        v = next(v for v in reversed(t.values) if v != o.default)
        return [v], v
    if isinstance(t, Integer):
        v = (t.lo or 0) + 7 if t.hi is None else min((t.lo or 0) + 7, t.hi)
        return [str(v)], v
    if isinstance(t, Number):
        base = o.default if o.default is not None else (t.lo or 0.0)
        v = base + 0.5 * ((t.hi if t.hi is not None else 1.0) - base) if t.hi is not None else base + 0.125
        if o.key.endswith("attitude_deg"):
            v = 0.25
        return [repr(v)], v
    if isinstance(t, options.Scheduler):
        return ["tcp://127.0.0.1:8786"], "tcp://127.0.0.1:8786"
    return ["somewhere"], "somewhere"


def subparsers():
    from plugin.cli import build_parser

    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return action.choices


@pytest.mark.parametrize("command", pipeline.COMMANDS)
def test_the_cli_exposes_exactly_the_schemas_options(command):
    sub = subparsers()[command]
    # a command's own arguments that are no set-up option (info's FILE... and --json)
    own = set(getattr(pipeline.command_module(command), "OWN_ARGUMENTS", ()))
    dests = {a.dest: a for a in sub._actions if a.dest not in ("help", "config", "quiet") and a.dest not in own}
    shown = for_command(command, "cli")
    assert set(dests) == {o.key for o in shown}
    for o in shown:
        assert dests[o.key].option_strings == [o.cli]


@pytest.mark.parametrize("command", pipeline.COMMANDS)
def test_every_flag_reaches_its_key(command):
    """Each flag, given alone with a non-default value, sets exactly its option."""
    mod = pipeline.command_module(command)
    sub = subparsers()[command]
    for o in for_command(command, "cli"):
        words, want = example(o)
        args = sub.parse_args([o.cli, *words])
        cfg = load_config(None, **config_from_args(mod, args))
        assert options.get(cfg, o.key) == want, o.key
        changed = {p.key for p in OPTIONS if options.get(cfg, p.key) != options.get(DEFAULTS, p.key)}
        implied = {"planes.source"} if o.key == "planes.regions" else set()
        assert changed == {o.key} | implied, (o.cli, changed)


def test_regions_alone_join_the_plane_sources(tmp_path):
    assert load_config(None, planes={"regions": "r.gpkg"})["planes"]["source"] == "both"
    assert load_config(None, planes={"regions": "r.gpkg", "source": "regions"})["planes"]["source"] == "regions"
    assert load_config({"planes": {"source": "none"}}, planes={"regions": "r.gpkg"})["planes"]["source"] == "regions"
    # in a set-up itself, a regions file does not change the source
    assert load_config({"planes": {"regions": "r.gpkg"}})["planes"]["source"] == "auto"


# --- the front ends' words ------------------------------------------------------------------------
def test_an_option_is_named_in_each_front_ends_words():
    assert label("overwrite", "cli") == "--overwrite"
    assert label("overwrite", "dock") == "Replace earlier results"
    assert label("overwrite", "processing") == "Replace earlier results (OVERWRITE)"
    assert label("overwrite") == "overwrite"
    assert label("lever_arm", "processing") == "Lever arm (x forward, y right, z down) (LEVER_X/LEVER_Y/LEVER_Z)"
    assert label("estimate.range_bias.sigma", "cli") == "--estimate"          # keys below an option
    assert label("adjustment.tolerance", "cli") == "'adjustment.tolerance' in the --config file"
    assert label("adjustment.tolerance", "dock") == "'adjustment.tolerance' (in a saved set-up)"
    assert label("no.such.key", "dock") == "no.such.key"
    for o in OPTIONS:
        for front_end in FRONT_ENDS:
            assert label(o.key, front_end)


def test_a_bad_flag_is_named_by_its_flag_and_key(tmp_path, capsys):
    from plugin import cli

    code = cli.main(["qc", "--quiet", "--strips", "a.las", "--out", str(tmp_path / "o"), "--cell-size", "0.001"])
    err = capsys.readouterr().err
    assert code == 2
    assert "--cell-size (config key 'qc.cell_size_m'): 0.001 is below the minimum 0.05 m" in err
    assert not (tmp_path / "o").exists()


def test_report_rows_are_the_schemas_labels_and_units():
    from plugin.workflow.reporting import settings_rows

    cfg = load_config({"lever_arm": [0.12, -0.34, 0.567], "sigmas": {"heading_deg": 0.01},
                       "output": {"correction_method": "exact"}})
    rows = dict(settings_rows(cfg))
    assert list(rows) == [o.label for o in OPTIONS if o.report]
    assert rows[option("lever_arm").label] == "0.12, -0.34, 0.567 m"
    assert rows[option("sigmas.heading_deg").label] == "0.01 deg"
    assert rows[option("sigmas.position_vertical_m").label] == "same as position"
    assert rows[option("gps_week").label] == "from the LAS header"
    assert rows[option("output.correction_method").label] == "exact chain"
    assert rows[option("estimate").label].startswith("free: boresight_roll, boresight_pitch")


def test_validation_errors_name_the_key_and_what_was_expected():
    cases = [({"sigmas": {"attitude_noise_deg": 3.0}}, "sigmas.attitude_noise_deg", "the unit is degrees"),
             ({"max_gap_s": 10 ** 5000}, "max_gap_s", "a 5001-digit integer"),
             ({"planes": {"min_points": True}}, "planes.min_points", "expected an integer >= 3, got true"),
             ({"output": {"laz": None, "chunk_size": 10 ** 400}}, "output.chunk_size", "got a 401-digit integer"),
             ({"seed": 2 ** 60}, "seed", "expected an integer 0..4294967295"),
             ({"planes": {"min_points": 2 ** 60}}, "planes.min_points", "beyond the largest integer"),
             ({"estimate": {"range_bias": {"sigma": 1e400}}}, "estimate.range_bias.sigma", "got inf")]
    for given, key, words in cases:
        with pytest.raises(ConfigError) as info:
            load_config(given)
        assert info.value.key == key and words in str(info.value), (key, str(info.value))


def test_a_choice_of_words_and_truth_values():
    """e.g. "auto", true, false: true is not 1, and the command line writes them as words."""
    from plugin.core.options import Option
    from plugin.workflow.commands._common import argument

    t = Choice(("auto", True, False), ("automatic", "yes", "no"))
    assert t.check("k", True) is True and t.check("k", "auto") == "auto" and t.text(False) == "no"
    for bad in (1, 0, "true", None):
        with pytest.raises(Exception, match="is not one of auto, true, false"):
            t.check("k", bad)
    o = Option("split", t, "auto", "Split", "split the files", ("qc",), cli="--split")
    parser = argparse.ArgumentParser()
    parser.add_argument(o.cli, **argument(o))
    assert parser.parse_args(["--split", "false"]).split == "false"
    flag = Option("split", t, "auto", "Split", "split the files", ("qc",), cli="--split", cli_const=True)
    parser = argparse.ArgumentParser()
    parser.add_argument(flag.cli, **argument(flag))
    assert parser.parse_args(["--split"]).split is True and parser.parse_args([]).split is None
