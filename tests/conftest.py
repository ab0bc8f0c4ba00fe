"""Shared test fixtures."""
from __future__ import annotations

import os

import pytest


@pytest.fixture(scope="session", autouse=True)
def fingerbg_cache(tmp_path_factory):
    """Compile every model of the test session into a temporary cache, never into ~/.cache."""
    path = tmp_path_factory.mktemp("fingerbg_cache")
    old = os.environ.get("FINGERBG_CACHE")
    os.environ["FINGERBG_CACHE"] = str(path)
    yield path
    if old is None:
        os.environ.pop("FINGERBG_CACHE", None)
    else:
        os.environ["FINGERBG_CACHE"] = old
