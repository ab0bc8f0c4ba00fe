"""Shared test fixtures and markers.

`make test` runs every test; CI runs it from a fresh cache.  `make test-fast` is the contributor's
loop: `-m "not finger and not slow_finger and not slow"`.  What it skips, and why:

* marker `finger` (every tests/test_finger*.py, and a few @pytest.mark.finger tests elsewhere): each
  compiles a finger model (~40 s of CPU cold);
* marker `slow_finger`: the long finger runs of tests/test_finger_energy.py;
* marker `slow`, long by nature:
  - whole files, set below in SLOW_FILES (each with its reason);
  - single tests carrying @pytest.mark.slow: the Dask client and LocalCluster runs, the zarr round trip
    and the netCDF sweep command (tests/test_ensemble.py); compiles in a second process, two processes
    building at once, and the three links against the optimised and Debian's SUNDIALS, each in a fresh
    process (tests/test_build.py); the 1000-term sum and the eager-evaluation limits, each several
    seconds (tests/test_hostile.py); the long 3-D hinge, two-axis and node-in-bowl simulations
    (tests/test_lib_spatial3d*.py).
Every stage keeps quick tests in the fast loop; `make test` runs all of the above.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

# Test files that are slow as a whole (marker `slow`), with the reason.
SLOW_FILES = {
    "test_cli.py": "every test runs the command line in a fresh Python process (~2 s of imports each)",
    "test_cache.py": "damages cache entries and heals them, rebuilding libraries, in subprocesses",
    "test_pickle.py": "loads pickled and saved models in fresh processes",
    "test_c_api.py": "builds and runs C programs against the generated library",
    "test_packaging.py": "builds and installs the wheel (CI profile) and reads the package metadata",
    "test_docs.py": "builds the API reference with pdoc",
    "test_fuzz.py": "hypothesis property runs of dozens of generated models and argument sets",
    "test_bench_chain.py": "compiles and simulates the benchmark chain family",
    "test_bench_foreign.py": "runs MuJoCo and BondGraphTools beside the compiled models",
    "test_lib_spatial_string_equivalence.py": "compiles hand-written and generated spatial strings, four sizes",
}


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
    """Every test of the finger models carries the marker `finger`, every test of a SLOW_FILES file the
    marker `slow` (make test-fast skips both)."""
    for item in items:
        name = Path(str(item.fspath)).name
        if name.startswith("test_finger"):
            item.add_marker(pytest.mark.finger)
        if name in SLOW_FILES:
            item.add_marker(pytest.mark.slow)
