"""Algebraic loops solved in the generated code: linear (numerical solve) and nonlinear (Newton)."""
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq

import fingerbg_compiler as fb
from fingerbg_compiler.errors import SimulationError
from fingerbg_compiler.sequence import LinearSolve, NewtonSolve

CAUSALITY = Path(__file__).resolve().parent.parent / "models" / "examples" / "causality"
TIGHT = dict(rtol=1e-10, atol=1e-12)


def central_jacobian(model, t, x, h=1e-7):
    cols = []
    for j in range(len(x)):
        up, down = x.copy(), x.copy()
        step = h * max(1.0, abs(x[j]))
        up[j] += step
        down[j] -= step
        cols.append((model.rhs(t, up) - model.rhs(t, down)) / (2 * step))
    return np.array(cols).T


def test_resistor_ladder_equals_its_thevenin_equivalent():
    model = fb.compile(CAUSALITY / "resistor_ladder.bg")
    assert any(isinstance(a, LinearSolve) for a in model.equations.assignments)
    for params in ({}, {"R1": 4.0, "R2": 0.5, "R3": 2.0, "Cc": 2.0}):
        p = {**model.defaults, **params}
        v_th = p["V"] * p["R2"] / (p["R1"] + p["R2"])
        r_th = p["R1"] * p["R2"] / (p["R1"] + p["R2"]) + p["R3"]
        r = model.simulate(t_end=10, dt=0.1, params=params, **TIGHT)
        assert np.allclose(r["vC"], v_th * (1 - np.exp(-r.t / (r_th * p["Cc"]))), atol=1e-8 * v_th)
        assert model.jacobian(0.0, [0.3], params)[0, 0] == pytest.approx(-1 / (r_th * p["Cc"]), rel=1e-12)


def test_diode_loop_is_solved_by_newton():
    model = fb.compile(CAUSALITY / "diode_clamp.bg")
    assert any(isinstance(a, NewtonSolve) for a in model.equations.assignments)
    r = model.simulate(t_end=0.3, dt=0.01, **TIGHT)
    p = model.defaults
    # the steady state from a direct numerical solution of the diode law
    v_diode = brentq(lambda v: p["Is"] * (np.exp(v / p["Vt"]) - 1) - p["I0"], 0.0, 2.0, xtol=1e-15)
    assert r["v"][-1] == pytest.approx(v_diode + p["Rs"] * p["I0"], rel=1e-8)
    # at every instant the loop's equations hold: source current = C dv/dt + diode current,
    # and the diode sees v - Rs i_diode
    v, i = r["v"], r["i_diode"]
    assert np.allclose(i, p["Is"] * (np.exp((v - p["Rs"] * i) / p["Vt"]) - 1), rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("name", ["resistor_ladder.bg", "diode_clamp.bg"])
def test_compiled_loops_agree_with_the_reference(name):
    model = fb.compile(CAUSALITY / name)
    r = model.simulate(t_end=0.5, dt=0.01, **TIGHT)
    for method in ("cvode", "scipy"):
        ref = model.reference(method).simulate(t_end=0.5, dt=0.01, **TIGHT)
        scale = np.max(np.abs(r.states)) + 1e-300
        assert np.max(np.abs(ref.states - r.states)) < 1e-6 * scale
    for x in (np.array([0.0]), np.array([1e-3]), np.array([1.4e-3])):
        jac = model.jacobian(0.1, x)
        assert np.allclose(jac, central_jacobian(model, 0.1, x), rtol=1e-5, atol=1e-9)
        assert np.allclose(jac, model.reference().jacobian(0.1, x), rtol=1e-12)


def test_newton_failure_is_a_solver_error_naming_the_loop():
    # The series branch needs v = Rs i + e with i = e^2: no real solution for v < -1/(4 Rs).
    model = fb.compile("""fingerbg 1
Sf src(f = 0)
R rs(resistance = 1)
R d(f = e^2)
C cap(capacitance = 1, q0 = -1)
0 n
1 m
src -> n -> cap, m
m -> rs, d
""")
    with pytest.raises(SimulationError) as info:
        model.simulate(t_end=1, dt=0.1)
    message = str(info.value)
    assert "Newton's method did not converge in the algebraic loop through R 'rs', R 'd'" in message
    assert "at t = 0" in message
