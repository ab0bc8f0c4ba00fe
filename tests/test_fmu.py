"""FMU export (fingerbg_compiler/fmu.py, csrc/fbg_fmi2.c), checked by FMPy, which is independent of
this compiler: its validator reads the FMU, its own CVode solver integrates the Model Exchange FMU
(events from the event indicators), and its master steps the Co-Simulation FMU.  Both must give
what `Model.simulate()` gives, at tight tolerances, on the same output grid."""
from __future__ import annotations

import ctypes
import zipfile
from pathlib import Path

import numpy as np
import pytest

import fingerbg_compiler as fb
from fingerbg_compiler.cli import main
from fingerbg_compiler.simulation import ArgumentError

fmpy = pytest.importorskip("fmpy")
from fmpy.validation import validate_fmu  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "models" / "examples"
FINGER = ROOT / "models" / "finger" / "index_finger_planar.bg"
REFERENCE = dict(rtol=1e-10, atol=1e-12)
FMU_RTOL = 1e-8  # FMPy: its CVode's rtol (and atol = rtol * nominal, 1); the CS FMU's rtol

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


@pytest.fixture(scope="module")
def exported(fingerbg_cache, tmp_path_factory):
    folder = tmp_path_factory.mktemp("fmu")
    out = {}
    for name, _, _ in CASES:
        model = fb.compile(EXAMPLES / name, cache_dir=fingerbg_cache)
        out[name] = model, model.export_fmu(folder / f"{Path(name).stem}.fmu")
    return out


@pytest.mark.parametrize("name", [c[0] for c in CASES])
def test_fmpy_finds_no_problems(exported, name):
    assert validate_fmu(str(exported[name][1])) == []


@pytest.mark.parametrize("kind", ["ModelExchange", "CoSimulation"])
@pytest.mark.parametrize("name, t_end, tol", CASES)
def test_fmpy_reproduces_simulate(exported, name, t_end, tol, kind):
    model, path = exported[name]
    times = np.linspace(0.0, t_end, 101)
    errors = compared(model, run_fmu(path, model, kind, t_end), times)
    worst = max(errors, key=errors.get)
    assert errors[worst] < tol, (worst, errors[worst])


@pytest.mark.parametrize("kind", ["ModelExchange", "CoSimulation"])
def test_a_parameter_set_in_the_fmu_is_the_models(exported, kind):
    """A changed stiffness changes the run as it changes simulate()'s (and the initial state that
    follows the parameters follows it in the FMU too)."""
    model, path = exported["mass_spring_damper.bg"]
    name = model.parameter_names[0]
    params = {name: 2.5 * model.defaults[name]}
    times = np.linspace(0.0, 2.0, 101)
    errors = compared(model, run_fmu(path, model, kind, 2.0, params), times, params)
    assert max(errors.values()) < 1e-4
    assert max(compared(model, run_fmu(path, model, kind, 2.0), times, params).values()) > 1e-3


def test_model_description_lists_the_model(exported):
    model, path = exported["sliding_on_surface.bg"]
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
    assert md.guid == fmpy.read_model_description(str(model.export_fmu(path.with_name("again.fmu")))).guid


def test_kind_selects_the_interfaces(exported, tmp_path):
    model, _ = exported["mass_spring_damper.bg"]
    me = fmpy.read_model_description(str(model.export_fmu(tmp_path / "me.fmu", kind="me")))
    assert me.modelExchange is not None and me.coSimulation is None
    with zipfile.ZipFile(tmp_path / "me.fmu") as archive:
        names = archive.namelist()
    assert "binaries/linux64/me.so" in names and "modelDescription.xml" in names
    assert any(n.startswith("binaries/linux64/libfbgrt-") for n in names)


def test_the_binary_exports_only_the_fmi_functions(exported, tmp_path):
    """Two FMUs loaded with RTLD_GLOBAL must not share the model's own functions (fbgm_rhs & co.)."""
    _, path = exported["mass_spring_damper.bg"]
    with zipfile.ZipFile(path) as archive:
        archive.extractall(tmp_path)
    binary = ctypes.CDLL(str(tmp_path / "binaries" / "linux64" / "mass_spring_damper.so"))
    assert hasattr(binary, "fmi2Instantiate") and hasattr(binary, "fmi2DoStep")
    assert not hasattr(binary, "fbgm_rhs") and not hasattr(binary, "fbgm_descriptor")


@pytest.mark.parametrize("kwargs, message", [
    (dict(kind="both-ish"), "unknown FMU kind 'both-ish'"),
    (dict(fmi="3"), "FMI version '3' is not supported"),
])
def test_bad_requests_are_argument_errors(exported, tmp_path, kwargs, message):
    model, _ = exported["mass_spring_damper.bg"]
    with pytest.raises(ArgumentError, match=message):
        model.export_fmu(tmp_path / "m.fmu", **kwargs)


def test_bad_paths_are_argument_errors(exported, tmp_path):
    model, _ = exported["mass_spring_damper.bg"]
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


def test_cli_export_fmu_takes_defines(fingerbg_cache, tmp_path, monkeypatch):
    """--define N=3 on the chain of masses: 2 N states, as its comment says."""
    monkeypatch.setenv("FINGERBG_CACHE", str(fingerbg_cache))
    out = tmp_path / "chain.fmu"
    assert main(["export-fmu", str(EXAMPLES / "mass_chain.bg"), "-o", str(out), "--define", "N=3"]) == 0
    md = fmpy.read_model_description(str(out))
    assert len(md.derivatives) == 6
    assert validate_fmu(str(out)) == []


@pytest.fixture(scope="module")
def finger_fmu(fingerbg_cache, tmp_path_factory):
    model = fb.compile(FINGER, cache_dir=fingerbg_cache)
    return model, model.export_fmu(tmp_path_factory.mktemp("finger") / "finger.fmu")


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


@pytest.mark.parametrize("kind", ["ModelExchange", "CoSimulation"])
def test_a_sliding_mode_is_an_error_with_the_runtimes_message(fingerbg_cache, tmp_path, kind):
    """Exact Coulomb friction stronger than the push, at rest on its surface (as in
    tests/test_switching.py): the FMU refuses with the runtime's cause, it does not chatter."""
    model = fb.compile("fingerbg 1\nSe push(e = 0.5)\nR friction(e = sign(f))\nI m(mass = 1)\n1 v\n"
                       "push -> v -> m, friction\n", cache_dir=fingerbg_cache)
    path = model.export_fmu(tmp_path / "stuck.fmu")
    messages = []

    def logger(component, instance, status, category, message):
        messages.append(message.decode())

    with pytest.raises(Exception, match="failed with status 3"):
        fmpy.simulate_fmu(str(path), fmi_type=kind, stop_time=1.0, logger=logger)
    assert any("sliding on switching surface 0 at t = 0" in m and "smooth" in m for m in messages), messages


# ---- top-level inputs: causality "input", set with fmi2SetReal (FMPy's input= signals)

STEP_TIMES, STEP_VALUES = [0.0, 0.73, 1.31, 2.17], [1.0, -2.0, 0.5, 3.0]


@pytest.fixture(scope="module")
def rc_fmu(fingerbg_cache, tmp_path_factory):
    model = fb.compile(EXAMPLES / "rc_driven.bg", cache_dir=fingerbg_cache)
    return model, model.export_fmu(tmp_path_factory.mktemp("fmu_inputs") / "rc_driven.fmu")


def test_an_input_is_listed_with_causality_input(rc_fmu):
    model, path = rc_fmu
    assert validate_fmu(str(path)) == []
    description = fmpy.read_model_description(str(path))
    (u,) = [v for v in description.modelVariables if v.name == "u"]
    assert (u.causality, u.variability, u.type, float(u.start), u.unit) == ("input", "continuous", "Real", 0.0, "V")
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
    """FMI 2: an input set before fmi2DoStep holds over the communication step.  A ramp given to FMPy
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
