"""Top-level inputs at run time (fingerbg_compiler/inputs.py, csrc/fbg_inputs.c and the run loop of
csrc/fbg_runtime.c, reference.py): tabulated signals against closed forms of linear systems (the
convolution of the input with the impulse response), the C runtime against the pure-Python reference,
and the errors of simulate(inputs=...)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import fingerbg_compiler as fb
from fingerbg_compiler.inputs import InputSignal
from fingerbg_compiler.simulation import ArgumentError

EXAMPLES = Path(__file__).resolve().parent.parent / "models" / "examples"
TIGHT = dict(rtol=1e-10, atol=1e-12)
TAU = 0.5  # rc_driven.bg: R C

# A mass-spring-damper pushed by a force input whose default reads a parameter (m = 2, k = 50, b = 4).
FORCED_MASS = (EXAMPLES / "forced_mass.bg").read_text()

# A held step sequence: values V[k] from T[k] on (0 before T[0]); breakpoints off the output grid.
T_STEPS = [0.0, 0.73, 1.31, 2.17]
V_STEPS = [1.0, -2.0, 0.5, 3.0]


@pytest.fixture(scope="module")
def rc(fingerbg_cache):
    return fb.compile(EXAMPLES / "rc_driven.bg", cache_dir=fingerbg_cache)


@pytest.fixture(scope="module")
def forced(fingerbg_cache):
    return fb.compile(FORCED_MASS, cache_dir=fingerbg_cache)


def rc_ramp(t, slope):
    """v_C of the RC filter from rest under u = slope t: the convolution in closed form."""
    return slope * (t - TAU * (1 - np.exp(-t / TAU)))


def rc_steps(t, times, values):
    """v_C under a held step sequence: the sum of the step responses of its jumps."""
    out, before = np.zeros_like(t), 0.0
    for tk, vk in zip(times, values):
        out += np.where(t >= tk, (vk - before) * (1 - np.exp(-np.clip(t - tk, 0, None) / TAU)), 0.0)
        before = vk
    return out


def msd_step(t, t1, F, m=2.0, k=50.0, b=4.0):
    """The displacement of the mass-spring-damper from rest under a force step F at t1 (underdamped)."""
    wn, zeta = np.sqrt(k / m), b / (2 * np.sqrt(k * m))
    wd, s = wn * np.sqrt(1 - zeta**2), np.clip(t - t1, 0, None)
    return np.where(t >= t1, F / k * (1 - np.exp(-zeta * wn * s) * (np.cos(wd * s) + zeta / np.sqrt(1 - zeta**2)
                                                                   * np.sin(wd * s))), 0.0)


def test_model_lists_its_inputs(rc, forced):
    assert rc.input_names == ("u",) and forced.input_names == ("F",)
    assert rc.parameter_names == ("R", "C")  # an input is no parameter
    assert rc.equations.inputs[0].unit == "V"


def test_a_linear_table_is_a_ramp(rc):
    t = np.linspace(0, 3, 31)
    r = rc.simulate(t_eval=t, inputs={"u": ([0.0, 3.0], [0.0, 6.0])}, **TIGHT)
    np.testing.assert_allclose(r["v_C"], rc_ramp(t, 2.0), rtol=0, atol=1e-8)
    np.testing.assert_allclose(r["v_R"], 2.0 * t - rc_ramp(t, 2.0), rtol=0, atol=1e-8)  # reads u itself


@pytest.mark.parametrize("form", ["tuple", "dataclass"])
def test_held_steps_between_output_times(rc, form):
    """The jumps fall between output times, one output interval holds two of them: the integrator
    stops at each, so the result is as accurate as the tolerances, not as lucky as the step sizes."""
    t = np.array([0.0, 0.5, 1.5, 2.5, 3.0])
    signal = (T_STEPS, V_STEPS, "zoh") if form == "tuple" else InputSignal(T_STEPS, V_STEPS, interpolation="zoh")
    r = rc.simulate(t_eval=t, inputs={"u": signal}, **TIGHT)
    np.testing.assert_allclose(r["v_C"], rc_steps(t, T_STEPS, V_STEPS), rtol=0, atol=1e-8)


def test_held_steps_at_default_tolerances(rc):
    """With the default tolerances and a coarse grid the error stays at the tolerance's level."""
    t = np.linspace(0, 3, 4)
    r = rc.simulate(t_eval=t, inputs={"u": (T_STEPS, V_STEPS, "zoh")})
    np.testing.assert_allclose(r["v_C"], rc_steps(t, T_STEPS, V_STEPS), rtol=0, atol=2e-5)


def test_output_times_on_and_next_to_breakpoints(rc):
    """An output time on a breakpoint, and others within roundoff of it: the outputs there are the
    right-continuous values (the jump has happened), the states continuous."""
    t = np.array([0.0, 0.73 - 1e-16, 0.73, 0.73 + 1e-16, 1.31, 2.0])
    r = rc.simulate(t_eval=t, inputs={"u": (T_STEPS, V_STEPS, "zoh")}, **TIGHT)
    np.testing.assert_allclose(r["v_C"], rc_steps(t, T_STEPS, V_STEPS), rtol=0, atol=1e-8)
    assert r["v_R"][2] == pytest.approx(-2.0 - r["v_C"][2], abs=1e-12)  # u(0.73) = -2
    assert r["v_R"][4] == pytest.approx(0.5 - r["v_C"][4], abs=1e-12)


def test_a_table_holds_its_end_values(rc):
    """Before its first time a table is its first value, after its last time its last value."""
    t = np.linspace(0, 4, 9)
    r = rc.simulate(t_eval=t, inputs={"u": ([1.0, 2.0], [1.0, 1.0])}, **TIGHT)
    np.testing.assert_allclose(r["v_C"], 1 - np.exp(-t / TAU), rtol=0, atol=1e-8)
    r = rc.simulate(t_eval=t, inputs={"u": ([0.0, 1.0], [0.0, 2.0])}, **TIGHT)  # a ramp, then 2 held
    late = t >= 1.0
    expected = 2 * rc_ramp(1.0, 1.0) * np.exp(-(t - 1) / TAU) + 2 * (1 - np.exp(-(t - 1) / TAU))
    np.testing.assert_allclose(r["v_C"][late], expected[late], rtol=0, atol=1e-8)


def test_a_number_is_a_constant_input(rc):
    t = np.linspace(0, 2, 5)
    r = rc.simulate(t_eval=t, inputs={"u": 3.0}, **TIGHT)
    np.testing.assert_allclose(r["v_C"], 3 * (1 - np.exp(-t / TAU)), rtol=0, atol=1e-8)


def test_a_force_input_drives_the_mass(forced):
    t = np.linspace(0, 4, 41)
    r = forced.simulate(t_eval=t, inputs={"F": ([0.0, 0.5], [0.0, 3.0], "zoh")}, **TIGHT)
    np.testing.assert_allclose(r["x"], msd_step(t, 0.5, 3.0), rtol=0, atol=1e-9)


def test_an_input_not_given_keeps_its_default(forced):
    """The default reads a parameter: with F0 = 2 and no signal the input is the constant 2."""
    t = np.linspace(0, 3, 31)
    r = forced.simulate(t_eval=t, params={"F0": 2.0}, **TIGHT)
    np.testing.assert_allclose(r["x"], msd_step(t, 0.0, 2.0), rtol=0, atol=1e-9)
    assert np.all(forced.simulate(t_eval=t, **TIGHT)["x"] == 0.0)


@pytest.mark.parametrize("signal", [([0.0, 1.0, 2.5], [0.0, 2.0, -1.0]), (T_STEPS, V_STEPS, "zoh")])
def test_c_and_reference_agree(rc, signal):
    t = np.linspace(0, 3, 61)
    ours = rc.simulate(t_eval=t, inputs={"u": signal}, **TIGHT)
    theirs = rc.reference().simulate(t_eval=t, inputs={"u": signal}, **TIGHT)
    for name in ("cap.q", "v_C", "v_R"):
        np.testing.assert_allclose(ours[name], theirs[name], rtol=0, atol=1e-8)


def test_reference_against_the_closed_form(rc):
    t = np.linspace(0, 3, 13)
    r = rc.reference().simulate(t_eval=t, inputs={"u": (T_STEPS, V_STEPS, "zoh")}, **TIGHT)
    np.testing.assert_allclose(r["v_C"], rc_steps(t, T_STEPS, V_STEPS), rtol=0, atol=1e-8)


@pytest.mark.parametrize("inputs, message", [
    ({"w": 1.0}, r"inputs: unknown input 'w'; the model's inputs are: u"),
    ("u", r"inputs must be a dict of input names"),
    ({"u": ([0, 2, 1], [0, 1, 2])}, r"inputs\['u'\]: the times must be strictly increasing; t\[2\] = 1.0 follows t\[1\] = 2.0"),
    ({"u": ([0, 1, 1], [0, 1, 2])}, r"inputs\['u'\]: the times must be strictly increasing"),
    ({"u": ([0, 1, 2], [0, 1])}, r"inputs\['u'\]: 3 times but 2 values"),
    ({"u": ([0, np.nan], [0, 1])}, r"inputs\['u'\]: time 1 is not finite"),
    ({"u": ([0, 1], [np.inf, 1])}, r"inputs\['u'\]: value 0 is not finite"),
    ({"u": ([], [])}, r"inputs\['u'\]: the times and the values must be 1-D arrays with at least one entry"),
    ({"u": ([[0, 1]], [[0, 1]])}, r"inputs\['u'\]: the times and the values must be 1-D"),
    ({"u": ([0, 1], ["a", "b"])}, r"inputs\['u'\]: the times and the values must be arrays of numbers"),
    ({"u": ([0, 1], [0, 1], "cubic")}, r"inputs\['u'\]: interpolation must be one of 'linear', 'zoh', got 'cubic'"),
    ({"u": np.nan}, r"inputs\['u'\] must be finite"),
    ({"u": "high"}, r"inputs\['u'\] must be a number, \(t, values\)"),
])
def test_bad_inputs_are_argument_errors(rc, inputs, message):
    for model in (rc, rc.reference()):
        with pytest.raises(ArgumentError, match=message):
            model.simulate(t_end=1.0, inputs=inputs)


def test_an_input_is_not_a_parameter(rc):
    with pytest.raises(ArgumentError, match=r"params: 'u' is an input of the model, not a parameter; give it with "
                                            r"inputs=\{'u': \.\.\.\}"):
        rc.simulate(t_end=1.0, params={"u": 1.0})


def test_a_model_without_inputs_refuses_them(fingerbg_cache):
    model = fb.compile(EXAMPLES / "mass_spring_damper.bg", cache_dir=fingerbg_cache)
    with pytest.raises(ArgumentError, match="unknown input 'u'; the model's inputs are: none"):
        model.simulate(t_end=1.0, inputs={"u": 1.0})


# The force pushes only: a switch on the input itself, max(F, 0).
PUSHED_MASS = FORCED_MASS.replace("Se push(e = F)", "Se push(e = max(F, 0))")


@pytest.mark.parametrize("simulator", ["C", "reference"])
def test_a_jump_of_the_input_across_a_switch_flips_its_mode(fingerbg_cache, simulator):
    """F jumps from 3 to -1 at t = 0.5: the surface F = 0 is crossed by the jump, inside no step
    (CVODE would never see that sign change), so the mode flips at the breakpoint itself."""
    model = fb.compile(PUSHED_MASS, cache_dir=fingerbg_cache)
    model = model if simulator == "C" else model.reference()
    t = np.linspace(0, 3, 31)
    r = model.simulate(t_eval=t, inputs={"F": ([0.0, 0.5], [3.0, -1.0], "zoh")}, **TIGHT)
    np.testing.assert_allclose(r["x"], msd_step(t, 0.0, 3.0) - msd_step(t, 0.5, 3.0), rtol=0, atol=1e-9)
    assert [round(e.t, 12) for e in r.events] == [0.5]


@pytest.mark.parametrize("simulator", ["C", "reference"])
def test_output_times_between_breakpoints_the_integrator_passed(rc, simulator):
    """A zero input in a table with breakpoints at 1, 2, ..., 20 and the capacitor decaying from 1 V:
    CVODE's steps grow to reach each breakpoint while several output times before it are still to be
    interpolated; they are, before the restart there."""
    model = rc if simulator == "C" else rc.reference()
    grid = np.arange(0.0, 21.0)
    t = np.linspace(0, 20, 201)
    r = model.simulate(t_eval=t, initial={"cap.q": 0.25}, inputs={"u": (grid, np.zeros_like(grid))}, **TIGHT)
    np.testing.assert_allclose(r["v_C"], np.exp(-t / TAU), rtol=0, atol=1e-9)


def test_a_default_that_cannot_be_evaluated_names_the_input(fingerbg_cache):
    model = fb.compile(FORCED_MASS.replace("input F = F0 [N]", "input F = sqrt(F0) [N]"), cache_dir=fingerbg_cache)
    with pytest.raises(ArgumentError, match=r"input 'F' is \(.*j\); inputs must be finite real numbers"):
        model.simulate(t_end=1.0, params={"F0": -1.0})


@pytest.mark.parametrize("simulator", ["C", "reference"])
def test_a_model_without_states_reads_its_input_at_each_output_time(fingerbg_cache, simulator):
    text = "fingerbg 1\nparam R = 4\ninput u = 0\nSe s(e = u)\nR r(resistance = R)\ns -> r\noutput i = r.f\n"
    model = fb.compile(text, cache_dir=fingerbg_cache)
    model = model if simulator == "C" else model.reference()
    t = np.array([0.0, 0.5, 1.0, 1.5, 2.5])
    r = model.simulate(t_eval=t, inputs={"u": ([0.0, 1.0, 2.0], [0.0, 8.0, -4.0], "zoh")})
    np.testing.assert_array_equal(r["i"], [0.0, 0.0, 2.0, 2.0, -1.0])
    r = model.simulate(t_eval=t, inputs={"u": ([0.0, 1.0, 2.0], [0.0, 8.0, -4.0])})
    np.testing.assert_allclose(r["i"], [0.0, 1.0, 2.0, 0.5, -1.0], rtol=1e-15)


def test_input_breakpoints_beside_a_surface_of_time_alone(fingerbg_cache):
    """u plus a square wave (sin(7 t) > 0: a surface of time alone, which the runtime scans ahead of
    CVODE with stops of its own): the two kinds of stop share the integrator; against the sum of the
    step responses of every jump of the source."""
    text = (EXAMPLES / "rc_driven.bg").read_text().replace("Se source(e = u)", "Se source(e = u + if(sin(7*t) > 0, 1, 0))")
    model = fb.compile(text, cache_dir=fingerbg_cache)
    t = np.linspace(0, 3, 61)
    r = model.simulate(t_eval=t, inputs={"u": (T_STEPS, V_STEPS, "zoh")}, **TIGHT)
    rises = [2 * np.pi * j / 7 for j in range(4)]
    square = rc_steps(t, sorted(rises + [r + np.pi / 7 for r in rises]), [1.0, 0.0] * 4)
    np.testing.assert_allclose(r["v_C"], rc_steps(t, T_STEPS, V_STEPS) + square, rtol=0, atol=1e-8)
    assert r.stats["n_events"] == 7  # the square wave's edges after t = 0
