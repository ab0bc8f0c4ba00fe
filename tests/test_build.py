"""Stages 5-6 (codegen.py, build.py): generated C, the library cache, concurrency.

The cache claims are checked from outside: a second process with a broken C
compiler (CC=/bin/false) must still load the model, and the same broken
compiler with an empty cache must fail -- which proves the variable really
reaches the compiler.
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import fingerbg_compiler as fb
from fingerbg_compiler import build
from fingerbg_compiler.errors import BuildError

REPO = Path(__file__).resolve().parent.parent

MSD = """\
fingerbg 1
# mass, spring, damper driven by a sine force
param m     = 1.0   [kg]
param k     = 40.0  [N/m]
param b     = 0.8   [N*s/m]
param F0    = 2.0   [N]
param omega = 3.0   [rad/s]
param x0    = 0.05  [m]

Se drive(e = F0*sin(omega*t))
I  mass(mass = m)
C  spring(stiffness = k, q0 = x0)
R  damper(resistance = b)
1  v

drive -> v -> mass, spring, damper

output x = spring.q
output P = damper.e*damper.f
"""

# The same model with every name chosen to collide with C: libc functions, C
# keywords, and the identifiers of the generated code and the runtime itself.
# Units try to end the C comment they are printed in.
HOSTILE = """\
fingerbg 1
# mass, spring, damper driven by a sine force
param x     = 1.0   [kg]
param xdot  = 40.0  [N/m]
param v0    = 0.8   [N*s/m]
param MODEL = 2.0   [N]
param sin   = 3.0   [rad/s]
param y     = 0.05  [m]

Se main(e = MODEL*sin(sin*t))
I  printf(mass = x)
C  return(stiffness = xdot, q0 = y)
R  double(resistance = v0)
1  exit

main -> exit -> printf, return, double

output abort = return.q
output fbgm_simulate = double.e*double.f
"""

TF_GY = """\
fingerbg 1
param ratio = 2
Se a(e = 1)
TF n(ratio = ratio)
GY g(modulus = 3)
C  c(stiffness = 1)
R  r(resistance = 0.5)
0  j
a -> n -> g -> j -> c, r
output q = c.q
"""


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    path = tmp_path_factory.mktemp("build_cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("FINGERBG_CACHE", str(path))
        yield path


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("build_models")
    out = {}
    for name, text in {"msd": MSD, "hostile": HOSTILE, "tfgy": TF_GY}.items():
        (folder / f"{name}.bg").write_text(text)
        out[name] = folder / f"{name}.bg"
    return out


@pytest.fixture(scope="module")
def msd(cache, files):
    return fb.compile(files["msd"])


@pytest.fixture(scope="module")
def tfgy(cache, files):
    return fb.compile(files["tfgy"])


def strip_comments(code: str) -> str:
    """The code without its comments and string literals (the names of the C API's tables)."""
    return re.sub(r'"(?:\\.|[^"\\])*"', '""', re.sub(r"/\*.*?\*/", "", code, flags=re.S))


# --------------------------------------------------------------------------- cache, seen from outside

SCRIPT = r"""
import json, sys
import fingerbg_compiler as fb
try:
    m = fb.compile(sys.argv[1])
except fb.BuildError as exc:
    print(json.dumps({"error": type(exc).__name__, "message": str(exc)}))
    sys.exit(3)
r = m.simulate(t_end=1.0, dt=0.25)
print(json.dumps({"from_cache": m.library.from_cache, "key": m.library.key,
                  "path": str(m.library.path), "q": r["spring.q"].tolist()}))
"""


def run_compile(model: Path, cache: Path, broken_compiler: bool) -> subprocess.CompletedProcess:
    env = dict(os.environ, FINGERBG_CACHE=str(cache))
    if broken_compiler:
        env.update(CC="/bin/false", LDSHARED="/bin/false", CXX="/bin/false")
    return subprocess.run([sys.executable, "-c", SCRIPT, str(model)], env=env, capture_output=True,
                          text=True, timeout=120, cwd=str(model.parent))


@pytest.mark.slow
def test_second_compile_in_another_process_does_not_run_the_compiler(tmp_path, files):
    cache = tmp_path / "cache"
    first = run_compile(files["msd"], cache, broken_compiler=False)
    assert first.returncode == 0, first.stderr
    a = json.loads(first.stdout.strip().splitlines()[-1])
    assert a["from_cache"] is False
    assert Path(a["path"]).is_file() and Path(a["path"]).is_relative_to(cache)

    second = run_compile(files["msd"], cache, broken_compiler=True)
    assert second.returncode == 0, second.stdout + second.stderr
    b = json.loads(second.stdout.strip().splitlines()[-1])
    assert b["from_cache"] is True
    assert b["key"] == a["key"] and b["path"] == a["path"]
    assert b["q"] == a["q"]


def test_broken_compiler_with_empty_cache_fails(tmp_path, files):
    # Proves that CC=/bin/false reaches the compiler, so the test above is meaningful.
    proc = run_compile(files["msd"], tmp_path / "empty_cache", broken_compiler=True)
    assert proc.returncode == 3, proc.stdout + proc.stderr
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    assert info["error"] == "BuildError"
    assert "C compiler failed" in info["message"]
    # a failed build leaves no library behind
    assert not list((tmp_path / "empty_cache").rglob("*.so"))


def test_build_error_in_process(tmp_path, monkeypatch):
    monkeypatch.setenv("CC", "/bin/false")
    monkeypatch.setenv("LDSHARED", "/bin/false")
    # a model no other test compiles, so neither the cache nor this process has it
    text = MSD.replace("output P", "output unique_to_this_test = 3*spring.q\noutput P")
    with pytest.raises(BuildError, match="C compiler failed"):
        fb.compile(text, cache_dir=tmp_path)


# --------------------------------------------------------------------------- the cache in one process


def test_library_lives_in_the_cache(msd, cache):
    lib = msd.library
    assert lib.path.is_file() and lib.path.is_relative_to(cache)
    assert (lib.path.parent / "model.c").read_text() == msd.source.code
    assert lib.path.parent.name == lib.key


def test_changing_a_parameter_default_does_not_recompile(msd, cache, files, tmp_path):
    changed = tmp_path / "msd.bg"  # same file name: the name is printed in a C comment
    changed.write_text(MSD.replace("param k     = 40.0", "param k     = 55.0"))
    before = sorted(cache.rglob("*.so"))
    other = fb.compile(changed)
    assert other.library.key == msd.library.key
    assert other.source.code == msd.source.code
    assert other.library.from_cache is True
    assert sorted(cache.rglob("*.so")) == before
    # ... and the new default is used
    assert other.defaults["k"] == 55.0 and msd.defaults["k"] == 40.0
    a = msd.simulate(t_end=2.0, dt=0.5)["spring.q"]
    b = other.simulate(t_end=2.0, dt=0.5)["spring.q"]
    c = msd.simulate(t_end=2.0, dt=0.5, params={"k": 55.0})["spring.q"]
    assert not np.allclose(a, b)
    np.testing.assert_array_equal(b, c)


def test_same_model_twice_in_one_process_is_the_same_library(msd, files):
    again = fb.compile(files["msd"])
    assert again.library.from_cache is True
    assert again.library.key == msd.library.key
    assert again.library.lib is msd.library.lib


# --------------------------------------------------------------------------- generated C


def test_c_comments_name_every_element_and_its_line(msd, files):
    code = msd.source.code
    graph = msd.causal.graph
    for element in graph.elements:
        tag = f"{element.kind} {element.name} (msd.bg:{element.location.line})"
        assert f"/* {tag}" in code, f"no comment for {tag}"
    assert "/* Se drive (msd.bg:10): e = F0*sin(omega*t) */" in code
    assert "/* C spring (msd.bg:12): stiffness = k */" in code
    assert "Generated by fingerbg_compiler" in code and "msd.bg" in code
    # the state and parameter tables in the header comment
    assert "x[0]  mass.p" in code and "x[1]  spring.q" in code
    assert "p[1]  k [N/m]" in code


def test_a_unit_that_would_end_a_c_comment_is_refused_at_its_place(cache):
    # (units never go into the C code; the parser refuses what could mean something there anyway)
    with pytest.raises(fb.ModelError, match=r"<string>:3:15: error: the unit \[\*/ int evil; /\*\] holds ';'"):
        fb.compile(HOSTILE.replace("param x     = 1.0   [kg]", "param x = 1.0 [*/ int evil; /*]"))


def test_no_model_identifier_in_c_code(cache, files, msd):
    hostile = fb.compile(files["hostile"])
    code = strip_comments(hostile.source.code)
    identifiers = set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", code))
    for name in ("main", "printf", "exit", "abort", "evil"):
        assert name not in identifiers, f"model name {name!r} leaked into C code"
    # Outside comments, the C code uses exactly the identifiers of the same model with plain
    # names (sympy may order the factors of a product differently, so compare the sets).
    plain = set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", strip_comments(msd.source.code)))
    assert identifiers == plain
    assert "int evil" not in code
    # the names are in the C API's string tables, escaped: they cannot end the literal or form a trigraph
    assert '{ "printf.p", "return.q", }' in hostile.source.code
    assert '"*/ int evil; /*"' not in hostile.source.code
    # ... and it works, with the same answer
    a = hostile.simulate(t_end=3.0, dt=0.1)
    b = msd.simulate(t_end=3.0, dt=0.1)
    assert hostile.state_names == ("printf.p", "return.q")
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a["abort"], b["x"])
    np.testing.assert_array_equal(a["fbgm_simulate"], b["P"])


# --------------------------------------------------------------------------- several models, threads


def test_two_models_in_one_process(msd, tfgy):
    assert msd.library.key != tfgy.library.key
    a1 = msd.simulate(t_end=2.0, dt=0.5)
    q = tfgy.simulate(t_end=30.0, dt=10.0)["q"]
    a2 = msd.simulate(t_end=2.0, dt=0.5)
    np.testing.assert_array_equal(a1.states, a2.states)
    # TF: e2 = e1/2 = 0.5; GY: f2 = e1/3 -> 1/6; steady state of the RC: q = (1/6)*0.5 = 1/12
    assert q[-1] == pytest.approx(1 / 12, rel=1e-4)
    assert tfgy.state_names == ("c.q",) and msd.state_names == ("mass.p", "spring.q")


def test_threads_simulate_at_once(msd, tfgy):
    jobs = [
        (msd, dict(t_end=40.0, dt=0.01)),
        (tfgy, dict(t_end=40.0, dt=0.01)),
        (msd, dict(t_end=40.0, dt=0.01, params={"k": 10.0, "b": 0.1})),
        (tfgy, dict(t_end=40.0, dt=0.01, params={"ratio": 5.0})),
    ]
    serial = [model.simulate(**kw) for model, kw in jobs]
    repeats = 3
    results: dict[tuple[int, int], object] = {}
    failures = []
    barrier = threading.Barrier(len(jobs))

    def work(i):
        model, kw = jobs[i]
        try:
            barrier.wait(timeout=30)
            for r in range(repeats):
                results[(i, r)] = model.simulate(**kw)
        except BaseException as exc:  # noqa: BLE001
            failures.append((i, exc))

    threads = [threading.Thread(target=work, args=(i,)) for i in range(len(jobs))]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=120)
    assert not failures, failures
    assert len(results) == len(jobs) * repeats
    for (i, r), res in results.items():
        np.testing.assert_array_equal(res.states, serial[i].states, err_msg=f"job {i}, repeat {r}")
        np.testing.assert_array_equal(res.outputs, serial[i].outputs, err_msg=f"job {i}, repeat {r}")
    # the jobs really are different
    assert not np.allclose(serial[0].states, serial[2].states)
    assert not np.allclose(serial[1].states, serial[3].states)


def test_simulate_releases_the_gil_so_two_threads_simulate_at_once(msd):
    # With a switch interval of an hour the interpreter does not take the GIL from a thread that
    # holds it: the main thread runs again while the other simulates only if simulate() gives
    # the GIL up inside its C call.  The main thread then checks where the other one is (in
    # the C call of Model._integrate, not finished) and runs a second simulation meanwhile;
    # both must be what the closed form says.
    from test_examples import msd_closed_form

    params = {"k": 10.0, "b": 0.05}
    kwargs = dict(t_end=3000.0, dt=0.01, params=params, rtol=1e-10, atol=1e-12)
    started, done, results = threading.Event(), threading.Event(), {}

    def long_run():
        started.set()
        results["thread"] = msd.simulate(**kwargs)
        done.set()

    saved = sys.getswitchinterval()
    sys.setswitchinterval(3600.0)
    try:
        worker = threading.Thread(target=long_run)
        worker.start()
        started.wait()
        # Each sleep gives the GIL up; the main thread has it back only when the worker gives it up
        # too (numpy does for large arrays), until the worker is in the C call of _integrate.
        where = None
        while where != "_integrate" and not done.is_set():
            time.sleep(1e-4)
            frame = sys._current_frames().get(worker.ident)
            where = frame.f_code.co_name if frame is not None else None
        finished = done.is_set()
        results["main"] = msd.simulate(**{**kwargs, "t_end": 30.0})
    finally:
        sys.setswitchinterval(saved)
        worker.join()
    assert where == "_integrate" and not finished
    for r in results.values():
        x, v = msd_closed_form(r.t, m=1.0, k=10.0, b=0.05, F0=2.0, omega=3.0, x0=0.05)
        np.testing.assert_allclose(r["x"], x, rtol=0, atol=1e-6 * np.abs(x).max())
    np.testing.assert_array_equal(results["main"].states, results["thread"].states[:len(results["main"].t)])


@pytest.mark.slow
def test_two_processes_building_the_same_model_at_once(tmp_path, files):
    # Both race to publish the same cache entry; both must succeed with the same library.
    cache = tmp_path / "race"
    env = dict(os.environ, FINGERBG_CACHE=str(cache))
    for var in ("CC", "LDSHARED", "CXX"):
        env.pop(var, None)
    procs = [subprocess.Popen([sys.executable, "-c", SCRIPT, str(files["msd"])], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    a, b = (json.loads(o.strip().splitlines()[-1]) for o, _ in outs)
    assert a["key"] == b["key"] and a["path"] == b["path"] and a["q"] == b["q"]
    assert len(list(cache.rglob("libfbgm-*.so"))) == 1 and len(list(cache.rglob("libfbgrt-*.so"))) == 1
    assert not [p for p in cache.iterdir() if p.name.startswith("build-")]  # no leftover work folders


def test_library_path_exists_for_a_second_cache_folder(msd, files, tmp_path):
    other = fb.compile(files["msd"], cache_dir=tmp_path / "second")
    assert other.library.path.is_file()


def _assert_same_numbers(a, b):
    """Two builds of the diode clamp compute bit for bit the same RHS, Jacobian and simulation."""
    import numpy as np

    for x in ([0.0], [1e-3], [1.5e-3]):
        assert np.array_equal(a.rhs(0.1, x), b.rhs(0.1, x))
        assert np.array_equal(a.jacobian(0.1, x), b.jacobian(0.1, x))
    ra, rb = a.simulate(t_end=0.1, dt=0.01), b.simulate(t_end=0.1, dt=0.01)
    assert np.array_equal(ra.states, rb.states) and np.array_equal(ra.outputs, rb.outputs)


def test_split_functions_compute_the_same(monkeypatch, tmp_path):
    """Large programs are emitted as part functions filling a values array; the numbers must not change."""
    import fingerbg_compiler as fb
    from fingerbg_compiler import codegen

    path = Path(__file__).resolve().parent.parent / "models" / "examples" / "causality" / "diode_clamp.bg"
    whole = fb.compile(path, cache_dir=tmp_path / "a")
    monkeypatch.setattr(codegen, "PART_SIZE", 2)
    split = fb.compile(path, cache_dir=tmp_path / "b")
    assert "_part1(" in split.source.code and "_part1(" not in whole.source.code
    _assert_same_numbers(split, whole)


def test_part_functions_in_separate_translation_units_compute_the_same(monkeypatch, tmp_path):
    """Large generated C has its part functions compiled as separate units, in parallel: the
    library must compute exactly what the one-unit library computes, and export nothing new."""
    import fingerbg_compiler as fb
    from fingerbg_compiler import build, codegen

    path = Path(__file__).resolve().parent.parent / "models" / "examples" / "causality" / "diode_clamp.bg"
    monkeypatch.setattr(codegen, "PART_SIZE", 2)
    whole = fb.compile(path, cache_dir=tmp_path / "a")
    code, units = build.split_parts(whole.source.code, 3)
    assert len(units) == 3 and "static int model_rhs_part0(" not in code
    assert sum(u.count("int model_") for u in units) == whole.source.code.count("static int model_") - \
        code.count("static int model_")
    monkeypatch.setattr(build, "PARALLEL_SOURCE_BYTES", 0)
    monkeypatch.setattr(build.os, "cpu_count", lambda: 3)  # split whatever this machine has
    compiled = []
    original = build._compile_units
    monkeypatch.setattr(build, "_compile_units", lambda units, *a: compiled.append(len(units)) or original(units, *a))
    build._loaded.clear()
    split = fb.compile(path, cache_dir=tmp_path / "b")
    # the main code is a unit of its own, compiled with the parts (the first core gets fewer parts)
    _, alongside = build.split_parts(whole.source.code, 3, main_alongside=True)
    assert 2 <= len(alongside) <= 3 and compiled == [1 + len(alongside)] and not split.library.from_cache
    _assert_same_numbers(split, whole)
    symbols = subprocess.run(["nm", "-D", "--defined-only", str(split.library.path)], capture_output=True,
                             text=True).stdout
    assert "_part0" not in symbols


def test_compile_flags_by_source_size(msd):
    from fingerbg_compiler import build
    from fingerbg_compiler.codegen import CSource

    small = build.compile_flags(msd.source)
    assert "-O2" in small and "-g0" in small and len(msd.source.code) <= build.LARGE_SOURCE_BYTES
    huge = CSource(" " * (build.LARGE_SOURCE_BYTES + 1), "", 0, 0, 0)
    flags = build.compile_flags(huge)
    assert "-O1" in flags and "-O2" not in flags and "-g0" in flags
    assert set(build.LARGE_SOURCE_EXTRA_FLAGS) <= set(flags) and not set(build.LARGE_SOURCE_EXTRA_FLAGS) & set(small)
    assert build.COMPILE_FLAGS == small  # the default list itself is unchanged


@pytest.mark.skipif(subprocess.run(["which", "objdump"], capture_output=True).returncode != 0, reason="no objdump")
def test_large_source_flags_change_no_machine_code(msd, tmp_path):
    """The flags a large model gets besides -O1 only save the C compiler time: the generated code
    compiles to the same machine code with and without them (objdump of the object files)."""
    from fingerbg_compiler.resources import resource_dir

    (tmp_path / "model.c").write_text(msd.source.code)
    listings = []
    for extra in ([], build.LARGE_SOURCE_EXTRA_FLAGS):
        obj = tmp_path / f"model{len(listings)}.o"
        subprocess.run(build._compiler() + ["-c"] + build.BASE_FLAGS + build.MODEL_FLAGS + ["-O1", "-g0", "-std=c99",
                       "-fno-math-errno"] + extra + [f"-I{resource_dir('csrc')}", str(tmp_path / "model.c"),
                       "-o", str(obj)], check=True)
        dump = subprocess.run(["objdump", "-d", str(obj)], capture_output=True, text=True, check=True).stdout
        listings.append(dump.split("\n", 2)[2])  # (the first lines name the file)
    assert listings[0] == listings[1] and "model_rhs" in listings[0]


@pytest.mark.slow
def test_a_model_compiled_before_loads_without_the_front_end(tmp_path):
    """Second compile in a fresh process: names, defaults, events and the Jacobian come from the cached
    ModelInfo, the symbolic work is skipped, and the answers are those of a full compile."""
    lib = tmp_path / "lib.bg"
    lib.write_text("fingerbg 1\nmodel Spring(a)\n    param k = 100\n    C s(e = k*max(q, 0), q0 = 0.01)\n"
                   "    a -> s\nend\n")
    main = tmp_path / "m.bg"
    main.write_text('fingerbg 1\nimport "lib.bg"\nparam m = 2\nparam k2 = 4*m\nI mass(mass = m)\n'
                    "Se g(e = -1)\n1 v\ng -> v -> mass\nSpring sp(k = k2*25)\nv -> sp.a\noutput x = sp.s.q\n")
    script = ("import sys, json, fingerbg_compiler as fb\n"
              "m = fb.compile(sys.argv[1])\n"
              "r = m.simulate(t_end=2, dt=0.5, params={'m': 3})\n"
              "print(json.dumps({'front': m._front is not None, 'x': list(r['x']), 'events': len(r.events),"
              " 'k2': m.defaults['k2'], 'sp.k': m.defaults['sp.k'], 'jac': m.jacobian(0, [0.1, 0.02]).tolist()}))\n")
    env = {**os.environ, "FINGERBG_CACHE": str(tmp_path / "cache")}

    def run():
        out = subprocess.run([sys.executable, "-c", script, str(main)], env=env, capture_output=True, text=True,
                             check=True).stdout
        return json.loads(out.strip().splitlines()[-1])

    first, second = run(), run()
    assert first["front"] and not second["front"]
    assert first == {**second, "front": True}
    assert second["k2"] == 8 and second["sp.k"] == 200 and second["events"] >= 1
    # an edit of the imported file is a different model
    lib.write_text(lib.read_text().replace("param k = 100", "param k = 50"))
    third = run()
    assert third["front"]


# --------------------------------------------------------------------------- which SUNDIALS a model links

# Loads scikits.odes (the reference, linked to Debian's libsundials_cvode at /usr) before the model
# (whose runtime library links libsundials_cvodes of the SUNDIALS that build.py picks), runs both, and reports which files
# the process maps and where the loader bound the model's and the reference's calls (LD_DEBUG).
LINKING_SCRIPT = r"""
import json, sys
import scikits.odes.sundials.cvode  # Debian's libsundials_cvode, nvecserial, sunmatrixdense/band first
import fingerbg_compiler as fb
m = fb.compile(sys.argv[1])
ours = m.simulate(t_end=2.0, dt=0.25, linear_solver="klu")
reference = m.reference().simulate(t_end=2.0, dt=0.25)
maps = sorted({line.split()[-1] for line in open("/proc/self/maps") if "libsundials" in line})
print(json.dumps({"maps": maps, "ours": ours["spring.q"].tolist(), "reference": reference["spring.q"].tolist()}))
"""


def run_linking_script(model: Path, tmp_path: Path, **env_changes) -> tuple[dict, str, dict]:
    """(the script's report, its stderr, {(calling file, symbol): file bound to}) for a fresh process."""
    env = {k: v for k, v in os.environ.items() if k != "SUNDIALS_DIR"}
    env.update(FINGERBG_CACHE=str(tmp_path / "cache"), LD_DEBUG="bindings", LD_DEBUG_OUTPUT=str(tmp_path / "ld"),
               **env_changes)
    proc = subprocess.run([sys.executable, "-c", LINKING_SCRIPT, str(model)], env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    bindings = {}
    for log in tmp_path.glob("ld.*"):
        for m in re.finditer(r"binding file (\S+) \[\d+\] to (\S+) \[\d+\]: normal symbol `(\w+)'", log.read_text()):
            bindings[(m.group(1), m.group(3))] = m.group(2)
    return json.loads(proc.stdout.strip().splitlines()[-1]), proc.stderr, bindings


def bound(bindings: dict, caller: str, symbol: str) -> str:
    found = [to for (who, sym), to in bindings.items() if sym == symbol and caller in who]
    assert len(set(found)) == 1, (caller, symbol, found)
    return found[0]


def test_sundials_dir_overrides_and_an_unstamped_prefix_is_not_used(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.delenv("SUNDIALS_DIR", raising=False)
    prefix = build.optimised_sundials_prefix()
    assert prefix == tmp_path / "fingerbg-sundials" / f"sundials-{build.OPTIMISED_SUNDIALS_VERSION}-release"
    (prefix / "lib").mkdir(parents=True)  # an interrupted build: no stamp yet
    assert build.sundials_prefix() == ""
    (prefix / build.OPTIMISED_SUNDIALS_STAMP).write_text("sundials 6.4.1 ...")
    assert build.sundials_prefix() == str(prefix)
    monkeypatch.setenv("SUNDIALS_DIR", "/opt/sundials-7")
    assert build.sundials_prefix() == "/opt/sundials-7"


def test_debian_fallback_warns_once_naming_the_cost(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))  # no optimised build there
    monkeypatch.delenv("SUNDIALS_DIR", raising=False)
    monkeypatch.setattr(build, "_warned_unoptimised", threading.Event())
    first, second = build.sundials_libraries(), build.sundials_libraries()
    assert first == second and first[0] == "sundials_cvodes" and "sundials_cvode" not in first
    lines = [line for line in capsys.readouterr().err.splitlines() if "SUNDIALS" in line]
    assert lines == [build.UNOPTIMISED_WARNING]
    assert "unoptimised" in lines[0] and "slower per step" in lines[0] and "scripts/setup.sh" in lines[0]


@pytest.mark.slow
def test_the_optimised_sundials_is_linked_by_default_beside_the_reference(tmp_path, files):
    """With scripts/setup.sh's build present, a model links its CVODES (not Debian's CVODE) and, in the same
    process as scikits.odes on Debian's CVODE, every SUNDIALS call of the model binds into that prefix
    while the reference's bind into Debian's library; both answer the same."""
    prefix = build.optimised_sundials_prefix()
    if not (prefix / build.OPTIMISED_SUNDIALS_STAMP).is_file():
        pytest.skip(f"no optimised SUNDIALS at {prefix} (scripts/setup.sh could not build it)")
    report, stderr, bindings = run_linking_script(files["msd"], tmp_path)
    assert build.UNOPTIMISED_WARNING not in stderr
    ours = [p for p in report["maps"] if p.startswith(str(prefix))]
    assert any(Path(p).name.startswith("libsundials_cvodes.so") for p in ours), report["maps"]
    assert not any(Path(p).name.startswith("libsundials_cvode.so") for p in ours)  # CVODES only
    assert any(p.startswith("/usr/") and "libsundials_cvode.so" in p for p in report["maps"])  # the reference's
    for symbol in ("CVodeCreate", "CVodeInit", "SUNContext_Create", "N_VNew_Serial", "SUNSparseMatrix",
                   "SUNLinSol_KLU"):
        assert bound(bindings, "libfbgrt-", symbol).startswith(str(prefix)), symbol
    for symbol in ("CVodeCreate", "N_VNew_Serial"):
        assert not bound(bindings, "scikits/odes", symbol).startswith(str(prefix)), symbol
    np.testing.assert_allclose(report["ours"], report["reference"], rtol=1e-5, atol=1e-8)


@pytest.mark.slow
def test_without_the_optimised_build_models_link_debians_cvodes(tmp_path, files):
    report, stderr, bindings = run_linking_script(files["msd"], tmp_path, XDG_CACHE_HOME=str(tmp_path / "empty"))
    assert stderr.count(build.UNOPTIMISED_WARNING) == 1
    assert all(p.startswith("/usr/") for p in report["maps"]), report["maps"]
    assert "libsundials_cvodes.so" in bound(bindings, "libfbgrt-", "CVodeCreate")
    np.testing.assert_allclose(report["ours"], report["reference"], rtol=1e-5, atol=1e-8)


@pytest.mark.slow
def test_a_model_cached_against_debians_sundials_is_rebuilt_once_the_optimised_one_is_there(tmp_path, files):
    prefix = build.optimised_sundials_prefix()
    if not (prefix / build.OPTIMISED_SUNDIALS_STAMP).is_file():
        pytest.skip(f"no optimised SUNDIALS at {prefix} (scripts/setup.sh could not build it)")
    script = ("import sys, fingerbg_compiler as fb\n"
              "m = fb.compile(sys.argv[1]); m.simulate(t_end=0.1)\n"
              "print(sorted({l.split()[-1] for l in open('/proc/self/maps') if 'libsundials_cvodes' in l}))\n")
    env = {k: v for k, v in os.environ.items() if k != "SUNDIALS_DIR"}
    env["FINGERBG_CACHE"] = str(tmp_path / "cache")  # one cache for both runs

    def mapped(**changes):
        return subprocess.run([sys.executable, "-c", script, str(files["msd"])], env={**env, **changes},
                              capture_output=True, text=True, check=True, timeout=300).stdout
    assert "/usr/lib" in mapped(XDG_CACHE_HOME=str(tmp_path / "empty"))  # Debian's, and now cached
    assert str(prefix) in mapped()


# A junction's effort sum whose rounding depends on the order of its terms: (A + B) + C = 1, but
# (B + C) + A = 0 in doubles (1 is below half an ulp of 1e16).  Six storages and two bonds before it
# make its bonds b9, b10, b11, which sympy orders as text (b10, b11, b9); the C sums them in the order
# the bonds were made in both models, so a model that only adds bonds elsewhere rounds the same.
ORDERED_SUM = """param A = 1e16
param B = -1e16
param C = 1
MSe s1(e = A*sin(t))
MSe s2(e = B*sin(t))
MSe s3(e = C*sin(t))
I mass(mass = 1)
1 j
s1 -> j
s2 -> j
s3 -> j
j -> mass
"""
BONDS_BEFORE = "Sf z(f = 0)\nR r(resistance = 1)\n1 k\nz -> k\n" + "".join(
    f"C c{i}(stiffness = 1)\nk -> c{i}\n" for i in range(6)) + "k -> r\n"


def test_a_junction_sums_its_bonds_in_the_order_they_were_made():
    alone = fb.compile("fingerbg 1\n" + ORDERED_SUM)
    after = fb.compile("fingerbg 1\n" + BONDS_BEFORE + ORDERED_SUM)
    (sum_after,) = [a.expr for a in after.equations.assignments
                    if a.targets[0] == after.equations.derivatives[after.state_names.index("mass.p")]]
    assert [s.name for s in sum_after.args] == ["b10.e", "b11.e", "b9.e"]  # sympy's order: as text
    derivatives = [m.rhs(np.pi / 2, np.zeros(len(m.state_names)))[m.state_names.index("mass.p")]
                   for m in (alone, after)]
    assert derivatives == [(1e16 + -1e16) + 1.0] * 2 == [1.0, 1.0]
