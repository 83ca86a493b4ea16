"""Optional extras in tests: ``require("matplotlib")`` imports the package or skips the test, unless
``MVREG_REQUIRE_EXTRAS=1`` (the CI extras stage), where a missing extra fails the test instead of hiding it."""

import importlib
import os

import pytest


def require(module: str):
    if os.environ.get("MVREG_REQUIRE_EXTRAS") == "1":
        return importlib.import_module(module)
    return pytest.importorskip(module)
