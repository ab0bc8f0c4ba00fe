"""The floating node on a bone surface (models/lib/planar/node.bg) and the muscle-tendon units
(models/lib/muscle.bg), with their examples (sliding_on_surface.bg, muscle_twitch.bg).

References are independent of the compiler: the friction cone (closed-form rest angle) with the
creep that the regularised friction law allows (a scalar ODE integrated here), the linear
mass-spring-damper of an impact, the exact geometry of an ellipse, momentum and angular momentum
balances, and Haeufle et al. 2014's algorithm for the CE velocity written out below in plain
Python (their published procedure: concentric root of the quadratic, eccentric one if it is
positive) and integrated with scipy.

The last section keeps the compiler/runtime bugs met on the way, fixed since, as regression tests.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

import fingerbg_compiler as fb

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "models" / "examples"
NODE_LIB = ROOT / "models" / "lib" / "planar" / "node.bg"
BODY_LIB = ROOT / "models" / "lib" / "planar" / "body.bg"
MUSCLE_LIB = ROOT / "models" / "lib" / "muscle.bg"
TIGHT = dict(rtol=1e-10, atol=1e-12, max_steps=10**6)


def assert_c_matches_reference(model, t_end, dt, params=None, rel=1e-6, events_until=None, tolerances=TIGHT):
    """One rhs evaluation and a whole run, C against the pure-Python reference (scikits CVODE)."""
    ref = model.reference()
    p = model.parameter_vector(params)
    x0 = model.initial_state(p)
    np.testing.assert_allclose(x0, ref.initial_state(p), rtol=1e-15, atol=0)
    rng = np.random.default_rng(3)
    for _ in range(4):
        x = x0 + np.maximum(np.abs(x0), 1e-3) * 1e-2 * rng.normal(size=x0.size)
        a, b = model.rhs(0.3 * t_end, x, params), ref.rhs(0.3 * t_end, x, params)
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-11 * np.max(np.abs(b)))
    c = model.simulate(t_end=t_end, dt=dt, params=params, **tolerances)
    r = ref.simulate(t_end=t_end, dt=dt, params=params, **tolerances)
    until = t_end if events_until is None else events_until
    assert [round(e.t, 9) for e in c.events if e.t < until] == [round(e.t, 9) for e in r.events if e.t < until]
    for name in c.names:
        scale = np.max(np.abs(r[name]))
        if scale > 1e-8:
            assert np.max(np.abs(c[name] - r[name])) <= rel * scale, name


# =======================================================================================
# Node: the sliding example (a node dragged round the inside of a ring)
# =======================================================================================

@pytest.fixture(scope="module")
def sliding():
    return fb.compile(EXAMPLES / "sliding_on_surface.bg")


def creep_after_stop(mu, radius, xs, vs, hold):
    """Angle the node creeps back into the friction cone during `hold` after it stopped sliding.

    At rest the regularised |v| = sqrt(v^2 + vs^2) of the bristle law lets the bristle state w
    relax: w' = (v - sqrt(v^2 + vs^2) w)/xs, while the pull holds the node quasi-statically at
    tan(psi) = mu w, so v = -radius psi' = -radius mu cos^2(psi) w'.  Solving both for w' gives
    w' = -(w vs/xs)/sqrt((1 + a)^2 - (w a)^2), a = radius mu cos^2(psi)/xs; the creep is largest
    when it starts from the cone's edge, w = 1.  Returns psi_cone - psi(hold)."""
    psi_cone = math.atan(mu)

    def rate(t, y):
        w = y[0]
        a = radius * mu * math.cos(math.atan(mu * w)) ** 2 / xs
        return [-(w * vs / xs) / math.sqrt((1 + a) ** 2 - (w * a) ** 2)]

    w_end = solve_ivp(rate, (0, hold), [1.0], rtol=1e-10, atol=1e-14).y[0, -1]
    return psi_cone - math.atan(mu * w_end)


def test_node_comes_to_rest_on_the_friction_cone(sliding):
    p = sliding.defaults
    mu, F0, k, R = p["mu"], p["F0"], p["k"], p["R"]
    r = sliding.simulate(t_end=1.0, dt=1e-3, **TIGHT)
    psi, t = r["psi"], r.t
    psi_cone = math.atan(mu)
    # While the pull turns the node is dragged along behind it, sliding: along the tangent
    #   F0 sin(psi) - mu N - c_t rho phi' = m rho phi'',   N = F0 cos(psi) + m rho phi'^2
    # (Coulomb friction at its full mu N once the bristle has saturated, the tangential drag c_t,
    # the node's inertia, rho the radius it runs at), with phi', phi'' from the run itself.
    m, c_t = p["m"], p["c_t"]
    phi = np.unwrap(r["phi"])
    rate, accel, rho = np.gradient(phi, t), np.gradient(np.gradient(phi, t), t), r["radius"]
    dragging = (t > 0.25) & (t < 0.45)
    residual = (F0 * np.sin(psi) - mu * (F0 * np.cos(psi) + m * rho * rate**2) - c_t * rho * rate
                - m * rho * accel)
    assert np.max(np.abs(residual[dragging])) < 1e-4 * F0
    assert np.all(psi[dragging] > psi_cone)  # friction and drag both hold the node back
    # after the pull stops (t_turn = 0.5 s) the node settles within ~0.2 s (m = 10 g, c_t = 2 N s/m:
    # it approaches the cone's edge from outside, the drag decaying with the node's speed)
    # and rests on the edge of the cone.  It can only creep back into the cone, by at most what
    # the regularisation allows (creep_after_stop: 5.8e-6 rad in the 0.5 s hold); the penalty
    # stiffness moves the node radially only (a circle), and the presliding bristle is saturated
    # (w -> 1) after the ~10 mm of sliding, so nothing else shifts the rest angle.  (Measured:
    # 1.6e-7 rad above the cone at 0.6 s, 1e-6 below it at 0.7 s, 4.5e-6 below it at 1 s.)
    hold = t > 0.7
    creep = creep_after_stop(mu, R + F0 / k, p["node.xs"], p["node.vs"], 0.5)
    assert 1e-6 < creep < 2e-5
    assert np.all(psi[hold] <= psi_cone + 1e-7)
    assert np.all(psi[hold] >= psi_cone - creep - 1e-7)
    assert psi[-1] == pytest.approx(psi_cone, abs=creep + 1e-7)  # measured 4.5e-6 below the cone
    assert np.ptp(r["phi"][hold]) < 2 * creep  # at rest
    # at rest: the normal force balances the pressing component, friction the tangential one
    # (|T| = mu N: on the edge of the cone), and the node sits at R + N/k
    end = -1
    assert r["N"][end] == pytest.approx(F0 * math.cos(psi[end]), rel=1e-7)
    assert abs(r["T"][end]) == pytest.approx(F0 * math.sin(psi[end]), rel=1e-6)
    assert abs(r["T"][end]) == pytest.approx(mu * r["N"][end], rel=3e-5)
    assert r["radius"][end] - R == pytest.approx(r["N"][end] / k, rel=1e-6)


def test_sliding_example_c_matches_reference(sliding):
    # at rtol 1e-11: at 1e-10 the two integrators' errors in the node's small kinetic energy (4.9e-6 J at
    # most) are 4.8e-7 (C) and 9.4e-7 (reference) of its largest value against a run at rtol 1e-13, of
    # opposite signs, so they disagree by 1.15e-6; at 1e-11 by 6.0e-8
    assert_c_matches_reference(sliding, t_end=1.0, dt=0.005, tolerances=dict(TIGHT, rtol=1e-11, atol=1e-13))


# =======================================================================================
# Node on a fixed surface: contact, cone from both sides, ellipse geometry
# =======================================================================================

FIXED = f"""fingerbg 1
import "{NODE_LIB}"
param Fx = 0 [N]
param Fy = -1 [N]
Se pull_x(e = Fx)
Se pull_y(e = Fy)
Node node(g = 0)
Sf gx(f = 0)
Sf gy(f = 0)
Sf gw(f = 0)
pull_x -> node.px
pull_y -> node.py
node.bx -> gx
node.by -> gy
node.bw -> gw
"""


@pytest.fixture(scope="module")
def fixed():
    return fb.compile(FIXED)


def test_no_reaction_off_the_surface_and_penetration_bounded(fixed):
    """A node released 0.1 mm above the top of a fixed cylinder (R = 10 mm) and pulled down by 1 N."""
    F, k, c, m, R, h = 1.0, 1e5, 10.0, 1e-4, 0.01, 1e-4
    r = fixed.simulate(t_end=0.02, dt=2e-6, params={"node.y0": R + h}, **TIGHT)
    pen, N = r["node.penetration"], r["node.N"]
    off = pen < 0
    assert off.sum() > 50 and (~off).sum() > 100
    np.testing.assert_array_equal(N[off], 0.0)  # exactly zero off the surface (exact switching)
    assert np.all(N[~off] > 0)
    # the contact switches on (surface k delta = 0) after the free fall of the gap h
    (contact,) = [e for e in r.events if e.direction > 0 and "delta@signal*node.k > 0" in e.description]
    # (to the position error of the run, ~1e-11 m in 1.4e-4 s at 1.4 m/s: 1e-7 of the time)
    assert contact.t == pytest.approx(math.sqrt(2 * h * m / F), rel=1e-6)
    # The impact, in closed form: m d'' + c d' + k d = F from d = 0, d' = v_i (overdamped here:
    # c = 10 > 2 sqrt(k m) = 6.3, so it stays in contact).
    v_i, t_c = math.sqrt(2 * F * h / m), contact.t
    s1, s2 = np.roots([m, c, k])
    A = np.linalg.solve([[1, 1], [s1, s2]], [-F / k, v_i])
    tc = r.t[r.t >= t_c] - t_c
    closed = F / k + A[0] * np.exp(s1 * tc) + A[1] * np.exp(s2 * tc)
    assert np.max(np.abs(pen[r.t >= t_c] - closed)) < 1e-6 * F / k
    # the node never penetrates more than the energy allows (damping only removes energy),
    # 1/2 k d^2 <= F (h + d), and comes to rest at d = F/k (N = F)
    bound = F / k + math.sqrt((F / k) ** 2 + 2 * F * h / k)
    assert F / k < pen.max() < bound
    assert pen[-1] == pytest.approx(F / k, rel=1e-9) and N[-1] == pytest.approx(F, rel=1e-9)
    # pressed from a 1 nm gap (no impact to speak of) the overdamped contact does not overshoot F/k
    r = fixed.simulate(t_end=0.01, dt=1e-5, params={"node.y0": R + 1e-9}, **TIGHT)
    assert r["node.penetration"].max() <= F / k * (1 + 1e-6)
    assert r["node.penetration"][-1] == pytest.approx(F / k, rel=1e-9)


def test_friction_cone_from_both_sides_on_a_convex_surface(fixed):
    """On top of a cylinder, a pull of fixed direction tilted by alpha from the inward normal:
    inside the cone (tan alpha < mu) the node holds (up to the presliding of the bristle, a few
    xs); outside it slides off (a pull of fixed direction on a convex surface is unstable) and
    leaves the surface, where the reaction is exactly zero."""
    F, k, mu, R, xs = 1.0, 1e5, 0.3, 0.01, 1e-5
    results = {}
    for factor in (0.8, 1.2):
        alpha = factor * math.atan(mu)
        params = {"Fx": F * math.sin(alpha), "Fy": -F * math.cos(alpha), "node.mu": mu,
                  "node.y0": R - F * math.cos(alpha) / k}
        results[factor] = fixed.simulate(t_end=0.05, dt=1e-4, params=params, **TIGHT)
    hold = results[0.8]
    # presliding: the bristle state w builds up as w = 1 - exp(-s/xs), so holding the ratio
    # w = tan(alpha)/mu = 0.79 needs s = -xs ln(1 - w) = 1.6 xs of tangential travel
    w = math.tan(0.8 * math.atan(mu)) / mu
    travel = np.hypot(hold["node.x"] - hold["node.x"][0], hold["node.y"] - hold["node.y"][0])
    assert travel.max() < -xs * math.log(1 - w) * 1.05
    # at rest the friction carries the pull's tangential part at the node's final place (the
    # 16 um of presliding turned the normal by 1.6 mrad): |T|/N = mu |w| = tan(angle(pull, -n))
    phi = math.atan2(hold["node.y"][-1], hold["node.x"][-1])
    angle = 0.8 * math.atan(mu) + (math.pi / 2 - phi)
    assert abs(hold["node.bristle"][-1]) == pytest.approx(math.tan(angle) / mu, rel=1e-6)
    assert hold["node.N"][-1] == pytest.approx(F * math.cos(angle), rel=1e-9)
    assert abs(hold["node.T"][-1]) == pytest.approx(F * math.sin(angle), rel=1e-6)
    slide = results[1.2]
    assert slide["node.x"][-1] > R  # gone past the side of the cylinder
    off = slide["node.penetration"] < 0
    assert off[-1] and off.sum() > 50
    np.testing.assert_array_equal(slide["node.N"][off], 0.0)
    np.testing.assert_array_equal(slide["node.T"][off], 0.0)


def test_ellipse_normal_and_penetration(fixed):
    """A node pushed onto a fixed ellipse (Ra = 20 mm, Rb = 10 mm) at a generic point, along the
    ellipse's normal there, rests where it was put.  The model's normal is the direction of the
    gradient of the implicit function s = sqrt(u^2/Ra^2 + v^2/Rb^2) at the node and its
    penetration the first-order distance (1 - s) s/|grad s^2/2|; checked here against the exact
    geometry: the gradient direction, and the exact distance to the ellipse (minimised over the
    curve), which the first-order distance matches to O(delta^2 kappa) <= 2e-8 m (0.2 %)."""
    from scipy.optimize import minimize_scalar
    F, k, Ra, Rb, u = 1.0, 1e5, 0.02, 0.01, 0.6
    P = np.array([Ra * math.cos(u), Rb * math.sin(u)])
    n = np.array([math.cos(u) / Ra, math.sin(u) / Rb])
    n /= np.linalg.norm(n)
    start = P - n * F / k
    params = {"Fx": -F * n[0], "Fy": -F * n[1], "node.Ra": Ra, "node.Rb": Rb, "node.mu": 0.3,
              "node.x0": start[0], "node.y0": start[1]}
    r = fixed.simulate(t_end=0.01, dt=1e-4, params=params, **TIGHT)
    rest = np.array([r["node.x"][-1], r["node.y"][-1]])
    grad = np.array([rest[0] / Ra**2, rest[1] / Rb**2])
    grad /= np.linalg.norm(grad)
    np.testing.assert_allclose([r["node.normal_x"][-1], r["node.normal_y"][-1]], grad, rtol=0, atol=1e-12)
    # the gradient direction inside the surface is not quite the normal at P (the level sets of s
    # are scaled copies of the ellipse, not parallel curves): ~0.5 mrad here, held by friction
    tilt = math.asin(abs(n[0] * grad[1] - n[1] * grad[0]))
    assert 1e-4 < tilt < F / k * Ra / Rb**2
    assert r["node.N"][-1] == pytest.approx(F * math.cos(tilt), rel=1e-9)
    assert abs(r["node.T"][-1]) == pytest.approx(F * math.sin(tilt), rel=1e-6)
    # it stays where it was put, but for the presliding -xs ln(1 - w) that holding w = tan(tilt)/mu
    # takes (~2e-8 m)
    w = math.tan(tilt) / 0.3
    assert np.linalg.norm(rest - start) < -1e-5 * math.log(1 - w) * 1.1
    exact = minimize_scalar(lambda th: math.hypot(rest[0] - Ra * math.cos(th), rest[1] - Rb * math.sin(th)),
                            bounds=(u - 0.01, u + 0.01), method="bounded", options={"xatol": 1e-12}).fun
    assert r["node.penetration"][-1] == pytest.approx(exact, abs=2 * (F / k) ** 2 * Ra / Rb**2)
    assert r["node.penetration"][-1] == pytest.approx(F * math.cos(tilt) / k, rel=1e-9)


# =======================================================================================
# Node on a movable bone: the reaction acts back, equal and opposite
# =======================================================================================

BONE = f"""fingerbg 1
import "{NODE_LIB}"
import "{BODY_LIB}"
param th0 = 0.3
param nx0 = 0 [m]
param ny0 = 0 [m]
param Fx = 0.3 [N]
param Fy = -1.0 [N]
Body b(m = 0.02, J = 2e-6, g = 0, theta0 = th0)
Node node(g = 0, x0 = nx0, y0 = ny0, ox0 = b.x0, oy0 = b.y0, th0 = b.theta0, cx = 0.003, cy = -0.002,
          Ra = 0.012, Rb = 0.008, mu = 0.3)
Se pull_x(e = Fx)
Se pull_y(e = Fy)
pull_x -> node.px
pull_y -> node.py
node.bx -> b.vx
node.by -> b.vy
node.bw -> b.w
state L_ext = 0
der(L_ext) = node.r_x*Fy - node.r_y*Fx
output P_x = b.p_x.p + node.mx.p
output P_y = b.p_y.p + node.my.p
output L = b.h_z.p + b.r_x*b.p_y.p - b.r_y*b.p_x.p + node.r_x*node.my.p - node.r_y*node.mx.p
"""


def test_reaction_on_a_movable_bone_is_equal_and_opposite():
    model = fb.compile(BONE)
    th0, cx, cy, Ra, Rb, u, gap = 0.3, 0.003, -0.002, 0.012, 0.008, 1.2, 2e-6
    rot = np.array([[math.cos(th0), -math.sin(th0)], [math.sin(th0), math.cos(th0)]])
    n_body = np.array([math.cos(u) / Ra, math.sin(u) / Rb])
    start = rot @ (np.array([cx, cy]) + np.array([Ra * math.cos(u), Rb * math.sin(u)])
                   + gap * n_body / np.linalg.norm(n_body))
    r = model.simulate(t_end=0.05, dt=1e-4, params={"nx0": start[0], "ny0": start[1]}, **TIGHT)
    assert r["node.N"].max() > 0.5 and len(r.events) >= 1  # it hits the bone and presses on it
    assert r["b.omega"][-1] != 0 and abs(r["b.r_x"][-1]) > 1e-4  # the bone moves and turns
    # Newton's third law through the ports: the total momentum changes only by the pull...
    Fx, Fy = 0.3, -1.0
    scale = math.hypot(Fx, Fy) * r.t[-1]
    assert np.max(np.abs(r["P_x"] - Fx * r.t)) < 1e-9 * scale
    assert np.max(np.abs(r["P_y"] - Fy * r.t)) < 1e-9 * scale
    # ... and the angular momentum about the origin only by the pull's moment: the contact force
    # and the torque reduced to the body's centre are consistent (tau = rho x F on the body)
    L_scale = np.max(np.abs(r["L_ext"]))
    assert L_scale > 1e-5
    assert np.max(np.abs(r["L"] - r["L_ext"])) < 1e-7 * L_scale
    np.testing.assert_allclose(r["node.tau"], (r["node.x"] - r["node.o_x"]) * r["node.Fy"]
                               - (r["node.y"] - r["node.o_y"]) * r["node.Fx"], rtol=0, atol=1e-12)
    # the node's copies of the bone's position and angle follow the bone
    for mine, body in (("node.o_x", "b.r_x"), ("node.o_y", "b.r_y"), ("node.theta", "b.theta")):
        np.testing.assert_allclose(r[mine], r[body], rtol=0, atol=1e-9)


# =======================================================================================
# Muscle: Haeufle et al. 2014, written out independently
# =======================================================================================

HAEUFLE = dict(Fmax=1420.0, l_opt=0.092, dW_des=0.35, dW_asc=0.35, nu_des=1.5, nu_asc=3.0, A_rel0=0.25,
               B_rel0=2.25, S_ecc=2.0, F_ecc=1.5, L_PEE0=0.9, nu_PEE=2.5, F_PEE=2.0, D_SE=0.3, R_SE=0.01,
               l_SEE0=0.172, dU_nll=0.0425, dU_l=0.017, dF_SEE0=568.0)


def f_isom(l_CE, P=HAEUFLE):
    x = l_CE / P["l_opt"] - 1
    width, nu = (P["dW_des"], P["nu_des"]) if x >= 0 else (P["dW_asc"], P["nu_asc"])
    return math.exp(-(abs(x) / width) ** nu)


def f_pee(l_CE, P=HAEUFLE):
    slack = P["L_PEE0"] * P["l_opt"]
    K = P["F_PEE"] * P["Fmax"] / (P["l_opt"] * (P["dW_des"] + 1 - P["L_PEE0"])) ** P["nu_PEE"]
    return K * (l_CE - slack) ** P["nu_PEE"] if l_CE > slack else 0.0


def f_see(l_SEE, P=HAEUFLE):
    l0, nu = P["l_SEE0"], P["dU_nll"] / P["dU_l"]
    l_nll = (1 + P["dU_nll"]) * l0
    if l_SEE >= l_nll:
        return P["dF_SEE0"] + P["dF_SEE0"] / (P["dU_l"] * l0) * (l_SEE - l_nll)
    if l_SEE > l0:
        return P["dF_SEE0"] / (P["dU_nll"] * l0) ** nu * (l_SEE - l0) ** nu
    return 0.0


def haeufle(l_CE, l_SEE, v_MTU, q, P=HAEUFLE):
    """dl_CE/dt and the forces of the 4-element model, by the paper's procedure."""
    Fmax, l_opt, R = P["Fmax"], P["l_opt"], P["R_SE"]
    Fi, Fp, Fs = f_isom(l_CE, P), f_pee(l_CE, P), f_see(l_SEE, P)
    d_max = P["D_SE"] * Fmax * P["A_rel0"] / (l_opt * P["B_rel0"])
    A = P["A_rel0"] * (1 + 3 * q) / 4 * (1.0 if l_CE < l_opt else Fi)
    B = P["B_rel0"] * (3 + 4 * q) / 7

    def root(A, B, sign):
        D0 = l_opt * B * d_max * (R + (1 - R) * (q * Fi + Fp / Fmax))
        C2 = d_max * (R - (A - Fp / Fmax) * (1 - R))
        C1 = -C2 * v_MTU - D0 - Fs + Fp - Fmax * A
        C0 = D0 * v_MTU + l_opt * B * (Fs - Fp - Fmax * q * Fi)
        disc = C1 * C1 - 4 * C2 * C0
        return 0.0 if disc < 0 else (-C1 + sign * math.sqrt(disc)) / (2 * C2)

    v = root(A, B, -1)
    if v > 0:  # eccentric: the other asymptotes of the hyperbola
        B = q * Fi * (1 - P["F_ecc"]) / (q * Fi + A) * B / P["S_ecc"]
        A = -P["F_ecc"] * q * Fi
        v = root(A, B, +1)
    F_CE = Fmax * ((q * Fi + A) / (1 - v / (l_opt * B)) - A)
    F_SDE = d_max * ((1 - R) * (F_CE + Fp) / Fmax + R) * (v_MTU - v)
    return v, {"F_isom": Fi, "F_PEE": Fp, "F_SEE": Fs, "F_CE": F_CE, "F_SDE": F_SDE, "F": Fs + F_SDE}


def hill(v, l_CE, q, P=HAEUFLE):
    """The CE force of the Hill hyperbola at CE velocity v (concentric or eccentric branch)."""
    Fi, l_opt = f_isom(l_CE, P), P["l_opt"]
    A = P["A_rel0"] * (1 + 3 * q) / 4 * (1.0 if l_CE < l_opt else Fi)
    B = P["B_rel0"] * (3 + 4 * q) / 7
    if v > 0:
        B = q * Fi * (1 - P["F_ecc"]) / (q * Fi + A) * B / P["S_ecc"]
        A = -P["F_ecc"] * q * Fi
    return P["Fmax"] * ((q * Fi + A) / (1 - v / (l_opt * B)) - A)


def activation(t, a_min, a_max, t_on, t_rise, t_off, t_fall):
    return a_min + (a_max - a_min) * (np.clip((t - t_on) / t_rise, 0, 1) - np.clip((t - t_off) / t_fall, 0, 1))


def integrate_haeufle(times, l_CE0, l_MTU0, v_MTU, act, corners=()):
    """l_CE(t) of the MTU with l_MTU = l_MTU0 + v_MTU t, by scipy (DOP853 with its dense output),
    restarted at the activation's corners."""
    def rate(t, y):
        return [haeufle(y[0], l_MTU0 + v_MTU * t - y[0], v_MTU, float(act(t)))[0]]

    cuts = sorted({float(times[0]), *[c for c in corners if times[0] < c < times[-1]], float(times[-1])})
    values, y = np.empty(len(times)), l_CE0
    for a, b in zip(cuts[:-1], cuts[1:]):
        s = solve_ivp(rate, (a, b), [y], method="DOP853", dense_output=True, rtol=1e-12, atol=1e-15,
                      first_step=1e-6, max_step=2e-3)
        inside = (times >= a) & (times <= b)
        values[inside] = s.sol(times[inside])[0]
        y = s.y[0, -1]
    return values


MTU_MODEL = f"""fingerbg 1
import "{MUSCLE_LIB}"
param v_b = 0 [m/s]
MTU m()
Sf origin(f = 0)
Sf insertion(f = -v_b)   # the bond points into the source: its f is minus the end's velocity
m.a -> origin
m.b -> insertion
"""


@pytest.fixture(scope="module")
def mtu():
    return fb.compile(MTU_MODEL)


def see_length(F, P=HAEUFLE):
    return brentq(lambda length: f_see(length, P) - F, P["l_SEE0"], 2 * P["l_SEE0"], xtol=1e-15)


def test_isometric_force_at_full_activation_and_optimal_length(mtu):
    """Held at the length where the fully active CE sits at l_opt: the tension tends to
    Fmax F_isom(l_opt) + F_PEE(l_opt) = 1420 + 66.1 N, i.e. Fmax plus the parallel elastic
    element's share (6.6 % for Haeufle's PEE); the SEE carries it all, the SDE nothing."""
    P = HAEUFLE
    F_iso = P["Fmax"] + f_pee(P["l_opt"])
    assert F_iso == pytest.approx(1486.1, abs=0.1)
    l_MTU = P["l_opt"] + see_length(F_iso)
    l_CE0 = P["l_opt"] + 0.003  # start off the equilibrium: it relaxes (tau ~ 45 ms)
    params = {"m.a_min": 1.0, "m.a_max": 1.0}
    r = mtu.simulate(t_end=0.8, dt=0.01, params=params, initial={"m.pee.q": l_CE0, "m.see.q": l_MTU - l_CE0},
                     **TIGHT)
    assert r["m.l_CE"][-1] == pytest.approx(P["l_opt"], rel=1e-8)
    assert r["m.F"][-1] == pytest.approx(F_iso, rel=1e-7)
    assert r["m.F_CE"][-1] == pytest.approx(P["Fmax"], rel=1e-7)
    assert r["m.F_PEE"][-1] == pytest.approx(f_pee(P["l_opt"]), rel=1e-6)
    assert abs(r["m.F_SDE"][-1]) < 1e-6
    np.testing.assert_allclose(r["m.l_MTU"], l_MTU, rtol=0, atol=1e-12)  # both ends are held
    # the whole relaxation agrees with Haeufle's procedure integrated independently
    l_CE = integrate_haeufle(r.t, l_CE0, l_MTU, 0.0, lambda t: 1.0)
    assert np.max(np.abs(r["m.l_CE"] - l_CE)) < 1e-9
    F = [haeufle(lc, l_MTU - lc, 0.0, 1.0)[1]["F"] for lc in l_CE]
    assert np.max(np.abs(r["m.F"] - F)) < 1e-6 * F_iso


def test_force_velocity_lower_when_shortening_higher_when_lengthening(mtu):
    """From the isometric state at l_opt the insertion moves at constant speed.  After 20 ms the
    tension is below the isometric one when shortening, above it when lengthening; the CE force
    follows the Hill hyperbola at the CE velocity (concentric or eccentric branch) and stays
    below the eccentric asymptote F_ecc Fmax F_isom."""
    P = HAEUFLE
    F_iso = P["Fmax"] + f_pee(P["l_opt"])
    l_SEE = see_length(F_iso)
    params = {"m.a_min": 1.0, "m.a_max": 1.0, "m.l_CE0": P["l_opt"] * (1 + 1e-4), "m.l_SEE_init": l_SEE}
    tension = {}
    for v in (-0.1, -0.02, 0.02, 0.1):
        r = mtu.simulate(t_end=0.02, dt=5e-4, params={**params, "v_b": v}, **TIGHT)
        tension[v] = r["m.F"][-1]
        # the closed-form root satisfies the force balance, and F_CE is the hyperbola at v_CE
        assert np.max(np.abs(r["m.balance"])) < 1e-9 * P["Fmax"]
        hyperbola = [hill(vc, lc, 1.0) for vc, lc in zip(r["m.v_CE"], r["m.l_CE"])]
        assert np.max(np.abs(r["m.F_CE"] - hyperbola)) < 1e-9 * P["Fmax"]
        assert np.all(np.sign(r["m.v_CE"][5:]) == np.sign(v))  # the CE follows the imposed motion
        assert np.all(r["m.F_CE"] < P["F_ecc"] * P["Fmax"] * r["m.Fisom"])
        # and the run agrees with Haeufle's procedure integrated independently
        l_CE = integrate_haeufle(r.t, params["m.l_CE0"], params["m.l_CE0"] + l_SEE, v, lambda t: 1.0)
        assert np.max(np.abs(r["m.l_CE"] - l_CE)) < 1e-9
    assert tension[-0.1] < tension[-0.02] < F_iso < tension[0.02] < tension[0.1]
    assert tension[-0.1] < 0.8 * F_iso and tension[0.1] > 1.1 * F_iso
    # the eccentric side is steeper near v = 0 (S_ecc = 2): compare the slopes of the hyperbola
    h = 1e-6
    con = (hill(0.0, P["l_opt"], 1.0) - hill(-h, P["l_opt"], 1.0)) / h
    ecc = (hill(h, P["l_opt"], 1.0) - hill(0.0, P["l_opt"], 1.0)) / h
    assert ecc / con == pytest.approx(P["S_ecc"], rel=1e-4)


@pytest.fixture(scope="module")
def twitch():
    return fb.compile(EXAMPLES / "muscle_twitch.bg")


def test_twitch_rises_and_falls(twitch):
    p = twitch.defaults
    r = twitch.simulate(t_end=1.0, dt=1e-3, **TIGHT)
    t, F = r.t, r["F"]
    t_on, t_off = p["t_on"], p["t_on"] + p["t_pulse"]
    assert F.max() > 10 * F[0]  # ~600 N from ~50 N
    i_peak = np.argmax(F)
    assert t_on < t[i_peak] <= t_off + 0.002  # peak at the end of the pulse (it never saturates)
    rising = (t > t_on + 0.006) & (t < t_off)
    assert np.all(np.diff(F[rising]) > 0)
    falling = (t > t_off + p["muscle.t_fall"] + 0.002) & (t < 0.3)
    assert np.all(np.diff(F[falling]) < 0)
    # back to rest: the isometric equilibrium at the rest activation a_min, where the SEE carries
    # the PEE force plus a_min Fmax F_isom (5 N more than at the start, which had the PEE's only:
    # 7 N of CE force, less what the PEE loses as the CE shortens to make room for it)
    P = dict(HAEUFLE)
    l_MTU = r["l_CE"][0] + r["muscle.l_SEE"][0]
    l_rest = brentq(lambda x: f_see(l_MTU - x) - f_pee(x) - p["a_min"] * P["Fmax"] * f_isom(x), 0.08, 0.092)
    assert F[-1] == pytest.approx(f_see(l_MTU - l_rest), rel=1e-5)
    assert 0 < F[-1] - F[0] < p["a_min"] * P["Fmax"]
    # against Haeufle's procedure integrated independently (same ODE: to the solvers' error)

    def act(s):
        return activation(s, p["a_min"], p["a_max"], t_on, p["muscle.t_rise"], t_off, p["muscle.t_fall"])

    corners = (t_on, t_on + p["muscle.t_rise"], t_off, t_off + p["muscle.t_fall"])
    l_CE = integrate_haeufle(t, r["l_CE"][0], l_MTU, 0.0, act, corners)
    assert np.max(np.abs(r["l_CE"] - l_CE)) < 1e-9
    F_ref = np.array([haeufle(lc, l_MTU - lc, 0.0, float(act(s)), P)[1]["F"] for lc, s in zip(l_CE, t)])
    assert np.max(np.abs(F - F_ref)) < 1e-6 * F.max()


def test_twitch_example_c_matches_reference(twitch):
    # (events after 0.5 s are the CE velocity changing sign at round-off level as the unit comes to
    # rest: their times depend on the integrator)
    assert_c_matches_reference(twitch, t_end=1.0, dt=0.005, events_until=0.5)


# =======================================================================================
# Passive tendon
# =======================================================================================

TENDON = f"""fingerbg 1
import "{MUSCLE_LIB}"
param v_b = 0.02 [m/s]
Tendon tnd(l0 = 0.171)
Sf origin(f = 0)
Sf insertion(f = -v_b)   # the bond points into the source: its f is minus the end's velocity
tnd.a -> origin
tnd.b -> insertion
state W = 0
der(W) = -tnd.jF.e*v_b
"""


def test_passive_tendon_toe_region_and_damping():
    model = fb.compile(TENDON)
    v, l0, v_d = 0.02, 0.171, 2.76
    r = model.simulate(t_end=1.0, dt=1e-3, **TIGHT)
    length = l0 + v * r.t
    np.testing.assert_allclose(r["tnd.l"], length, rtol=0, atol=1e-12)
    F_el = np.array([f_see(x) for x in length])  # Haeufle's SEE law: slack, toe, linear
    assert np.all(r["tnd.F"][length < 0.172] == 0.0)  # slack: no force
    np.testing.assert_allclose(r["tnd.F_el"], F_el, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(r["tnd.F"], F_el * (1 + v / v_d), rtol=1e-9, atol=1e-9)
    assert r["tnd.F"][-1] > 568  # into the linear region
    # the work done on it is the elastic energy plus what the damper dissipated
    dissipated = np.concatenate([[0], np.cumsum((r["tnd.P_diss"][1:] + r["tnd.P_diss"][:-1]) / 2 * np.diff(r.t))])
    assert np.max(np.abs(r["W"] - r["tnd.E"] - dissipated)) < 1e-5 * r["W"][-1]


# =======================================================================================
# Compiler and runtime bugs met while writing these libraries (see the report)
# =======================================================================================

def _spring(law, q0, extra=""):
    return f"""fingerbg 1
param nu = 1.5
param w = 0.35
{extra}Se drive(e = 1)
C s(e = {law}, q0 = {q0})
R r(resistance = 1)
1 v
drive -> v -> s, r
"""


def test_power_of_a_quotient_with_parameter_exponent_compiles():
    a = fb.compile(_spring("(max(q, 0)/w)^nu", 0.1)).simulate(t_end=1, dt=0.1)
    b = fb.compile(_spring("max(q, 0)^1.5/0.35^1.5", 0.1)).simulate(t_end=1, dt=0.1)
    np.testing.assert_allclose(a["s.q"], b["s.q"], rtol=1e-6)


def test_parameter_exponent_at_zero_base():
    # (was a bug: sympy's d(u^nu)/du = nu*u^nu/u is 0/0 at u = 0; jacobian.partial differentiates to nu*u^(nu-1))
    # q = 0 is an equilibrium: the drive (1) balances exp(-0) = 1; the run should just stay there
    r = fb.compile(_spring("exp(-max(q, 0)^nu)", 0)).simulate(t_end=1, dt=0.1)
    np.testing.assert_array_equal(r["s.q"], 0.0)


def test_bug_nested_min_max_builds():
    model = fb.compile("fingerbg 1\nSe drive(e = min(max(t - 0.2, 0), 0.5))\nI m(mass = 1)\n1 v\ndrive -> v -> m\n")
    r = model.simulate(t_end=1, dt=0.5, rtol=1e-10, atol=1e-12)
    assert r["m.p"][-1] == pytest.approx(0.5**2 / 2 + 0.5 * 0.3, rel=1e-8)


PUSH = """fingerbg 1
Se push(e = if(t > 0.5, 1, 0))
I m(mass = 1, p0 = 0)
R r(e = if(f > 0, 2, 1)*f)
1 v
push -> v -> m
v -> r
"""


def test_bug_leaving_a_surface_after_a_restart():
    r = fb.compile(PUSH).simulate(t_end=10, dt=0.5, rtol=1e-10, atol=1e-12)
    assert r["m.p"][-1] == pytest.approx(0.5, rel=1e-4)


def test_node_starting_exactly_on_the_surface(fixed):
    # (was a bug: a one-step probe saw no motion at rest; the runtime now probes two Euler steps)
    r = fixed.simulate(t_end=0.01, dt=1e-4, params={"node.y0": 0.01}, **TIGHT)
    assert r["node.penetration"][-1] == pytest.approx(1e-5, rel=1e-6)


STEP_AT_START = "fingerbg 1\nSe drive(e = if(t > 0, 1, 0))\nI m(mass = 1)\n1 v\ndrive -> v -> m\n"


def test_c_path_takes_the_side_a_time_switch_moves_to():
    r = fb.compile(STEP_AT_START).simulate(t_end=1, dt=0.5, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(r["m.p"], [0, 0.5, 1.0], atol=1e-9)


def test_reference_cvode_start_on_a_time_switch():
    # (was a bug: the reference kept the live condition's mode at t0; it now settles like the C path)
    r = fb.compile(STEP_AT_START).reference("cvode").simulate(t_end=1, dt=0.5, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(r["m.p"], [0, 0.5, 1.0], atol=1e-9)


def test_reference_scipy_at_rest_on_a_surface():
    # (was a bug: scipy counts g = 0 -> 0 as a crossing; the events are offset by 1e-12 now)
    ref = fb.compile(PUSH).reference("scipy")
    segment, count = ref._scipy, [0]

    def guarded(*args):
        count[0] += 1
        if count[0] > 1000:
            raise RuntimeError("more than 1000 segments: the scipy reference loops")
        return segment(*args)

    ref._scipy = guarded
    r = ref.simulate(t_end=10, dt=0.5, rtol=1e-10, atol=1e-12)
    assert r["m.p"][-1] == pytest.approx(0.5, rel=1e-4)
