"""FMU export (fingerbg_compiler/fmu.py, csrc/fbg_fmu.c, fbg_fmi2.c, fbg_fmi3.c), FMI 2.0 and 3.0,
checked by FMPy, which is independent of this compiler: its validator reads the FMU, its own CVode
solver integrates the Model Exchange FMU (events from the event indicators), and its master steps
the Co-Simulation FMU.  Both must give what `Model.simulate()` gives, at tight tolerances, on the
same output grid.  The directional derivatives, called through FMPy's low-level API, must be the
finite differences of the FMU's own derivatives and outputs, and Model.linearize's A and C."""
from __future__ import annotations

import ctypes
import shutil
import xml.etree.ElementTree as ET
import zipfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

import fingerbg_compiler as fb
from fingerbg_compiler.cli import main
from fingerbg_compiler.simulation import ArgumentError

fmpy = pytest.importorskip("fmpy")
from fmpy.fmi2 import FMU2Model  # noqa: E402
from fmpy.fmi3 import FMU3Model  # noqa: E402
from fmpy.validation import validate_fmu  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "models" / "examples"
FINGER = ROOT / "models" / "finger" / "index_finger_planar.bg"
REFERENCE = dict(rtol=1e-10, atol=1e-12)
FMU_RTOL = 1e-8  # FMPy: its CVode's rtol (and atol = rtol * nominal, 1); the CS FMU's rtol
FMI = ["2", "3"]
# The central differences' step, relative to 1 + |x_j|: the round-off it brings is 1e-16 / step of a
# value (a noise floor of 100 times that is round-off for `undeclared`).
FD_STEP = 1e-8
PLATFORM = {"2": "linux64", "3": "x86_64-linux"}  # the binaries' folder: the standards' names

# (model, end time, tolerance relative to each variable's largest magnitude).  The tolerance is
# that of the FMU runs (1e-8, absolute 1e-8), not of the comparison: sliding_on_surface has
# states of 1e-5 (a penetration), resolved to 1e-3 of themselves at an absolute tolerance of 1e-8.
CASES = [("mass_spring_damper.bg", 2.0, 1e-4),
         ("rlc_series.bg", 0.5, 1e-4),           # a step source at t_on: one event indicator
         ("pendulum_compliant.bg", 2.0, 1e-4),
         ("sliding_on_surface.bg", 1.0, 2e-3)]    # contact and friction: three event indicators


def compared(model, result, times, params=None, floor=1e-12):
    """The largest difference of each variable of an FMPy result from simulate(), relative to its
    largest magnitude in simulate()'s run plus `floor` (for variables that stay at round-off)."""
    r = model.simulate(t_eval=times, params=params, **REFERENCE)
    errors = {}
    for name in list(model.state_names) + list(model.output_names):
        ours = np.asarray(r[name])
        theirs = np.interp(times, result["time"], result[name])  # (ME results add rows at events)
        errors[name] = np.max(np.abs(theirs - ours)) / (np.max(np.abs(ours)) + floor)
    return errors


def run_fmu(path, model, kind, t_end, start_values=None):
    return fmpy.simulate_fmu(str(path), fmi_type=kind, stop_time=t_end, output_interval=t_end / 100,
                             relative_tolerance=FMU_RTOL, start_values=start_values or {},
                             output=list(model.state_names) + list(model.output_names))


def midpoint(model, t_end):
    """(t, x): half-way through simulate()'s run, a point off the switching surfaces' starts."""
    t = t_end / 2
    r = model.simulate(t_eval=[0.0, t], **REFERENCE)
    return t, np.array([r[s][-1] for s in model.state_names])


class LowLevel:
    """A Model Exchange instance of FMPy's low-level API (fmpy.fmi2.FMU2Model, fmpy.fmi3.FMU3Model),
    the same calls under the two versions' names."""

    def __init__(self, instance, fmi: str):
        self.instance, self.fmi = instance, fmi

    def values(self, refs):
        return list((self.instance.getReal if self.fmi == "2" else self.instance.getFloat64)(refs))

    def set_states(self, x):
        self.instance.setContinuousStates((ctypes.c_double * len(x))(*x), len(x))

    def set_values(self, refs, values):
        (self.instance.setReal if self.fmi == "2" else self.instance.setFloat64)(refs, list(values))

    def derivative(self, unknowns, knowns, seed):
        return np.array(self.instance.getDirectionalDerivative(unknowns, knowns, seed))


@contextmanager
def model_exchange(path, fmi, t, x):
    """The FMU instantiated for Model Exchange and initialised at (t, x): the modes are those of x."""
    md = fmpy.read_model_description(str(path))
    folder = fmpy.extract(str(path))
    refs = [d.variable.derivative.valueReference for d in md.derivatives]  # the states, in order
    args = dict(guid=md.guid, unzipDirectory=folder, modelIdentifier=md.modelExchange.modelIdentifier,
                instanceName="test")
    try:
        if fmi == "2":
            instance = FMU2Model(**args)
            instance.instantiate()
            instance.setupExperiment(startTime=t)
            instance.enterInitializationMode()
            instance.setReal(refs, list(x))
            instance.exitInitializationMode()
            instance.newDiscreteStates()
        else:
            instance = FMU3Model(**args)
            instance.instantiate()
            instance.enterInitializationMode(startTime=t)
            instance.setFloat64(refs, list(x))
            instance.exitInitializationMode()
            instance.updateDiscreteStates()
        instance.enterContinuousTimeMode()
        yield LowLevel(instance, fmi)
        instance.terminate()
        instance.freeInstance()
    finally:
        shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture(scope="module")
def exported(fingerbg_cache, tmp_path_factory):
    """Each case as an FMI 2 and an FMI 3 FMU: {(name, fmi): (model, path)}."""
    out = {}
    for name, _, _ in CASES:
        model = fb.compile(EXAMPLES / name, cache_dir=fingerbg_cache)
        for fmi in FMI:
            folder = tmp_path_factory.mktemp(f"fmi{fmi}")
            out[name, fmi] = model, model.export_fmu(folder / f"{Path(name).stem}.fmu", fmi=fmi)
    return out


@pytest.mark.parametrize("fmi", FMI)
@pytest.mark.parametrize("name", [c[0] for c in CASES])
def test_fmpy_finds_no_problems(exported, name, fmi):
    path = exported[name, fmi][1]
    assert validate_fmu(str(path)) == []
    assert fmpy.read_model_description(str(path)).fmiVersion == f"{fmi}.0"


@pytest.mark.parametrize("fmi", FMI)
@pytest.mark.parametrize("kind", ["ModelExchange", "CoSimulation"])
@pytest.mark.parametrize("name, t_end, tol", CASES)
def test_fmpy_reproduces_simulate(exported, name, t_end, tol, kind, fmi):
    model, path = exported[name, fmi]
    times = np.linspace(0.0, t_end, 101)
    errors = compared(model, run_fmu(path, model, kind, t_end), times)
    worst = max(errors, key=errors.get)
    assert errors[worst] < tol, (worst, errors[worst])


@pytest.mark.parametrize("fmi", FMI)
@pytest.mark.parametrize("kind", ["ModelExchange", "CoSimulation"])
def test_a_parameter_set_in_the_fmu_is_the_models(exported, kind, fmi):
    """A changed stiffness changes the run as it changes simulate()'s (and the initial state that
    follows the parameters follows it in the FMU too)."""
    model, path = exported["mass_spring_damper.bg", fmi]
    name = model.parameter_names[0]
    params = {name: 2.5 * model.defaults[name]}
    times = np.linspace(0.0, 2.0, 101)
    errors = compared(model, run_fmu(path, model, kind, 2.0, params), times, params)
    assert max(errors.values()) < 1e-4
    assert max(compared(model, run_fmu(path, model, kind, 2.0), times, params).values()) > 1e-3


@pytest.mark.parametrize("fmi", FMI)
def test_model_description_lists_the_model(exported, fmi):
    model, path = exported["sliding_on_surface.bg", fmi]
    md = fmpy.read_model_description(str(path))
    variables = {v.name: v for v in md.modelVariables}
    assert md.numberOfEventIndicators == len(model.info.surfaces) == 3
    assert [variables[s].causality for s in model.state_names] == ["local"] * len(model.state_names)
    assert [d.variable.name for d in md.derivatives] == [f"der({s})" for s in model.state_names]
    assert [d.variable.derivative.name for d in md.derivatives] == list(model.state_names)
    assert [o.variable.name for o in md.outputs] == list(model.output_names)
    x0 = model.simulate(t_eval=[0.0])
    for name in model.state_names:
        assert float(variables[name].start) == x0[name][0]
    for name, value in model.defaults.items():
        assert variables[name].causality == "parameter" and variables[name].variability == "tunable"
        assert float(variables[name].start) == value
    units = {p.name: p.unit for p in model.equations.parameters}
    assert variables["k"].unit == units["k"] == "N/m"
    assert md.coSimulation is not None and md.modelExchange is not None
    # (read from the file: FMPy 0.3 reads FMI 3's plural providesDirectionalDerivatives as the singular)
    with zipfile.ZipFile(path) as archive:
        root = ET.fromstring(archive.read("modelDescription.xml"))
    provides = "providesDirectionalDerivatives" if fmi == "3" else "providesDirectionalDerivative"
    assert [root.find(kind).get(provides) for kind in ("ModelExchange", "CoSimulation")] == ["true", "true"]
    assert md.guid == fmpy.read_model_description(str(model.export_fmu(path.with_name("again.fmu"), fmi=fmi))).guid
    if fmi == "3":  # the event indicators are variables, and time is the independent one
        indicators = [e.variable for e in md.eventIndicators]
        assert [v.description for v in indicators] == [f"switching surface {k}: {s}"
                                                       for k, s in enumerate(model.info.surfaces)]
        assert [v.name for v in md.modelVariables if v.causality == "independent"] == ["time"]


@pytest.mark.parametrize("fmi", FMI)
def test_outputs_carry_the_units_the_model_file_gives(exported, fmi):
    """mass_spring_damper.bg writes a unit on each output (x [m], vel [m/s], P_damp [W], E [J]); the
    FMU lists them on the variables and among its unit definitions, and its states (an element's q
    and p, which have none in the language) without one."""
    model, path = exported["mass_spring_damper.bg", fmi]
    md = fmpy.read_model_description(str(path))
    variables = {v.name: v for v in md.modelVariables}
    assert {o: variables[o].unit for o in model.output_names} == {"x": "m", "vel": "m/s", "P_damp": "W", "E": "J"}
    assert all(variables[s].unit is None for s in model.state_names)
    assert {"m", "m/s", "W", "J", "N/m"} <= {u.name for u in md.unitDefinitions}


@pytest.mark.parametrize("fmi", FMI)
def test_the_fmu_reads_its_variables_by_value_reference(exported, fmi):
    """Through FMPy's low-level API, at a point of a run: the states, derivatives and outputs are
    simulate()'s and the model's right-hand side at that point; in FMI 3 the event indicators are
    the surfaces (fmi3GetEventIndicators) and time is the time."""
    model, path = exported["sliding_on_surface.bg", fmi]
    t, x = midpoint(model, 1.0)
    md = fmpy.read_model_description(str(path))
    ref = {v.name: v.valueReference for v in md.modelVariables}
    r = model.simulate(t_eval=[0.0, t], **REFERENCE)
    with model_exchange(path, fmi, t, x) as fmu:
        assert np.array_equal(fmu.values([ref[s] for s in model.state_names]), x)
        derivatives = fmu.values([ref[f"der({s})"] for s in model.state_names])
        assert np.allclose(derivatives, model.rhs(t, x), rtol=1e-12, atol=0)
        outputs = fmu.values([ref[o] for o in model.output_names])
        assert np.allclose(outputs, [r[o][-1] for o in model.output_names], rtol=1e-9, atol=1e-12)
        if fmi == "3":
            n = len(model.info.surfaces)
            g = (ctypes.c_double * n)()
            fmu.instance.getEventIndicators(g, n)
            assert fmu.values([e.variable.valueReference for e in md.eventIndicators]) == list(g)
            assert fmu.values([ref["time"]]) == [t]


def directional_derivatives(model, path, fmi, t_end, step=FD_STEP):
    """At the midpoint of the model's run: the FMU's directional derivatives of all its derivatives
    and outputs along each known, the states then the inputs (unit seeds: the columns of
    d(xdot, y)/d(x, u)), and along a random direction of all the knowns; the central differences
    of the FMU's own derivatives and outputs (a state moved by fmiSetContinuousStates, an input set
    as a value); and Model.linearize's [[A, B], [C, D]] at the same point."""
    t, x = midpoint(model, t_end)
    md = fmpy.read_model_description(str(path))
    ref = {v.name: v.valueReference for v in md.modelVariables}
    knowns = [ref[s] for s in model.state_names + model.input_names]
    unknowns = [ref[f"der({s})"] for s in model.state_names] + [ref[o] for o in model.output_names]
    n, u = len(x), model.parameter_vector(None)[len(model.parameter_names):]
    direction = np.random.default_rng(17).normal(size=len(knowns))
    with model_exchange(path, fmi, t, x) as fmu:
        columns = np.column_stack([fmu.derivative(unknowns, [k], [1.0]) for k in knowns])
        along = fmu.derivative(unknowns, knowns, list(direction))
        differences = np.zeros_like(columns)
        point = np.concatenate([x, u])
        for j in range(len(knowns)):
            h = step * (1.0 + abs(point[j]))
            ends = []
            for sign in (1.0, -1.0):
                moved = point + sign * h * np.eye(len(point))[j]
                fmu.set_states(moved[:n])
                fmu.set_values(knowns[n:], moved[n:])
                ends.append(np.array(fmu.values(unknowns)))
            differences[:, j] = (ends[0] - ends[1]) / (2 * h)
    lin = model.linearize(x, t=t)
    return dict(columns=columns, along=along, direction=direction, differences=differences, step=step,
                linearized=np.block([[lin.A, lin.B], [lin.C, lin.D]]), description=md, model=model)


@pytest.fixture(scope="module")
def jacobians(exported):
    """directional_derivatives of each FMU of the cases: {(name, fmi): ...}."""
    t_ends = {name: t_end for name, t_end, _ in CASES}
    return {(name, fmi): directional_derivatives(model, path, fmi, t_ends[name])
            for (name, fmi), (model, path) in exported.items()}


def row_scale(reference, floor):
    """Each row's largest magnitude plus `floor` times the matrix's largest: rows of different
    units compare each on its own scale, and rows at round-off (the derivatives of an energy
    balance, 1e-12 where the terms are 1) on the floor."""
    return np.max(np.abs(reference), axis=1, keepdims=True) + floor * np.max(np.abs(reference))


def deviation(matrix, reference, floor):
    """The largest difference of `matrix` from `reference`, each row relative to its row_scale."""
    return float(np.max(np.abs(matrix - reference) / row_scale(reference, floor)))


def undeclared(j):
    """The (unknown, knowns) pairs where a finite difference moves and ModelStructure lists no
    dependency (differences below 100 times the step's round-off count as nothing)."""
    md, model = j["description"], j["model"]
    unknowns = list(md.derivatives) + list(md.outputs)
    assert [u.variable.name for u in unknowns] == [f"der({s})" for s in model.state_names] + list(model.output_names)
    moving = np.abs(j["differences"]) > 1e-14 / j["step"] * row_scale(j["differences"], 1e-9)
    missing = []
    for row, unknown in enumerate(unknowns):
        knowns = model.state_names + model.input_names
        moved = {knowns[k] for k in np.flatnonzero(moving[row])} - {v.name for v in unknown.dependencies}
        if moved:
            missing.append((unknown.variable.name, moved))
    return missing


@pytest.mark.parametrize("fmi", FMI)
@pytest.mark.parametrize("name", [c[0] for c in CASES])
def test_directional_derivatives_are_finite_differences(jacobians, name, fmi):
    """The analytic d(xdot, y)/dx of the FMU against central differences (step FD_STEP (1 + |x_j|))
    of its own fmi2GetReal/fmi3GetFloat64, row by row relative to the row's magnitude (measured,
    both versions: 1.3e-9 mass_spring_damper, 5.8e-10 rlc_series, 1.3e-8 pendulum_compliant,
    5.8e-9 sliding_on_surface)."""
    j = jacobians[name, fmi]
    assert deviation(j["columns"], j["differences"], 1e-9) < 1e-5
    assert np.max(np.abs(j["columns"])) > 0


@pytest.mark.parametrize("fmi", FMI)
@pytest.mark.parametrize("name", [c[0] for c in CASES])
def test_directional_derivatives_are_the_linearisation(jacobians, name, fmi):
    """The same columns are Model.linearize's A (over the derivatives) and C (over the outputs), and
    along any direction the derivative is [A; C] times it (measured: 5e-16 of the row on the sliding
    node, 5e-17 on the pendulum, exactly on the linear models)."""
    j = jacobians[name, fmi]
    assert deviation(j["columns"], j["linearized"], 1e-12) < 1e-12
    along = np.abs(j["along"] - j["linearized"] @ j["direction"])
    assert np.max(along / (row_scale(j["linearized"], 1e-12)[:, 0] * np.sum(np.abs(j["direction"])))) < 1e-12


@pytest.mark.parametrize("fmi", FMI)
def test_dependencies_are_the_jacobians_pattern(jacobians, fmi):
    """ModelStructure's dependencies list every state on which a derivative or an output depends
    (each nonzero of the finite differences), and no more than the pattern: the sliding node's
    position moves with its momentum alone (d(r_x)/dt = p_x / m)."""
    for (name, version), j in jacobians.items():
        if version == fmi:
            assert undeclared(j) == [], name
    md = jacobians["sliding_on_surface.bg", fmi]["description"]
    derivative = next(d for d in md.derivatives if d.variable.name == "der(node.r_x)")
    assert [v.name for v in derivative.dependencies] == ["node.mx.p"]


@pytest.mark.parametrize("fmi", FMI)
def test_directional_derivatives_refuse_what_they_do_not_have(exported, fmi, capsys):
    """Knowns are the states: a parameter as a known is an error that says so."""
    model, path = exported["mass_spring_damper.bg", fmi]
    ref = {v.name: v.valueReference for v in fmpy.read_model_description(str(path)).modelVariables}
    with model_exchange(path, fmi, 0.0, model.initial_state(model.parameter_vector(None))) as fmu:
        with pytest.raises(Exception, match="GetDirectionalDerivative failed"):
            fmu.derivative([ref[f"der({model.state_names[0]})"]], [ref[model.parameter_names[0]]], [1.0])
    assert "directional derivatives are taken with respect to the states" in capsys.readouterr().out


@pytest.mark.parametrize("fmi", FMI)
def test_kind_selects_the_interfaces(exported, tmp_path, fmi):
    model, _ = exported["mass_spring_damper.bg", fmi]
    me = fmpy.read_model_description(str(model.export_fmu(tmp_path / "me.fmu", kind="me", fmi=fmi)))
    assert me.modelExchange is not None and me.coSimulation is None
    with zipfile.ZipFile(tmp_path / "me.fmu") as archive:
        names = archive.namelist()
    assert f"binaries/{PLATFORM[fmi]}/me.so" in names and "modelDescription.xml" in names
    assert any(n.startswith(f"binaries/{PLATFORM[fmi]}/libfbgrt-") for n in names)


@pytest.mark.parametrize("fmi", FMI)
def test_the_binary_exports_only_the_fmi_functions(exported, tmp_path, fmi):
    """Two FMUs loaded with RTLD_GLOBAL must not share the model's own functions (fbgm_rhs & co.)."""
    _, path = exported["mass_spring_damper.bg", fmi]
    with zipfile.ZipFile(path) as archive:
        archive.extractall(tmp_path)
    binary = ctypes.CDLL(str(tmp_path / "binaries" / PLATFORM[fmi] / "mass_spring_damper.so"))
    assert hasattr(binary, f"fmi{fmi}Instantiate" if fmi == "2" else "fmi3InstantiateModelExchange")
    assert hasattr(binary, f"fmi{fmi}DoStep") and hasattr(binary, f"fmi{fmi}GetDirectionalDerivative")
    for glue in ("fbgm_rhs", "fbgm_descriptor", "fbgm_jacobian", "fbg_fmu_new"):
        assert not hasattr(binary, glue), glue


@pytest.mark.parametrize("kwargs, message", [
    (dict(kind="both-ish"), "unknown FMU kind 'both-ish'"),
    (dict(fmi="4"), "FMI version '4' is not supported: only FMI 2.0 and 3.0"),
])
def test_bad_requests_are_argument_errors(exported, tmp_path, kwargs, message):
    model, _ = exported["mass_spring_damper.bg", "2"]
    with pytest.raises(ArgumentError, match=message):
        model.export_fmu(tmp_path / "m.fmu", **kwargs)


def test_bad_paths_are_argument_errors(exported, tmp_path):
    model, _ = exported["mass_spring_damper.bg", "2"]
    with pytest.raises(ArgumentError, match="ends in .fmu"):
        model.export_fmu(tmp_path / "m.zip")
    with pytest.raises(ArgumentError, match="does not exist"):
        model.export_fmu(tmp_path / "no" / "m.fmu")
    (tmp_path / "d.fmu").mkdir()
    with pytest.raises(ArgumentError, match="is a folder"):
        model.export_fmu(tmp_path / "d.fmu")


def test_cli_export_fmu(fingerbg_cache, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("FINGERBG_CACHE", str(fingerbg_cache))
    out = tmp_path / "msd.fmu"
    assert main(["export-fmu", str(EXAMPLES / "mass_spring_damper.bg"), "-o", str(out), "--kind", "cs"]) == 0
    assert "wrote" in capsys.readouterr().out
    assert fmpy.read_model_description(str(out)).modelExchange is None
    assert main(["export-fmu", str(EXAMPLES / "mass_spring_damper.bg"), "-o", str(tmp_path / "x" / "m.fmu")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: the folder of") and "Traceback" not in err
    with pytest.raises(SystemExit) as exit_:
        main(["export-fmu", str(EXAMPLES / "mass_spring_damper.bg"), "--kind", "de"])
    assert exit_.value.code == 2


@pytest.mark.parametrize("fmi", FMI)
def test_cli_export_fmu_takes_defines(fingerbg_cache, tmp_path, monkeypatch, fmi):
    """--define N=3 on the chain of masses: 2 N states, as its comment says, and the derivatives
    depend on the neighbours only: spring i stretches with the velocities of masses i-1 and i,
    mass i is pushed by springs i and i+1 and the dampers between its neighbours' velocities."""
    monkeypatch.setenv("FINGERBG_CACHE", str(fingerbg_cache))
    out = tmp_path / "chain.fmu"
    assert main(["export-fmu", str(EXAMPLES / "mass_chain.bg"), "-o", str(out), "--define", "N=3", "--fmi", fmi]) == 0
    md = fmpy.read_model_description(str(out))
    assert md.fmiVersion == f"{fmi}.0" and len(md.derivatives) == 6
    assert validate_fmu(str(out)) == []
    dependencies = {d.variable.name: {v.name for v in d.dependencies} for d in md.derivatives}
    assert dependencies["der(s[1].q)"] == {"m[1].p"}
    assert dependencies["der(s[3].q)"] == {"m[2].p", "m[3].p"}
    assert dependencies["der(m[1].p)"] == {"m[1].p", "m[2].p", "s[1].q", "s[2].q"}
    assert dependencies["der(m[3].p)"] == {"m[2].p", "m[3].p", "s[3].q"}


@pytest.fixture(scope="module")
def finger_model(fingerbg_cache):
    return fb.compile(FINGER, cache_dir=fingerbg_cache)


@pytest.fixture(scope="module", params=FMI, ids=[f"fmi{v}" for v in FMI])
def finger_fmu(finger_model, tmp_path_factory, request):
    folder = tmp_path_factory.mktemp(f"finger{request.param}")
    return finger_model, finger_model.export_fmu(folder / "finger.fmu", fmi=request.param)


@pytest.mark.finger
def test_planar_finger_fmu_is_valid(finger_fmu):
    assert validate_fmu(str(finger_fmu[1])) == []


@pytest.mark.finger
@pytest.mark.parametrize("kind", ["ModelExchange", "CoSimulation"])
def test_planar_finger_fmu(finger_fmu, kind):
    """The planar finger, FDP force ramped, for 0.05 s (the MCP flexes by 0.14 rad): the joint angles
    to 1e-6 rad (measured: ME 6e-10, CS 2e-8), and every state and output to 2e-3 of its largest
    magnitude plus 1e-9 (the energy-balance outputs stay at round-off, 1e-15; measured: ME 3e-4,
    CS 7e-4, both a contact's normal velocity, node_hood.v_N)."""
    model, path = finger_fmu
    params = {"F_FDP": 1.5, "t_ramp": 0.1}
    times = np.linspace(0.0, 0.05, 101)
    result = run_fmu(path, model, kind, 0.05, params)
    r = model.simulate(t_eval=times, params=params, **REFERENCE)
    for joint in ("theta_MCP", "theta_PIP", "theta_DIP"):
        assert np.ptp(r[joint]) > 0.05  # the finger moves
        assert np.max(np.abs(np.interp(times, result["time"], result[joint]) - r[joint])) < 1e-6, joint
    errors = compared(model, result, times, params, floor=1e-9)
    worst = max(errors, key=errors.get)
    assert errors[worst] < 2e-3, (worst, errors[worst])


@pytest.fixture(scope="module")
def stuck_fmus(fingerbg_cache, tmp_path_factory):
    """Exact Coulomb friction stronger than the push, at rest on its surface (as in
    tests/test_switching.py), as an FMI 2 and an FMI 3 FMU."""
    model = fb.compile("fingerbg 1\nSe push(e = 0.5)\nR friction(e = sign(f))\nI m(mass = 1)\n1 v\n"
                       "push -> v -> m, friction\n", cache_dir=fingerbg_cache)
    return {fmi: model.export_fmu(tmp_path_factory.mktemp(f"stuck{fmi}") / "stuck.fmu", fmi=fmi) for fmi in FMI}


@pytest.mark.parametrize("fmi", FMI)
@pytest.mark.parametrize("kind", ["ModelExchange", "CoSimulation"])
def test_a_sliding_mode_is_an_error_with_the_runtimes_message(stuck_fmus, kind, fmi):
    """The FMU refuses with the runtime's cause, it does not chatter."""
    messages = []

    def logger(*args):  # FMI 2: (component, instance, status, category, message); FMI 3: (env, status, category, message)
        messages.append(args[-1].decode())

    with pytest.raises(Exception, match="failed with status 3"):
        fmpy.simulate_fmu(str(stuck_fmus[fmi]), fmi_type=kind, stop_time=1.0, logger=logger)
    assert any("sliding on switching surface 0 at t = 0" in m and "smooth" in m for m in messages), messages


@pytest.mark.finger
def test_planar_finger_directional_derivatives(finger_fmu):
    """The planar finger at the midpoint of its run at rest (135 states, 551 outputs, smoothed
    contacts, tendon segments' momenta of order 5e-6): the directional derivatives are the central
    differences of the FMU's derivatives and outputs at a step of 1e-10 (at 1e-8 some entries are
    off by 2e-4, at 1e-6 by a factor of 10; they settle on the analytic values as the step
    shrinks) (measured: 7.8e-7), and Model.linearize's A and C (measured: 1.9e-10, on the rows of
    the muscles' energy balances, whose derivatives are round-off, 1e-11, against the floor of
    1e-12 of the largest entry, 4e10), and every state a difference moves is a listed dependency."""
    model, path = finger_fmu
    fmi = fmpy.read_model_description(str(path)).fmiVersion[0]
    j = directional_derivatives(model, path, fmi, 0.05, step=1e-10)
    assert deviation(j["columns"], j["differences"], 1e-9) < 1e-5
    assert deviation(j["columns"], j["linearized"], 1e-12) < 1e-8
    assert undeclared(j) == []


# ---- top-level inputs: causality "input", set with fmi2SetReal (FMPy's input= signals)

STEP_TIMES, STEP_VALUES = [0.0, 0.73, 1.31, 2.17], [1.0, -2.0, 0.5, 3.0]


@pytest.fixture(scope="module", params=FMI, ids=[f"fmi{v}" for v in FMI])
def rc_fmu(fingerbg_cache, tmp_path_factory, request):
    model = fb.compile(EXAMPLES / "rc_driven.bg", cache_dir=fingerbg_cache)
    return model, model.export_fmu(tmp_path_factory.mktemp("fmu_inputs") / "rc_driven.fmu", fmi=request.param)


def test_an_input_is_listed_with_causality_input(rc_fmu):
    model, path = rc_fmu
    assert validate_fmu(str(path)) == []
    description = fmpy.read_model_description(str(path))
    (u,) = [v for v in description.modelVariables if v.name == "u"]
    real = "Real" if description.fmiVersion == "2.0" else "Float64"
    assert (u.causality, u.variability, u.type, float(u.start), u.unit) == ("input", "continuous", real, 0.0, "V")
    # after the parameters: the outputs keep their value references after the inputs
    vr = {v.name: v.valueReference for v in description.modelVariables}
    assert vr["u"] == 2 * len(model.state_names) + len(model.parameter_names)
    assert vr["v_C"] == vr["u"] + 1


@pytest.mark.parametrize("kind", ["ModelExchange", "CoSimulation"])
def test_a_held_input_signal_reproduces_simulate(rc_fmu, kind):
    """FMPy sets the input at every step with fmi2SetReal; a step sequence (two rows at each jump, as
    FMPy writes a discontinuity) gives what simulate() gives with the same held table."""
    model, path = rc_fmu
    rows = [(0.0, 1.0)] + [row for t, before, after in zip(STEP_TIMES[1:], STEP_VALUES, STEP_VALUES[1:])
                           for row in ((t, before), (t, after))] + [(3.0, 3.0)]
    signal = np.array(rows, dtype=[("time", float), ("u", float)])
    result = fmpy.simulate_fmu(str(path), fmi_type=kind, stop_time=3.0, output_interval=0.01, input=signal,
                               relative_tolerance=FMU_RTOL, output=["cap.q", "v_C", "v_R"])
    times = result["time"]
    r = model.simulate(t_eval=times, inputs={"u": (STEP_TIMES, STEP_VALUES, "zoh")}, **REFERENCE)
    np.testing.assert_allclose(result["cap.q"], r["cap.q"], rtol=0, atol=1e-6)
    # v_R reads u itself: at a jump FMPy may report either side, so compare away from the jumps
    away = np.min(np.abs(times[:, None] - np.array(STEP_TIMES)[None, :]), axis=1) > 1e-9
    np.testing.assert_allclose(result["v_R"][away], r["v_R"][away], rtol=0, atol=1e-5)


def test_co_simulation_holds_the_input_over_a_step(rc_fmu):
    """An input set before fmi2DoStep / fmi3DoStep holds over the communication step.  A ramp given to FMPy
    (which sets u(t_k) at each communication point t_k) is simulate()'s held table of those samples."""
    model, path = rc_fmu
    ramp = np.array([(0.0, 0.0), (3.0, 6.0)], dtype=[("time", float), ("u", float)])
    result = fmpy.simulate_fmu(str(path), fmi_type="CoSimulation", stop_time=3.0, output_interval=0.05,
                               input=ramp, relative_tolerance=FMU_RTOL, output=["cap.q"])
    times = result["time"]
    held = model.simulate(t_eval=times, inputs={"u": (times, 2.0 * times, "zoh")}, **REFERENCE)
    linear = model.simulate(t_eval=times, inputs={"u": (times, 2.0 * times)}, **REFERENCE)
    np.testing.assert_allclose(result["cap.q"], held["cap.q"], rtol=0, atol=1e-6)
    assert np.max(np.abs(result["cap.q"] - linear["cap.q"])) > 1e-2  # (the hold is what makes the difference)


def test_directional_derivatives_by_the_input_are_the_closed_form(rc_fmu):
    """The RC filter (its comment): dq/dt = -q/(R C) + u/R, v_C = q/C, i = dq/dt, v_R = u - q/C, so
    with R = 2, C = 0.25: A = -2, B = 0.5, and the outputs' rows (4, 0), (-2, 0.5), (-4, 1).  The
    input is a known of the directional derivatives and a dependency in ModelStructure."""
    model, path = rc_fmu
    fmi = fmpy.read_model_description(str(path)).fmiVersion[0]
    j = directional_derivatives(model, path, fmi, 1.0)
    assert [*model.output_names] == ["v_C", "i", "v_R"]
    closed = np.array([[-2.0, 0.5], [4.0, 0.0], [-2.0, 0.5], [-4.0, 1.0]])
    np.testing.assert_allclose(j["columns"], closed, rtol=1e-14, atol=0)
    np.testing.assert_allclose(j["linearized"], closed, rtol=1e-14, atol=0)
    assert deviation(j["columns"], j["differences"], 1e-9) < 1e-6
    np.testing.assert_allclose(j["along"], closed @ j["direction"], rtol=1e-14, atol=1e-15)
    assert undeclared(j) == []
    md = j["description"]
    dependencies = {u.variable.name: [v.name for v in u.dependencies] for u in list(md.derivatives) + list(md.outputs)}
    assert dependencies == {"der(cap.q)": ["cap.q", "u"], "v_C": ["cap.q"], "i": ["cap.q", "u"], "v_R": ["cap.q", "u"]}
