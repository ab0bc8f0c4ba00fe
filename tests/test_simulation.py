"""simulation.Simulator: parameters with defaults written as expressions of earlier parameters.

parameter_vector evaluates the defaults once and, for a call that sets some parameters, evaluates
again only the defaults that read them (directly or through other defaults); the answers must be
those of evaluating every default in order, whatever was asked before.
"""
from __future__ import annotations

import math
import threading
from pathlib import Path

import numpy as np
import pytest

import fingerbg_compiler as fb
from fingerbg_compiler.simulation import ArgumentError

MODEL = """fingerbg 1
param a = 2 [m]
param b = 3*a [m]
param c = b + 3 [m]
param d = 5 [m]
param g = d*a [m]
param h = sqrt(c - 8) [m]
C  spring(stiffness = 1, q0 = a)
R  damper(resistance = 1)
1  v
v -> spring, damper
output total = a + b + c + d + g + h
"""


def by_hand(a=2.0, d=5.0, **given):
    b = given.get("b", 3 * a)
    c = given.get("c", b + 3)
    g = given.get("g", d * a)
    h = given.get("h", math.sqrt(c - 8))
    return [a, b, c, d, g, h]


@pytest.fixture(scope="module")
def model():
    return fb.compile(MODEL)


@pytest.mark.parametrize("given", [{}, {"a": 4.0}, {"d": 1.0}, {"b": 10.0}, {"a": 3.0, "c": 20.0},
                                   {"g": -1.0}, {"a": 4.0}, {}, {"h": 0.5, "a": 5.0}])
def test_defaults_follow_the_parameters_they_read(model, given):
    # the same model object throughout: each call must not depend on what was set before
    assert model.parameter_vector(given).tolist() == pytest.approx(by_hand(**given), rel=1e-15)


def test_the_simulation_sees_the_recomputed_defaults(model):
    r = model.simulate(t_eval=[0.0], params={"a": 4.0})
    assert r["total"][0] == pytest.approx(sum(by_hand(a=4.0)))
    assert r["spring.q"][0] == 4.0  # q0 = a


def test_a_default_that_becomes_invalid_is_named(model):
    # a = 1: c = 6, h = sqrt(-2): not a real number
    with pytest.raises(ArgumentError, match="parameter 'h' is .*finite real numbers"):
        model.parameter_vector({"a": 1.0})
    assert np.isfinite(model.parameter_vector({"a": 1.0, "h": 0.0})).all()
    with pytest.raises(ArgumentError, match="parameter 'b' must be a number"):
        model.parameter_vector({"b": "x"})
    with pytest.raises(ArgumentError, match="unknown parameter 'z'"):
        model.parameter_vector({"z": 1.0})


def test_a_model_without_states_runs_in_c_and_in_the_reference():
    """All storages dependent (an Sf fixes the inertia's flow): nothing to integrate.  The reference
    used to crash the interpreter here (scikits.odes on a system of size 0; found by test_fuzz)."""
    model = fb.compile("fingerbg 1\nparam F = 2.0\nSf src(f = F*sin(t))\n0 j0\nsrc -> j0\nI e0(mass = 1.0)\n"
                       "1 n0\nR r0(resistance = 2.0)\nj0 -> n0 -> e0, r0\noutput y = e0.e\n")
    assert model.state_names == ()
    t = np.linspace(0, 1, 5)
    exact = 2.0 * np.cos(t)  # e = m df/dt with f = F sin(t)
    np.testing.assert_allclose(model.simulate(t_eval=t)["y"], exact, rtol=1e-12)
    np.testing.assert_allclose(model.reference().simulate(t_eval=t)["y"], exact, rtol=1e-12)


def test_a_simulation_error_pickles_with_its_partial_result():
    """Errors come back from the process workers of simulate_many (and from Dask) as themselves: x' =
    -10 sqrt(x) reaches x = 0 at t = 0.2 and cannot go on."""
    import pickle

    from fingerbg_compiler.errors import SimulationError
    from fingerbg_compiler.simulation import InvariantError

    model = fb.compile("fingerbg 1\nstate x = 1\nder(x) = -10*sqrt(x)\nC c(capacitance = 1)\nR r(resistance = 1)\n"
                       "1 n\nn -> c, r\n")
    with pytest.raises(SimulationError) as caught:
        model.simulate(t_end=1, dt=0.01)
    error = caught.value
    again = pickle.loads(pickle.dumps(error))
    assert type(again) is SimulationError and str(again) == str(error)
    assert (again.flag, again.flag_name, again.t_reached) == (error.flag, error.flag_name, error.t_reached)
    assert np.array_equal(again.result.states, error.result.states) and 0.15 < again.t_reached < 0.25
    invariant = InvariantError.__new__(InvariantError)
    SimulationError.__init__(invariant, "energy drifted", 0, "FBG_INVARIANT", 1.0, None)
    invariant.violations = ["energy drifted"]
    again = pickle.loads(pickle.dumps(invariant))
    assert type(again) is InvariantError and again.violations == ["energy drifted"] and str(again) == str(invariant)


# ---- the cost of a call (issue 14, item 6): the same results and checks, fewer of them repeated ----

EXAMPLES = Path(__file__).resolve().parent.parent / "models" / "examples"
SETTINGS = [dict(t_end=2.0), dict(t_end=2.0, rtol=1e-10, atol=1e-12, max_order=2),
            dict(t_end=2.0, h_max=0.05, h_init=1e-4), dict(t_end=2.0, atol=[1e-6, 1e-9])]


@pytest.mark.parametrize("example", ["mass_spring_damper.bg", "sliding_on_surface.bg"])
@pytest.mark.parametrize("solver", ["dense", "klu"])
def test_runs_that_reuse_the_solver_equal_fresh_runs_bit_for_bit(example, solver):
    # One Model keeps its SUNDIALS objects per thread (fbg_workspace) and restarts them for the next
    # run; each run must be, to the bit, the run of a Model compiled afresh (whose first run makes
    # its objects), whatever settings ran before it on the same objects.
    path = EXAMPLES / example
    model = fb.compile(path)
    n = len(model.state_names)
    for settings in SETTINGS + SETTINGS[::-1]:
        settings = dict(settings, atol=settings["atol"][:1] * n if isinstance(settings.get("atol"), list) else
                        settings.get("atol", 1e-8))
        reused = model.simulate(linear_solver=solver, progress=False, **settings)
        fresh = fb.compile(path).simulate(linear_solver=solver, progress=False, **settings)
        assert reused.states.tobytes() == fresh.states.tobytes(), settings
        assert reused.outputs.tobytes() == fresh.outputs.tobytes(), settings
        assert reused.stats["steps"] == fresh.stats["steps"] and reused.events == fresh.events


def test_a_thread_has_its_own_solver_objects():
    model = fb.compile(EXAMPLES / "mass_spring_damper.bg")
    model.simulate(t_end=1.0)
    mine = model._caller().workspace
    other = {}
    thread = threading.Thread(target=lambda: other.update(workspace=model._caller().workspace))
    thread.start()
    thread.join()
    assert mine != model._ffi.NULL and other["workspace"] != mine and model._caller().workspace == mine


@pytest.mark.parametrize("t_eval, message", [
    ([0.0, float("nan")], "t_eval contains NaN or infinite times"),
    ([0.0, float("inf")], "t_eval contains NaN or infinite times"),
    ([0.0, 2.0, 1.0], "t_eval must be non-decreasing"),
    ([-1.0, 1.0], r"t_eval starts at -1.0 before t0 = 0.0"),
    ([0, 10**400], "t_eval"),
    (["0", "x"], "t_eval must be a one-dimensional sequence of numbers"),
    ([[0.0, 1.0]], "t_eval must be one-dimensional"),
])
def test_a_short_time_grid_is_checked_as_a_long_one(model, t_eval, message):
    with pytest.raises(ArgumentError, match=message):
        model.simulate(t_eval=t_eval)
    long_grid = list(t_eval) + [t_eval[-1]] * 40 if not isinstance(t_eval[0], list) else t_eval
    with pytest.raises(ArgumentError, match=message):
        model.simulate(t_eval=long_grid)


def test_short_grids_of_ints_and_floats_are_the_times_given(model):
    r = model.simulate(t_eval=(0, 0.5, 1))
    assert r.t.dtype == float and r.t.tolist() == [0.0, 0.5, 1.0]


def test_solver_settings_are_checked_once_per_value_and_type(model):
    model.simulate(t_end=1.0, max_events_per_interval=1000)
    with pytest.raises(ArgumentError, match="max_events_per_interval must be a positive integer"):
        model.simulate(t_end=1.0, max_events_per_interval=True)  # == 1 as a key without its type
    model.simulate(t_end=1.0, max_order=1)
    with pytest.raises(ArgumentError, match="max_order must be an integer from 0 to 5"):
        model.simulate(t_end=1.0, max_order=1.5)
    for _ in range(2):
        with pytest.raises(ArgumentError, match="rtol must be a non-negative number"):
            model.simulate(t_end=1.0, rtol=float("nan"))
    assert model.solver_options(1e-6, 1e-8, 100) is model.solver_options(1e-6, 1e-8, 100)


def test_a_result_keeps_its_own_run_when_later_runs_reuse_the_buffers():
    # Result.stats (with the events) and Result.parameters are made when first read, from what the
    # run left: its own fbg_stats and a copy of the events, not this thread's buffers, which the
    # next run overwrites.  Each must read as the same run read at once, whatever ran in between.
    import dataclasses
    import pickle

    model = fb.compile(EXAMPLES / "muscle_twitch.bg")
    first = dict(t_end=2.0, progress=False)
    read_at_once = model.simulate(**first)
    expected = (dict(read_at_once.stats), dict(read_at_once.parameters))
    assert expected[0]["n_events"] == len(expected[0]["events"]) > 3
    assert expected[1] == model.defaults
    pickled = pickle.loads(pickle.dumps(model.simulate(**first)))  # pickled before it was read
    unread = model.simulate(**first)
    other = model.simulate(t_end=0.5, params={"t_pulse": 0.01}, progress=False)  # other events, other counts
    assert other.stats["n_events"] < expected[0]["n_events"] and other.parameters["t_pulse"] == 0.01
    assert other.events != expected[0]["events"][:len(other.events)]
    for result in (unread, pickled):
        assert result.stats == expected[0] and result.events == expected[0]["events"]
        assert result.parameters == expected[1]
        assert {f.name for f in dataclasses.fields(result)} == set(vars(result))  # every field, nothing else
    assigned = model.simulate(**first)
    assigned.stats = {"steps": -1}  # (before it was read: what the run left for it is not pickled)
    assert pickle.loads(pickle.dumps(assigned)).stats == {"steps": -1}


def test_the_kept_default_vectors_are_not_changed_by_runs(model):
    # A run at the defaults passes the parameter vector and initial state the model keeps (read-only)
    # to C; a run with params or initial gets vectors of its own.
    before = model.parameter_vector(None).tolist()
    model.simulate(t_eval=[0.0, 1.0])
    given = model.simulate(t_eval=[0.0], params={"a": 4.0}, initial={"spring.q": 7.0})
    assert given["spring.q"][0] == 7.0 and given.parameters["b"] == 12.0
    again = model.simulate(t_eval=[0.0])
    assert again["spring.q"][0] == 2.0 and model.parameter_vector(None).tolist() == before == by_hand()
    assert again.parameters == dict(zip(model.parameter_names, by_hand()))


def test_params_names_seen_before_are_checked_as_new_ones(model):
    # parameter_vector goes straight to the defaults a known set of names affects (Simulator._plans);
    # the values are still checked each time, and other names take the whole path.
    assert model.parameter_vector({"a": 4.0}).tolist() == pytest.approx(by_hand(a=4.0), rel=1e-15)
    with pytest.raises(ArgumentError, match="parameter 'a' must be a number, got 'x'"):
        model.parameter_vector({"a": "x"})
    with pytest.raises(ArgumentError, match="parameter 'a' is nan"):
        model.parameter_vector({"a": float("nan")})
    with pytest.raises(ArgumentError, match="parameter 'h' is .*finite real numbers"):
        model.parameter_vector({"a": 1.0})  # (its default h = sqrt(c - 8) is no real number)
    with pytest.raises(ArgumentError, match="params: parameter names are strings, got 1"):
        model.parameter_vector({1: 2.0})
    assert model.parameter_vector({"a": 3.0, "c": 20.0}).tolist() == pytest.approx(by_hand(a=3.0, c=20.0))
    assert model.parameter_vector({"c": 20.0, "a": 3.0}).tolist() == pytest.approx(by_hand(a=3.0, c=20.0))


def test_a_changed_atol_array_is_seen_by_the_next_run():
    # solver_options returns the last run's options for the same argument objects, but only for
    # hashable ones: an array can change in place between two runs.
    model = fb.compile(EXAMPLES / "mass_spring_damper.bg")
    atol = np.array([1e-6])
    loose = model.simulate(t_end=2.0, atol=atol, rtol=0.0).stats["steps"]
    atol[0] = 1e-12
    assert model.simulate(t_end=2.0, atol=atol, rtol=0.0).stats["steps"] > 2 * loose
    model.simulate(t_end=1.0, stability_limit_detection=True)
    with pytest.raises(ArgumentError, match="stability_limit_detection must be None"):
        model.simulate(t_end=1.0, stability_limit_detection=1)  # (== True, another type)


# ---- solver settings (issue 14, item 2) ----

@pytest.mark.parametrize("settings", [dict(max_order=3), dict(delta_gamma_max=0.05), dict(lsetup_frequency=3),
                                      dict(stability_limit_detection=True), dict(stability_limit_detection=False)])
@pytest.mark.parametrize("solver", ["dense", "klu"])
def test_solver_settings_keep_the_closed_form(settings, solver):
    from test_examples import msd_closed_form

    model = fb.compile(EXAMPLES / "mass_spring_damper.bg")
    r = model.simulate(t_end=10.0, dt=0.01, rtol=1e-9, atol=1e-11, linear_solver=solver, **settings)
    x, _ = msd_closed_form(r.t, 1.0, 40.0, 0.8, 2.0, 3.0, 0.05)
    np.testing.assert_allclose(r["x"], x, atol=1e-6)


def test_solver_settings_reach_cvode():
    # What each setting changes is visible in CVODE's counters: Newton-matrix setups every few
    # steps with a low lsetup_frequency, fewer with a high one or with a delta_gamma_max that lets
    # gamma change more between setups (a lower one than the default changes little: CVODE changes
    # the step by 50 % or more at a time); order 1 takes many more steps than order 5.
    def stats(name, **settings):
        return fb.compile(EXAMPLES / name).simulate(t_end=10.0, dt=0.01, progress=False, **settings).stats

    default = stats("mass_spring_damper.bg")
    assert stats("mass_spring_damper.bg", lsetup_frequency=2)["lin_setups"] > 3 * default["lin_setups"]
    assert stats("mass_spring_damper.bg", lsetup_frequency=1000)["lin_setups"] < 0.7 * default["lin_setups"]
    assert stats("mass_spring_damper.bg", max_order=1)["steps"] > 10 * default["steps"]
    unset = stats("mass_spring_damper.bg", lsetup_frequency=0, delta_gamma_max=0.0, stability_limit_detection=None)
    assert unset == default
    motor = stats("dc_motor_gear.bg")["lin_setups"]
    assert stats("dc_motor_gear.bg", delta_gamma_max=3.0)["lin_setups"] < 0.8 * motor


@pytest.mark.parametrize("settings, message", [
    (dict(delta_gamma_max=-0.1), "delta_gamma_max must be 0"),
    (dict(delta_gamma_max=float("nan")), "delta_gamma_max must be a finite number"),
    (dict(lsetup_frequency=-1), "lsetup_frequency must be an integer from 0"),
    (dict(lsetup_frequency=2.5), "lsetup_frequency must be an integer from 0"),
    (dict(stability_limit_detection=1), "stability_limit_detection must be None"),
])
def test_bad_solver_settings_name_the_argument(model, settings, message):
    with pytest.raises(ArgumentError, match=message):
        model.simulate(t_end=1.0, **settings)
