"""The hook-string library (models/lib/planar/string.bg) and the string-over-hooks example.

References are independent of the compiler: the Atwood machine, a clothesline (a mass on a
frictionless ring sliding on a string tied at two points) solved by root finding, a string
spinning two masses in a circle, free fall of a mass on a slack string, the capstan factor
exp(mu beta) from the hook geometry, energy balances, and the pure-Python reference simulator
of the same equations.
"""
from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq

import fingerbg_compiler as fb

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "models" / "examples" / "string_over_hooks.bg"
LIB = ROOT / "models" / "lib" / "planar"
IMPORTS = f'import "{LIB / "body.bg"}"\nimport "{LIB / "string.bg"}"\n'
TIGHT = dict(rtol=1e-10, atol=1e-12, max_steps=10**6)

# the example's geometry and defaults
M, G, L0, EA = 0.1, 9.81, 0.3, 1e3
H1, H2 = np.array([0.0, 0.0]), np.array([0.2, 0.05])
U1 = (H2 - H1) / np.linalg.norm(H2 - H1)


def wrap_angle(u_in, u_out):
    return np.arccos(np.clip(np.dot(u_in, u_out), -1, 1))


BETA1 = wrap_angle(np.array([0.0, 1.0]), U1)   # up from the mass, then towards H2
BETA2 = wrap_angle(U1, np.array([0.0, -1.0]))  # then straight down to the puller


@pytest.fixture(scope="module")
def example():
    return fb.compile(EXAMPLE)


# ---------------------------------------------------------------------------------------
# Frictionless strings
# ---------------------------------------------------------------------------------------

def atwood(hooks) -> str:
    """Two masses hanging from the two ends of a String over the given fixed hooks: A straight
    under the first hook, B under the last (both end segments vertical)."""
    n = len(hooks)
    h = ", ".join(f"h{i}x = {x}, h{i}y = {y}" for i, (x, y) in enumerate(hooks, 1))
    xb = hooks[-1][0]
    return "fingerbg 1\n" + IMPORTS + f"""\
param mA = 0.3
param mB = 0.2
param k = 1e4
param T_star = 2*mA*mB*9.81/(mA + mB)
Body a(m = mA, J = 1, x0 = 0, y0 = -0.3)
Body b(m = mB, J = 1, x0 = {xb}, y0 = -0.4)
Free fa
Free fb
fa.a -> a.w
fb.a -> b.w
String str(n = {n}, {h}, xa0 = 0, ya0 = -0.3, xb0 = {xb}, yb0 = -0.4,
           k = k, delta0 = T_star/k)
str.ax -> a.vx
str.ay -> a.vy
str.bx -> b.vx
str.by -> b.vy
output E = a.KE + a.PE + b.KE + b.PE + str.E
"""


ATWOOD = atwood([(0, 0), (0.1, 0)])


@pytest.mark.parametrize("hooks", [[(0, 0), (0.1, 0)], [(0, 0)], [(0, 0), (0.04, 0.03), (0.1, 0)]],
                         ids=["two_hooks", "one_hook", "three_hooks"])
def test_atwood_machine_over_hooks(hooks):
    """Two masses on a String over fixed hooks, both end segments vertical: one tension T,
    a = g (mA - mB)/(mA + mB), T = 2 mA mB g/(mA + mB), whatever the hooks between.  Started with
    the stretch T/k at rest, the stretch rate -v_A - v_B stays 0, so this is the exact motion."""
    model = fb.compile(atwood(hooks))
    r = model.simulate(t_end=0.3, dt=0.01, **TIGHT)
    mA, mB = 0.3, 0.2
    a = G * (mA - mB) / (mA + mB)
    T_star = 2 * mA * mB * G / (mA + mB)
    xb = hooks[-1][0]
    assert np.allclose(r["a.r_y"], -0.3 - a * r.t**2 / 2, rtol=0, atol=1e-9)
    assert np.allclose(r["b.r_y"], -0.4 + a * r.t**2 / 2, rtol=0, atol=1e-9)
    np.testing.assert_allclose(r["str.T"], T_star, rtol=1e-9)
    # the same tension in both segments, and in the forces on the two masses
    np.testing.assert_allclose(r["str.sa.T"], r["str.sb.T"], rtol=1e-14)
    assert np.allclose(r["a.r_x"], 0, atol=1e-12) and np.allclose(r["b.r_x"], xb, atol=1e-12)
    # the string's copies of the end points follow the bodies
    np.testing.assert_allclose(r["str.sa.yb"], r["a.r_y"], rtol=0, atol=1e-10)
    # the length over the hooks: the two vertical segments plus the polygon of the hooks
    between = sum(np.hypot(x1 - x0, y1 - y0) for (x0, y0), (x1, y1) in itertools.pairwise(hooks))
    np.testing.assert_allclose(r["str.length"], -r["a.r_y"] - r["b.r_y"] + between, rtol=1e-12)
    np.testing.assert_allclose(r["str.length"] - r["str.rest_length"], T_star / 1e4, rtol=1e-8)
    assert np.ptp(r["E"]) < 1e-9


# A mass on a frictionless ring (a moving hook) sliding on a string tied at P0 = (-d, 0) and
# P1 = (d, 0): two anchored Segments gathered on the ring's 1-junctions, one Tendon.  Air drag on
# the mass damps the sliding (which does not change the string's length).
CLOTHESLINE = "fingerbg 1\n" + IMPORTS + """\
param m = 0.1
param d = 0.2
param k = 1e3
param L0 = 0.5
param xm0 = 0.08
param ym0 = -0.15
param drag = 0.4
Body mass(m = m, J = 1, x0 = xm0, y0 = ym0)
Free spin
spin.a -> mass.w
Segment s0(anchored = true, xa = -d, ya = 0, xb0 = xm0, yb0 = ym0)
Segment s1(anchored = true, xa = d, ya = 0, xb0 = xm0, yb0 = ym0)
Tendon tendon(k = k, c = 2, delta0 = sqrt((xm0 + d)^2 + ym0^2) + sqrt((xm0 - d)^2 + ym0^2) - L0)
0 T
s0.l -> T
s1.l -> T
T -> tendon.l
R dragx(damping = drag)
R dragy(damping = drag)
1 ringx
1 ringy
s0.bx -> ringx
s1.bx -> ringx
s0.by -> ringy
s1.by -> ringy
ringx -> mass.vx
ringy -> mass.vy
ringx -> dragx
ringy -> dragy
output vertical_sum = -(s0.u_y + s1.u_y)
output horizontal_sum = -(s0.u_x + s1.u_x)
"""


# the same with the moving end's position bound as an input (AnchoredSegmentIn before the rewrite)
CLOTHESLINE_INPUTS = (CLOTHESLINE
                      .replace("Segment s0(anchored = true, xa = -d, ya = 0, xb0 = xm0, yb0 = ym0)",
                               "Segment s0(anchored = true, inputs = true, xa = -d, ya = 0, xb = mass.r_x, yb = mass.r_y)")
                      .replace("Segment s1(anchored = true, xa = d, ya = 0, xb0 = xm0, yb0 = ym0)",
                               "Segment s1(anchored = true, inputs = true, xa = d, ya = 0, xb = mass.r_x, yb = mass.r_y)"))


@pytest.mark.parametrize("inputs", [False, True], ids=["copies", "inputs"])
def test_clothesline_equilibrium_balances_gravity(inputs):
    """At rest the ring is midway (equal angles: T (u0x + u1x) = 0) and the tension carries the
    weight through the sum of the two segments' vertical direction components:
        T (sin a0 + sin a1) = m g,   T = k (2 l - L0),  l = sqrt(d^2 + h^2),  sin a = h/l."""
    assert CLOTHESLINE_INPUTS.count("inputs = true") == 2
    model = fb.compile(CLOTHESLINE_INPUTS if inputs else CLOTHESLINE)
    assert any(name.startswith(("s0.", "s1.")) for name in model.state_names) != inputs
    r = model.simulate(t_end=15, dt=0.05, **TIGHT)
    m, d, k, L0 = 0.1, 0.2, 1e3, 0.5

    def residual(h):
        ell = np.hypot(d, h)
        return k * (2 * ell - L0) * 2 * h / ell - m * G

    h = brentq(residual, 1e-6, 1.0, xtol=1e-15)
    ell = np.hypot(d, h)
    T = k * (2 * ell - L0)
    assert abs(r["mass.r_x"][-1]) < 1e-9
    assert r["mass.r_y"][-1] == pytest.approx(-h, abs=1e-9)
    assert r["tendon.T"][-1] == pytest.approx(T, rel=1e-8)
    # one tension in both segments, all the time (one junction), and T * sum(u_y) = m g at rest
    np.testing.assert_array_equal(r["s0.T"], r["s1.T"])
    assert r["tendon.T"][-1] * r["vertical_sum"][-1] == pytest.approx(m * G, rel=1e-8)
    assert abs(r["horizontal_sum"][-1]) < 1e-8
    # it really started off-centre and swung
    assert r["mass.r_x"].max() > 0.07 and r["mass.r_x"].min() < -0.01


SPIN = "fingerbg 1\n" + IMPORTS + """\
param m = 0.1
param r0 = 0.1
param k = 1e4
param delta = 1e-3
param w = sqrt(k*delta/(m*r0))
Body a(m = m, J = 1, g = 0, x0 = r0, y0 = 0, vy0 = w*r0)
Body b(m = m, J = 1, g = 0, x0 = -r0, y0 = 0, vy0 = -w*r0)
Free fa
Free fb
fa.a -> a.w
fb.a -> b.w
Segment seg(xa0 = r0, ya0 = 0, xb0 = -r0, yb0 = 0)
Tendon tendon(k = k, delta0 = delta)
seg.l -> tendon.l
seg.ax -> a.vx
seg.ay -> a.vy
seg.bx -> b.vx
seg.by -> b.vy
"""


# the same segment with the end positions bound as inputs (no copies): SegmentIn before the rewrite
SPIN_INPUTS = SPIN.replace("Segment seg(xa0 = r0, ya0 = 0, xb0 = -r0, yb0 = 0)",
                           "Segment seg(inputs = true, xa = a.r_x, ya = a.r_y, xb = b.r_x, yb = b.r_y)")


@pytest.mark.parametrize("inputs", [False, True], ids=["copies", "inputs"])
def test_string_between_two_moving_points_spins_them(inputs):
    """A Segment between two free masses (no gravity) at a fixed stretch: steady circular motion
    with the tension as centripetal force, k delta = m w^2 r; with its end positions integrated
    (copies) or bound as inputs to the bodies' positions (no states of its own)."""
    model = fb.compile(SPIN_INPUTS if inputs else SPIN)
    assert any(name.startswith("seg.") for name in model.state_names) != inputs
    r = model.simulate(t_end=1, dt=0.01, **TIGHT)
    w = np.sqrt(1e4 * 1e-3 / (0.1 * 0.1))  # 31.6 rad/s: 5 turns
    assert np.allclose(r["a.r_x"], 0.1 * np.cos(w * r.t), atol=1e-7)
    assert np.allclose(r["a.r_y"], 0.1 * np.sin(w * r.t), atol=1e-7)
    assert np.allclose(r["b.r_x"], -r["a.r_x"], atol=1e-12)
    np.testing.assert_allclose(r["seg.T"], 10.0, rtol=1e-6)
    np.testing.assert_allclose(r["seg.length"], 0.2, rtol=1e-7)
    if not inputs:
        # the segment's own copies of the end points drift from the bodies only by the integration
        # error (rtol 1e-10 over 5 turns, 3 m of path: measured 3e-9 m)
        assert np.max(np.abs(r["seg.xa"] - r["a.r_x"])) < 1e-8


PENDULUM = "fingerbg 1\n" + IMPORTS + """\
param m = 0.1
param k = 1e4
param c = 0
param x0 = 0.1
param slack = 0
Body mass(m = m, J = 1, x0 = x0, y0 = -0.3)
Free spin
spin.a -> mass.w
String str(n = 2, pulled = true, h1x = 0, h1y = 0, h2x = 0.2, h2y = 0.05, xa0 = x0, ya0 = -0.3, S0 = 0.1,
           k = k, c = c, delta0 = m*9.81/k - slack)
Sf hold(f = 0)
hold -> str.s
str.ax -> mass.vx
str.ay -> mass.vy
output E = mass.KE + mass.PE + str.E
"""


@pytest.fixture(scope="module")
def pendulum():
    return fb.compile(PENDULUM)


def test_frictionless_energy_is_conserved(pendulum):
    """The mass swings on the elastic string over two hooks (c = 0): kinetic + gravity + spring
    energy is constant to the solver's tolerance."""
    r = pendulum.simulate(t_end=2, dt=0.01, **TIGHT)
    swing = M * G * (np.hypot(0.1, 0.3) - 0.3)  # energy scale of the swing, 1.6e-2 J
    assert np.ptp(r["E"]) < 1e-8 * swing  # measured 4e-10 of it
    assert r["mass.r_x"].min() < -0.09  # it swings through


def test_string_force_is_along_the_segment(pendulum):
    """The force on the end point is -T u (u the unit vector from H1 to the point): dp/dt of
    the mass from the compiled right-hand side at states along a swing."""
    r = pendulum.simulate(t_end=0.5, dt=0.05, **TIGHT)
    ix, iy = pendulum.state_names.index("mass.p_x.p"), pendulum.state_names.index("mass.p_y.p")
    for k in range(len(r.t)):
        xdot = pendulum.rhs(r.t[k], r.states[k])
        T, ux, uy = r["str.T"][k], r["str.sa.u_x"][k], r["str.sa.u_y"][k]
        assert xdot[ix] == pytest.approx(-T * ux, rel=1e-12, abs=1e-12)
        assert xdot[iy] == pytest.approx(-T * uy - M * G, rel=1e-12)
        assert ux * ux + uy * uy == pytest.approx(1, rel=1e-14)
    assert np.ptp(r["str.sa.u_x"]) > 0.5  # the direction does swing


def test_slack_string_free_fall(pendulum):
    """Started slack by 5 mm, the mass falls freely (T = 0) until the string is taut: the switch
    happens at t = sqrt(2 slack/g) (exact switching: an event)."""
    slack = 5e-3
    r = pendulum.simulate(t_end=0.05, dt=1e-3, params={"x0": 0, "slack": slack}, **TIGHT)
    t_taut = np.sqrt(2 * (slack - M * G / 1e4) / G)  # the stretch starts at m g/k - slack
    first = r.events[0]
    assert first.t == pytest.approx(t_taut, abs=1e-8)
    before = r.t < t_taut
    assert np.all(r["str.T"][before] == 0)
    np.testing.assert_allclose(r["mass.r_y"][before], -0.3 - G * r.t[before] ** 2 / 2, atol=1e-10)
    assert r["str.T"].max() > 2 * M * G  # then it catches the falling mass


MUSCLE = "fingerbg 1\n" + IMPORTS + """\
param m = 0.1
param me = 0.01
param F = 2*m*9.81
param k = 1e4
param a = (F - m*9.81)/(m + me)
Body mass(m = m, J = 1, x0 = 0, y0 = -0.3)
Free spin
spin.a -> mass.w
String str(n = 2, pulled = true, h1x = 0, h1y = 0, h2x = 0.2, h2y = 0.05, xa0 = 0, ya0 = -0.3, S0 = 0.1,
           k = k, delta0 = m*(9.81 + a)/k)
Se muscle(e = F)
I end(mass = me)
1 pulled
muscle -> pulled -> end
pulled -> str.s
str.ax -> mass.vx
str.ay -> mass.vy
"""


def test_muscle_force_through_an_end_inertia():
    """A muscle force F (an Se) pulls the end through a small end mass m_e: mass and end move
    together with a = (F - m g)/(m + m_e) and T = m (g + a).  Started at rest with that tension,
    the stretch rate (the end's speed minus the mass's) stays 0: the exact motion."""
    model = fb.compile(MUSCLE)
    r = model.simulate(t_end=0.2, dt=0.01, **TIGHT)
    m, me = 0.1, 0.01
    a = (2 * m * G - m * G) / (m + me)
    np.testing.assert_allclose(r["mass.r_y"], -0.3 + a * r.t**2 / 2, rtol=0, atol=1e-9)
    np.testing.assert_allclose(r["str.S"], 0.1 + a * r.t**2 / 2, rtol=0, atol=1e-9)
    np.testing.assert_allclose(r["str.T"], m * (G + a), rtol=1e-8)


# ---------------------------------------------------------------------------------------
# The example: capstan friction
# ---------------------------------------------------------------------------------------

def test_example_starts_in_equilibrium(example):
    r = example.simulate(t_end=1, dt=0.1, params={"v_pull": 0}, **TIGHT)
    for name in ("T0", "T1", "T2"):
        np.testing.assert_allclose(r[name], M * G, rtol=1e-12)
    np.testing.assert_allclose(r["y"], -L0, rtol=1e-12)
    np.testing.assert_allclose(r["str.beta_1"], BETA1, rtol=1e-12)
    np.testing.assert_allclose(r["str.beta_2"], BETA2, rtol=1e-12)
    assert BETA1 + BETA2 == pytest.approx(np.pi)  # the string turns from up to down


def test_without_friction_every_segment_has_the_same_tension(example):
    """mu = 0: the hooks only resist slip viscously (resistance b), so the segments, started at
    different tensions (2 m g in the middle), equalise, and at rest every segment carries m g
    (the segment to the mass is vertical: T u_y = m g with u_y = 1)."""
    params = {"mu1": 0, "mu2": 0, "str.tension0_1": 2 * M * G, "v_pull": 0}
    r = example.simulate(t_end=1.5, dt=0.01, params=params, **TIGHT)
    k1 = EA / np.linalg.norm(H2 - H1)
    assert r["str.Ks1.q"][0] * 1e-6 * k1 == pytest.approx(2 * M * G)  # the elastic part of T1
    late = r.t > 1.0
    for name in ("T0", "T1", "T2"):
        np.testing.assert_allclose(r[name][late], M * G, rtol=1e-8)
    np.testing.assert_allclose(r["T0"][late] * r["str.u0_y"][late], M * G, rtol=1e-8)
    assert abs(r["x"][-1]) < 1e-12 and np.ptp(r["x"]) < 1e-12


@pytest.mark.parametrize("b", [1.0, 0.1])
def test_capstan_ratio_while_slipping(example, b):
    """Pulling the end slowly (1 cm/s) the string first sticks, then slips over both hooks and
    lifts the mass at the pull speed.  In steady slip (s_h = v) the capstan law gives
        T_h = E_h T_{h-1} + x_h,   E_h = exp(mu beta_h),   x_h = y - w^2/(4 y),  y = b v
    (x_h the inverse of the smoothed max (x + sqrt(x^2 + w^2))/2 = b s_h, w = w_slip), so the
    measured ratio exceeds the capstan value exp(mu beta) by x_h/(E_h T_{h-1}) < b v/(E_h T):
    0.8 % at b = 1 N*s/m (T ~ 1 N), 0.06 % at b = 0.1.  b and w are the regularising widths of
    the Coulomb law; the ratio is exact in the limit b v << T."""
    v, mu, w = 0.01, 0.2, 1e-3
    times = np.concatenate([np.linspace(0, 0.005, 11), np.linspace(0.01, 2, 200)])
    r = example.simulate(t_eval=times, params={"v_pull": v, "b": b}, **TIGHT)
    E1, E2 = np.exp(mu * BETA1), np.exp(mu * BETA2)
    # first hook 1 sticks (the mass stays put) while the puller loads segments 2 and 1; it only
    # creeps, at w^2/(4 b |x|) of the smoothed law (x = T1 - E1 T0 ~ -0.3 N: 1e-5 m/s at b = 0.1)
    early = r.t <= 0.005
    assert np.all(np.abs(r["str.slip1"][early]) < 0.01 * v) and np.all(np.abs(r["y"][early] + L0) < 1e-6)
    assert np.all(np.diff(r["T1"][early]) > 0)
    late = r.t > 1.0
    T0, T1, T2 = r["T0"][late], r["T1"][late], r["T2"][late]
    np.testing.assert_allclose(T0, M * G, rtol=1e-6)  # the mass rises steadily ...
    np.testing.assert_allclose(np.diff(r["y"][late]) / np.diff(r.t[late]), v, rtol=1e-6)  # ... at v
    np.testing.assert_allclose(r["str.slip1"][late], v, rtol=1e-6)
    np.testing.assert_allclose(r["str.slip2"][late], v, rtol=1e-6)
    ratio1, ratio2 = T1 / T0, T2 / T1
    assert np.all(ratio1 > E1) and np.all(ratio2 > E2)
    assert np.all(ratio1 / E1 - 1 < b * v / (E1 * M * G))
    assert np.all(np.abs(ratio1 / E1 - 1) < 0.01) and np.all(np.abs(ratio2 / E2 - 1) < 0.01)
    # the regularised law itself (the other max of each hook adds ~w^2/(4 T) ~ 3e-7 N)
    y = b * v
    np.testing.assert_allclose(T1 - E1 * T0, y - w**2 / (4 * y), rtol=1e-3)
    np.testing.assert_allclose(T2 - E2 * T1, y - w**2 / (4 * y), rtol=1e-3)


def capstan(hooks) -> str:
    """The example's mass and puller on a CapstanString over the given hooks (the mass straight
    under the first, the end pulled straight down from the last; every segment at m g)."""
    n = len(hooks)
    h = ", ".join(f"h{i}x = {x}, h{i}y = {y}" for i, (x, y) in enumerate(hooks, 1))
    return "fingerbg 1\n" + IMPORTS + f"""\
param v_pull = 0.01
Body mass(m = {M}, J = 1e-4, g = {G}, x0 = 0, y0 = -{L0})
Free spin
CapstanString str(n = {n}, {h}, phi = -pi/2, xa0 = 0, ya0 = -{L0}, S0 = 0.1, EA = {EA}, tau = 5e-3,
                  b = 0.1, (mu{{i}} = 0.2 for i in 1:{n}), (tension0_{{j}} = {M*G} for j in 0:{n}))
Sf pull(f = v_pull)
spin.a -> mass.w
str.ax -> mass.vx
str.ay -> mass.vy
pull -> str.s
"""


@pytest.mark.parametrize("hooks", [[(0.0, 0.0)], [(0.0, 0.0), (0.1, 0.06), (0.2, 0.05)]],
                         ids=["one_hook", "three_hooks"])
def test_capstan_ratio_over_any_number_of_hooks(hooks):
    """CapstanString over n hooks, pulled slowly: in steady slip every hook slips at the pull
    speed and T_h = E_h T_{h-1} + x (as in test_capstan_ratio_while_slipping), E_h = exp(mu beta_h)
    with beta_h the wrap angle of the hook geometry (one hook straight up then down: beta = pi), and
    the measured ratio exceeds the capstan factor by less than b v/(E_h T_{h-1})."""
    n, v, mu, b, w = len(hooks), 0.01, 0.2, 0.1, 1e-3
    model = fb.compile(capstan(hooks))
    r = model.simulate(t_end=2, dt=0.01, **TIGHT)
    points = [np.array([0.0, -L0])] + [np.array(h) for h in hooks] + [np.array(hooks[-1]) + [0.0, -1.0]]
    u = [(q - p) / np.linalg.norm(q - p) for p, q in itertools.pairwise(points)]
    late = r.t > 1.5
    np.testing.assert_allclose(r["str.T0"][late], M * G, rtol=1e-6)  # the mass rises steadily ...
    np.testing.assert_allclose(np.diff(r["mass.r_y"][late]) / np.diff(r.t[late]), v, rtol=1e-6)  # ... at v
    y = b * v  # the slip resistance's share of the tension step

    def smax(x):
        return (x + np.sqrt(x**2 + w**2)) / 2

    for h in range(1, n + 1):
        beta = wrap_angle(u[h - 1], u[h])
        np.testing.assert_allclose(r[f"str.beta_{h}"][late], beta, rtol=1e-9)
        np.testing.assert_allclose(r[f"str.slip{h}"][late], v, rtol=1e-6)
        T_in, T_out, E = r[f"str.T{h - 1}"][late], r[f"str.T{h}"][late], np.exp(mu * beta)
        assert np.all(T_out / T_in > E) and np.all(T_out / T_in / E - 1 < y / (E * T_in))
        # the smoothed law itself, with both of its max: the slip rate the tensions give is v
        np.testing.assert_allclose((smax(T_out - E * T_in) - smax(T_in - E * T_out)) / b, v, rtol=1e-6)
    if n == 1:
        assert wrap_angle(u[0], u[1]) == pytest.approx(np.pi)


def test_energy_balance_with_friction_and_damping(example):
    """Pulled, slipping, swinging: stored energy + dissipated work - work of the puller is
    constant (hooks and dampers are passive)."""
    r = example.simulate(t_end=2, dt=0.01, params={"v_pull": 0.02, "x0": 0.03}, **TIGHT)
    assert r["W_diss"][-1] > 0.1 * r["W_pull"][-1] > 0
    assert np.ptp(r["balance"]) < 1e-8 * r["W_pull"][-1]  # measured 1.4e-9 of it
    assert np.all(np.diff(r["W_diss"]) >= -1e-15)


def test_sticking_hooks_conserve_energy(example):
    """Held end, no damping (tau = 0), the mass swinging: the tension of the swinging segment
    stays within exp(-mu beta) .. exp(mu beta) of its neighbour, so the hooks stick and do
    (almost) no work: only the creep of the smoothed law (~1e-7 m/s) dissipates, 4e-7 of the
    swing energy in 2 s; stored energy + that work is conserved to the solver's tolerance."""
    r = example.simulate(t_end=2, dt=0.01, params={"tau": 0, "x0": 0.03, "v_pull": 0}, **TIGHT)
    swing = M * G * (np.hypot(0.03, L0) - L0)
    assert np.max(np.abs(r["str.slip1"])) < 1e-6 and np.max(np.abs(r["str.slip2"])) < 1e-6
    assert r["W_diss"][-1] < 1e-5 * swing
    assert np.ptp(r["E"]) < 1e-5 * swing
    assert np.ptp(r["balance"]) < 1e-9 * swing
    assert np.ptp(r["T0"]) > 0.02  # the swing does change the tension of segment 0 ...
    assert np.ptp(r["T1"]) < 1e-3 * M * G  # ... but hardly that beyond the hook


def test_compiled_agrees_with_the_reference(example):
    params = {"v_pull": 0.01, "x0": 0.02}
    x = example.initial_state(example.parameter_vector(params))
    ref = example.reference()
    np.testing.assert_allclose(x, ref.initial_state(ref.parameter_vector(params)), rtol=1e-15, atol=0)
    rng = np.random.default_rng(3)
    for _ in range(5):
        xr = x * (1 + 1e-3 * rng.normal(size=x.size)) + 1e-4 * rng.normal(size=x.size)
        a, b = example.rhs(0.0, xr, params), ref.rhs(0.0, xr, params)
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9 * np.max(np.abs(b)))
    opts = dict(t_end=0.3, dt=0.01, params=params, **TIGHT)
    c, r = example.simulate(**opts), ref.simulate(**opts)
    assert [e.surface for e in c.events] == [e.surface for e in r.events]
    for name in example.state_names + ("T0", "T1", "T2", "balance"):
        scale = np.max(np.abs(r[name])) + 1e-300
        assert np.max(np.abs(c[name] - r[name])) <= 1e-6 * scale, name


# ---------------------------------------------------------------------------------------
# Compiler bugs met while writing the library (see the report); the library avoids them.
# ---------------------------------------------------------------------------------------

# CapstanString as first written: the segment dampers on the scaled side of the 1/unit
# transformers (inside the algebraic loop through dampers and hooks).
SCALED_DAMPERS_OLD = """\
        R Rs{j}(e = tau*k{j}*unit^2*f*step(Ks{j}.q))
        Z{j} -> sc{j} -> S{j}j
        S{j}j -> Ks{j}, Rs{j}"""
SCALED_DAMPERS_NEW = """\
        R Rs{j}(e = tau*k{j}*f*step(Ks{j}.q))
        Z{j} -> S{j}j -> sc{j} -> Ks{j}
        S{j}j -> Rs{j}"""


def _lib_text_for_tmp() -> str:
    """string.bg's text for a copy in another folder: its relative import made absolute."""
    return (LIB / "string.bg").read_text().replace('import "../tendon.bg"', f'import "{LIB.parent / "tendon.bg"}"')


def test_newton_converged_on_the_residual(tmp_path):
    text = _lib_text_for_tmp()
    assert SCALED_DAMPERS_NEW in text
    (tmp_path / "string.bg").write_text(text.replace(SCALED_DAMPERS_NEW, SCALED_DAMPERS_OLD))
    (tmp_path / "body.bg").write_text((LIB / "body.bg").read_text())
    example = EXAMPLE.read_text().replace('import "../lib/planar/', 'import "')
    (tmp_path / "example.bg").write_text(example)
    model = fb.compile(tmp_path / "example.bg")
    # the same physics, only the damper is on the other side of the unit transformer
    r = model.simulate(t_end=1, dt=0.01, params={"v_pull": 0.01}, **TIGHT)
    y, w = 0.01, 1e-3  # b v, w_slip: as in test_capstan_ratio_while_slipping
    assert r["T1"][-1] / r["T0"][-1] == pytest.approx(np.exp(0.2 * BETA1) + (y - w**2 / (4 * y)) / (M * G), rel=1e-5)


# A Kelvin-Voigt spring pulled through a slip element that opens at the force F: damper and
# slip conductance form a nonlinear loop (Newton), with a switch (max) inside it.
SLIP_LOOP = """fingerbg 1
option switching = smooth(1e-3)
param v = 0.01
Sf pull(f = v)
0 Z
1 S
C spring(stiffness = 1000)
R damper(damping = 10)
R slip(f = max(e - 1, 0)/1)
pull -> Z -> S -> spring, damper
Z -> slip
output T = Z.e
"""


def test_model_wide_smoothing_of_a_loop():
    model = fb.compile(SLIP_LOOP)
    (newton,) = [a for a in model.equations.assignments if type(a).__name__ == "NewtonSolve"]
    r = model.simulate(t_end=0.5, dt=0.01, rtol=1e-10, atol=1e-12)
    # spring force k v t until it reaches F = 1 N (t = 0.1), then slipping at T ~ F + b v
    assert r["T"][-1] == pytest.approx(1.01, abs=1e-4)


def test_exact_switching_inside_a_loop(tmp_path):
    """CapstanString with exact (event) hook laws at mu = 0: the tensions equalise."""
    text = _lib_text_for_tmp()
    assert text.count(", smooth = w_slip)") == 1  # (in the loop over the hooks)
    (tmp_path / "string.bg").write_text(text.replace(", smooth = w_slip)", ")"))
    (tmp_path / "body.bg").write_text((LIB / "body.bg").read_text())
    (tmp_path / "example.bg").write_text(EXAMPLE.read_text().replace('import "../lib/planar/', 'import "'))
    model = fb.compile(tmp_path / "example.bg")
    params = {"mu1": 0, "mu2": 0, "str.tension0_1": 2 * M * G, "v_pull": 0}
    r = model.simulate(t_end=0.3, dt=0.01, params=params, **TIGHT)
    for name in ("T0", "T1", "T2"):
        assert r[name][-1] == pytest.approx(M * G, rel=1e-5)


SLACK = """fingerbg 1
Se weight(e = 0.1*9.81)
C tendon(e = 1000*max(q, 0), q0 = -0.01)
I mass(mass = 0.1)
1 v
weight -> v -> mass
v -> tendon
"""


def test_scipy_reference_with_two_events_between_outputs():
    model = fb.compile(SLACK)
    c = model.simulate(t_end=0.4, dt=0.2, rtol=1e-10, atol=1e-12)
    assert len(c.events) == 6  # four of them between the outputs at 0, 0.2, 0.4
    r = model.reference("scipy").simulate(t_end=0.4, dt=0.2, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(r.states, c.states, rtol=1e-6)
