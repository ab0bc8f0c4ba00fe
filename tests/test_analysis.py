"""Linearisation and steady states (fingerbg_compiler/analysis.py) against closed forms: hand-written
A and C matrices, eigenvalues from characteristic polynomials, statics F = k x, the momentum a free
pair of masses keeps, and the planar finger's rest found by a long simulation."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import fingerbg_compiler as fb
from fingerbg_compiler.simulation import ArgumentError

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "models" / "examples"

# A mass pushed by a constant force onto a spring (law given), with a damper.
LOADED_SPRING = """fingerbg 1
param m = 2.0
param k = 50.0
param k3 = 0.0
param b = 3.0
param F = 4.0
Se push(e = F)
I mass(mass = m)
C spring(e = k*q + k3*q^3)
R damper(resistance = b)
1 v
push -> v -> mass, spring, damper
output x = spring.q
output T = spring.e
"""

# Two masses joined by a spring and a damper, nothing else: their total momentum is conserved.
FREE_PAIR = """fingerbg 1
param M1 = 1.0
param M2 = 3.0
param k = 50.0
param c = 2.0
param p10 = 1.5
param q0 = 0.1
I m1(mass = M1, p0 = p10)
I m2(mass = M2)
C s(stiffness = k, q0 = q0)
R d(resistance = c)
1 v1
1 v2
0 link
1 rel
v1 -> m1
v2 -> m2
v1 -> link -> v2
link -> rel -> s, d
"""


def spring_with_law(law: str) -> str:
    return LOADED_SPRING.replace("C spring(e = k*q + k3*q^3)", f"C spring(e = {law})")


@pytest.fixture(scope="module")
def msd():
    return fb.compile(EXAMPLES / "mass_spring_damper.bg")


def test_mass_spring_damper_matrices(msd):
    m, k, b = 1.3, 40.0, 0.8
    p, q = 0.3, 0.02
    lin = msd.linearize(x={"mass.p": p, "spring.q": q}, params={"m": m, "k": k, "b": b})
    assert lin.states == ("mass.p", "spring.q")
    # dp/dt = F(t) - k q - b p/m,  dq/dt = p/m
    np.testing.assert_allclose(lin.A, [[-b / m, -k], [1 / m, 0]], rtol=1e-14)
    # x = q, vel = p/m, P_damp = b (p/m)^2, E = p^2/(2m) + k q^2/2
    assert lin.outputs == ("x", "vel", "P_damp", "E")
    np.testing.assert_allclose(lin.C, [[0, 1], [1 / m, 0], [2 * b * p / m**2, 0], [p / m, k * q]], rtol=1e-13)
    assert lin.B.shape == (2, 0) and lin.D.shape == (4, 0) and lin.inputs == ()
    # eigenvalues: the roots of m s^2 + b s + k
    np.testing.assert_allclose(np.sort_complex(lin.eigenvalues()), np.sort_complex(np.roots([m, b, k])), rtol=1e-12)
    (mode,) = lin.modes()  # one complex pair, listed once
    assert mode.natural_frequency == pytest.approx(np.sqrt(k / m), rel=1e-12)
    assert mode.damping_ratio == pytest.approx(b / (2 * np.sqrt(k * m)), rel=1e-12)
    assert mode.time_constant == pytest.approx(2 * m / b, rel=1e-12)


def test_outputs_and_state_rows(msd):
    lin = msd.linearize(outputs=["E", "spring.q"])
    x0 = 0.05  # the initial stretch, p = 0
    np.testing.assert_allclose(lin.C, [[0, 40.0 * x0], [0, 1]], rtol=1e-13)
    with pytest.raises(ArgumentError, match="unknown output 'Q'"):
        msd.linearize(outputs=["Q"])
    with pytest.raises(ArgumentError, match="unknown parameter 'kk'"):
        msd.linearize(params={"kk": 1})
    with pytest.raises(ArgumentError, match="u has 1 entries; the model has 0 inputs"):
        msd.linearize(u=[1.0])
    with pytest.raises(ArgumentError, match="x has 3 entries"):
        msd.linearize(x=[0, 0, 0])


def test_rlc_matrices():
    model = fb.compile(EXAMPLES / "rlc_series.bg")
    R, L, C = 2.0, 0.5, 0.02
    q, flux = 0.01, 0.2
    lin = model.linearize(x={"cap.q": q, "coil.p": flux}, t=1.0, outputs=["i", "v_C", "v_L", "E", "P_R"])
    jq, jp = model.state_names.index("cap.q"), model.state_names.index("coil.p")
    A = np.zeros((2, 2))
    A[jq, jp] = 1 / L  # dq/dt = i = p/L
    A[jp, jq], A[jp, jp] = -1 / C, -R / L  # dp/dt = V0 - R p/L - q/C
    np.testing.assert_allclose(lin.A, A, rtol=1e-14)
    i = flux / L
    rows = {"i": (0, 1 / L), "v_C": (1 / C, 0), "v_L": (-1 / C, -R / L), "E": (q / C, flux / L), "P_R": (0, 2 * R * i / L)}
    expected = np.zeros((5, 2))
    for r, name in enumerate(lin.outputs):
        expected[r, jq], expected[r, jp] = rows[name]
    np.testing.assert_allclose(lin.C, expected, rtol=1e-13)
    # omega0 = 1/sqrt(L C) = 10, alpha = R/(2L) = 2: s = -2 +- i sqrt(96)
    np.testing.assert_allclose(lin.eigenvalues(), [-2 - 1j * np.sqrt(96), -2 + 1j * np.sqrt(96)], rtol=1e-12)


def test_two_mass_chain_matrices():
    model = fb.compile(EXAMPLES / "mass_chain.bg", define={"N": 2})
    M, k, c = 1.0, 100.0, 0.5
    i = {name: model.state_names.index(name) for name in ("m[1].p", "m[2].p", "s[1].q", "s[2].q")}
    # s[1].q = -x1, s[2].q = x1 - x2 (mass_chain.bg); M x1'' = -k x1 - k (x1 - x2) - c x1' - c (x1' - x2'),
    # M x2'' = -k (x2 - x1) - c (x2' - x1')
    A = np.zeros((4, 4))
    A[i["s[1].q"], i["m[1].p"]] = -1 / M
    A[i["s[2].q"], i["m[1].p"]], A[i["s[2].q"], i["m[2].p"]] = 1 / M, -1 / M
    A[i["m[1].p"], [i["s[1].q"], i["s[2].q"], i["m[1].p"], i["m[2].p"]]] = [k, -k, -2 * c / M, c / M]
    A[i["m[2].p"], [i["s[2].q"], i["m[1].p"], i["m[2].p"]]] = [k, c / M, -c / M]
    lin = model.linearize()
    np.testing.assert_allclose(lin.A, A, rtol=1e-14, atol=1e-14)
    # undamped: omega^2 = (k/M)(3 -+ sqrt 5)/2
    undamped = model.linearize(params={"c": 0.0})
    omega = np.sqrt(k / M * (3 - np.sqrt(5)) / 2), np.sqrt(k / M * (3 + np.sqrt(5)) / 2)
    np.testing.assert_allclose(np.sort(undamped.eigenvalues().imag), [-omega[1], -omega[0], omega[0], omega[1]],
                               rtol=1e-12)
    np.testing.assert_allclose(undamped.eigenvalues().real, 0, atol=1e-12)
    modes = undamped.modes()
    assert [m.natural_frequency for m in sorted(modes, key=lambda m: m.natural_frequency)] == \
        pytest.approx(list(omega), rel=1e-12)
    # damped: det(M s^2 + C s + K) = (M s^2 + 2c s + 2k)(M s^2 + c s + k) - (c s + k)^2
    poly = np.polysub(np.polymul([M, 2 * c, 2 * k], [M, c, k]), np.polymul([c, k], [c, k]))
    np.testing.assert_allclose(np.sort_complex(lin.eigenvalues()), np.sort_complex(np.roots(poly)), rtol=1e-10)


def test_output_rows_of_a_nonlinear_model_against_differences():
    """The compliant pendulum's outputs (energies, forces: nonlinear in the states) differentiated
    analytically, against central differences of the outputs computed in C."""
    model = fb.compile(EXAMPLES / "pendulum_compliant.bg")
    run = model.simulate(t_end=0.3, dt=0.3)
    x, t = run.states[-1], float(run.t[-1])
    lin = model.linearize(x=x, t=t)
    p = model.parameter_vector(None)
    pm = np.concatenate([p, model.mode_vector(t, x, p)])
    differences = np.zeros_like(lin.C)
    for j in range(len(x)):
        h = 1e-6 * max(1.0, abs(x[j]))
        up, down = x.copy(), x.copy()
        up[j] += h
        down[j] -= h
        differences[:, j] = (model.outputs_with_modes(t, up, pm) - model.outputs_with_modes(t, down, pm)) / (2 * h)
    scale = np.max(np.abs(lin.C), axis=1, keepdims=True) + 1e-12
    np.testing.assert_allclose(lin.C / scale, differences / scale, atol=1e-6)
    np.testing.assert_allclose(lin.A, model.jacobian(t, x), rtol=0, atol=0)


# B and D: a mass-spring-damper pushed by a force input (models/examples/forced_mass.bg), a series
# RLC driven by a voltage input.
DRIVEN_RLC = """fingerbg 1
param R = 2.0
param L = 0.5
param C = 0.02
input V = 1.5 [V]
Se source(e = V)
R res(resistance = R)
I coil(inductance = L)
C cap(capacitance = C)
1 loop
source -> loop -> res, coil, cap
output i = loop.f
output v_L = coil.e
output v_R = res.e
"""


def test_force_input_matrices():
    """x'' = (F - k x - b x')/m in the states (spring.q, mass.p): B = [0, 1]; D of the acceleration is
    1/m, of the power F v is v (at the operating point), of the displacement 0."""
    model = fb.compile(EXAMPLES / "forced_mass.bg")
    m, k, b, p0, F = 2.0, 50.0, 4.0, 0.8, 5.0
    lin = model.linearize(x={"mass.p": p0}, u={"F": F})
    assert lin.inputs == ("F",)
    jq, jp = model.state_names.index("spring.q"), model.state_names.index("mass.p")
    B = np.zeros((2, 1))
    B[jp, 0] = 1.0
    np.testing.assert_allclose(lin.B, B, rtol=0, atol=0)
    np.testing.assert_allclose(lin.D, [[0.0], [1 / m], [p0 / m]], rtol=1e-14)
    C = np.zeros((3, 2))
    C[0, jq] = 1.0
    C[1, jq], C[1, jp] = -k / m, -b / m**2
    C[2, jp] = F / m  # d(F p/m)/dp at F = 5
    np.testing.assert_allclose(lin.C, C, rtol=1e-14)
    # the same point, u as an array; and the transfer function x/F = 1/(m s^2 + b s + k) at s = 0
    np.testing.assert_allclose(model.linearize(x={"mass.p": p0}, u=[F]).D, lin.D, rtol=0)
    static = -lin.C[0] @ np.linalg.solve(lin.A, lin.B) + lin.D[0]
    np.testing.assert_allclose(static, [1 / k], rtol=1e-13)


def test_voltage_input_matrices():
    """L i' = V - R i - q/C in (cap.q, coil.p): B = [0, 1]; v_L = V - R i - q/C has D = 1, i and v_R none."""
    model = fb.compile(DRIVEN_RLC)
    R, L, C = 2.0, 0.5, 0.02
    lin = model.linearize(x={"cap.q": 0.01, "coil.p": 0.2})
    jq, jp = model.state_names.index("cap.q"), model.state_names.index("coil.p")
    A = np.zeros((2, 2))
    A[jq, jp], A[jp, jq], A[jp, jp] = 1 / L, -1 / C, -R / L
    np.testing.assert_allclose(lin.A, A, rtol=1e-14)
    B = np.zeros((2, 1))
    B[jp, 0] = 1.0
    np.testing.assert_allclose(lin.B, B, rtol=0, atol=0)
    np.testing.assert_allclose(lin.D, [[0.0], [1.0], [0.0]], rtol=0, atol=0)
    # the DC gain of the capacitor charge q/V = C: -(row of q) A^-1 B
    gain = -np.linalg.solve(lin.A, lin.B)[jq, 0]
    assert gain == pytest.approx(C, rel=1e-13)
    # a state as an output row has no feedthrough
    assert model.linearize(outputs=["coil.p", "v_L"]).D.tolist() == [[0.0], [1.0]]


@pytest.mark.parametrize("u, message", [
    ({"W": 1.0}, r"u: unknown input 'W'; the model's inputs are: V"),
    ([1.0, 2.0], r"u has 2 entries; the model has 1 inputs \(V\)"),
    ([np.nan], r"the value of input 'V' in u is not finite"),
    ("high", r"u must be a dict of input names to values or an array of 1 numbers"),
])
def test_bad_operating_inputs(u, message):
    with pytest.raises(ArgumentError, match=message):
        fb.compile(DRIVEN_RLC).linearize(u=u)


def test_input_jacobians_against_differences():
    """B and D of the forced mass at a point, against central differences of the right-hand side and
    the outputs computed in C with the input's slot moved."""
    model = fb.compile(EXAMPLES / "forced_mass.bg")
    x, t = np.array([0.02, -0.3]), 0.0
    lin = model.linearize(x=x, u={"F": 1.3})
    p = model.parameter_vector(None)
    p[len(model.parameter_names)] = 1.3
    h = 1e-6
    up, down = p.copy(), p.copy()
    up[-1] += h
    down[-1] -= h
    np.testing.assert_allclose(lin.B[:, 0], (model.rhs_with_modes(t, x, up) - model.rhs_with_modes(t, x, down)) / (2 * h),
                               rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(lin.D[:, 0], (model.outputs_with_modes(t, x, up) - model.outputs_with_modes(t, x, down))
                               / (2 * h), rtol=1e-8, atol=1e-10)


def test_steady_state_of_a_loaded_spring():
    model = fb.compile(LOADED_SPRING)
    m, k, b, F = 2.0, 50.0, 3.0, 4.0
    ss = model.steady_state()
    assert ss["spring.q"] == pytest.approx(F / k, rel=1e-12)
    assert ss["mass.p"] == pytest.approx(0, abs=1e-12)
    assert ss["T"] == pytest.approx(F, rel=1e-12)
    assert ss.stable is True and ss.conserved == 0
    np.testing.assert_allclose(np.sort_complex(ss.eigenvalues), np.sort_complex(np.roots([m, b, k])), rtol=1e-12)
    # stability follows the eigenvalues: a negative damper makes it unstable
    assert model.steady_state(params={"b": -3.0}).stable is False
    # a cubic spring: k q + k3 q^3 = F, the real root
    cubic = fb.compile(spring_with_law("k*q + k3*q^3")).steady_state(params={"k3": 2e4}, guess={"spring.q": 0.1})
    roots = np.roots([2e4, 0, k, -F])
    assert cubic["spring.q"] == pytest.approx(float(roots[np.isreal(roots)].real[0]), rel=1e-10)


def test_held_state_reports_its_holding_effort():
    model = fb.compile(LOADED_SPRING)
    k, F, k3 = 50.0, 4.0, 2e4
    # the spring held at c by an effort at its port: the holder adds F - (k c + k3 c^3) to the spring's force
    for c in (0.02, 0.1, -0.05):
        ss = model.steady_state(params={"k3": k3}, fixed={"spring.q": c})
        assert ss["spring.q"] == c
        assert ss["mass.p"] == pytest.approx(0, abs=1e-12)  # held means at rest
        assert ss.holding_kind == {"spring.q": "effort"}
        assert ss.holding["spring.q"] == pytest.approx(F - (k * c + k3 * c**3), rel=1e-10)
        assert ss.stable is None
    # the mass held at momentum P by a flow at its port: the junction's flow P/m + holding must be zero
    # (the spring at rest), so the holder's flow is -P/m, and the spring balances F
    held = model.steady_state(fixed={"mass.p": 1.0})
    assert held.holding_kind == {"mass.p": "flow"}
    assert held.holding["mass.p"] == pytest.approx(-1.0 / 2.0, rel=1e-12)
    assert held["spring.q"] == pytest.approx(F / k, rel=1e-12)
    # in steps from the guess (continuation): the same equilibrium for a model without conserved quantities
    stepped = model.steady_state(params={"k3": k3}, fixed={"spring.q": 0.1}, steps=4)
    assert stepped.holding["spring.q"] == pytest.approx(F - (k * 0.1 + k3 * 0.1**3), rel=1e-10)
    # an auxiliary state (no port) held: its equation dropped, the rate it would have cancelled
    follower = fb.compile(LOADED_SPRING + "state z = 0\nder(z) = spring.q - z\n")
    aux = follower.steady_state(fixed={"z": 0.5})
    assert aux.holding_kind == {"z": "rate"} and aux["spring.q"] == pytest.approx(F / k, rel=1e-12)
    assert aux.holding["z"] == pytest.approx(-(F / k - 0.5), rel=1e-12)
    with pytest.raises(ArgumentError, match="unknown state 'spring.x'"):
        model.steady_state(fixed={"spring.x": 0.1})
    with pytest.raises(ArgumentError, match=r"fixed\['spring.q'\] must be a finite number"):
        model.steady_state(fixed={"spring.q": float("nan")})


def test_conserved_momentum_is_kept():
    """The free pair comes to rest relative to each other, moving together with the momentum it
    started with: p1 + p2 = P0 and p1/M1 = p2/M2, the spring relaxed."""
    model = fb.compile(FREE_PAIR)
    M1, M2, P0 = 1.0, 3.0, 1.5
    ss = model.steady_state()
    assert ss.conserved == 1 and ss.stable is True  # the zero eigenvalue is the conserved momentum's
    V = P0 / (M1 + M2)
    assert ss["m1.p"] == pytest.approx(M1 * V, rel=1e-12)
    assert ss["m2.p"] == pytest.approx(M2 * V, rel=1e-12)
    assert ss["s.q"] == pytest.approx(0, abs=1e-12)
    # the same rest as a long simulation
    run = model.simulate(t_end=60.0, dt=60.0, rtol=1e-11, atol=1e-13)
    np.testing.assert_allclose(ss.x, run.states[-1], atol=1e-9)


def test_switching_modes_are_consistent_at_the_solution():
    """A spring that stiffens past q1 (k1 q + k2 max(q - q1, 0)): solved first with the soft mode of
    the guess, whose solution F/k1 lies past q1, then with the stiff mode."""
    k1, k2, q1, F = 50.0, 150.0, 0.05, 4.0
    model = fb.compile(spring_with_law(f"k*q + {k2}*max(q - {q1}, 0)"))
    ss = model.steady_state(params={"k": k1}, guess={"spring.q": 0.0})
    assert ss.mode_rounds == 2
    assert ss["spring.q"] == pytest.approx((F + k2 * q1) / (k1 + k2), rel=1e-12)
    # below the kink, one round
    soft = model.steady_state(params={"k": k1, "F": 1.0}, guess={"spring.q": 0.0})
    assert soft.mode_rounds == 1 and soft["spring.q"] == pytest.approx(1.0 / k1, rel=1e-12)


def test_modes_that_do_not_settle_are_reported():
    """A force that jumps by J at q1: with the mode below, the rest F/k is above q1; with the mode
    above, (F - J)/k is below: no equilibrium (the mass sits on the jump)."""
    model = fb.compile(spring_with_law("k*q + 3*step(q - 0.05)"))
    with pytest.raises(fb.SteadyStateError, match="do not settle") as info:
        model.steady_state(guess={"spring.q": 0.0})
    assert info.value.residual_norm < 1e-6  # each mode's own solve converged


def test_solver_failure_names_the_residual():
    """F = 4 N on a spring that cannot carry more than 1 N: no equilibrium."""
    model = fb.compile(spring_with_law("tanh(q)"))
    with pytest.raises(fb.SteadyStateError, match=r"stopped .* from rest .* worst in d\(") as info:
        model.steady_state()
    assert info.value.residual_norm > 0.5  # (least squares shares the 3 N it cannot carry between the equations)


@pytest.mark.finger
def test_planar_finger_statics_against_rest(fingerbg_cache):
    """The planar finger without friction (mu_hook = mu_bone = 0) under EDC and FDP: the steady state
    (after a short settle) agrees with the end of a long simulation, and is nearer rest than it."""
    finger = fb.compile(ROOT / "models" / "finger" / "index_finger_planar.bg")
    params = {"mu_hook": 0, "mu_bone": 0, "F_EDC": 2.0, "F_FDP": 1.0}
    ss = finger.steady_state(params=params, settle=2.0)
    long = finger.simulate(t_eval=[0, 10.0], params=params, rtol=1e-10, atol=1e-12, max_steps=10**7)
    rest = long.states[-1]
    assert ss.residual_norm < 1e-9 and ss.stable is True and ss.conserved > 0
    assert np.max(np.abs(finger.rhs(10.0, rest, params))) > 100 * ss.residual_norm
    # the bristle states of the (frictionless) hooks and nodes creep on in the simulation and move nothing
    # else; the energy integrals keep their values at the guess
    compared = [i for i, n in enumerate(finger.state_names) if not n.split(".")[-1].startswith("w_")
                and not n.startswith("w_") and n not in ("W_in", "W_diss")]
    for joint in ("MCP", "PIP", "DIP"):
        name = f"{joint}_r.spring.q"
        assert ss[name] == pytest.approx(rest[finger.state_names.index(name)], abs=1e-9)
    np.testing.assert_allclose(ss.x[compared], rest[compared], rtol=1e-7, atol=1e-8)
    tensions = [n for n in finger.output_names if n.endswith(".T")][:6]
    end = long.outputs[-1]
    for name in tensions:
        assert ss[name] == pytest.approx(end[finger.output_names.index(name)], rel=1e-6, abs=1e-9)


# A bar on a torsion spring (spring angle tors.q) that stretches a linear spring through a lever of
# arm L cos(ang), ang the bar's angle integrated beside the spring's (as the finger's bones and joint
# springs both integrate a joint angle): the stretch integrates L cos(ang) d(ang)/dt, so s.q - L sin(ang)
# is conserved, a quantity nonlinear in the states (like a joint gap stored beside the bones' geometry).
LEVER = """fingerbg 1
param L = 1.0
I bar(mass = 0.5)
C tors(stiffness = 2.0)
R drag(resistance = 0.3)
state ang = 0
der(ang) = w.f
MTF arm(ratio = L*cos(ang))
C s(stiffness = 3.0)
1 w
1 v
w -> bar, tors, drag
w -> arm -> v -> s
"""


def test_held_far_keeps_a_nonlinear_conserved_quantity():
    """Held at theta from 0, the stretch must be L sin(theta) (the exact conserved quantity).  With the
    conserved directions taken halfway (trapezoidal rule) the error falls as h^2 for `steps` of size h
    (measured: 0.047 in one step, 3.1e-5 in 40); taken at the start of each step only, it would be
    L (1 - cos(theta)) h/2 = 2.9e-3 in 40 steps, and L (theta - sin(theta)) = 0.083 in one."""
    model = fb.compile(LEVER)
    theta = 0.8
    for steps, bound in ((1, 0.05), (40, 4e-5)):
        ss = model.steady_state(guess={"tors.q": 0.0, "s.q": 0.0, "ang": 0.0}, fixed={"tors.q": theta}, steps=steps)
        assert ss["ang"] == pytest.approx(theta, abs=1e-9)  # (the linear conserved quantity ang - tors.q)
        assert ss["s.q"] == pytest.approx(np.sin(theta), abs=bound)
        assert ss.residual_norm < 1e-9
    # the holder carries the torsion spring and the lever: 2 theta + L cos(theta) 3 s
    assert -ss.holding["tors.q"] == pytest.approx(2 * theta + 3 * np.cos(theta) * ss["s.q"], rel=1e-6)


# Two masses on springs in series, a wall - s1 - m1 - s2 - m2 chain pulled by F at m2: at rest each spring
# carries F, s1.q = F/k1 and s2.q = F/k2, and the tip moves by F (1/k1 + 1/k2).
SPRING_CHAIN = """fingerbg 1
param k1 = 100.0
param k2 = 40.0
param F = 3.0
Se load(e = F)
I m1(mass = 1.0)
I m2(mass = 0.5)
C s1(stiffness = k1)
C s2(stiffness = k2)
R d1(resistance = 2.0)
R d2(resistance = 1.5)
1 v1
1 v2
0 link
1 rel
load -> v2 -> m2
v1 -> m1, s1, d1
v2 -> link -> v1
link -> rel -> s2, d2
output tip = s1.q + s2.q
"""


def test_steady_state_sensitivities_of_a_spring_chain():
    """The static deflection's derivatives in closed form: d(F/k)/dk = -F/k^2, d(F/k)/dF = 1/k; held
    at s1.q = c, the holder carries F - k1 c: its derivatives -c by k1, 1 by F, 0 by k2."""
    model = fb.compile(SPRING_CHAIN)
    k1, k2, F, c = 100.0, 40.0, 3.0, 0.01
    ss = model.steady_state(sensitivities=["k1", "k2", "F"])
    expected = {"s1.q": (-F / k1**2, 0.0, 1 / k1), "s2.q": (0.0, -F / k2**2, 1 / k2),
                "tip": (-F / k1**2, -F / k2**2, 1 / k1 + 1 / k2), "m1.p": (0.0, 0.0, 0.0)}
    for name, slopes in expected.items():
        got = [ss.sensitivity(name, q) for q in ("k1", "k2", "F")]
        np.testing.assert_allclose(got, slopes, rtol=1e-12, atol=1e-15)
    held = model.steady_state(fixed={"s1.q": c}, sensitivities=["k1", "k2", "F"])
    assert held.holding["s1.q"] == pytest.approx(F - k1 * c, rel=1e-12)
    # (held: the holder's direction is differenced along the held state, round-off ~1e-16/1e-6 of its slope)
    np.testing.assert_allclose(held.holding_sensitivities["s1.q"], [-c, 0.0, 1.0], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose([held.sensitivity("s1.q", q) for q in ("k1", "k2", "F")], 0.0, atol=1e-15)
    np.testing.assert_allclose([held.sensitivity("s2.q", q) for q in ("k1", "k2", "F")], expected["s2.q"],
                               rtol=1e-9, atol=1e-12)
    with pytest.raises(ArgumentError, match="no sensitivities by 'm'"):
        ss.sensitivity("tip", "m")
    with pytest.raises(ArgumentError, match="unknown parameter 'kk'"):
        model.steady_state(sensitivities=["kk"])


def central_difference(model, name: str, param: str, h: float = 1e-6, holding: bool = False, **options) -> float:
    value = model.defaults[param]
    sides = []
    for sign in (1, -1):
        ss = model.steady_state(params={param: value * (1 + sign * h)}, **options)
        sides.append(ss.holding[name] if holding else ss[name])
    return (sides[0] - sides[1]) / (2 * h * value)


def test_steady_state_sensitivities_against_differences():
    """Against central differences of steady_state: the lever held by its linear spring (the holder's
    direction, the lever arm L cos(ang), moves with the bar and with L), the cubic spring held (the
    slope of its law depends on k), and the free pair, whose conserved momentum comes from the
    initial state (so it moves with p10 and, through the velocity kept, with M1)."""
    lever = fb.compile(LEVER)
    start = lever.steady_state(guess={"tors.q": 0.0, "s.q": 0.0, "ang": 0.0}, fixed={"tors.q": 0.8}, steps=40)
    # (from the equilibrium itself as the guess, as a fit does: its nonlinear conserved quantity is then kept
    # along its gradient there; from a far guess steady_state keeps it to second order in the distance only)
    held = {"guess": lever.steady_state(guess=start, fixed={"s.q": 0.5}, steps=10), "fixed": {"s.q": 0.5}}
    ss = lever.steady_state(sensitivities=["L"], **held)
    assert ss.holding_sensitivities["s.q"][0] == pytest.approx(
        central_difference(lever, "s.q", "L", holding=True, **held), rel=1e-7)
    cubic = fb.compile(LOADED_SPRING)
    held = {"fixed": {"spring.q": 0.07}}
    ss = cubic.steady_state(params={"k3": 2e4}, sensitivities=["k", "F"], **held)
    c = 0.07
    np.testing.assert_allclose(ss.holding_sensitivities["spring.q"], [-c, 1.0], rtol=1e-10)
    pair = fb.compile(FREE_PAIR)
    ss = pair.steady_state(sensitivities=["M1", "p10", "k"])
    for name in ("m1.p", "m2.p"):
        for param in ("M1", "p10", "k"):
            assert ss.sensitivity(name, param) == pytest.approx(central_difference(pair, name, param), rel=1e-7,
                                                                abs=1e-9)
    assert ss.sensitivity("m1.p", "p10") == pytest.approx(1.0 / 4.0, rel=1e-12)  # M1 / (M1 + M2)


@pytest.mark.finger
def test_planar_finger_held_sensitivities_against_differences(fingerbg_cache):
    """The frictionless planar finger under EDC and FDP, its PIP held 0.1 rad from rest: the slip forces'
    and the PIP holding moment's derivatives by two band stiffnesses and the EDC load against central
    differences of steady_state (from the solution itself, as a fit starts them)."""
    finger = fb.compile(ROOT / "models" / "finger" / "index_finger_planar.bg")
    params = {"mu_hook": 0, "mu_bone": 0, "F_EDC": 2.0, "F_FDP": 1.0}
    rest = finger.steady_state(params=params, settle=2.0)
    fixed = {"PIP_r.spring.q": rest["PIP_r.spring.q"] + 0.1}
    held = finger.steady_state(params=params, guess=rest, t=rest.t, fixed=fixed, steps=10)
    names = ["EA_CS", "EA_LB_r", "F_EDC"]
    ss = finger.steady_state(params=params, guess=held, t=rest.t, fixed=fixed, sensitivities=names)
    for param in names:
        value, h = {**finger.defaults, **params}[param], 1e-5
        sides = [finger.steady_state(params={**params, param: value * (1 + s * h)}, guess=held, t=rest.t, fixed=fixed)
                 for s in (1, -1)]
        for name in ("T_TE", "T_ES"):
            difference = (sides[0][name] - sides[1][name]) / (2 * h * value)
            assert ss.sensitivity(name, param) == pytest.approx(difference, rel=1e-6, abs=1e-9 * abs(ss[name]) / value)
        moment = (sides[0].holding["PIP_r.spring.q"] - sides[1].holding["PIP_r.spring.q"]) / (2 * h * value)
        assert ss.holding_sensitivities["PIP_r.spring.q"][names.index(param)] == pytest.approx(moment, rel=1e-6)
