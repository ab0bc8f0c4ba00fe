"""The planar rigid-body library (models/lib/planar) and the compliant pendulum example.

References are independent of the compiler: the compound pendulum's period (small-angle
formula and complete elliptic integral), the linear theory of a pendulum on an elastic
pivot, free fall, a torsional oscillator's closed form, turning points from energy, and
the pure-Python reference simulator of the same equations.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq
from scipy.special import ellipk

import fingerbg_compiler as fb

ROOT = Path(__file__).resolve().parent.parent
PENDULUM = ROOT / "models" / "examples" / "pendulum_compliant.bg"
LIB = ROOT / "models" / "lib" / "planar"
IMPORTS = f'import "{LIB / "body.bg"}"\nimport "{LIB / "coupling.bg"}"\n'

M, L, G, K = 1.0, 1.0, 9.81, 1e6  # the example's defaults
D = L / 2
I_PIVOT = M * L**2 / 3
OMEGA0_SQ = M * G * D / I_PIVOT


@pytest.fixture(scope="module")
def pendulum():
    return fb.compile(PENDULUM)


def upward_crossings(t, x):
    i = np.where((x[:-1] < 0) & (x[1:] >= 0))[0]
    return t[i] - x[i] * (t[i + 1] - t[i]) / (x[i + 1] - x[i])


def period(result, name="angle"):
    crossings = upward_crossings(result.t, result[name])
    assert len(crossings) >= 5
    return np.diff(crossings).mean()


def ideal_period(theta0):
    """Exact period of the compound pendulum on an ideal pin, amplitude theta0."""
    return 4 * np.sqrt(I_PIVOT / (M * G * D)) * ellipk(np.sin(theta0 / 2) ** 2)


def compliant_pivot_shift():
    """Relative lengthening of the small-angle period by the pivot spring (linear theory).

    Horizontal pivot displacement x_p and angle theta (small): the centre of mass is at
    x_p + d theta, so
        m (x_p'' + d theta'') = -k x_p,      J theta'' = -m g d theta + d k x_p.
    With x ~ exp(i w t):  m J w^4 - (k I_p + m^2 g d) w^2 + k m g d = 0.  Its slow root is
    w^2 = w0^2 (1 - (m w0^2/k)(m d^2/I_p) + O(1/k^2)), so the period grows by the relative
    amount (1/2)(m w0^2/k)(m d^2/I_p) = 5.5e-6 for m = L = 1, k = 1e6: the ratio of the swing
    to the pivot-mode frequency squared, times the share of I_p carried by the pivot offset.
    Returned from the exact root of the quartic."""
    J = M * L**2 / 12
    a, b, c = M * J, -(K * I_PIVOT + M**2 * G * D), K * M * G * D
    w2_slow = (-b - np.sqrt(b * b - 4 * a * c)) / (2 * a)
    return np.sqrt(OMEGA0_SQ / w2_slow) - 1


def test_small_angle_period_matches_the_compound_pendulum(pendulum):
    theta0 = 1e-3
    r = pendulum.simulate(t_end=20, dt=1e-3, params={"theta0": theta0}, rtol=1e-10, atol=1e-13, max_steps=10**6)
    measured = period(r)
    ideal = 2 * np.pi * np.sqrt(I_PIVOT / (M * G * D))
    shift = compliant_pivot_shift()
    first_order = 0.5 * (M * OMEGA0_SQ / K) * (M * D**2 / I_PIVOT)
    assert shift == pytest.approx(first_order, rel=1e-4) and 5e-6 < shift < 6e-6
    # Against the ideal pin the only error is the pivot's compliance: allow twice its size.
    assert abs(measured / ideal - 1) < 2 * shift
    # And the compliance is what it is: the measured lengthening equals the linear theory
    # (the amplitude correction theta0^2/16 = 6e-8 is taken out with the exact ideal period;
    # measured 5.51813e-6 against 5.51813e-6).
    excess = measured / ideal_period(theta0) - 1
    assert excess == pytest.approx(shift, rel=0.01)


def test_energy_with_the_spring_energy_is_conserved_without_damping(pendulum):
    theta0 = 1.0
    r = pendulum.simulate(t_end=30, dt=5e-3, params={"theta0": theta0, "c": 0}, rtol=1e-10, atol=1e-12,
                          max_steps=10**6)
    assert len(upward_crossings(r.t, r["angle"])) >= 17  # ~18 swings
    swing = M * G * D * (1 - np.cos(theta0))  # energy scale of the motion
    drift = np.ptp(r["E"]) / swing
    # BDF is slightly dissipative on undamped oscillators; at rtol 1e-10 the drift over 18 swings
    # is ~5e-10 of the swing energy.  1e-8 leaves a margin of ~20.
    assert drift < 1e-8, drift
    # The spring energy is needed: without it the sum varies ~5e-5 of the swing energy.
    without_spring = np.ptp(r["E"] - r["E_spring"]) / swing
    assert without_spring > 100 * drift and without_spring > 1e-6


def test_large_swing_period_matches_the_elliptic_integral(pendulum):
    theta0 = 2.0
    r = pendulum.simulate(t_end=20, dt=1e-3, params={"theta0": theta0}, rtol=1e-10, atol=1e-12, max_steps=10**6)
    measured, exact = period(r), ideal_period(theta0)
    # The pivot moves by at most F_max/k with F_max = m g + m w_max^2 d (weight plus centripetal
    # load at the bottom, w_max^2 = 2 m g d (1 - cos theta0)/I_p): a relative change of the
    # geometry, and of the period, of at most F_max/(k d) = 6.1e-5.  (Measured: 2.3e-5.)
    w_max_sq = 2 * M * G * D * (1 - np.cos(theta0)) / I_PIVOT
    bound = (M * G + M * w_max_sq * D) / (K * D)
    assert abs(measured / exact - 1) < bound
    assert measured / exact - 1 > 0  # a compliant pivot only slows the pendulum
    # the period really is the large-amplitude one: 34 % longer than the small-angle period
    assert measured / (2 * np.pi * np.sqrt(I_PIVOT / (M * G * D))) > 1.3


def test_compiled_agrees_with_the_reference(pendulum):
    params = {"theta0": 2.0, "c": 50.0}
    x = pendulum.initial_state(pendulum.parameter_vector(params))
    ref = pendulum.reference()
    np.testing.assert_allclose(x, ref.initial_state(ref.parameter_vector(params)), rtol=1e-15, atol=0)
    rng = np.random.default_rng(7)
    for _ in range(5):
        xr = x + np.maximum(np.abs(x), 1e-2) * rng.normal(size=x.size)
        a, b = pendulum.rhs(0.0, xr, params), ref.rhs(0.0, xr, params)
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * np.max(np.abs(b)))
    opts = dict(t_end=1.0, dt=0.01, params=params, rtol=1e-10, atol=1e-12, max_steps=10**6)
    c, r = pendulum.simulate(**opts), ref.simulate(**opts)
    for name in pendulum.state_names + ("angle", "E"):
        scale = np.max(np.abs(r[name]))
        assert np.max(np.abs(c[name] - r[name])) <= 1e-6 * scale, name


def test_gap_unit_is_only_a_scaling(pendulum):
    """Translation stores its gap in `unit` (micrometres) for the solver's sake; in metres the
    motion is the same (to the looser error control that metres give the gap)."""
    opts = dict(t_end=2, dt=0.01, params={"theta0": 1.0}, rtol=1e-10, atol=1e-12, max_steps=10**6)
    micro = pendulum.simulate(**opts)
    metres = pendulum.simulate(**{**opts, "params": {"theta0": 1.0, "pivot.unit": 1.0}})
    assert np.max(np.abs(micro["angle"] - metres["angle"])) < 1e-8
    assert np.max(np.abs(micro["pivot.gap_y"] - metres["pivot.gap_y"])) < 1e-3 * np.max(np.abs(micro["pivot.gap_y"]))
    np.testing.assert_allclose(micro["pivot.sx.q"] * 1e-6, micro["pivot.gap_x"], rtol=1e-15)


FREE_FALL = "fingerbg 1\n" + IMPORTS + """\
param g = 9.81
Body b(m = 0.3, J = 2e-3, g = g, x0 = 0.1, y0 = 2.0, theta0 = 0.4, vx0 = 0.5, vy0 = 1.5, omega0 = 7.0)
BodyPoint tip(a = 0.05, b = -0.02, theta0 = b.theta0)
Free fx
Free fy
tip.vx -> b.vx
tip.vy -> b.vy
tip.w -> b.w
vpx: fx.a -> tip.px
fy.a -> tip.py
output v_Px = vpx.f
output v_Py = tip.Py.f
output tip_x = b.r_x + tip.rho_x
output tip_y = b.r_y + tip.rho_y
"""


def test_free_fall_and_constant_spin():
    model = fb.compile(FREE_FALL)
    r = model.simulate(t_end=2, dt=0.01, rtol=1e-10, atol=1e-12)
    t, g, w0, theta0 = r.t, 9.81, 7.0, 0.4
    # to the solver's tolerance: rtol 1e-10 of |r_y| <= 15 m, i.e. ~1.5e-9 per step (measured 1.1e-9)
    assert np.allclose(r["b.r_y"], 2.0 + 1.5 * t - g * t**2 / 2, rtol=0, atol=1e-8)
    assert np.allclose(r["b.r_x"], 0.1 + 0.5 * t, rtol=0, atol=1e-9)
    assert np.allclose(r["b.p_y.p"], 0.3 * (1.5 - g * t), rtol=0, atol=1e-12)
    # no torque at all: the angular momentum is constant to the last bit, the angle linear
    np.testing.assert_array_equal(r["b.h_z.p"], 2e-3 * w0)
    assert np.allclose(r["b.theta"], theta0 + w0 * t, rtol=0, atol=1e-9)
    np.testing.assert_allclose(r["tip.theta"], r["b.theta"], rtol=0, atol=1e-12)  # the point's copy
    # the body-fixed point: rho = R(theta) (a, b), v_P = v + w x rho
    th = theta0 + w0 * t
    rho_x, rho_y = 0.05 * np.cos(th) + 0.02 * np.sin(th), 0.05 * np.sin(th) - 0.02 * np.cos(th)
    assert np.allclose(r["tip_x"], 0.1 + 0.5 * t + rho_x, atol=1e-9)
    assert np.allclose(r["tip_y"], 2.0 + 1.5 * t - g * t**2 / 2 + rho_y, atol=1e-9)
    assert np.allclose(r["v_Px"], 0.5 - w0 * rho_y, atol=1e-9)
    assert np.allclose(r["v_Py"], 1.5 - g * t + w0 * rho_x, atol=1e-9)


# A body pinned at its centre of mass, with a passive joint moment to ground.
TORSION = "fingerbg 1\n" + IMPORTS + """\
param J = 2e-3
param th0 = 0.2
param spin = 0
Body b(m = 0.1, J = J, theta0 = th0, omega0 = spin, y0 = -0.1*9.81/1e6)
Translation pin(c = 600, gy0 = -0.1*9.81/1e6)
Rotation joint(theta_rel0 = th0)
Sf gx(f = 0)
Sf gy(f = 0)
Sf gw(f = 0)
pin.ax -> gx
pin.ay -> gy
pin.bx -> b.vx
pin.by -> b.vy
joint.wa -> gw
joint.wb -> b.w
output E = b.KE + joint.E
"""


@pytest.fixture(scope="module")
def torsion():
    return fb.compile(TORSION)


def test_rotation_coupling_is_a_damped_torsion_spring(torsion):
    J, k, b, th0 = 2e-3, 0.1, 1e-3, 0.2
    r = torsion.simulate(t_end=2, dt=0.01, params={"joint.A1": 0, "joint.A2": 0}, rtol=1e-10, atol=1e-12)
    alpha, wd = b / (2 * J), np.sqrt(k / J - (b / (2 * J)) ** 2)
    expected = th0 * np.exp(-alpha * r.t) * (np.cos(wd * r.t) + alpha / wd * np.sin(wd * r.t))
    assert np.max(np.abs(r["joint.theta_rel"] - expected)) < 1e-7 * th0
    assert np.allclose(r["joint.tau"], -k * r["joint.theta_rel"] - b * r["b.omega"], atol=1e-12)
    np.testing.assert_allclose(r["joint.theta_rel"], r["b.theta"], rtol=0, atol=1e-12)  # relative to ground


def test_range_of_motion_limits_push_back(torsion):
    # No spring, no damper: the body spins freely until the exponential limits turn it around.
    params = {"joint.k_theta": 0, "joint.b_theta": 0, "th0": 0.5, "spin": 3.0}
    # (dt = 1e-4: sampling the turning points, where theta'' ~ 90 rad/s^2, to ~1e-7)
    r = torsion.simulate(t_end=3, dt=1e-4, params=params, rtol=1e-11, atol=1e-13, max_steps=10**6)
    theta, E = r["joint.theta_rel"], r["E"]
    # the energy error is made in the two bounces and scales with rtol (1e-6 of E at rtol 1e-9,
    # 1.6e-8 at 1e-11)
    assert np.ptp(E) < 1e-7 * E[0]
    A, B, th_min, th_max = 1e-3, 20.0, -0.5, 1.5

    def potential(x):
        return A / B * np.exp(-B * (x - th_min)) + A / B * np.exp(B * (x - th_max))

    # turning points where all the energy is in the limits: past theta_max and before theta_min
    upper = brentq(lambda x: potential(x) - E[0], 0.5, 3.0)
    lower = brentq(lambda x: potential(x) - E[0], -2.0, 0.5)
    assert th_max < upper and lower < th_min
    assert theta.max() == pytest.approx(upper, abs=1e-6)
    assert theta.min() == pytest.approx(lower, abs=1e-6)
    # the torque on the body opposes the excursion at both ends
    assert r["joint.tau"][np.argmax(theta)] < 0 < r["joint.tau"][np.argmin(theta)]


# Two links (PlanarBody2 over PlanarBody1) joined by translational and rotational couplings,
# with every damper on: the stored energy plus the dissipated work (integrated in an auxiliary
# state) is constant.
DOUBLE = "fingerbg 1\n" + IMPORTS + """\
param L1 = 0.4
param L2 = 0.3
param th1 = 1.0
param th2 = 1.6
PlanarBody2 upper(m = 0.6, J = 0.6*L1^2/12, theta0 = th1, b1 = L1/2, b2 = -L1/2,
                  x0 = L1/2*sin(th1), y0 = -L1/2*cos(th1))
PlanarBody1 lower(m = 0.4, J = 0.4*L2^2/12, theta0 = th2, b = L2/2,
                  x0 = L1*sin(th1) + L2/2*sin(th2), y0 = -L1*cos(th1) - L2/2*cos(th2))
Translation pivot(c = 50)
Translation knee(c = 50)
Rotation hinge(k_theta = 0.5, b_theta = 0.01, theta_rel0 = th2 - th1, theta_min = -0.2, theta_max = 0.7,
               A1 = 0.01, A2 = 0.01, B1 = 30, B2 = 30)
Sf gx(f = 0)
Sf gy(f = 0)
pivot.ax -> gx
pivot.ay -> gy
pivot.bx -> upper.p1x
pivot.by -> upper.p1y
knee.ax -> upper.p2x
knee.ay -> upper.p2y
knee.bx -> lower.px
knee.by -> lower.py
hinge.wa -> upper.w
hinge.wb -> lower.w
state W = 0
der(W) = pivot.dx.e*pivot.dx.f + pivot.dy.e*pivot.dy.f + knee.dx.e*knee.dx.f + knee.dy.e*knee.dy.f \\
         + hinge.damper.e*hinge.damper.f
output E = upper.KE + upper.PE + lower.KE + lower.PE + pivot.E + knee.E + hinge.E
output balance = E + W
output gap_x = lower.r_Px - upper.r_P2x
output gap_y = lower.r_Py - upper.r_P2y
"""


def test_double_pendulum_power_balance():
    model = fb.compile(DOUBLE)
    r = model.simulate(t_end=3, dt=1e-3, rtol=1e-10, atol=1e-12, max_steps=10**6)
    E, balance = r["E"], r["balance"]
    assert r["W"][-1] > 1e-3 * abs(E[0])  # the dampers (mostly the hinge's) do dissipate
    assert np.ptp(balance) < 1e-7 * abs(E[0])
    assert np.all(np.diff(E) < 1e-9)  # passive: stored energy never grows
    # the joint holds: the two points stay within load/k (~1e-5 m) of each other, and the gap
    # the coupling stores is the one between the points' positions (body r + rho)
    assert np.max(np.hypot(r["gap_x"], r["gap_y"])) < 5e-5
    np.testing.assert_allclose(r["gap_x"], r["knee.gap_x"], rtol=0, atol=1e-8)
    np.testing.assert_allclose(r["gap_y"], r["knee.gap_y"], rtol=0, atol=1e-8)
    # theta_rel is the difference of the body angles
    np.testing.assert_allclose(r["hinge.theta_rel"], r["lower.body.theta"] - r["upper.body.theta"], atol=1e-9)


# ---------------------------------------------------------------------------------------
# Compiler bugs met while writing the library (see the report); nothing in the library depends on them.
# ---------------------------------------------------------------------------------------

# A top-level parameter named like a generated temporary (w0, w1, ...: the rhs's shared
# subexpressions) that the right-hand side does not use.
TEMP_NAME = """fingerbg 1
param w0 = 2
param m = 3
I a(mass = m, p0 = 1)
I b(mass = m)
C c(stiffness = 1/m)
1 v
0 n
v -> a
v -> n -> c
n -> b
output y = w0*a.p
"""


def test_parameter_named_like_a_temporary():
    model = fb.compile(TEMP_NAME)
    opts = dict(t_end=1, dt=0.5, rtol=1e-10, atol=1e-12)
    r, ref = model.simulate(**opts), model.reference().simulate(**opts)
    assert np.allclose(r["y"], 2 * r["a.p"]) and np.allclose(r.states, ref.states, atol=1e-9)


def test_generated_comment_keeps_the_law():
    model = fb.compile("fingerbg 1\nparam a = 1\nparam b = 2\nTF lever(ratio = -(a + b))\nI m(mass = 1, p0 = 1)\n"
                       "C k(stiffness = 1)\n1 v\n0 u\nu -> k\nu -> lever -> v -> m\n")
    assert "-(a + b)" in model.source.code
