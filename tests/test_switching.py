"""Nonsmooth laws: exact switching (modes, root functions, events) and smoothing."""
import numpy as np
import pytest

import fingerbg_compiler as fb
from fingerbg_compiler.errors import SimulationError

# A mass dropped onto a tendon that carries tension only in stretch (slack below q = 0).
SLACK = """fingerbg 1
param k = 1000
param m = 0.1
param g = 9.81
param drop = 0.01
Se weight(e = m*g)
C tendon(e = k*max(q, 0), q0 = -drop)
I mass(mass = m)
1 v
weight -> v -> mass
v -> tendon
output E = mass.p^2/(2*m) + k*max(tendon.q, 0)^2/2 - m*g*tendon.q
"""
K, M, G, DROP = 1000.0, 0.1, 9.81, 0.01


def contact_times():
    """Analytic contact and flight times of the bouncing mass."""
    t_fall = np.sqrt(2 * DROP / G)
    v_impact = G * t_fall
    omega = np.sqrt(K / M)
    q_eq = M * G / K
    amplitude = np.hypot(q_eq, v_impact / omega)
    t_contact = (np.pi + 2 * np.arcsin(q_eq / amplitude)) / omega
    return t_fall, t_contact


@pytest.mark.parametrize("simulator", ["C", "cvode", "scipy"])
def test_events_at_the_analytic_contact_times(simulator):
    model = fb.compile(SLACK)
    sim = model if simulator == "C" else model.reference(simulator)
    r = sim.simulate(t_end=0.4, dt=0.01, rtol=1e-10, atol=1e-12)
    t_fall, t_contact = contact_times()
    times = [e.t for e in r.events]
    expected = [t_fall, t_fall + t_contact, 3 * t_fall + t_contact, 3 * t_fall + 2 * t_contact]
    assert len(times) >= 4
    assert np.allclose(times[:4], expected, rtol=0, atol=1e-7)
    # elastic bounces: energy is conserved through every switch
    assert np.ptp(r["E"]) < 1e-6 * M * G * DROP


def test_no_step_spans_a_switch():
    """Exact switching restarts the integrator at each event; it needs fewer error-test failures
    than letting CVODE step over the kink."""
    exact = fb.compile(SLACK).simulate(t_end=0.4, dt=0.01, rtol=1e-8, atol=1e-10)
    assert exact.stats["n_events"] >= 4
    assert exact.stats["err_test_fails"] <= 10


def test_smoothing_approaches_exact_switching():
    exact = fb.compile(SLACK).simulate(t_end=0.1, dt=0.001, rtol=1e-10, atol=1e-12)
    errors = []
    for width in (1e-4, 1e-5, 1e-6):
        smooth = fb.compile(SLACK.replace("fingerbg 1\n", f"fingerbg 1\noption switching = smooth({width})\n"))
        assert not smooth.equations.surfaces
        r = smooth.simulate(t_end=0.1, dt=0.001, rtol=1e-10, atol=1e-12)
        assert r.events == []
        errors.append(np.max(np.abs(r["tendon.q"] - exact["tendon.q"])))
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 1e-5


def test_smoothing_per_element():
    model = fb.compile(SLACK.replace("C tendon(e = k*max(q, 0), q0 = -drop)",
                                     "C tendon(e = k*max(q, 0), q0 = -drop, smooth = 1e-6)"))
    assert not model.equations.surfaces
    assert model.simulate(t_end=0.1, dt=0.01).events == []


def test_step_source_switches_at_its_time():
    model = fb.compile("""fingerbg 1
param t_on = 0.3
Se s(e = 2*step(t - t_on))
R r(resistance = 1)
C c(capacitance = 1)
1 n
s -> n -> c, r
""")
    r = model.simulate(t_end=1, dt=0.1, rtol=1e-10, atol=1e-12)
    assert [round(e.t, 12) for e in r.events] == [0.3]
    # RC charging: q = 2 (1 - exp(-(t - t_on))) after t_on, 0 before
    expected = np.where(r.t >= 0.3, 2.0 * (1 - np.exp(-(r.t - 0.3))), 0.0)
    assert np.allclose(r["c.q"], expected, atol=1e-8)


def test_chattering_is_reported():
    # Exact Coulomb friction stronger than the push: the velocity chatters around zero.
    model = fb.compile("""fingerbg 1
Se push(e = 0.5)
R friction(e = sign(f))
I m(mass = 1)
1 v
push -> v -> m, friction
""")
    with pytest.raises(SimulationError) as info:
        model.simulate(t_end=1, dt=0.1, max_steps=100000)
    assert "sliding on switching surface" in str(info.value) and "smooth" in str(info.value)
    assert info.value.t_reached == 0.0  # it starts at rest, on the surface


def test_solver_statistics_add_up_over_the_restarts_at_switches():
    # CVodeReInit at a switch zeroes CVODE's counters; the reported statistics must cover the whole
    # run: a run across a switch at t = 0.9 takes more steps than the same run stopped at 0.85.
    import fingerbg_compiler as fb
    model = fb.compile("fingerbg 1\nSe push(e = if(t > 0.9, 1, 0))\nI m(mass = 1, p0 = 1)\nC k(stiffness = 400)\n"
                       "1 v\npush -> v -> m, k\n")
    before = model.simulate(t_end=0.85, dt=0.05, rtol=1e-8, atol=1e-10).stats
    after = model.simulate(t_end=1.0, dt=0.05, rtol=1e-8, atol=1e-10).stats
    assert after["n_events"] == 1
    assert after["steps"] > before["steps"] and after["rhs_evals"] > before["rhs_evals"]


def test_klu_keeps_its_analysis_across_the_restarts_at_switches():
    """The runtime keeps KLU's symbolic analysis across CVodeReInit (the pattern never changes) and
    factors afresh after each restart: through many restarts the bouncing mass on KLU still hits the
    analytic contact times and conserves energy, as on the dense solver."""
    model = fb.compile(SLACK)
    klu = model.simulate(t_end=0.4, dt=0.01, rtol=1e-10, atol=1e-12, linear_solver="klu")
    dense = model.simulate(t_end=0.4, dt=0.01, rtol=1e-10, atol=1e-12, linear_solver="dense")
    assert klu.stats["linear_solver"] == "klu" and klu.stats["n_events"] >= 6
    t_fall, t_contact = contact_times()
    expected = [t_fall, t_fall + t_contact, 3 * t_fall + t_contact, 3 * t_fall + 2 * t_contact]
    assert np.allclose([e.t for e in klu.events][:4], expected, rtol=0, atol=1e-7)
    assert np.ptp(klu["E"]) < 1e-6 * M * G * DROP
    np.testing.assert_allclose(klu.states, dense.states, rtol=1e-6, atol=1e-9)
