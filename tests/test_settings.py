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
