"""Stage 6 (build.py, csrc/fbg_api.c, csrc/fbg_model_api.h): the model as a plain C library.

`fingerbg compile MODEL -o DIR` writes the model library, its runtime library and the headers of
the C API.  A C program (tests/c_api/run_model.c) is compiled against those headers, linked with
the model library alone and run in a process without Python; it must reproduce `simulate()` bit
for bit (same parameters, initial values and tolerances: the same C code runs), and, on the
mass-spring-damper, the closed form.  The library must find its runtime beside itself ($ORIGIN),
not in the cache.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_examples import msd_closed_form

import fingerbg_compiler as fb

REPO = Path(__file__).resolve().parent.parent
EXAMPLES = REPO / "models" / "examples"
PROGRAM = Path(__file__).resolve().parent / "c_api" / "run_model.c"


def export(model: Path, out: Path, *flags: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("CC", "LDSHARED")}
    env["PYTHONPATH"] = str(REPO)
    return subprocess.run([sys.executable, "-m", "fingerbg_compiler.cli", "compile", str(model), "-o", str(out),
                           *flags], env=env, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """model stem -> (the folder `fingerbg compile` wrote, moved away from where it was written,
    and the program linked against it).  The sliding node's library has the sensitivities' derivatives."""
    programs = {}
    for stem, path, flags in (("mass_spring_damper", EXAMPLES / "mass_spring_damper.bg", ()),
                              ("sliding_on_surface", EXAMPLES / "sliding_on_surface.bg", ("--sensitivities",))):
        first = tmp_path_factory.mktemp(stem) / "out"
        proc = export(path, first, *flags)
        assert proc.returncode == 0, proc.stderr
        folder = first.parent / "moved"
        first.rename(folder)  # nothing may point at the folder it was written to
        exe = folder / "run_model"
        cmd = ["gcc", "-std=c99", "-Wall", "-Wextra", "-Werror", f"-DMODEL_HEADER=\"{stem}.h\"", f"-I{folder}",
               str(PROGRAM), f"-L{folder}", f"-l{stem}", f"-Wl,-rpath,{folder}", "-lm", "-o", str(exe)]
        link = subprocess.run(cmd, capture_output=True, text=True)
        assert link.returncode == 0, link.stderr
        programs[stem] = folder, exe
    return programs


def run_program(exe: Path, t_end: float, n: int, rtol: float, atol: float, *settings: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "FINGERBG"))}
    proc = subprocess.run([str(exe), str(t_end), str(n), repr(rtol), repr(atol), *settings], env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    lines = [line for line in proc.stdout.strip().splitlines() if not line.startswith("d/d ")]
    table = np.array([[float(v) for v in line.split(",")] for line in lines[2:-1]])
    sensitivities = {}
    for line in proc.stdout.splitlines():
        if line.startswith("d/d "):
            name, *values = line[4:].split(",")
            sensitivities.setdefault(name, []).append([float(v) for v in values])
    steps, events = re.fullmatch(r"steps (\d+) events (\d+)", lines[-1]).groups()
    return {"states": tuple(lines[0].split(",")), "outputs": tuple(lines[1].split(",")), "table": table,
            "steps": int(steps), "events": int(events),
            "sensitivities": {name: np.array(rows) for name, rows in sensitivities.items()}}


def test_compile_writes_the_library_its_runtime_and_headers(built):
    folder, _ = built["mass_spring_damper"]
    names = {p.name for p in folder.iterdir()}
    assert {"libmass_spring_damper.so", "mass_spring_damper.h", "fbg_model_api.h", "fbg_runtime.h",
            "model.c"} <= names
    (runtime,) = [n for n in names if n.startswith("libfbgrt-")]
    dynamic = subprocess.run(["readelf", "-d", str(folder / "libmass_spring_damper.so")], capture_output=True,
                             text=True, check=True).stdout
    assert f"Shared library: [{runtime}]" in dynamic and "[$ORIGIN]" in dynamic
    assert "python" not in dynamic.lower()
    header = (folder / "mass_spring_damper.h").read_text()
    assert "#define FBGM_N_STATES 2" in header and "spring.q" in header


def test_the_program_finds_the_runtime_beside_the_library(built):
    folder, exe = built["mass_spring_damper"]
    resolved = subprocess.run(["ldd", str(exe)], capture_output=True, text=True, check=True).stdout
    (line,) = [line for line in resolved.splitlines() if "libfbgrt-" in line]
    assert f"=> {folder}/libfbgrt-" in line, resolved
    assert "libpython" not in resolved


def test_the_program_reproduces_simulate_and_the_closed_form(built):
    _, exe = built["mass_spring_damper"]
    params = dict(m=1.0, k=55.0, b=0.8, F0=2.0, omega=3.0, x0=0.05)
    run = run_program(exe, 5.0, 50, 1e-10, 1e-13, "k=55")
    model = fb.compile(EXAMPLES / "mass_spring_damper.bg")
    t = run["table"][:, 0]
    r = model.simulate(t_eval=t, params={"k": 55.0}, rtol=1e-10, atol=1e-13)
    assert run["states"] == model.state_names and run["outputs"] == model.output_names
    np.testing.assert_array_equal(run["table"][:, 1:3], r.states)
    np.testing.assert_array_equal(run["table"][:, 3:], r.outputs)
    assert run["steps"] == r.stats["steps"]
    x, v = msd_closed_form(t, **params)
    np.testing.assert_allclose(r["x"], x, rtol=0, atol=1e-7 * np.abs(x).max())
    np.testing.assert_allclose(r["vel"], v, rtol=0, atol=1e-7 * np.abs(v).max())


def test_the_program_reproduces_a_switching_model_with_expression_defaults(built):
    # sliding_on_surface: friction switching (events), defaults that are expressions of other
    # parameters (the node starts at F0/k inside the ring, at beta0 = -pi/2): setting F0 must move
    # the start as in Python, and an initial value set by name must win over the model's own.
    _, exe = built["sliding_on_surface"]
    model = fb.compile(EXAMPLES / "sliding_on_surface.bg")
    run = run_program(exe, 1.0, 100, 1e-8, 1e-12, "F0=1.5", "mu=0.2", "x:node.w_b=0.01")
    t = run["table"][:, 0]
    r = model.simulate(t_eval=t, params={"F0": 1.5, "mu": 0.2}, initial={"node.w_b": 0.01}, rtol=1e-8, atol=1e-12)
    assert r.events and run["events"] == r.stats["n_events"]
    n = len(model.state_names)
    np.testing.assert_array_equal(run["table"][:, 1:1 + n], r.states)
    np.testing.assert_array_equal(run["table"][:, 1 + n:], r.outputs)
    default = model.simulate(t_eval=t[:2], rtol=1e-8, atol=1e-12)
    assert not np.array_equal(default.states[0], r.states[0])  # the defaults did follow F0


def test_the_program_reproduces_the_partial_sensitivities(built):
    """fbg_settings.n_sens: partial derivatives (every other parameter held, expression defaults too), the
    same as simulate(sensitivities=...) with every parameter given (so that no default follows), bit for bit."""
    _, exe = built["sliding_on_surface"]
    model = fb.compile(EXAMPLES / "sliding_on_surface.bg")
    run = run_program(exe, 0.5, 20, 1e-8, 1e-12, "mu=0.2", "s:mu", "s:F0")
    t = run["table"][:, 0]
    everything = {**model.simulate(t_end=1e-3, params={"mu": 0.2}).parameters}
    r = model.simulate(t_eval=t, params=everything, sensitivities=["mu", "F0"], rtol=1e-8, atol=1e-12)
    n = len(model.state_names)
    np.testing.assert_array_equal(run["table"][:, 1:1 + n], r.states)
    for k, name in enumerate(("mu", "F0")):
        rows = run["sensitivities"][name]
        np.testing.assert_array_equal(rows[:, 0], t)
        np.testing.assert_array_equal(rows[:, 1:1 + n], r.state_sensitivities[:, k])
        np.testing.assert_array_equal(rows[:, 1 + n:], r.output_sensitivities[:, k])
    # F0 moves the node's start only through expression defaults, which the C API holds
    assert np.all(run["sensitivities"]["F0"][0, 1:1 + n] == 0)
    if shutil.which("valgrind") is None:
        return
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "FINGERBG"))}
    proc = subprocess.run(["valgrind", "--error-exitcode=9", "--leak-check=full", str(exe), "0.7", "10", "1e-6",
                           "1e-10", "s:mu", "s:t_turn"], env=env, capture_output=True, text=True)
    assert proc.returncode == 0 and "d/d t_turn" in proc.stdout, proc.stderr[-3000:]


def test_a_failing_run_reports_its_error_text(built, tmp_path):
    _, exe = built["mass_spring_damper"]
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "FINGERBG"))}
    proc = subprocess.run([str(exe), "5", "10", "1e-6", "1e-8", "m=nan"], env=env, capture_output=True, text=True)
    assert proc.returncode == 1 and "not finite" in proc.stdout
    proc = subprocess.run([str(exe), "5", "10", "1e-6", "1e-8", "no_such=1"], env=env, capture_output=True, text=True)
    assert proc.returncode == 1 and "no parameter -1" in proc.stdout
    proc = subprocess.run([str(exe), "5", "10", "1e-6", "1e-8", "s:k"], env=env, capture_output=True, text=True)
    assert proc.returncode == 1 and "compiled without the derivatives" in proc.stdout  # (no --sensitivities)
    proc = subprocess.run([str(exe), "5", "10", "1e-6", "1e-8", "s:no_such"], env=env, capture_output=True, text=True)
    assert proc.returncode == 1 and "sens_params holds -1" in proc.stdout
    if shutil.which("valgrind") is None:
        return
    proc = subprocess.run(["valgrind", "--error-exitcode=9", "--leak-check=full", str(exe), "1", "10", "1e-6", "1e-8"],
                          env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]


def test_inputs_through_the_c_api(tmp_path):
    """rc_driven.bg's input from a C program: a held table in the settings, then a constant set as the
    parameter slot it is; both against the closed forms of the RC filter (tau = R C = 0.5 s)."""
    folder = tmp_path / "out"
    proc = export(EXAMPLES / "rc_driven.bg", folder)
    assert proc.returncode == 0, proc.stderr
    exe = folder / "run_inputs"
    cmd = ["gcc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-DMODEL_HEADER=\"rc_driven.h\"", f"-I{folder}",
           str(PROGRAM.parent / "run_inputs.c"), f"-L{folder}", "-lrc_driven", f"-Wl,-rpath,{folder}", "-lm",
           "-o", str(exe)]
    link = subprocess.run(cmd, capture_output=True, text=True)
    assert link.returncode == 0, link.stderr
    run = subprocess.run([str(exe)], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stdout + run.stderr
    t, held, constant = np.array([[float(v) for v in line.split(",")] for line in run.stdout.split()]).T
    expected, before = np.zeros_like(t), 0.0
    for tk, vk in zip([0.0, 0.73, 1.31, 2.17], [1.0, -2.0, 0.5, 3.0]):
        expected += np.where(t >= tk, (vk - before) * (1 - np.exp(-np.clip(t - tk, 0, None) / 0.5)), 0.0)
        before = vk
    np.testing.assert_allclose(held, expected, rtol=0, atol=1e-8)
    np.testing.assert_allclose(constant, 3 * (1 - np.exp(-t / 0.5)), rtol=0, atol=1e-8)
