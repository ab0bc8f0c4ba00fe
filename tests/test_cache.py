"""The cache heals itself (build.py, model.py, info.validated_info).

Each damaged entry is made from a whole one, written by a first compile in another process, and
the next compile runs in a process of its own too: a SIGBUS or SIGSEGV then fails the test with
the signal instead of killing pytest.  That compile must warn (a CacheWarning naming the entry
and the cause), build again what was damaged and simulate the mass-spring-damper as its closed
form says; the compile after it must find a whole entry and say nothing.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
from collections import OrderedDict
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
from test_examples import msd_closed_form

import fingerbg_compiler as fb
from fingerbg_compiler import build
from fingerbg_compiler import model as model_module
from fingerbg_compiler.build import LibraryShape
from fingerbg_compiler.info import InvalidModelInfo, ModelInfo, check_against_library, validated_info
from fingerbg_compiler.model import analyse

REPO = Path(__file__).resolve().parent.parent
MSD = REPO / "models" / "examples" / "mass_spring_damper.bg"
MSD_PARAMS = dict(m=1.0, k=40.0, b=0.8, F0=2.0, omega=3.0, x0=0.05)  # the file's defaults

COMPILE = r"""
import json, sys, warnings
import fingerbg_compiler as fb
from fingerbg_compiler.build import CacheWarning
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    model = fb.compile(sys.argv[1])
r = model.simulate(t_end=5.0, dt=0.1, rtol=1e-10, atol=1e-13)
print(json.dumps({"warnings": [str(w.message) for w in caught if issubclass(w.category, CacheWarning)],
                  "other_warnings": [str(w.message) for w in caught if not issubclass(w.category, CacheWarning)],
                  "from_cache": model.library.from_cache, "library": str(model.library.path),
                  "t": r.t.tolist(), "x": r["x"].tolist(), "vel": r["vel"].tolist(),
                  "outputs": list(r.output_names), "states": list(r.state_names)}))
"""


def run_compile(cache: Path) -> dict:
    env = dict(os.environ, FINGERBG_CACHE=str(cache), PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-c", COMPILE, str(MSD)], env=env, capture_output=True, text=True,
                          timeout=300)
    if proc.returncode < 0:
        pytest.fail(f"the compile died of {signal.Signals(-proc.returncode).name}\n{proc.stderr[-2000:]}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def assert_closed_form(run: dict) -> None:
    t = np.array(run["t"])
    x, v = msd_closed_form(t, **MSD_PARAMS)
    assert run["states"] == ["mass.p", "spring.q"] and run["outputs"] == ["x", "vel", "P_damp", "E"]
    np.testing.assert_allclose(run["x"], x, rtol=0, atol=1e-7 * np.abs(x).max())
    np.testing.assert_allclose(run["vel"], v, rtol=0, atol=1e-7 * np.abs(v).max())


@pytest.fixture(scope="module")
def whole_cache(tmp_path_factory) -> Path:
    """A cache holding the mass-spring-damper as a first compile leaves it."""
    cache = tmp_path_factory.mktemp("whole") / "cache"
    first = run_compile(cache)
    assert first["warnings"] == [] and first["from_cache"] is False
    assert_closed_form(first)
    return cache


@pytest.fixture
def cache(whole_cache, tmp_path) -> Path:
    """A copy of the whole cache for one test to damage (new files: the copy maps nothing)."""
    copy = tmp_path / "cache"
    shutil.copytree(whole_cache, copy)
    return copy


def library_of(cache: Path) -> Path:
    (path,) = cache.rglob("libfbgm-*.so")
    return path


def info_file_of(cache: Path) -> Path:
    (path,) = (cache / "models").rglob("*.json")
    return path


def edit_info(cache: Path, change) -> None:
    path = info_file_of(cache)
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def truncate(cache):
    library = library_of(cache)
    os.truncate(library, library.stat().st_size // 2)


def zero_length(cache):
    os.truncate(library_of(cache), 0)


def random_bytes(cache):
    library = library_of(cache)
    library.write_bytes(np.random.default_rng(13).bytes(library.stat().st_size))


def foreign_elf(cache):
    import ctypes.util

    libc = Path("/lib/x86_64-linux-gnu/libc.so.6")
    shutil.copyfile(libc if libc.exists() else ctypes.util.find_library("c"), library_of(cache))


def foreign_executable(cache):
    shutil.copyfile("/bin/true", library_of(cache))


def deleted_library(cache):
    library_of(cache).unlink()


def deleted_record(cache):
    (library_of(cache).parent / build.MANIFEST).unlink()


def entry_is_a_file(cache):
    entry = library_of(cache).parent
    shutil.rmtree(entry)
    entry.write_bytes(b"not a folder")


LIBRARY_DAMAGE = {
    "entry_is_a_file": (entry_is_a_file, "unreadable"),
    "truncated": (truncate, "bytes long"),
    "zero_length": (zero_length, "bytes long"),
    "random_bytes": (random_bytes, "sha256"),
    "foreign_elf_libc": (foreign_elf, "bytes long"),
    "foreign_elf_true": (foreign_executable, "bytes long"),
    "deleted_so_folder_kept": (deleted_library, "is missing"),
    "no_size_and_hash": (deleted_record, "no size and hash"),
}


@pytest.mark.parametrize("damage", LIBRARY_DAMAGE, ids=str)
def test_a_damaged_library_is_removed_and_built_again(cache, damage):
    make, cause = LIBRARY_DAMAGE[damage]
    entry = library_of(cache).parent
    make(cache)
    healed = run_compile(cache)
    (warning,) = healed["warnings"]
    assert f"damaged cache entry {entry}" in warning and cause in warning, warning
    assert healed["from_cache"] is False  # built again
    assert_closed_form(healed)
    again = run_compile(cache)
    assert again["warnings"] == [] and again["from_cache"] is True
    assert_closed_form(again)
    assert not [p for p in cache.rglob("trash-*")] and not [p for p in cache.rglob("build-*")]


def runtime_of(cache: Path) -> Path:
    (path,) = (cache / build.RUNTIME_FOLDER).rglob("libfbgrt-*.so")
    return path


RUNTIME_DAMAGE = {
    "truncated": (lambda path: os.truncate(path, path.stat().st_size // 2), "bytes long"),
    "foreign_elf_true": (lambda path: shutil.copyfile("/bin/true", path), "bytes long"),
    "deleted": (lambda path: path.unlink(), "is missing"),
}


@pytest.mark.parametrize("damage", RUNTIME_DAMAGE, ids=str)
def test_a_damaged_runtime_library_is_removed_and_built_again(cache, damage):
    # The runtime is checked before the model that links it is loaded: the model's own entry is
    # whole and stays (it is loaded from the cache once the runtime is built again).
    make, cause = RUNTIME_DAMAGE[damage]
    runtime = runtime_of(cache)
    make(runtime)
    healed = run_compile(cache)
    (warning,) = healed["warnings"]
    assert f"damaged cache entry {runtime.parent}" in warning and cause in warning, warning
    assert healed["from_cache"] is True  # the model library was whole
    assert_closed_form(healed)
    assert build._damage(runtime_of(cache)) is None
    again = run_compile(cache)
    assert again["warnings"] == [] and again["from_cache"] is True
    assert_closed_form(again)


def test_two_processes_heal_the_same_entry_at_once(cache):
    # The lock file of the entry lets one of them remove and rebuild it; the other waits and
    # loads what the first built (it must not remove that in turn).
    truncate(cache)
    env = dict(os.environ, FINGERBG_CACHE=str(cache), PYTHONPATH=str(REPO))
    procs = [subprocess.Popen([sys.executable, "-c", COMPILE, str(MSD)], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    runs = [json.loads(out.strip().splitlines()[-1]) for out, _ in outs]
    assert sorted(len(r["warnings"]) for r in runs) == [0, 1]
    assert sorted(r["from_cache"] for r in runs) == [False, True]
    for run in runs:
        assert_closed_form(run)
    library_of(cache)  # exactly one library
    assert not list(cache.rglob("trash-*")) and not list(cache.rglob("build-*"))


def test_a_library_whose_record_matches_but_fails_to_load_is_built_again(cache):
    # A foreign ELF with a record written for it: it passes the size and hash check, and the
    # loader's own failure is what is caught.  (libc loads; /bin/true does not: a PIE executable.)
    library = library_of(cache)
    shutil.copyfile("/bin/true", library)
    build._write_manifest(library)
    healed = run_compile(cache)
    (warning,) = healed["warnings"]
    assert "failed to load" in warning and library.parent.name in warning
    assert healed["from_cache"] is False
    assert_closed_form(healed)
    assert run_compile(cache)["warnings"] == []


def shorten_states(data):
    data["state_names"], data["state_units"] = data["state_names"][:1], data["state_units"][:1]
    data["jacobian_rows"] = [r for r, c in zip(data["jacobian_rows"], data["jacobian_cols"]) if max(r, c) < 1]
    data["jacobian_cols"] = [0] * len(data["jacobian_rows"])


INFO_DAMAGE = {  # more faults of the schema are checked in process, below
    "shortened_state_list": (shorten_states, "lists 1 states, its library has 2"),
    "extra_outputs": (lambda d: (d["output_names"].extend(["ghost", "ghost2"]), d["output_units"].extend(["", ""])),
                      "lists 6 outputs, its library has 4"),
    "library_key_relative": (lambda d: d.update(library_key="../../x"), "library_key"),
    "library_key_absolute": (lambda d: d.update(library_key="/tmp/x" + "0" * 58), "library_key"),
    "malformed_json": ("{\"library_key\": \"ab", "not JSON"),
    "empty_file": ("", "not JSON"),
}


@pytest.mark.parametrize("damage", INFO_DAMAGE, ids=str)
def test_a_damaged_model_info_is_removed_and_written_again(cache, damage):
    change, cause = INFO_DAMAGE[damage]
    info_file = info_file_of(cache)
    if isinstance(change, str):
        info_file.write_text(change)
    else:
        edit_info(cache, change)
    healed = run_compile(cache)
    (warning,) = healed["warnings"]
    assert f"damaged cache entry {info_file}" in warning and cause in warning, warning
    assert healed["from_cache"] is True  # the library was whole: only the front end ran again
    assert_closed_form(healed)
    # written anew, and whole: the next compile would load it without a word
    assert validated_info(info_file.read_text()).state_names == ("mass.p", "spring.q")


def test_a_library_key_never_leaves_the_cache(tmp_path):
    for key in ("../../x", "/etc/" + "0" * 59, "0" * 63, "g" * 64, "A" * 64, None, 7):
        with pytest.raises(ValueError, match="not a cache key"):
            build.load_cached_library(key, tmp_path)
    assert not list(tmp_path.iterdir())  # nothing created either


# --------------------------------------------------------------------------- the checks themselves, in process


@pytest.fixture(scope="module")
def msd_info() -> dict:
    """What compile writes for the mass-spring-damper (the front end only: nothing is built)."""
    return json.loads(ModelInfo.of(analyse(MSD), "ab" * 32).to_json())


EXPRESSION_DEFAULTS = """\
fingerbg 1
param a = 2
param b = 3*a + sin(a)^2
param c = max(a, b) / atan2(a, 1) - exp(-b)
I mass(mass = c)
C spring(stiffness = b)
1 v
v -> mass, spring
output x = spring.q
"""


# Every function of the language in a default: a default the tree cannot carry makes the model
# uncacheable today; once it can, the checks must accept the new tree (this test then says so).
EVERY_FUNCTION_DEFAULT = EXPRESSION_DEFAULTS.replace("param c =", """\
param d = asinh(a) + acosh(1 + a) + atanh(a/4) + sign(a - 1) + step(a) + ramp(a - 1) + if(a < 1, a, 2*a)
param g = sqrt(a) + abs(-a) + min(a, 1, d) + tan(a/4) + asin(a/4) + acos(a/4) + atan(a) + sinh(a) + cosh(a) + tanh(a) + log(a)
param c =""")


def test_every_example_model_info_passes_the_checks(tmp_path):
    (tmp_path / "expr.bg").write_text(EXPRESSION_DEFAULTS)
    (tmp_path / "every_function.bg").write_text(EVERY_FUNCTION_DEFAULT)
    checked = []
    for path in sorted((REPO / "models" / "examples").glob("*.bg")) + sorted(tmp_path.glob("*.bg")):
        info = ModelInfo.of(analyse(path), "0123456789abcdef" * 4)
        if info.cacheable:
            assert validated_info(info.to_json()) == info, path.name
            checked.append(path.stem)
    assert {"expr", "every_function"} <= set(checked) and len(checked) >= 10, checked


BAD_FIELDS = [
    (lambda d: d.update(defaults=d["defaults"][:-1]), "defaults is not a list of 6"),
    (lambda d: d["defaults"].__setitem__(1, float("nan")), "neither a number"),
    (lambda d: d["defaults"].__setitem__(1, True), "neither a number"),
    (lambda d: d["defaults"].__setitem__(1, [["p", 0], [1]]), "neither a number"),  # reads itself
    (lambda d: d["defaults"].__setitem__(1, [["p", 0], []]), "reads a parameter it does not list"),
    (lambda d: d["defaults"].__setitem__(1, [["sin", ["p", 0], 2.0], [0]]), "'sin' has 2 operands"),
    (lambda d: d["defaults"].__setitem__(1, [["^", ["p", 0]], [0]]), "'^' has 1 operands"),
    (lambda d: d["defaults"].__setitem__(1, [["evil", ["p", 0]], [0]]), "'evil' is not an operator"),
    (lambda d: d["defaults"].__setitem__(1, [["p", True], [0]]), "reads a parameter it does not list"),
    (lambda d: d["defaults"].__setitem__(2, [["p", 0], [1, 0]]), "neither a number"),  # not ascending
    (lambda d: d["defaults"].__setitem__(1, [{"p": 0}, [0]]), "is not a number or [operator"),
    (lambda d: d["defaults"].__setitem__(1, [["+", "os.system('x')"], [0]]), "is not a number or [operator"),
    (lambda d: d.update(jacobian_rows=[0, 1, 0, 2]), "jacobian_rows is not a list of state indices"),
    (lambda d: d.update(jacobian_cols=[0, 0, 1]), "jacobian_rows has 4 entries, jacobian_cols 3"),
    (lambda d: d.update(output_names=["x", "x", "P_damp", "E"]), "output_names has a name twice"),
    (lambda d: d.update(warnings=[3]), "warnings is not a list of strings"),
    (lambda d: d.update(cacheable=False), "not cacheable"),
    (lambda d: d.pop("surfaces"), "missing fields ['surfaces']"),
    (lambda d: d.update(library_key="ab" * 31 + "\n"), "library_key"),
    (lambda d: d.update(library_key=d["library_key"].upper()), "library_key"),
    (lambda d: d.update(state_names="mass.p"), "state_names is not a list of strings"),
    (lambda d: d.update(evil=1), "unknown fields ['evil']"),
    (lambda d: d.update(input_names=["u"]), "defaults is not a list of 7"),  # an input needs its default
    (lambda d: d.update(input_names=["u", "u"], defaults=d["defaults"] + [0.0, 0.0]), "input_names has a name twice"),
    (lambda d: d.update(input_names="u"), "input_names is not a list of strings"),
    (lambda d: d.update(widths="w"), "widths is not a list"),
    (lambda d: d.update(widths=[["w", [["p", 9], [9]]]]), "smoothing width 0 is not [description"),
    (lambda d: d.update(widths=[["w", [["evil", ["p", 0]], [0]]]]), "smoothing width 0: 'evil' is not an operator"),
    # A unit reaches HTML, plots and netCDF attributes: only what a model file may write passes.
    (lambda d: d.update(output_units=["m", "m/s"]), "output_units is not a list of 4 strings, one per output"),
    (lambda d: d.update(state_units=["", 7]), "state_units is not a list of 2 strings"),
    (lambda d: d["output_units"].__setitem__(0, "<script>alert(1)</script>"), "the unit of output 'x' holds '<'"),
    (lambda d: d["parameter_units"].__setitem__(1, "N*/m"), "the unit of parameter 'k' holds /* or */"),
    (lambda d: d["parameter_units"].__setitem__(1, "m" * 41), "is longer than 40 characters"),
]


@pytest.mark.parametrize("change, cause", BAD_FIELDS, ids=[c for _, c in BAD_FIELDS])
def test_info_schema_faults_are_named(msd_info, change, cause):
    data = json.loads(json.dumps(msd_info))
    change(data)
    with pytest.raises(InvalidModelInfo) as caught:
        validated_info(json.dumps(data))
    assert cause in str(caught.value)


@pytest.mark.parametrize("text", ["[1, 2]", "[" * 100_000, "{} x", '{"library_key": NaN}'])
def test_info_that_is_no_json_object_is_refused(text):
    with pytest.raises(InvalidModelInfo, match="not JSON|not a JSON object|missing fields"):
        validated_info(text)


def test_a_deep_default_tree_is_checked_without_recursion():
    from fingerbg_compiler.info import _tree_fault

    tree = ["p", 0]
    for _ in range(100_000):  # far deeper than Python's recursion limit
        tree = ["+", tree, 1.0]
    assert _tree_fault(tree, {0}) is None
    assert "reads a parameter it does not list" in _tree_fault(tree, {1})


def test_info_against_the_library_shape(msd_info):
    info = validated_info(json.dumps(msd_info))
    shape = LibraryShape(2, 6, 4, 0, (0, 1, 0, 1), (0, 0, 1, 1))
    check_against_library(info, shape)
    for other, cause in ((LibraryShape(3, 6, 4, 0, (0, 1, 0, 1), (0, 0, 1, 1)), "lists 2 states"),
                         (LibraryShape(2, 7, 4, 0, (0, 1, 0, 1), (0, 0, 1, 1)), "lists 6 parameters"),
                         (LibraryShape(2, 6, 3, 0, (0, 1, 0, 1), (0, 0, 1, 1)), "lists 4 outputs"),
                         (LibraryShape(2, 6, 4, 1, (0, 1, 0, 1), (0, 0, 1, 1)), "lists 0 switching surfaces"),
                         (LibraryShape(2, 6, 4, 0, (0, 1, 1), (0, 0, 1)), "lists 4 Jacobian entries"),
                         (LibraryShape(2, 6, 4, 0, (1, 0, 0, 1), (0, 0, 1, 1)), "Jacobian pattern")):
        with pytest.raises(InvalidModelInfo, match=cause):
            check_against_library(info, other)


def test_modules_that_only_use_models_leave_the_cache_valid(tmp_path):
    """Editing analysis.py or the builder must not make every cached model stale (the finger's front
    end costs ~35 s); editing a pipeline stage must."""
    from fingerbg_compiler.model import _USERS_OF_MODELS

    root = Path(__file__).resolve().parent.parent
    for folder in ("fingerbg_compiler", "templates", "csrc"):
        shutil.copytree(root / folder, tmp_path / folder, ignore=shutil.ignore_patterns("__pycache__"))
    assert all((tmp_path / "fingerbg_compiler" / name).is_file() for name in _USERS_OF_MODELS)

    def fingerprint():
        code = "from fingerbg_compiler.model import _compiler_fingerprint; print(_compiler_fingerprint())"
        return subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(tmp_path)},
                              capture_output=True, text=True, check=True).stdout

    before = fingerprint()
    for name in ("analysis.py", "builder.py"):
        with open(tmp_path / "fingerbg_compiler" / name, "a") as fh:
            fh.write("\n# edited\n")
    assert fingerprint() == before
    with open(tmp_path / "fingerbg_compiler" / "codegen.py", "a") as fh:
        fh.write("\n# edited\n")
    assert fingerprint() != before


def test_the_inputs_are_in_the_cached_info(tmp_path):
    """A model with an input loads from the cache with its input and the input's default, and its
    library's parameter vector (the parameters and then the inputs) agrees with the info."""
    with mock.patch.object(model_module, "_FRONTENDS", OrderedDict()), mock.patch.object(model_module, "_INFOS", {}):
        fresh = fb.compile(REPO / "models" / "examples" / "rc_driven.bg", cache_dir=tmp_path)
        model_module._FRONTENDS.clear()
        model_module._INFOS.clear()
        cached = fb.compile(REPO / "models" / "examples" / "rc_driven.bg", cache_dir=tmp_path)
    assert cached._front is None and cached.input_names == fresh.input_names == ("u",)
    assert cached.info.defaults == (2.0, 0.25, 0.0)
    r = cached.simulate(t_end=1.0, dt=1.0, inputs={"u": 1.0}, rtol=1e-10, atol=1e-12)
    assert r["v_C"][-1] == pytest.approx(1 - math.exp(-2.0), rel=1e-8)


def test_units_round_trip_through_the_cache(msd_info):
    # mass_spring_damper.bg writes a unit on every parameter and output; its states have none.
    info = validated_info(json.dumps(msd_info))
    assert info.units() == {"m": "kg", "k": "N/m", "b": "N*s/m", "F0": "N", "omega": "rad/s", "x0": "m",
                            "x": "m", "vel": "m/s", "P_damp": "W", "E": "J"}
    assert info.state_units == ("", "")
    older = {k: v for k, v in msd_info.items() if not k.endswith("_units")}  # written before units were kept
    assert validated_info(json.dumps(older)).units() == {}
