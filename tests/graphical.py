"""Access to SAPIEN for the tests that render: skipped where it is not installed, unless it is required.

``scripts/test.sh`` sets BODYSCHEMA_REQUIRE_GRAPHICAL=1 after ``setup-graphical.sh`` has installed the
renderer, so that in CI a broken install fails these tests instead of skipping them.
"""

from __future__ import annotations

import importlib.util
import os

import pytest


def require_sapien() -> None:
    if importlib.util.find_spec("sapien") is None:
        if os.environ.get("BODYSCHEMA_REQUIRE_GRAPHICAL") == "1":
            pytest.fail("SAPIEN is required here (BODYSCHEMA_REQUIRE_GRAPHICAL=1) but is not installed")
        pytest.skip("SAPIEN is not installed (scripts/setup-graphical.sh installs it)")
