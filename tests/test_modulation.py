"""Modulated elements, signals and auxiliary states."""
from pathlib import Path

import numpy as np
import pytest

import fingerbg_compiler as fb
from fingerbg_compiler.errors import ModelError, SimulationError

PENDULUM = Path(__file__).resolve().parent.parent / "models" / "examples" / "pendulum_modulated.bg"


def period(result, name):
    x, t = result[name], result.t
    i = np.where((x[:-1] < 0) & (x[1:] >= 0))[0]
    # linear interpolation of the upward zero crossings
    crossings = t[i] - x[i] * (t[i + 1] - t[i]) / (x[i + 1] - x[i])
    return np.diff(crossings).mean()


@pytest.mark.parametrize("theta0", [0.05, 0.5, 1.5])
def test_pendulum_period_and_energy(theta0):
    model = fb.compile(PENDULUM)
    r = model.simulate(t_end=30, dt=0.002, params={"theta0": theta0}, rtol=1e-11, atol=1e-13)
    # exact period of the pendulum: 4 sqrt(L/g) K(sin(theta0/2)) (complete elliptic integral)
    from scipy.special import ellipk
    exact = 4 * np.sqrt(1 / 9.81) * ellipk(np.sin(theta0 / 2) ** 2)
    assert abs(period(r, "theta") - exact) < 1e-5 * exact
    assert np.ptp(r["E"]) < 1e-7 * r["E"][0]


def test_modulated_transformer_equals_fixed_one_when_constant():
    base = """fingerbg 1
param n = 3
Se f(e = sin(t))
{kind} lever(ratio = {ratio})
I m(mass = 2)
C k(stiffness = 5)
1 a
1 b
f -> a -> lever -> b -> m, k
"""
    fixed = fb.compile(base.format(kind="TF", ratio="n"))
    modulated = fb.compile(base.format(kind="MTF", ratio="n + 0*m.p"))
    r1 = fixed.simulate(t_end=5, dt=0.05, rtol=1e-10, atol=1e-12)
    r2 = modulated.simulate(t_end=5, dt=0.05, rtol=1e-10, atol=1e-12)
    assert np.allclose(r1.states, r2.states, atol=1e-10)


def test_modulated_resistor_reads_a_state_and_a_flow():
    # Damping that grows with stretch, and a source that reads the velocity: closed-loop control.
    text = """fingerbg 1
param kp = 4
Se control(e = -kp*v.f)
MR brake(resistance = 1 + spring.q^2)
I m(mass = 1, p0 = 1)
C spring(stiffness = 10)
1 v
control -> v -> m, spring, brake
"""
    model = fb.compile(text)
    r = model.simulate(t_end=3, dt=0.01, rtol=1e-10, atol=1e-12)
    ref = model.reference().simulate(t_end=3, dt=0.01, rtol=1e-10, atol=1e-12)
    assert np.allclose(r.states, ref.states, atol=1e-8)
    # hand-written right-hand side of the same system
    x = np.array([0.3, 0.2])  # m.p, spring.q
    v = x[0]
    expected = [-4 * v - 10 * x[1] - (1 + x[1] ** 2) * v, v]
    assert np.allclose(model.rhs(0.0, x), expected, rtol=1e-14)


def test_linear_signal_loop_is_solved():
    # a = 2 b, b = a + 1  =>  a = -2, b = -1
    text = "fingerbg 1\nsignal a = 2*b\nsignal b = a + 1\nSe s(e = a)\nR r(resistance = 1)\nI m(mass = 1)\n1 j\n" \
           "s -> j -> r, m\noutput A = a\noutput B = b\n"
    r = fb.compile(text).simulate(t_eval=[0.0])
    assert r["A"][0] == pytest.approx(-2) and r["B"][0] == pytest.approx(-1)


def test_nonlinear_signal_loop_is_solved_or_reported():
    # a = b^2 + 1, b = a/4 - 1  =>  a = (a/4 - 1)^2 + 1: a = 4 +- ... real roots 4 and 20? check both ways
    text = ("fingerbg 1\nsignal a = b^2 + 1\nsignal b = a/4 - 1\nSe s(e = a)\nR r(resistance = 1)\nI m(mass = 1)\n"
            "1 j\ns -> j -> r, m\noutput A = a\noutput B = b\n")
    r = fb.compile(text).simulate(t_eval=[0.0])
    a, b = r["A"][0], r["B"][0]
    assert a == pytest.approx(b**2 + 1, rel=1e-10) and b == pytest.approx(a / 4 - 1, rel=1e-10)
    # no real solution: a = b^2 + 1, b = -a  =>  a^2 - a + 1 = 0
    impossible = text.replace("signal b = a/4 - 1", "signal b = -a")
    with pytest.raises(SimulationError) as info:
        fb.compile(impossible).simulate(t_end=1)
    assert "Newton's method did not converge in the algebraic loop through signal 'a', signal 'b'" in str(info.value)


@pytest.mark.parametrize("text, expected", [
    ("fingerbg 1\nstate x = 0\nSe s(e = 1)\nR r(resistance = 1)\ns -> r\n", "has no differential equation"),
    ("fingerbg 1\nder(x) = 1\nSe s(e = 1)\nR r(resistance = 1)\ns -> r\n", "not declared as an auxiliary state"),
    ("fingerbg 1\nstate x = t\nder(x) = 1\nSe s(e = 1)\nR r(resistance = 1)\ns -> r\n", "parameters only"),
    ("fingerbg 1\nSe s(e = r.z)\nR r(resistance = 1)\ns -> r\n", "R 'r' has no variable 'z'"),
])
def test_signal_and_state_errors(text, expected):
    with pytest.raises(ModelError) as info:
        fb.load_equations(text)
    assert expected in str(info.value)
