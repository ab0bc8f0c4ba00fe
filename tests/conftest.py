"""Shared test fixtures and markers."""
from __future__ import annotations

import os
from pathlib import Path

import pytest


@pytest.fixture(scope="session", autouse=True)
def fingerbg_cache(tmp_path_factory):
    """Compile every model of the test session into FINGERBG_CACHE when it is set (so that a local
    rerun does not cold-compile the fingers again), else into a temporary cache, never into
    ~/.cache.  CI sets it to a fresh folder (.ci/run)."""
    given = os.environ.get("FINGERBG_CACHE")
    if given:
        yield Path(given)
        return
    path = tmp_path_factory.mktemp("fingerbg_cache")
    os.environ["FINGERBG_CACHE"] = str(path)
    yield path
    os.environ.pop("FINGERBG_CACHE", None)


def pytest_collection_modifyitems(config, items):
    """Every test of the finger models carries the marker `finger` (make test-fast skips them)."""
    for item in items:
        if Path(str(item.fspath)).name.startswith("test_finger"):
            item.add_marker(pytest.mark.finger)
