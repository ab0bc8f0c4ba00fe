"""Switching faster than CVODE's steps (issue 13): surfaces of time alone are scanned ahead of the
integrator, the chatter guard names its surface and tells regular switching from accumulation,
and the reference recovers where the C path does."""
import math
import re
import warnings

import numpy as np
import pytest
import sympy as sp

import fingerbg_compiler as fb
from fingerbg_compiler.errors import SimulationError
from fingerbg_compiler.simulation import ArgumentError, SimulationWarning
from fingerbg_compiler.timescales import MIXED, OTHER, TIMED, surface_timescales

# An auxiliary state integrating a square wave; the RC pair only makes the file a bond graph.
SQUARE = """fingerbg 1
param w = 1000
state x = 0
der(x) = {law}
C c(capacitance = 1)
R r(resistance = 1)
1 n
n -> c, r
"""


def square_wave_integral(w, t_end):
    """The integral of sign(sin(w t)) from 0 to t_end: +1 for the first half of each period."""
    period = 2 * math.pi / w
    rest = t_end - math.floor(t_end / period) * period
    return rest if rest <= period / 2 else period - rest


@pytest.fixture(scope="module")
def square():
    return fb.compile(SQUARE.format(law="sign(sin(w*t))"))


def test_square_wave_is_integrated_exactly(square):
    """The issue's example: with frozen modes the right-hand side is constant, CVODE's steps grew
    past the period and x(100) came out 0.349.  Default tolerances, no h_max."""
    with pytest.warns(SimulationWarning, match="events_truncated"):
        r = square.simulate(t_end=100, dt=0.1)
    exact = square_wave_integral(1000.0, 100.0)
    assert abs(exact - 0.0031058) < 1e-7
    assert abs(r["x"][-1] - exact) <= 1e-6
    # every output time too, against the closed form
    expected = np.array([square_wave_integral(1000.0, t) for t in r.t])
    assert np.max(np.abs(r["x"] - expected)) <= 1e-6
    # each zero of sin(w t) flips both surfaces (sin > 0 and -sin > 0); the start on the surface
    # settles one of them at t = 0
    crossings = math.floor(100 * 1000 / math.pi)
    at_start = sum(1 for e in r.events if e.t == 0.0)
    assert r.stats["n_events"] - at_start == 2 * crossings
    assert r.events_truncated and len(r.events) == 10_000
    assert not [w for w in r.warnings if "surface" in w]


def test_surfaces_are_classified(square):
    assert surface_timescales(square.equations).kinds == (TIMED, TIMED)
    step_only = fb.compile(SQUARE.format(law="step(t - 0.3) + step(x - 0.1)"))
    assert set(surface_timescales(step_only.equations).kinds) == {OTHER}  # linear in t, or states only
    mixed = fb.compile(SQUARE.format(law="sign(sin(w*t) - x)"))
    assert set(surface_timescales(mixed.equations).kinds) == {MIXED}
    ramped = fb.compile(SQUARE.format(law="step(t^2*x - 1)"))  # a polynomial in t: bounded crossings
    assert set(surface_timescales(ramped.equations).kinds) == {OTHER}


PWM = """fingerbg 1
param V = 2
param duty_level = 0.95
param w = 6283.185307179586
Se source(e = V*step(sin(w*t) - duty_level))
R r(resistance = 1000)
C cap(capacitance = 1e-3)
1 n
source -> n -> r, cap
"""


def pwm_rc_closed_form(t_end, V=2.0, level=0.95, w=2 * math.pi * 1000, tau=1.0, C=1e-3):
    """RC charged by a pulse train: q relaxes towards C*V while the pulse is on, towards 0 while
    it is off, exactly exponentially between the analytic switching times."""
    on, off = math.asin(level) / w, (math.pi - math.asin(level)) / w
    period = 2 * math.pi / w
    times = []
    for n in range(int(t_end / period) + 2):
        times += [(n * period + on, 1.0), (n * period + off, 0.0)]
    q, t, level_now = 0.0, 0.0, 0.0
    for t_switch, new_level in times + [(t_end, None)]:
        t_switch = min(t_switch, t_end)
        target = C * V * level_now
        q = target + (q - target) * math.exp(-(t_switch - t) / tau)
        t = t_switch
        if t >= t_end:
            return q
        level_now = new_level


def test_pwm_source_drives_an_rc_circuit_as_the_closed_form():
    """Narrow pulses (10 % duty, 1 kHz) into an RC circuit with a 1 s time constant: the states
    change slowly, so nothing but the surface itself tells CVODE how short the pulses are."""
    model = fb.compile(PWM)
    r = model.simulate(t_end=0.2, dt=0.05, rtol=1e-8, atol=1e-12)
    exact = pwm_rc_closed_form(0.2)
    assert exact > 1e-5
    assert abs(r["cap.q"][-1] - exact) <= 1e-6 * exact
    assert r.stats["n_events"] == 2 * 200


def test_an_ordinary_model_keeps_its_steps():
    """Surfaces linear in t, or of the states only, are left to CVODE alone: the step source of
    test_switching takes the same steps with and without a stop at every output time."""
    model = fb.compile(SQUARE.format(law="step(t - 0.3)"))
    assert model._lib.fbgm_surface_kind(0) == OTHER
    r = model.simulate(t_end=1, dt=0.1)
    assert r.stats["n_events"] == 1 and abs(r["x"][-1] - 0.7) < 1e-9


def test_regular_fast_switching_is_not_called_zeno(square):
    with pytest.raises(SimulationError) as info:
        square.simulate(t_end=100, dt=50)
    message = str(info.value)
    assert info.value.flag_name == "FBG_ERR_CHATTER"
    assert "more than 10000 switching events between the output times t = 0 and t = 50" in message
    assert re.search(r"surface [01] \(-?sin\(t\*w\) > 0", message), message
    assert "regular" in message and "Zeno" not in message
    # the last event is the 5000th zero of sin(w t) (two events each): t = 5000 pi / w
    assert info.value.t_reached == pytest.approx(5001 * math.pi / 1000, abs=1e-9)


def test_max_events_per_interval_is_an_argument(square):
    with pytest.raises(SimulationError, match="more than 100 switching events between the output times "
                                              "t = 0 and t = 1 "):
        square.simulate(t_end=2, dt=1, max_events_per_interval=100)
    r = square.simulate(t_end=2, dt=1, max_events_per_interval=2000)
    assert abs(r["x"][-1] - square_wave_integral(1000.0, 2.0)) <= 1e-6
    with pytest.raises(ArgumentError, match="max_events_per_interval"):
        square.simulate(t_end=1, max_events_per_interval=0)


def test_accumulating_events_are_called_zeno_like():
    """sin(1/(1 - t)) has zeros at t = 1 - 1/(n pi), closer and closer towards t = 1."""
    model = fb.compile(SQUARE.format(law="sign(sin(1/(1 - t)))"))
    with pytest.raises(SimulationError) as info:
        model.simulate(t_eval=[0.0, 0.999999])
    message = str(info.value)
    assert "more than 10000 switching events" in message and "Zeno-like" in message
    assert info.value.t_reached > 0.9999


def test_a_surface_of_t_and_the_states_is_reported():
    model = fb.compile(SQUARE.format(law="sign(sin(w*t) - x)"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = model.simulate(t_end=0.01, dt=0.001)
    notes = [w for w in r.warnings if "depends on the states and on t, not as a rational function" in w]
    assert len(notes) == 2 and "switching surface 0 (-x + sin(t*w) > 0" in notes[0]
    bounded = model.simulate(t_end=0.01, dt=0.001, h_max=1e-4)
    assert bounded.warnings == []


def test_a_surface_too_fast_to_follow_is_reported():
    model = fb.compile(SQUARE.format(law="sign(sin(w*t))").replace("param w = 1000", "param w = 1e14"))
    with pytest.warns(SimulationWarning, match="changes faster than its crossings can be followed"):
        r = model.simulate(t_end=1e-9, dt=1e-10, max_events_per_interval=10**6)
    assert any("switching surface" in w and "may have been missed" in w for w in r.warnings)


@pytest.mark.parametrize("method", ["cvode", "scipy"])
def test_reference_integrates_the_square_wave_exactly(square, method):
    """The pure-Python reference scans the surfaces of time alone as the C runtime does and brackets
    each crossing from g itself: against the closed form, at every output time, with the same events."""
    r = square.reference(method).simulate(t_end=1, dt=0.1)
    expected = np.array([square_wave_integral(1000.0, t) for t in r.t])
    assert np.max(np.abs(r["x"] - expected)) <= 1e-9
    assert r.stats["n_events"] == square.simulate(t_end=1, dt=0.1).stats["n_events"] == 637
    assert r.warnings == []


def test_reference_drives_the_rc_circuit_with_pwm_as_the_closed_form():
    model = fb.compile(PWM)
    r = model.reference().simulate(t_end=0.05, dt=0.05, rtol=1e-10, atol=1e-14)
    exact = pwm_rc_closed_form(0.05)
    assert abs(r["cap.q"][-1] - exact) <= 1e-7 * exact  # (measured 7.4e-9, as the C path)
    assert r.stats["n_events"] == 2 * 50


def test_reference_reports_a_surface_too_fast_to_follow():
    model = fb.compile(SQUARE.format(law="sign(sin(w*t))").replace("param w = 1000", "param w = 1e14"))
    with pytest.warns(SimulationWarning, match="changes faster than its crossings can be followed"):
        r = model.reference().simulate(t_end=1e-9, dt=1e-10)
    assert any("switching surface" in w and "may have been missed" in w for w in r.warnings)


# The reference (scikits.odes): a law that cannot be evaluated at a Newton trial point.
DECAY = """fingerbg 1
param k = 10
state x = 1
der(x) = {law}
C c(capacitance = 1)
R r(resistance = 1)
1 n
n -> c, r
"""


def test_reference_recovers_from_a_trial_value_outside_the_law():
    """x' = -k (x - eps) sqrt(x) with loose tolerances: CVODE's Newton iteration tries x < 0, where
    math.sqrt raises; that was an opaque SystemError.  Now CVODE retries with a smaller step, as
    with the C path's NaN, and both agree."""
    model = fb.compile(DECAY.format(law="-k*(x - 1e-6)*sqrt(x)"))
    grid = dict(t_end=10, dt=1, rtol=1e-2, atol=1e-2)
    c = model.simulate(**grid)
    ref = model.reference().simulate(**grid)
    assert abs(ref["x"][-1] - c["x"][-1]) <= 1e-6
    # the solution x = 1 / (1 + k t / 2)^2 (eps aside), to the tolerance asked for
    assert abs(ref["x"][-1] - 1 / (1 + 10 * 10 / 2) ** 2) <= 1e-2


@pytest.mark.parametrize("method", ["cvode", "scipy"])
def test_reference_failure_names_time_and_cause(method):
    """x' = -k sqrt(x) reaches x = 0 at t = 2 / k and cannot go on: a SimulationError that says
    where and why, not a SystemError."""
    model = fb.compile(DECAY.format(law="-k*sqrt(x)"))
    with pytest.raises(SimulationError) as info:
        model.reference(method).simulate(t_end=1, dt=0.1)
    assert "the right-hand side could not be evaluated" in str(info.value)
    assert "ValueError: math domain error" in str(info.value)
    assert 0.19 < info.value.t_reached < 0.3


def _sympy_rational_in(g, t):
    """The reference: sympy's own is_rational_function, each mode-conditioned law's branches
    standing in turn (as a sum of branch times an unknown weight)."""
    def branches(*pairs):
        if any(isinstance(c, sp.Basic) and t in c.free_symbols for _, c in pairs):
            return sp.Piecewise(*pairs)
        return sp.Add(*[value * sp.Dummy("w") for value, _ in pairs])
    return g.replace(sp.Piecewise, branches).is_rational_function(t)


def test_rational_in_agrees_with_sympy():
    from fingerbg_compiler.timescales import _rational_in

    t, x, a = sp.symbols("t x a", real=True)
    m = sp.Symbol("mode[0]", real=True)
    cases = [t * x - 1, (t ** 2 + a) / (x - t) ** 3, sp.sin(t) - x, sp.sqrt(t) * x, t ** a - x, a ** t + x,
             sp.Piecewise((t / (1 + t), m > 0), (x * t, True)) - x, sp.Piecewise((sp.exp(t), m > 0), (t, True)) * x,
             sp.Piecewise((t, t > 1), (0, True)) + x, sp.sin(a) * t ** -2 + x, sp.Abs(x) * t, sp.Abs(t) * x,
             (x + sp.Piecewise((t, m > 0), (1, True))) ** -1, sp.cos(x) + 3]
    verdicts = [_rational_in(g, t) for g in cases]
    assert verdicts == [_sympy_rational_in(g, t) for g in cases]
    assert True in verdicts and False in verdicts
