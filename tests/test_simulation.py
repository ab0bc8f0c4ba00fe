"""simulation.Simulator: parameters with defaults written as expressions of earlier parameters.

parameter_vector evaluates the defaults once and, for a call that sets some parameters, evaluates
again only the defaults that read them (directly or through other defaults); the answers must be
those of evaluating every default in order, whatever was asked before.
"""
from __future__ import annotations

import math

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
