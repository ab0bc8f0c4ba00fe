"""Shared test fixtures and markers.

`make test` runs every test; CI runs it from a fresh cache.  `make test-fast` is the contributor's
loop: `-m "not finger and not slow_finger and not slow"`.  What it skips, and why:

* marker `finger` (every tests/test_finger*.py, and a few @pytest.mark.finger tests elsewhere): each
  compiles a finger model (~40 s of CPU cold);
* marker `slow_finger`: the long finger runs of tests/test_finger_energy.py;
* marker `slow`, long by nature:
  - whole files, set below in SLOW_FILES (each with its reason);
  - single tests and parametrizations, set below in SLOW_TESTS (each with its reason);
  - single tests carrying @pytest.mark.slow: the Dask client and LocalCluster runs, the zarr round trip
    and the netCDF sweep command (tests/test_ensemble.py); compiles in a second process, two processes
    building at once, and the three links against the optimised and Debian's SUNDIALS, each in a fresh
    process (tests/test_build.py); the 1000-term sum and the eager-evaluation limits, each several
    seconds (tests/test_hostile.py); the long 3-D hinge, two-axis and node-in-bowl simulations
    (tests/test_lib_spatial3d*.py).
Every stage keeps quick tests in the fast loop; `make test` runs all of the above.

Measured 2026-12-17 on the shared 2-core machine (PYTHONDONTWRITEBYTECODE=1 there, so no .pyc is kept):
`FINGERBG_CACHE=<folder> make test-fast`, 961 tests on two pytest-xdist workers: 1 min 38 s cold (empty
folder), 60 s warm (57.9 s in pytest; load 1.4 to 2.0).  The same tests in one process took 2 min 40 s
cold and 1 min 34 s warm.  Before the marker `slow`: 973 tests, 8 min 34 s cold and 10 min 37 s warm.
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
    "test_runtime_c.py": "compiles the C runtime and its own test program",
    "test_fmu.py": "builds FMUs with gcc and runs them in FMPy's solvers",
}

# Single tests (file::name, or file::name[parameter id]) that are slow, with the reason: mostly the
# pure-Python reference integrated with scipy on the larger examples, and command lines run in a fresh
# process.  The same comparison on the other examples, and the compiled runs, stay in the fast loop.
SLOW_TESTS = {
    "test_examples.py::test_rhs_and_outputs_match_reference[muscle_twitch]": "Python reference, 11 s",
    "test_examples.py::test_compiled_agrees_with_reference[string_over_hooks-scipy]": "Python reference",
    "test_examples.py::test_compiled_agrees_with_reference[string_over_hooks-cvode]": "Python reference",
    "test_examples.py::test_compiled_agrees_with_reference[tendon_over_hooks-scipy]": "Python reference",
    "test_examples.py::test_compiled_agrees_with_reference[muscle_twitch-scipy]": "Python reference",
    "test_examples.py::test_compiled_agrees_with_reference[muscle_twitch-cvode]": "Python reference",
    "test_examples.py::test_rhs_and_outputs_match_reference[string_over_hooks]": "Python reference",
    "test_examples.py::test_dc_motor_transient_matches_matrix_exponential[defaults]": "long transient",
    "test_lib_string.py::test_compiled_agrees_with_the_reference": "Python reference of the string",
    "test_lib_string.py::test_newton_converged_on_the_residual": "long Newton-checked run",
    "test_fast_switching.py::test_reference_integrates_the_square_wave_exactly[scipy]": "Python reference",
    "test_flatten.py::test_hierarchical_parameter_from_the_command_line": "command line in a fresh process",
    "test_flatten.py::test_cli_reports_submodel_errors_without_traceback": "command line in a fresh process",
    "test_dependent.py::test_check_reports_the_dependent_storage": "command line in a fresh process",
    "test_hostile.py::test_a_huge_multibond_is_refused_before_it_is_built": "several seconds to refuse",
    "test_hostile.py::test_a_huge_structural_dimension_is_refused_before_it_is_built": "several seconds",
    "test_build.py::test_broken_compiler_with_empty_cache_fails": "compiles in a fresh process",
    "test_lib_spatial3d.py::test_compiled_path_agrees_with_reference": "Python reference in 3-D",
    "test_loops.py::test_compiled_loops_agree_with_the_reference[diode_clamp.bg]": "Python reference",
    "test_lib_node_muscle.py::test_twitch_example_c_matches_reference": "Python reference",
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
    """Every test of the finger models carries the marker `finger`, every test of a SLOW_FILES file or
    in SLOW_TESTS the marker `slow` (make test-fast skips both).  A SLOW_TESTS entry naming a function
    its collected file does not define is an error, so that a renamed test does not silently return to
    the fast loop."""
    modules = {}
    for item in items:
        name = Path(str(item.fspath)).name
        modules[name] = getattr(item, "module", None)
        if name.startswith("test_finger"):
            item.add_marker(pytest.mark.finger)
        keys = {f"{name}::{item.name}", f"{name}::{getattr(item, 'originalname', item.name)}"}
        if name in SLOW_FILES or keys & SLOW_TESTS.keys():
            item.add_marker(pytest.mark.slow)
    stale = [key for key in SLOW_TESTS if modules.get(key.split("::")[0]) is not None
             and not hasattr(modules[key.split("::")[0]], key.split("::")[1].split("[")[0])]
    if stale:
        raise pytest.UsageError(f"tests/conftest.py SLOW_TESTS names tests that do not exist: {stale}")
