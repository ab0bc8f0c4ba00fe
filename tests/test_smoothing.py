"""Smoothed switching laws (`option switching = smooth(w)`, `smooth = w`): each law's smooth
stand-in against its closed form and its symmetry (sign odd, abs even, step(x) + step(-x) = 1,
max symmetric, min(a, b) = -max(-a, -b)), and the consequences of an odd sign: two tanks joined
by a smoothed orifice settle at equal pressures, smoothed friction does not push at zero slip."""
import math

import numpy as np
import pytest

import fingerbg_compiler as fb
from fingerbg_compiler.simulation import ArgumentError

W = 0.1
LAWS = {  # the rate of mass m_<name>, and its closed form
    "sign": ("sign(x)", lambda x, y: math.tanh(x / W)),
    "nested_sign": ("if(x > 0, 1, if(x < 0, -1, 0))", lambda x, y: math.tanh(x / W)),
    "abs": ("abs(x)", lambda x, y: math.sqrt(x * x + W * W)),
    "step": ("step(x)", lambda x, y: (1 + math.tanh(x / W)) / 2),
    "ramp": ("ramp(x)", lambda x, y: x * (1 + math.tanh(x / W)) / 2),
    "max": ("max(x, y)", lambda x, y: (x + y + math.sqrt((x - y) ** 2 + W * W)) / 2),
    "min": ("min(x, y)", lambda x, y: (x + y - math.sqrt((x - y) ** 2 + W * W)) / 2),
}
LAWS_MODEL = "\n".join(
    ["fingerbg 1", f"option switching = smooth({W})", "param x = 0", "param y = 0"]
    + [f"Se s_{n}(e = {law})\nI m_{n}(mass = 1)\ns_{n} -> m_{n}" for n, (law, _) in LAWS.items()] + [""])
POINTS = [0.0, 1e-3, 0.037, 0.1, 0.45, 2.0]


@pytest.fixture(scope="module")
def laws():
    model = fb.compile(LAWS_MODEL)
    assert not model.equations.surfaces  # smoothed: no events
    names = [f"m_{n}.p" for n in LAWS]
    assert list(model.state_names) == names

    def value(name, x, y=0.0):
        return model.rhs(0.0, np.zeros(len(names)), {"x": x, "y": y})[names.index(f"m_{name}.p")]
    return value


@pytest.mark.parametrize("name", sorted(LAWS))
def test_smoothed_law_is_its_closed_form(laws, name):
    _, closed = LAWS[name]
    for x in POINTS + [-p for p in POINTS]:
        for y in (0.0, 0.3, -0.05):
            assert laws(name, x, y) == pytest.approx(closed(x, y), rel=1e-14, abs=1e-15), (x, y)


def test_smoothed_sign_is_odd_and_zero_at_zero(laws):
    for name in ("sign", "nested_sign"):
        assert laws(name, 0.0) == 0.0
        for x in POINTS:
            assert laws(name, -x) == -laws(name, x)
        assert laws(name, 10 * W) == pytest.approx(1.0, abs=1e-8)


def test_symmetries_of_abs_step_min_and_max(laws):
    for x in POINTS:
        assert laws("abs", -x) == laws("abs", x)
        assert laws("step", x) + laws("step", -x) == pytest.approx(1.0, abs=1e-15)
        assert laws("ramp", x) - laws("ramp", -x) == pytest.approx(x, abs=1e-15)
        for y in (0.0, 0.3, -0.05):
            assert laws("max", x, y) == pytest.approx(laws("max", y, x), abs=1e-15)
            assert laws("min", x, y) == pytest.approx(-laws("max", -x, -y), abs=1e-15)
            assert laws("min", x, y) + laws("max", x, y) == pytest.approx(x + y, abs=1e-15)


ORIFICE = """fingerbg 1
# Two tanks (capacitances C1, C2) joined by an orifice, Q = Cd sign(dp) sqrt(|dp|), smoothed.
option switching = smooth(w)
param w = 0.01
param C1 = 1
param C2 = 2
param Cd = 1
param V1_0 = 3
C tank1(capacitance = C1, q0 = V1_0)
C tank2(capacitance = C2)
R orifice(f = Cd*sign(e)*sqrt(abs(e)))
0 p1
1 pipe
0 p2
p1 -> tank1, pipe
pipe -> orifice, p2
p2 -> tank2
output dp = tank1.q/C1 - tank2.q/C2
output V = tank1.q + tank2.q
"""


@pytest.mark.parametrize("simulator", ["C", "cvode"])
def test_two_tanks_joined_by_a_smoothed_orifice_settle_at_equal_pressures(simulator):
    """Closed form: volume is conserved and the tanks end at the common pressure
    p = (V1 + V2)/(C1 + C2) = 1, dp = 0 (the asymmetric smoothing stopped at dp = -0.24 w)."""
    model = fb.compile(ORIFICE)
    sim = model if simulator == "C" else model.reference()
    r = sim.simulate(t_end=20, dt=1, rtol=1e-10, atol=1e-12)
    assert np.allclose(r["V"], 3.0, rtol=0, atol=1e-9)
    assert abs(r["dp"][-1]) < 1e-8
    assert r["tank1.q"][-1] == pytest.approx(1.0, abs=1e-8) and r["tank2.q"][-1] == pytest.approx(2.0, abs=1e-8)


FRICTION = """fingerbg 1
param F = 0
param muN = 1
param w = 1e-3
param v0 = 0
Se push(e = F)
R friction(e = muN*sign(f), smooth = w)
I m(mass = 1, p0 = v0)
1 v
push -> v -> m, friction
output force = friction.e
"""


def test_smoothed_friction_gives_no_force_at_zero_slip():
    model = fb.compile(FRICTION)
    r = model.simulate(t_end=1, dt=0.1, rtol=1e-10, atol=1e-14)
    assert np.all(r["m.p"] == 0.0) and np.all(r["force"] == 0.0)  # at rest and unpushed: stays so


def test_smoothed_friction_creeps_at_its_closed_form_and_is_odd():
    """Pushed with F < mu N the mass creeps at the slip where the smoothed friction balances the
    push, mu N tanh(v/w) = F: v = w atanh(F/(mu N)); the push reversed gives the opposite run."""
    model = fb.compile(FRICTION)
    forward = model.simulate(t_end=1, dt=0.1, params={"F": 0.5, "v0": 0.2}, rtol=1e-10, atol=1e-14)
    backward = model.simulate(t_end=1, dt=0.1, params={"F": -0.5, "v0": -0.2}, rtol=1e-10, atol=1e-14)
    assert forward["m.p"][-1] == pytest.approx(1e-3 * math.atanh(0.5), rel=1e-6)
    assert np.allclose(backward["m.p"], -forward["m.p"], rtol=1e-8, atol=1e-14)


WIDTH_MODEL = """fingerbg 1
param w_neg = -1e-3
param tiny = 1e-200
param x0 = 1
option switching = smooth(WIDTH)
Se s(e = sign(x0))
I m(mass = 1)
s -> m
"""


@pytest.mark.parametrize("width, got", [
    ("-0.1", "got -0.1"), ("0", "got 0"), ("w_neg", "got w_neg = -0.001 at the parameters' defaults"),
    ("tiny*tiny", "got tiny*tiny = 0 at the parameters' defaults"), ("1e300*1e300", "= inf"),
    ("sqrt(-1)", "= not a real number")])
def test_a_bad_model_wide_width_is_a_located_error(width, got):
    with pytest.raises(fb.ModelError) as info:
        fb.compile(WIDTH_MODEL.replace("WIDTH", width))
    message = str(info.value)
    assert message.startswith("<string>:5:") and "the smoothing width must be positive and finite" in message
    assert got in message


@pytest.mark.parametrize("argument", ["smooth = -2", "smooth = 0", "smooth = w_neg"])
def test_a_bad_element_width_is_a_located_error(argument):
    text = WIDTH_MODEL.replace("option switching = smooth(WIDTH)\n", "").replace("sign(x0))", f"sign(x0), {argument})")
    with pytest.raises(fb.ModelError) as info:
        fb.compile(text)
    column = text.splitlines()[4].index(argument) + len("smooth = ") + 1
    assert str(info.value).startswith(f"<string>:5:{column}: error: the smoothing width of Se 's' must be "
                                      "positive and finite")


def test_a_multibond_element_width_is_checked_too():
    with pytest.raises(fb.ModelError, match="<string>:3:.*smoothing width of Se 's\\[1\\]' must be positive"):
        fb.compile("fingerbg 1\nparam x0 = 1\nSe[2] s(e = sign(x0), smooth = -1)\nI[2] m(mass = 1)\ns -> m\n")


def test_a_literal_below_double_precision_is_a_located_error():
    """1e-400 is a nonzero number to sympy and 0 to C: refused where it is written."""
    with pytest.raises(fb.ModelError, match=r"<string>:5:27: error: number 1e-400 is out of the range of double"):
        fb.compile(WIDTH_MODEL.replace("WIDTH", "1e-400"))
    with pytest.raises(fb.ModelError, match=r"number 0.5e-330 is out of the range"):
        fb.compile(WIDTH_MODEL.replace("WIDTH", "1").replace("x0 = 1", "x0 = 0.5e-330"))
    fb.compile(WIDTH_MODEL.replace("WIDTH", "1").replace("x0 = 1", "x0 = 0.0e-330"))  # zero is zero


def test_a_positive_parameter_width_is_accepted():
    model = fb.compile(WIDTH_MODEL.replace("WIDTH", "tiny"))
    assert model.simulate(t_end=1, dt=1)["m.p"][-1] == pytest.approx(1.0)


# A width that reads parameters is checked again whenever a run overrides them: the compile-time
# check saw only the defaults (issue 13: a negative width silently flips every switch it smooths).
@pytest.mark.parametrize("value, got", [(-1e-3, "got -0.001 with w = -0.001"), (0.0, "got 0 with w = 0")])
@pytest.mark.parametrize("where", ["element", "option"])
def test_a_width_overridden_at_run_time_is_checked(tmp_path, where, value, got):
    text = WIDTH_MODEL.replace("WIDTH", "w").replace("param tiny", "param w = 1e-3\nparam tiny")
    if where == "element":
        text = text.replace("option switching = smooth(w)\n", "").replace("sign(x0))", "sign(x0), smooth = w)")
    what = "the smoothing width of Se 's' (<string>:" if where == "element" else "the smoothing width (option switching)"
    fresh = fb.compile(text, cache_dir=tmp_path)
    cached = fb.compile(text, cache_dir=tmp_path)  # from the cache: its ModelInfo carries the width
    for simulator in (fresh, cached, fresh.reference()):
        assert simulator.simulate(t_end=1, dt=1, params={"w": 2e-3})["m.p"][-1] == pytest.approx(1.0)
        with pytest.raises(ArgumentError) as info:
            simulator.simulate(t_end=1, dt=1, params={"w": value})
        assert what in str(info.value) and f"must be positive and finite, {got}" in str(info.value)
    # a width that reads a parameter through another one's default
    derived = fb.compile(text.replace("param w = 1e-3", "param w0 = 1e-3\nparam w = 2*w0"), cache_dir=tmp_path)
    with pytest.raises(ArgumentError, match=r"positive and finite, got -0.002 with w = -0.002"):
        derived.simulate(t_end=1, dt=1, params={"w0": -1e-3})
