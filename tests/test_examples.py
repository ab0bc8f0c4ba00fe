"""The example models in models/examples/ against independent references.

Every check compares a simulation with something the compiler does not
produce itself: a closed-form solution, a hand-written linear system solved
by the matrix exponential, an analytic steady state, a conservation law, or
(for the cross-checks) two independent integrators of the same equations.

Error measure: for a signal y, ``max |y_sim - y_ref| / max |y_ref|`` on the
output grid ("relative to the signal's amplitude"), so signals that pass
through zero are judged fairly.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import quad, simpson
from scipy.linalg import expm

import fingerbg_compiler as fb

EXAMPLES = Path(__file__).resolve().parent.parent / "models" / "examples"
MODEL_FILES = sorted(EXAMPLES.glob("*.bg"))

# Tight tolerances for the closed-form comparisons: the global error of CVODE
# is typically 10-100 x rtol, far below the 1e-6 we ask for.
TIGHT = dict(rtol=1e-11, atol=1e-14, max_steps=10**6)
CLOSED_FORM_REL = 1e-6


@pytest.fixture(scope="session")
def compiled(fingerbg_cache):
    """Compile each example once per session (into the temporary cache)."""
    models: dict[str, fb.Model] = {}

    def get(stem: str) -> fb.Model:
        if stem not in models:
            models[stem] = fb.compile(EXAMPLES / f"{stem}.bg")
        return models[stem]

    return get


def rel_error(sim, ref) -> float:
    sim, ref = np.asarray(sim, float), np.asarray(ref, float)
    scale = np.max(np.abs(ref))
    assert scale > 0, "reference signal is identically zero; the relative error is meaningless"
    return float(np.max(np.abs(sim - ref)) / scale)


def assert_rel(sim, ref, tol, what):
    err = rel_error(sim, ref)
    assert err <= tol, f"{what}: error {err:.3e} relative to the amplitude exceeds {tol:.1e}"


def test_examples_exist():
    stems = {p.stem for p in MODEL_FILES}
    assert {"mass_spring_damper", "rlc_series", "dc_motor_gear", "cubic_spring_oscillator",
            "two_tanks", "lc_undamped"} <= stems


@pytest.mark.parametrize("path", MODEL_FILES, ids=lambda p: p.stem)
def test_example_has_header_comment(path):
    lines = path.read_text().splitlines()
    assert lines[0].strip() == "fingerbg 1"
    header = [ln for ln in lines[1:] if ln.startswith("#")]
    assert len(header) >= 5, "each example starts with a descriptive header comment"


# --------------------------------------------------------------------------
# Mass-spring-damper: driven underdamped oscillator, closed form
# --------------------------------------------------------------------------

def msd_closed_form(t, m, k, b, F0, omega, x0):
    """x(t), v(t) of m x'' + b x' + k x = F0 sin(omega t), x(0) = x0, x'(0) = 0 (underdamped)."""
    D = (k - m * omega**2) ** 2 + (b * omega) ** 2
    A = F0 * (k - m * omega**2) / D  # particular solution A sin + B cos
    B = -F0 * b * omega / D
    alpha = b / (2 * m)
    wd = np.sqrt(k / m - alpha**2)
    assert np.isfinite(wd) and wd > 0, "closed form written for the underdamped case"
    c1 = x0 - B  # x(0) = x0
    c2 = (alpha * c1 - A * omega) / wd  # x'(0) = 0
    decay = np.exp(-alpha * t)
    x = decay * (c1 * np.cos(wd * t) + c2 * np.sin(wd * t)) + A * np.sin(omega * t) + B * np.cos(omega * t)
    v = (decay * ((-alpha * c1 + wd * c2) * np.cos(wd * t) + (-alpha * c2 - wd * c1) * np.sin(wd * t))
         + A * omega * np.cos(omega * t) - B * omega * np.sin(omega * t))
    return x, v


@pytest.mark.parametrize("params", [
    {},
    {"b": 0.3, "omega": 7.0, "x0": -0.02},
    {"m": 2.5, "k": 10.0, "b": 2.0, "F0": 0.5, "omega": 1.0},
], ids=["defaults", "fast-drive", "heavy"])
def test_mass_spring_damper_closed_form(compiled, params):
    model = compiled("mass_spring_damper")
    p = {**model.defaults, **params}
    r = model.simulate(t_end=20, dt=0.01, params=params, **TIGHT)
    x, v = msd_closed_form(r.t, p["m"], p["k"], p["b"], p["F0"], p["omega"], p["x0"])
    assert_rel(r["x"], x, CLOSED_FORM_REL, "x")
    assert_rel(r["spring.q"], x, CLOSED_FORM_REL, "spring.q")
    assert_rel(r["vel"], v, CLOSED_FORM_REL, "vel")
    assert_rel(r["mass.p"], p["m"] * v, CLOSED_FORM_REL, "mass.p")
    assert_rel(r["P_damp"], p["b"] * v**2, CLOSED_FORM_REL, "P_damp")
    assert_rel(r["E"], p["m"] * v**2 / 2 + p["k"] * x**2 / 2, CLOSED_FORM_REL, "E")


# --------------------------------------------------------------------------
# Series RLC: step response, closed form
# --------------------------------------------------------------------------

def rlc_step_response(t, V0, t_on, R, L, C):
    """q(t), i(t) for L q'' + R q' + q/C = V0 step(t - t_on), at rest before t_on.

    With s1, s2 the roots of L s^2 + R s + 1/C (complex for the underdamped case;
    not valid for exact critical damping), for tau = t - t_on >= 0:
    q = C V0 [1 + (s2 e^{s1 tau} - s1 e^{s2 tau}) / (s1 - s2)], i = dq/dt.
    """
    s1, s2 = np.roots([L, R, 1 / C]).astype(complex)
    assert abs(s1 - s2) > 1e-6 * abs(s1), "critically damped: closed form not applicable"
    tau = np.maximum(np.asarray(t, float) - t_on, 0.0)
    e1, e2 = np.exp(s1 * tau), np.exp(s2 * tau)
    q = C * V0 * (1 + (s2 * e1 - s1 * e2) / (s1 - s2))
    i = C * V0 * s1 * s2 * (e1 - e2) / (s1 - s2)
    return q.real, i.real


@pytest.mark.parametrize("params, t_end", [
    ({}, 3.0),                                  # underdamped, switched on at t = 0.1
    ({"t_on": 0.0, "V0": 5.0}, 3.0),            # switched on at the start
    ({"R": 30.0}, 3.0),                         # overdamped (alpha = 30 > omega0 = 10)
    ({"R": 0.2, "L": 1.0, "C": 0.5, "t_on": 1.0}, 30.0),  # lightly damped, slow: ~7 periods
], ids=["underdamped", "t_on=0", "overdamped", "light"])
def test_rlc_series_step_response(compiled, params, t_end):
    model = compiled("rlc_series")
    p = {**model.defaults, **params}
    r = model.simulate(t_end=t_end, dt=t_end / 2000, params=params, **TIGHT)
    q, i = rlc_step_response(r.t, p["V0"], p["t_on"], p["R"], p["L"], p["C"])
    assert_rel(r["cap.q"], q, CLOSED_FORM_REL, "cap.q")
    assert_rel(r["i"], i, CLOSED_FORM_REL, "i")
    assert_rel(r["coil.p"], p["L"] * i, CLOSED_FORM_REL, "coil.p")
    assert_rel(r["v_C"], q / p["C"], CLOSED_FORM_REL, "v_C")
    assert_rel(r["E"], p["L"] * i**2 / 2 + q**2 / (2 * p["C"]), CLOSED_FORM_REL, "E")
    assert_rel(r["P_R"], p["R"] * i**2, CLOSED_FORM_REL, "P_R")
    # KVL at every sample: V(t) = v_R + v_L + v_C
    V = p["V0"] * (r.t >= p["t_on"])
    assert_rel(p["R"] * r["i"] + r["v_L"] + r["v_C"], V, 1e-9, "KVL")


def test_rlc_energy_split(compiled):
    """Charging a capacitor through R from a step: the source delivers C V0^2;
    half ends up in the capacitor, half is burnt in the resistor (independent of R, L)."""
    model = compiled("rlc_series")
    p = model.defaults
    r = model.simulate(t_end=15.0, dt=1e-3, **TIGHT)  # alpha = 2 1/s: e^{-2*14.9} ~ 1e-13
    half = p["C"] * p["V0"] ** 2 / 2
    burnt = simpson(r["P_R"], x=r.t)
    assert r["E"][-1] == pytest.approx(half, rel=1e-7)
    assert burnt == pytest.approx(half, rel=1e-7)
    assert r["cap.q"][-1] == pytest.approx(p["C"] * p["V0"], rel=1e-7)


# --------------------------------------------------------------------------
# Cross-check: compiled C path vs scikits.odes CVODE vs scipy BDF, every model
# --------------------------------------------------------------------------

# Horizon per example (a few characteristic times); new examples get a default.
T_END = {
    "mass_spring_damper": 10.0,
    "rlc_series": 3.0,
    "dc_motor_gear": 1.0,
    "cubic_spring_oscillator": 5.0,
    "two_tanks": 10000.0,
    "lc_undamped": 0.5,
}
# BDF's local errors accumulate over the steps (and are systematically dissipative
# on undamped oscillators): at rtol = 1e-9 the global error over ~8 periods of the
# LC tank is already ~1e-6 of the amplitude, at rtol = 1e-10 it is ~1e-7 for every
# example on its horizon.  So at rtol = 1e-10 any two correct integrators agree
# to 1e-6 of the signal scale with a margin of several times.
CROSS = dict(rtol=1e-10, atol=1e-12, max_steps=10**6)
CROSS_REL = 1e-6
# The sliding node's kinetic energy is small (4.9e-6 J at most) and its contact switches: at rtol 1e-10 the
# C path and the reference are 4.8e-7 and 9.4e-7 of its largest value from a run at rtol 1e-13, of
# opposite signs (1.15e-6 apart); at rtol 1e-11, 6.0e-8 apart.
CROSS_BY_MODEL = {"sliding_on_surface": dict(CROSS, rtol=1e-11, atol=1e-13)}
ROUNDOFF_SIGNAL = 1e-8  # far below every physical signal of the examples, far above round-off


@pytest.mark.parametrize("path", MODEL_FILES, ids=lambda p: p.stem)
def test_rhs_and_outputs_match_reference(compiled, path):
    """One right-hand-side evaluation in C equals the lambdified Python one (no integration)."""
    model = compiled(path.stem)
    ref = model.reference()
    p = model.parameter_vector(None)
    x0 = model.initial_state(p)
    np.testing.assert_allclose(x0, ref.initial_state(p), rtol=1e-15, atol=0)
    rng = np.random.default_rng(1)
    scale = np.maximum(np.abs(x0), 1e-3)
    for _ in range(5):
        x = x0 + scale * rng.normal(size=x0.size)
        t = float(rng.uniform(0, T_END.get(path.stem, 1.0)))
        a, b = model.rhs(t, x), ref.rhs(t, x)
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * np.max(np.abs(b)))


@pytest.mark.parametrize("method", ["cvode", "scipy"])
@pytest.mark.parametrize("path", MODEL_FILES, ids=lambda p: p.stem)
def test_compiled_agrees_with_reference(compiled, path, method):
    model = compiled(path.stem)
    t_end = T_END.get(path.stem, 1.0)
    grid = dict(t_end=t_end, dt=t_end / 200)
    tolerances = CROSS_BY_MODEL.get(path.stem, CROSS)
    c = model.simulate(**grid, **tolerances)
    ref = model.reference(method).simulate(**grid, **tolerances)
    np.testing.assert_array_equal(c.t, ref.t)
    assert c.names == ref.names
    for name in c.names:
        if np.max(np.abs(ref[name])) < ROUNDOFF_SIGNAL:
            # an error indicator (orthogonality, norm drift) that stays at round-off in both:
            # relative agreement means nothing there, closeness to zero does
            assert np.max(np.abs(c[name])) < ROUNDOFF_SIGNAL, name
            continue
        assert_rel(c[name], ref[name], CROSS_REL, f"{path.stem}: {name} (C vs {method})")


# --------------------------------------------------------------------------
# Undamped oscillators: conservation of the stored energy
# --------------------------------------------------------------------------

# BDF damps an undamped oscillator slightly at every step, so the energy error
# grows linearly with the number of periods: ~3e-8 per period at rtol = 1e-10 for
# the LC tank, ~1e-9 per period at rtol = 1e-11.  With rtol = 1e-11, ~50 periods
# stay below 1e-6 with a margin of a few.
ENERGY = dict(rtol=1e-11, atol=1e-14, max_steps=10**6)
ENERGY_REL = 1e-6


def assert_energy_constant(r, name, e0):
    """The stored-energy output starts at the analytic value e0 and stays there."""
    E = r[name]
    assert E[0] == pytest.approx(e0, rel=1e-14)
    drift = np.max(np.abs(E - e0)) / e0
    assert drift <= ENERGY_REL, f"energy drifts by {drift:.2e} of its value"


def test_cubic_spring_energy_conserved(compiled):
    model = compiled("cubic_spring_oscillator")
    p = model.defaults
    e0 = p["k"] * p["x0"] ** 2 / 2 + p["k3"] * p["x0"] ** 4 / 4
    r = model.simulate(t_end=40.0, dt=0.005, **ENERGY)  # ~53 periods
    assert_energy_constant(r, "E", e0)
    # it swings between -x0 and x0 and never beyond
    assert np.max(np.abs(r["x"])) <= p["x0"] * (1 + 1e-7)
    assert np.max(r["x"]) == pytest.approx(p["x0"], rel=1e-4)   # grid samples near the turning point
    assert np.min(r["x"]) == pytest.approx(-p["x0"], rel=1e-4)


def duffing_period(m, k, k3, x0):
    """Exact period of m x'' + k x + k3 x^3 = 0 released from rest at x0 (x = x0 sin theta)."""
    f = lambda th: 1.0 / np.sqrt((k + k3 * x0**2 * (1 + np.sin(th) ** 2) / 2) / m)  # noqa: E731
    value, err = quad(f, 0.0, np.pi / 2, epsabs=0, epsrel=1e-13)
    return 4 * value


@pytest.mark.parametrize("params", [{}, {"k3": 0.0}, {"k3": 2.0e4, "x0": 0.2}],
                         ids=["defaults", "linear", "strongly-nonlinear"])
def test_cubic_spring_period(compiled, params):
    model = compiled("cubic_spring_oscillator")
    p = {**model.defaults, **params}
    T = duffing_period(p["m"], p["k"], p["k3"], p["x0"])
    if p["k3"] == 0:
        assert T == pytest.approx(2 * np.pi * np.sqrt(p["m"] / p["k"]), rel=1e-12)
    r = model.simulate(t_eval=[0, T / 4, T / 2, 3 * T / 4, T, 10 * T], params=params, **TIGHT)
    x0 = p["x0"]
    p_max = np.sqrt(2 * p["m"] * (p["k"] * x0**2 / 2 + p["k3"] * x0**4 / 4))
    x, mom = r["x"], r["mass.p"]
    tol = CLOSED_FORM_REL
    assert abs(x[1]) <= tol * x0 and abs(x[3]) <= tol * x0          # zero crossings
    assert abs(mom[1] + p_max) <= tol * p_max                      # fastest, moving left
    assert abs(mom[3] - p_max) <= tol * p_max
    assert abs(x[2] + x0) <= tol * x0 and abs(mom[2]) <= tol * p_max  # opposite turning point
    assert abs(x[4] - x0) <= tol * x0 and abs(mom[4]) <= tol * p_max  # back after one period
    assert abs(x[5] - x0) <= tol * x0 and abs(mom[5]) <= tol * p_max  # and after ten


def test_lc_energy_and_closed_form(compiled):
    model = compiled("lc_undamped")
    p = model.defaults
    w = 1 / np.sqrt(p["L"] * p["C"])
    t_end = 50 * 2 * np.pi / w
    r = model.simulate(t_end=t_end, dt=t_end / 5000, **ENERGY)
    e0 = p["q0"] ** 2 / (2 * p["C"])
    assert_energy_constant(r, "E", e0)
    q = p["q0"] * np.cos(w * r.t)
    i = -p["q0"] * w * np.sin(w * r.t)
    assert_rel(r["cap.q"], q, 1e-5, "cap.q")   # phase error accumulates over 50 periods
    assert_rel(r["i"], i, 1e-5, "i")
    assert_rel(r["v_C"], q / p["C"], 1e-5, "v_C")


def test_msd_undamped_unforced_energy_conserved(compiled):
    model = compiled("mass_spring_damper")
    params = {"b": 0.0, "F0": 0.0}
    p = {**model.defaults, **params}
    w = np.sqrt(p["k"] / p["m"])
    t_end = 50 * 2 * np.pi / w
    r = model.simulate(t_end=t_end, dt=t_end / 5000, params=params, **ENERGY)
    assert_energy_constant(r, "E", p["k"] * p["x0"] ** 2 / 2)
    assert np.max(np.abs(r["P_damp"])) == 0.0
    assert_rel(r["x"], p["x0"] * np.cos(w * r.t), 1e-5, "x")


# --------------------------------------------------------------------------
# DC motor with gear
# --------------------------------------------------------------------------

def motor_matrices(p):
    """x = [i, omega_m, theta, omega_L]: dx/dt = A x + B V, written from the physics by hand."""
    Ra, La, K, Jm, bm, N, ks, JL, bL = (p[n] for n in ("Ra", "La", "K", "Jm", "bm", "N", "k_s", "JL", "bL"))
    A = np.array([
        [-Ra / La, -K / La, 0, 0],
        [K / Jm, -bm / Jm, -ks / (N * Jm), 0],
        [0, 1 / N, 0, -1],
        [0, 0, ks / JL, -bL / JL],
    ])
    B = np.array([1 / La, 0, 0, 0])
    return A, B


def motor_steady_state(p):
    b_eq = p["bm"] + p["bL"] / p["N"] ** 2  # load damping reflected through the gear
    den = p["Ra"] * b_eq + p["K"] ** 2
    omega_m = p["K"] * p["V"] / den
    i = b_eq * p["V"] / den
    omega_L = omega_m / p["N"]
    return i, omega_m, omega_L, p["bL"] * omega_L / p["k_s"]


MOTOR_CASES = [{}, {"N": 1.0}, {"V": 24.0, "N": 12.0, "bL": 5e-3, "JL": 1e-2}]
MOTOR_IDS = ["defaults", "direct-drive", "high-ratio"]


@pytest.mark.parametrize("params", MOTOR_CASES, ids=MOTOR_IDS)
def test_dc_motor_steady_state(compiled, params):
    model = compiled("dc_motor_gear")
    p = {**model.defaults, **params}
    A, B = motor_matrices(p)
    slowest = 1 / np.min(-np.linalg.eigvals(A).real)
    t_end = 40 * slowest  # transients decay below e^{-40}
    r = model.simulate(t_eval=[0.0, t_end], params=params, **TIGHT)
    i, omega_m, omega_L, theta = motor_steady_state(p)
    assert r["i"][-1] == pytest.approx(i, rel=1e-6)
    assert r["omega_m"][-1] == pytest.approx(omega_m, rel=1e-6)
    assert r["omega_L"][-1] == pytest.approx(omega_L, rel=1e-6)
    assert r["shaft.q"][-1] == pytest.approx(theta, rel=1e-6)
    # at steady state the gear relation holds for the load too, and all power is dissipated
    assert r["omega_L"][-1] == pytest.approx(r["omega_m"][-1] / p["N"], rel=1e-6)
    assert r["P_in"][-1] == pytest.approx(p["V"] * i, rel=1e-6)
    assert r["P_diss"][-1] == pytest.approx(r["P_in"][-1], rel=1e-6)
    # the steady state is also the solution of A x + B V = 0 (the hand-written model is consistent)
    np.testing.assert_allclose(np.linalg.solve(A, -B * p["V"]), [i, omega_m, theta, omega_L], rtol=1e-12)


@pytest.mark.parametrize("params", MOTOR_CASES, ids=MOTOR_IDS)
def test_dc_motor_transient_matches_matrix_exponential(compiled, params):
    model = compiled("dc_motor_gear")
    p = {**model.defaults, **params}
    A, B = motor_matrices(p)
    x_ss = np.linalg.solve(A, -B * p["V"])
    r = model.simulate(t_end=0.5, dt=1e-3, params=params, **TIGHT)
    x = np.array([x_ss - expm(A * t) @ x_ss for t in r.t])  # from rest
    for k, name in enumerate(("i", "omega_m", "shaft.q", "omega_L")):
        assert_rel(r[name], x[:, k], CLOSED_FORM_REL, name)


def test_dc_motor_gear_relation_and_power_balance(compiled):
    model = compiled("dc_motor_gear")
    p = model.defaults
    r = model.simulate(t_end=0.3, dt=1e-5, **TIGHT)
    # TF (e1 = n e2, f2 = n f1, n = 1/N): the gear output turns at omega_m / N at every instant
    np.testing.assert_allclose(r["omega_g"], r["omega_m"] / p["N"], rtol=1e-13, atol=0)
    # GY: motor torque = K i
    np.testing.assert_allclose(r["torque"], p["K"] * r["i"], rtol=1e-13, atol=0)
    # shaft twist rate = gear output speed - load speed (0-junction), checked by integration
    twist = r["shaft.q"] - r["shaft.q"][0]
    twist_from_speeds = np.array([simpson((r["omega_g"] - r["omega_L"])[: n + 1], x=r.t[: n + 1])
                                  for n in range(0, len(r.t), 3000)][1:])
    np.testing.assert_allclose(twist[::3000][1:], twist_from_speeds, rtol=1e-6,
                               atol=1e-6 * np.max(np.abs(twist)))
    # energy: E(t) - E(0) = integral of (P_in - P_diss)
    net = simpson(r["P_in"] - r["P_diss"], x=r.t)
    assert r["E"][-1] - r["E"][0] == pytest.approx(net, rel=1e-6)
    # power in = V i
    assert_rel(r["P_in"], p["V"] * r["i"], 1e-13, "P_in")


# --------------------------------------------------------------------------
# Two tanks
# --------------------------------------------------------------------------

def tanks_matrices(p):
    """x = [V1, V2]: dx/dt = A x + b, from p_i = V_i/C_i, C_i = A_i/(rho g), laminar R."""
    C1, C2 = p["A1"] / (p["rho"] * p["g"]), p["A2"] / (p["rho"] * p["g"])
    Rp, Ro = p["R_pipe"], p["R_out"]
    A = np.array([[-1 / (Rp * C1), 1 / (Rp * C2)],
                  [1 / (Rp * C1), -1 / (Rp * C2) - 1 / (Ro * C2)]])
    return A, np.array([p["Q_in"], 0.0]), (C1, C2)


TANK_CASES = [{}, {"h1_0": 2.0, "h2_0": 0.5}, {"Q_in": 3e-3, "R_pipe": 1e6, "A2": 2.0}]
TANK_IDS = ["empty-start", "prefilled", "other"]


@pytest.mark.parametrize("params", TANK_CASES, ids=TANK_IDS)
def test_two_tanks_steady_state(compiled, params):
    model = compiled("two_tanks")
    p = {**model.defaults, **params}
    A, _, (C1, C2) = tanks_matrices(p)
    t_end = 40 / np.min(-np.linalg.eigvals(A).real)
    r = model.simulate(t_eval=[0.0, t_end], params=params, **TIGHT)
    p2 = p["R_out"] * p["Q_in"]
    p1 = p2 + p["R_pipe"] * p["Q_in"]
    rg = p["rho"] * p["g"]
    assert r["P1"][-1] == pytest.approx(p1, rel=1e-6)
    assert r["P2"][-1] == pytest.approx(p2, rel=1e-6)
    assert r["h1"][-1] == pytest.approx(p1 / rg, rel=1e-6)
    assert r["h2"][-1] == pytest.approx(p2 / rg, rel=1e-6)
    assert r["tank1.q"][-1] == pytest.approx(C1 * p1, rel=1e-6)
    # at steady state inflow == pipe flow == outflow
    assert r["Q_pipe"][-1] == pytest.approx(p["Q_in"], rel=1e-6)
    assert r["Q_out"][-1] == pytest.approx(p["Q_in"], rel=1e-6)
    # the initial levels were applied as volumes A h
    assert r["tank1.q"][0] == pytest.approx(p["A1"] * p["h1_0"], abs=1e-15)
    assert r["tank2.q"][0] == pytest.approx(p["A2"] * p["h2_0"], abs=1e-15)


@pytest.mark.parametrize("params", TANK_CASES, ids=TANK_IDS)
def test_two_tanks_mass_conservation(compiled, params):
    """V_tot(t) - V_tot(0) = Q_in t - integral of Q_out, and the pipe flow obeys Ohm's law."""
    model = compiled("two_tanks")
    p = {**model.defaults, **params}
    r = model.simulate(t_end=5000.0, dt=1.0, params=params, **TIGHT)
    stored = r["V_tot"] - r["V_tot"][0]
    for n in (1000, 2500, 5000):
        balance = p["Q_in"] * r.t[n] - simpson(r["Q_out"][: n + 1], x=r.t[: n + 1])
        assert stored[n] == pytest.approx(balance, rel=1e-7, abs=1e-12)
    assert_rel(r["Q_pipe"], (r["P1"] - r["P2"]) / p["R_pipe"], 1e-12, "pipe law")
    assert_rel(r["Q_out"], r["P2"] / p["R_out"], 1e-12, "outlet law")


@pytest.mark.parametrize("params", TANK_CASES, ids=TANK_IDS)
def test_two_tanks_matrix_exponential(compiled, params):
    model = compiled("two_tanks")
    p = {**model.defaults, **params}
    A, b, _ = tanks_matrices(p)
    x_ss = np.linalg.solve(A, -b)
    x0 = np.array([p["A1"] * p["h1_0"], p["A2"] * p["h2_0"]])
    r = model.simulate(t_end=8000.0, dt=20.0, params=params, **TIGHT)
    x = np.array([x_ss + expm(A * t) @ (x0 - x_ss) for t in r.t])
    assert_rel(r["tank1.q"], x[:, 0], CLOSED_FORM_REL, "tank1.q")
    assert_rel(r["tank2.q"], x[:, 1], CLOSED_FORM_REL, "tank2.q")


@pytest.mark.parametrize("hooks", [3, 2])
def test_tendon_over_n_hooks_at_rest_carries_the_weight(hooks):
    """The tutorial's tendon over N hooks (N structural): frictionless, at rest every segment carries
    one tension, and with the mass straight under the last hook that tension is m g; the energy
    balance holds (it is also a declared invariant)."""
    model = fb.compile(EXAMPLES / "tendon_over_hooks.bg", define={"N": hooks})
    r = model.simulate(t_end=3, dt=0.01, params={"mu": 0}, rtol=1e-9, atol=1e-12, max_steps=10**6)
    assert r["T_max"][-1] == pytest.approx(0.1 * 9.81, rel=1e-6)
    assert r["T_min"][-1] == pytest.approx(r["T_max"][-1], rel=1e-6)
    assert r.violations == [] and np.ptp(r["balance"]) < 1e-8
