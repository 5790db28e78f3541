"""The ``umvs`` command's surface: ``--set`` overrides checked against the schema,
``umvs config show`` printing the config a run will use, ``--version``, and help text
on every flag (issue #16, steering from the command line)."""

from __future__ import annotations

import argparse

import pytest
import yaml

from jobs.cli import build_parser, main
from jobs.common import job_parser, pipeline_from_args
from jobs.config import parse_settings
from umvs.errors import ConfigError


def test_config_show_prints_every_stage_resolved_with_the_settings_applied(capsys):
    assert main(["config", "show", "micro", "--set", "stages.pretrain.optim.lr=5e-4", "--set", "label.T=3"]) == 0
    shown = yaml.safe_load(capsys.readouterr().out)
    assert shown["stages"]["pretrain"]["optim"]["lr"] == 0.0005
    assert shown["stages"]["posttrain"]["optim"]["lr"] != 0.0005  # only the stage named
    assert shown["pipeline"]["label"]["T"] == 3
    assert set(shown["stages"]) >= {"flow", "pretrain", "posttrain", "supervised"}


@pytest.mark.parametrize(
    ("setting", "named"),
    [
        ("stages.pretrain.optim.lrr=1", "stages.pretrain.optim.lrr"),
        ("stages.pretrain.optim.lr=fast", "stages.pretrain.optim.lr"),
        ("label.T=[1, 2", "--set label.T"),
        ("no_equals_sign", "--set"),
        ("stages..lr=1", "--set"),
    ],
)
def test_a_bad_setting_is_one_line_naming_its_key(setting, named, capsys):
    assert main(["config", "show", "micro", "--set", setting]) == 2
    err = capsys.readouterr().err
    assert named in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err


def test_jobs_and_train_read_the_same_settings():
    args = job_parser("test").parse_args(["--config", "micro", "--set", "stages.flow.schedule.epochs=7", "--set", "workers=1"])
    pipeline = pipeline_from_args(args)
    assert pipeline.stage_configs()["flow"].schedule.epochs == 7 and pipeline.workers == 1
    train_args = build_parser().parse_args(["train", "--stage", "flow", "--config", "micro", "--set", "stages.flow.schedule.epochs=7"])
    assert train_args.set == ["stages.flow.schedule.epochs=7"]


def test_numbers_without_a_dot_are_numbers():
    assert parse_settings(["a.b=1e-3", "a.c=2", "d=true", "e=name"]) == {"a": {"b": 0.001, "c": 2}, "d": True, "e": "name"}
    with pytest.raises(ConfigError, match="keys that do not also set a value"):
        parse_settings(["a=1", "a.b=2"])


def test_version(capsys):
    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0 and capsys.readouterr().out.startswith("umvs ")


def _parsers(parser: argparse.ArgumentParser, name: str = "umvs"):
    yield name, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub_name, sub in action.choices.items():
                yield from _parsers(sub, f"{name} {sub_name}")


def test_every_flag_has_help_text():
    missing = [
        f"{name} {'/'.join(action.option_strings) or action.dest}"
        for parsers in (_parsers(build_parser()), _parsers(job_parser("job"), "python -m jobs.X"))
        for name, parser in parsers
        for action in parser._actions
        if not isinstance(action, (argparse._HelpAction, argparse._SubParsersAction, argparse._VersionAction)) and not action.help
    ]
    assert missing == []
