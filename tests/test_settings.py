"""Settings parsed one way: a boolean from the environment is a boolean, garbage is one line."""

from __future__ import annotations

import pytest

from common.runtime import ConfigError, Shutdown, parse_flag
from components.planner import node as planner
from tests.zenoh_util import settings_for


@pytest.mark.parametrize(
    ("text", "value"), [("false", False), ("FALSE", False), ("0", False), ("True", True), ("on", True), (True, True)]
)
def test_a_flag_reads_as_it_says(text: object, value: bool) -> None:
    assert parse_flag(text) is value


def test_a_flag_that_is_neither_is_one_line() -> None:
    with pytest.raises(ValueError) as err:
        parse_flag("perhaps")
    assert "perhaps" in str(err.value) and "\n" not in str(err.value)


def test_the_planner_refuses_a_malformed_exit_when_done_before_it_connects() -> None:
    settings = settings_for(planner.DEFAULTS, 1, run_id="s1", samples=2, exit_when_done="perhaps")
    with pytest.raises(ConfigError, match="true or false"):
        planner.serve(settings, Shutdown())


def _load(schema: type, argv: list[str], config: str | None, env: dict[str, str], tmp_path, monkeypatch):  # type: ignore[no-untyped-def]
    import argparse
    from pathlib import Path

    from common.runtime import add_common_arguments, load_settings

    parser = argparse.ArgumentParser()
    add_common_arguments(parser)
    for key in env:
        monkeypatch.setenv(key, env[key])
    args = parser.parse_args(argv)
    if config is not None:
        path = Path(tmp_path) / "settings.yaml"
        path.write_text(config)
        args.config = path
    return load_settings(args, schema)


@pytest.mark.parametrize(
    ("config", "env"),
    [
        ("exit_when_done: false\nsamples: 7\nretry_s: 2\n", {}),
        ('exit_when_done: "false"\nsamples: "7"\nretry_s: "2.0"\n', {}),
        (None, {"BODYSCHEMA_EXIT_WHEN_DONE": "false", "BODYSCHEMA_SAMPLES": "7", "BODYSCHEMA_RETRY_S": "2"}),
        (None, {"BODYSCHEMA_EXIT_WHEN_DONE": "0", "BODYSCHEMA_SAMPLES": "7", "BODYSCHEMA_RETRY_S": "2e0"}),
    ],
)
def test_a_setting_is_parsed_one_way_from_a_file_or_the_environment(config, env, tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from common.settings import PlannerSettings

    s = _load(PlannerSettings, [], config, env, tmp_path, monkeypatch)
    assert s["exit_when_done"] is False and s["samples"] == 7 and s["retry_s"] == 2.0
    assert isinstance(s["samples"], int) and isinstance(s["retry_s"], float)


@pytest.mark.parametrize(
    ("config", "env", "match"),
    [
        ("samples: many\n", {}, "setting 'samples': expected `int`"),
        (None, {"BODYSCHEMA_SAMPLES": "0"}, "setting 'samples': expected `int` >= 1"),
        (None, {"BODYSCHEMA_OCCLUSION": "perhaps"}, "setting 'occlusion': expected `bool`"),
        ("method: sideways\n", {}, "setting 'method': invalid enum value 'sideways'"),
        ("retry_s: -1\n", {}, "setting 'retry_s'"),
        ("nonsense: 1\n", {}, "unknown keys \\['nonsense'\\]"),
        ("change: tool\n", {}, "unknown keys \\['change'\\]"),  # the simulator's alone
    ],
)
def test_a_malformed_or_unknown_setting_is_one_line(config, env, match, tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from common.settings import PlannerSettings

    with pytest.raises(ConfigError, match=match) as err:
        _load(PlannerSettings, [], config, env, tmp_path, monkeypatch)
    assert "\n" not in str(err.value)


def test_a_component_with_a_malformed_environment_exits_2_before_it_connects(monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    from components.estimator import node as estimator

    monkeypatch.setenv("BODYSCHEMA_STATE_EVERY", "often")
    assert estimator.main(["--connect", "tcp/127.0.0.1:1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "estimator: error: setting 'state_every': expected `int`, got `str`"


def test_the_planner_settings_defaults_are_the_planner_cores() -> None:
    from dataclasses import fields

    from common.settings import PlannerSettings
    from components.planner.core import PlannerConfig

    planner = PlannerSettings()
    for f in fields(PlannerConfig):
        # the shell's method is the main job's (UCSAL); gamma and delta unset mean the core's
        if f.name != "method" and hasattr(planner, f.name) and getattr(planner, f.name) is not None:
            assert getattr(planner, f.name) == f.default, f.name


def test_the_calibrate_commands_defaults_are_the_planner_cores() -> None:
    from bodyschema.cli import build_parser
    from bodyschema.commands.calibrate import _configs
    from components.planner.core import PlannerConfig, default_gamma

    for setting in ("geometric", "graphical"):
        args = build_parser().parse_args(["calibrate", "--setting", setting])
        _, planner = _configs(args, "al")
        assert planner == PlannerConfig(method="al", gamma=default_gamma(setting))
    args = build_parser().parse_args(["calibrate", "--setting", "graphical", "--eyes", "both"])
    assert _configs(args, "al")[1].gamma == default_gamma("graphical", "both")
