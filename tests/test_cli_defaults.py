"""The CLI's defaults are the configs': every option of a command whose value goes into its pipeline's config has
either the config field's default, or None (the CLI then leaves the field to the config). The CLI restates the
values so that `--help` shows them without importing numpy, pyarrow or torch; this holds the two equal, so a
default changed in a config and not in the CLI (or the other way round) fails here. Likewise an option's help
that lists choices names every entry of the registry they come from (a new reward, head or score the help
does not name fails)."""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any

import pytest
import typer.main

from dtdata.cli import app

#: command -> (module, config class)
CONFIGS = {
    "generate": ("dtdata.pipelines.generate", "GenerateConfig"),
    "convert": ("dtdata.pipelines.convert", "ConvertConfig"),
    "export": ("dtdata.pipelines.export", "ExportConfig"),
    "relabel": ("dtdata.pipelines.relabel", "RelabelConfig"),
    "obs": ("dtdata.pipelines.obs", "ObsConfig"),
    "quality": ("dtdata.pipelines.quality", "QualityConfig"),
    "returns": ("dtdata.pipelines.returns", "ReturnsConfig"),
    "select": ("dtdata.pipelines.select", "SelectConfig"),
    "train": ("dtdata.pipelines.train.config", "TrainPipelineConfig"),
    "evaluate": ("dtdata.pipelines.evaluate", "EvaluateConfig"),
    "inspect": ("dtdata.pipelines.inspect", "InspectConfig"),
}


def _parse_keys(value: str) -> Any:
    from dtdata.pipelines.obs import parse_keys

    return parse_keys(value)


def _reward_params() -> Any:
    from dtdata.rewards import RewardParams

    return RewardParams()


def _return_params() -> Any:
    from dtdata.returns import ReturnParams

    return ReturnParams()


#: (command, option) -> (what the config makes of the CLI's default, the config's default), for the options
#: whose value reaches the config under another name or through a parser
MAPPED = {
    ("relabel", "horizon"): (lambda v: v, lambda: _reward_params().horizon),
    ("relabel", "base"): (lambda v: v, lambda: _reward_params().base),
    ("returns", "gamma"): (lambda v: v, lambda: _return_params().gamma),
    ("returns", "n"): (lambda v: v, lambda: _return_params().n),
    ("train", "by"): (lambda v: v, lambda: _field_default("train", "top_by")),
    ("obs", "keys"): (_parse_keys, lambda: _field_default("obs", "keys")),
}


def _config(command: str) -> type:
    module, name = CONFIGS[command]
    return getattr(importlib.import_module(module), name)


def _field_default(command: str, name: str) -> Any:
    field = {f.name: f for f in dataclasses.fields(_config(command))}[name]
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return field.default


def _cases() -> list[tuple[str, str, Any]]:
    commands = typer.main.get_command(app).commands
    return [(c, p.name, p.default) for c in CONFIGS for p in commands[c].params]


def test_every_command_with_a_config_is_checked():
    commands = set(typer.main.get_command(app).commands)
    assert set(CONFIGS) <= commands
    assert len([case for case in _cases() if case[2] is not None]) > 60  # the scan sees the options


@pytest.mark.parametrize(("command", "option", "default"), _cases(), ids=[f"{c}-{o}" for c, o, _ in _cases()])
def test_cli_default_is_the_configs(command, option, default):
    fields = {f.name for f in dataclasses.fields(_config(command))}
    if (command, option) in MAPPED:
        made, expected = MAPPED[command, option]
        assert made(default) == expected()
    elif option in fields and default is not None:
        assert default == _field_default(command, option), f"dtdata {command} --{option.replace('_', '-')}"


def _registry(module: str, name: str) -> list[str]:
    return list(getattr(importlib.import_module(module), name))


#: (command, option) -> the registry whose every entry its help names (the help is written out in the CLI,
#: which does not import the registries' modules)
HELP_LISTS = {
    ("train", "model"): ("dtdata.learn.baselines", "MODELS"),
    ("train", "head"): ("dtdata.learn.heads", "HEADS"),
    ("train", "tokens"): ("dtdata.learn.model", "TOKEN_LAYOUTS"),
    ("train", "size"): ("dtdata.learn.model", "SIZES"),
    ("train", "reward"): ("dtdata.rewards", "REWARDS"),
    ("train", "by"): ("dtdata.quality.episodes", "TOP_BY"),
    ("relabel", "reward"): ("dtdata.rewards", "REWARDS"),
    ("relabel", "base"): ("dtdata.rewards", "BASES"),
    ("select", "reward"): ("dtdata.rewards", "REWARDS"),
    ("select", "by"): ("dtdata.quality.episodes", "TOP_BY"),
    ("quality", "reward"): ("dtdata.rewards", "REWARDS"),
    ("quality", "score"): ("dtdata.quality.scores", "SCORES"),
    ("obs", "mode"): ("dtdata.pipelines.obs", "MODES"),
    ("relabel", "engine"): ("dtdata.engines", "ENGINES"),
    ("evaluate", "engine"): ("dtdata.engines", "ENGINES"),
}


@pytest.mark.parametrize(("command", "option"), list(HELP_LISTS), ids=[f"{c}-{o}" for c, o in HELP_LISTS])
def test_help_names_every_registered_choice(command, option):
    param = next(p for p in typer.main.get_command(app).commands[command].params if p.name == option)
    missing = [name for name in _registry(*HELP_LISTS[command, option]) if name not in param.help]
    assert missing == [], f"dtdata {command} --{option} help does not name {missing}"
