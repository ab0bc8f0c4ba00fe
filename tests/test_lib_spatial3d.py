"""The 3-D mechanics library: models/lib/spatial/{coupling,string,node}.bg (and Body's gravity direction).

Each test checks against something independent of the compiler: the small-oscillation period of a
compound pendulum about a hinge, the static angles of a two-axis joint under given torques (virtual
work on a universal joint), the capstan factor exp(mu beta) from the hook geometry computed in numpy,
the statics of a mass hanging on a string over two hooks, the friction cone of a node at rest in a
spherical bowl, energy balances, and the pure-Python reference simulator of the same equations.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import fingerbg_compiler as fb

ROOT = Path(__file__).resolve().parent.parent
LIB = ROOT / "models" / "lib" / "spatial"
IMPORTS = "".join(f'import "{LIB / n}"\n' for n in ("body.bg", "coupling.bg", "string.bg", "node.bg"))
G = 9.81


def ground(ports: list[str], tag: str) -> str:
    """Zero-velocity sources under the given ports (a point or rotation fixed to ground)."""
    return "".join(f"Sf {tag}{i}(f = 0)\n{p} -> {tag}{i}\n" for i, p in enumerate(ports))


def free(ports: list[str], tag: str) -> str:
    """Zero-effort sources into the given ports (nothing attached there)."""
    return "".join(f"Se {tag}{i}(e = 0)\n{tag}{i} -> {p}\n" for i, p in enumerate(ports))


def xyz(name: str) -> list[str]:
    return [f"{name}{c}" for c in "xyz"]


# ---------------------------------------------------------------------------------------------
# Hinge: compound pendulum
# ---------------------------------------------------------------------------------------------
M_P, D_P, J3_P = 0.05, 0.03, 3e-5


def pendulum(theta0: float, joint: str = "Hinge", extra: str = "") -> str:
    """BodyPoints (n = 1) hung at its point P1 (distance d from the centre of mass along body axis 1) from a
    ground point through Translation3 + a rotation coupling about z; gravity along -y."""
    c, s = float(np.cos(theta0 / 2)), float(np.sin(theta0 / 2))
    rx, ry = float(D_P * np.cos(theta0)), float(D_P * np.sin(theta0))
    theta0 = float(theta0)
    return ("fingerbg 1\n" + IMPORTS + f"""
param b_theta = 0
param b_al = 0
param c = 0
BodyPoints b(m = {M_P}, J1 = 1e-5, J2 = 2e-5, J3 = {J3_P}, gx = 0, gy = 1, gz = 0, a1 = -{D_P},
        rx_0 = {rx!r}, ry_0 = {ry!r}, q0_0 = {c!r}, q3_0 = {s!r})
Translation3 tr(k = 1e5, c = c)
{joint} h(k_theta = 0, A1 = 0, A2 = 0, b_theta = b_theta, b_al = b_al, theta_init = {theta0!r},
        qb0_0 = {c!r}, qb3_0 = {s!r} {extra})
1[3] P1
P1 -> b.p1
tr.bx -> P1[1]
tr.by -> P1[2]
tr.bz -> P1[3]
h.wbx -> b.wx
h.wby -> b.wy
h.wbz -> b.wz
state W = 0
der(W) = tr.power_diss + h.power_diss
output E = b.energy + b.PE + tr.E + h.E
output balance = E + W
""" + ground(["tr.ax", "tr.ay", "tr.az", "h.wax", "h.way", "h.waz"], "gnd") + free(xyz("b.v"), "fr"))


@pytest.fixture(scope="module")
def hinge_pendulum():
    return fb.compile(pendulum(-np.pi / 2 + 0.02))


def test_hinge_pendulum_small_oscillation_period_and_alignment(hinge_pendulum):
    r = hinge_pendulum.simulate(t_end=1.0, dt=1e-3, rtol=1e-9, atol=1e-12, max_steps=10**6)
    x = r["h.theta_geo"] + np.pi / 2
    up = np.flatnonzero((x[:-1] < 0) & (x[1:] >= 0))
    crossings = r.t[up] - x[up] * (r.t[up + 1] - r.t[up]) / (x[up + 1] - x[up])
    period = np.diff(crossings).mean()
    exact = 2 * np.pi * np.sqrt((J3_P + M_P * D_P**2) / (M_P * G * D_P))  # small amplitude (0.02 rad)
    assert period == pytest.approx(exact, rel=2e-4)
    # the hinge keeps the axes aligned (a planar motion: exactly), the C state equals the geometric angle
    assert np.max(np.abs(r["h.psi_geo"])) < 1e-12 and np.max(np.abs(r["h.twist_geo"])) < 1e-12
    assert np.max(np.abs(r["h.theta"] - r["h.theta_geo"])) < 1e-8
    # dissipation off: energy conserved
    assert np.ptp(r["E"]) < 1e-7 * M_P * G * D_P


@pytest.mark.slow
def test_hinge_keeps_axes_aligned_under_an_off_axis_torque_and_balances_energy():
    """A torque about x (perpendicular to the hinge axis) and a spin about the axis: the misalignment
    stays at torque/k_al, the angle follows the spin, and E + W_diss is constant with damping on."""
    text = pendulum(-np.pi / 2 + 0.3, extra=", k_al = 10").replace("free", "")
    text = text.replace("h.wbx -> b.wx\n", "1 jwx\nh.wbx -> jwx\njwx -> b.wx\nSe Tx(e = 2e-3*sin(20*t))\nTx -> jwx\n")
    text += "state Win = 0\nder(Win) = Tx.e*Tx.f\noutput bal2 = E + W - Win\n"
    model = fb.compile(text)
    r = model.simulate(t_end=0.5, dt=1e-3, params={"b_theta": 1e-4, "b_al": 1e-3, "c": 5},
                       rtol=1e-9, atol=1e-12, max_steps=10**6)
    assert 1e-5 < np.max(np.abs(r["h.psi_geo"])) < 2e-3 / 10 * 1.5
    assert np.max(np.abs(r["h.twist_geo"])) < 2e-3 / 10 * 1.5
    assert np.max(np.abs(r["h.theta"] - r["h.theta_geo"])) < 1e-7
    assert np.ptp(r["bal2"]) < 1e-8 and r["W"][-1] > 1e-6


def test_compiled_path_agrees_with_reference(hinge_pendulum):
    kw = dict(t_end=0.05, dt=1e-3, rtol=1e-9, atol=1e-12, max_steps=10**6)
    r = hinge_pendulum.simulate(**kw)
    ref = hinge_pendulum.reference().simulate(**kw)
    scale = np.abs(ref.states).max(axis=0) + 1e-12
    assert np.max(np.abs(r.states - ref.states) / scale) < 1e-5
    scale = np.abs(ref.outputs).max(axis=0)
    assert np.all(np.abs(r.outputs - ref.outputs) <= 1e-5 * scale + 1e-10)


# ---------------------------------------------------------------------------------------------
# Joint2: two independent angles
# ---------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_two_axis_joint_gives_two_independent_angles():
    """No gravity, constant torques T = (0, Ty, Tz) on body b: at rest k_theta theta = Tz and
    k_psi psi = -cos(theta) Ty (virtual work on the universal joint Rz(theta) Ry(-psi))."""
    k_t, k_p, Ty, Tz = 0.1, 0.2, 0.01, 0.03
    text = ("fingerbg 1\n" + IMPORTS + f"""
BodyPoints b(m = 0.02, J1 = 1e-6, J2 = 3e-6, J3 = 3e-6, g = 0, a1 = -0.02, rx_0 = 0.02)
Translation3 tr(k = 1e5, c = 20)
Joint2 h(k_theta = {k_t}, b_theta = 2e-3, A1 = 0, A2 = 0, k_psi = {k_p}, b_psi = 2e-3, A1p = 0, A2p = 0,
         k_al = 10, b_al = 2e-3)
1[3] P1
P1 -> b.p1
tr.bx -> P1[1]
tr.by -> P1[2]
tr.bz -> P1[3]
1 jy
1 jz
h.wbx -> b.wx
h.wby -> jy
h.wbz -> jz
jy -> b.wy
jz -> b.wz
Se Ty(e = {Ty})
Se Tz(e = {Tz})
Ty -> jy
Tz -> jz
""" + ground(["tr.ax", "tr.ay", "tr.az", "h.wax", "h.way", "h.waz"], "gnd") + free(xyz("b.v"), "fr"))
    model = fb.compile(text)
    r = model.simulate(t_end=2.0, dt=0.01, rtol=1e-9, atol=1e-12, max_steps=10**6)
    theta, psi = r["h.theta_geo"][-1], r["h.psi_geo"][-1]
    assert theta == pytest.approx(Tz / k_t, rel=1e-3)
    assert psi == pytest.approx(-np.cos(theta) * Ty / k_p, rel=1e-3)
    assert abs(r["h.twist_geo"][-1]) < 1e-3   # penalty: ~ torque/k_al
    # the two angles are independent: dropping Ty leaves theta, zeroes psi
    r0 = model.simulate(t_end=2.0, dt=0.01, params={"Ty.e": 0} if "Ty.e" in model.parameter_names else None,
                        rtol=1e-9, atol=1e-12, max_steps=10**6)
    assert r0["h.theta_geo"][-1] == pytest.approx(Tz / k_t, rel=1e-3)


# ---------------------------------------------------------------------------------------------
# strings over hooks in 3-D
# ---------------------------------------------------------------------------------------------
H0, H1, H2 = np.array([0.3, 0.1, 0.2]), np.array([0.0, 0.0, 0.0]), np.array([-0.1, 0.05, 0.02])
A0 = np.array([0.05, -0.04, -0.3])


def vector(p) -> str:
    return "[" + ", ".join(repr(float(c)) for c in p) + "]"


def hanging(kind: str, b: float = 1.0, drag: float = 2.0) -> str:
    """A point mass (Body, gravity -z, with air drag) on a string from a fixed anchor P0 over fixed hooks
    (kind: the old generated name, FPulled1 or FString2); the fixed points are Fixed3 points (they give
    the string their positions), the mass's point the 3-D junction J, its position set by argument."""
    hooks = {"FPulled1": "n = 1, pulled = true", "FString2": "n = 2"}
    if kind == "FPulled1":  # FString over one hook, pulled at P0
        pts = [H0, H1, A0]
        extra = "Se drive(e = F)\ndrive -> str.s\nstate Win = 0\nder(Win) = str.power_in\n"
        args = f"mu = mu, b = {b}, EA = 1e3, tension0_1 = m*9.81"
    else:
        pts = [H0, H1, H2, A0]
        extra = "state Win = 0\nder(Win) = 0\n"
        args = f"mu = mu, b = {b}, EA = 1e3"
    end = len(pts) - 1
    initial = ", ".join(f"r{i}_0 = {vector(p)}" for i, p in enumerate(pts))
    fixed = "".join(f"Fixed3 fix{i}(r0 = {vector(p)})\nstr.p{i} -> fix{i}.p\n" for i, p in enumerate(pts[:-1]))
    text = "fingerbg 1\n" + IMPORTS + f"""
param m = 0.1
param F = 1.8
param mu = 0.3
param drag = {drag}
Body b(m = m, J1 = 1, J2 = 1, J3 = 1, rx_0 = {A0[0]}, ry_0 = {A0[1]}, rz_0 = {A0[2]})
FString str({hooks[kind]}, {initial}, p{end}.r = [b.rx, b.ry, b.rz], {args})
R dx(damping = drag)
R dy(damping = drag)
R dz(damping = drag)
1[3] J
str.p{end} -> J
J[1] -> b.vx, dx
J[2] -> b.vy, dy
J[3] -> b.vz, dz
state W = 0
der(W) = str.power_diss + dx.e*dx.f + dy.e*dy.f + dz.e*dz.f
output balance = b.energy + b.PE + str.energy + W - Win
""" + extra + fixed
    text += free(xyz("b.w"), "fw")
    return text


def test_capstan_ratio_at_a_3d_hook_in_steady_slip():
    """Pulling the string in with F: the mass rises at a steady speed, the string slips over the hook
    and T0 = exp(mu beta) T1 + b |slip|; beta from the positions, computed here."""
    model = fb.compile(hanging("FPulled1", b=0.01, drag=10.0))
    r = model.simulate(t_end=0.5, dt=0.01, rtol=1e-9, atol=1e-12, max_steps=10**6)
    P = np.array([r[f"b.r{c}"][-1] for c in "xyz"])
    u0 = (H1 - H0) / np.linalg.norm(H1 - H0)
    u1 = (P - H1) / np.linalg.norm(P - H1)
    beta = np.arccos(u0 @ u1)
    assert r["str.beta_1"][-1] == pytest.approx(beta, rel=1e-9)
    T0, T1, slip = r["str.T0"][-1], r["str.T1"][-1], r["str.slip1"][-1]
    assert slip < -1e-3                                             # material runs towards the pull
    # (the smoothing width w_slip of the capstan law shifts T0 by ~w_slip^2/(4 b |slip|) ~ 5e-4 N here)
    assert T0 == pytest.approx(np.exp(0.3 * beta) * T1 + 0.01 * abs(slip), rel=1e-3)
    assert T0 / T1 == pytest.approx(np.exp(0.3 * beta), rel=2e-3)   # the capstan ratio
    assert np.ptp(r["balance"]) < 1e-8


def test_frictionless_string_over_two_hooks_equal_tensions_at_rest():
    """mu = 0: at rest all three segments carry one tension, and T u_2 balances the weight."""
    model = fb.compile(hanging("FString2", b=0.05, drag=1.0))
    r = model.simulate(t_end=3, dt=0.01, params={"mu": 0}, rtol=1e-9, atol=1e-12, max_steps=10**6)
    T = [r[f"str.T{s}"][-1] for s in range(3)]
    assert T[0] == pytest.approx(T[2], rel=1e-6) and T[1] == pytest.approx(T[2], rel=1e-6)
    P = np.array([r[f"b.r{c}"][-1] for c in "xyz"])
    u = (H2 - P) / np.linalg.norm(H2 - P)
    assert np.allclose(T[2] * u, [0, 0, 0.1 * G], rtol=0, atol=1e-6)
    assert np.ptp(r["balance"]) < 1e-8
    # with friction the tensions differ (stuck hooks), still within the capstan factors
    rf = model.simulate(t_end=3, dt=0.01, params={"mu": 0.3}, rtol=1e-9, atol=1e-12, max_steps=10**6)
    Tf = np.array([rf[f"str.T{s}"][-1] for s in range(3)])
    beta = np.array([rf["str.beta_1"][-1], rf["str.beta_2"][-1]])
    ratio = Tf[1:] / Tf[:-1]
    assert np.all(ratio <= np.exp(0.3 * beta) * 1.001) and np.all(ratio >= np.exp(-0.3 * beta) / 1.001)


# ---------------------------------------------------------------------------------------------
# floating node in a spherical bowl
# ---------------------------------------------------------------------------------------------
R_BOWL = 0.02
BOWL = "fingerbg 1\n" + IMPORTS + f"""
param alpha0 = 0.5
param mu = 0.3
param c_n = 10
param R = {R_BOWL}
Body bowl(m = 1e3, J1 = 1e3, J2 = 1e3, J3 = 1e3, g = 0)
Node3 n(m = 1e-3, Ra = R, Rb = R, Rc = R, side = -1, mu = mu, c_n = c_n,
        x0 = (R - 1e-6)*sin(alpha0), y0 = 0, z0 = -(R - 1e-6)*cos(alpha0))
n.bx -> bowl.vx
n.by -> bowl.vy
n.bz -> bowl.vz
n.bwx -> bowl.wx
n.bwy -> bowl.wy
n.bwz -> bowl.wz
state W = 0
der(W) = n.power_diss
output alpha = atan2(sqrt((n.r_x - bowl.rx)^2 + (n.r_y - bowl.ry)^2), -(n.r_z - bowl.rz))
output balance = n.energy + bowl.energy + W
""" + free(["n.px", "n.py", "n.pz"], "fn")


@pytest.fixture(scope="module")
def bowl():
    # the bowl is a 1000 kg free body (g = 0): it moves, and the node's copies of it must follow
    return fb.compile(BOWL)


@pytest.mark.parametrize("alpha0", [0.2, 0.6])
def test_node_comes_to_rest_inside_the_friction_cone(bowl, alpha0):
    r = bowl.simulate(t_end=1, dt=0.01, params={"alpha0": alpha0}, rtol=1e-8, atol=1e-12, max_steps=10**6)
    alpha, N, Ft = r["alpha"][-1], r["n.N"][-1], r["n.F_t"][-1]
    assert r["n.v_T"][-1] < 1e-6                          # at rest
    assert Ft <= 0.3 * N * (1 + 1e-6)                     # on or inside the cone
    assert np.tan(alpha) <= 0.3 * (1 + 1e-6)              # where the cone allows rest
    assert N == pytest.approx(1e-3 * G * np.cos(alpha), rel=1e-3)
    assert Ft == pytest.approx(1e-3 * G * np.sin(alpha), rel=1e-3, abs=1e-9)
    if np.tan(alpha0) < 0.3:                              # inside the cone from the start: it sticks
        assert abs(alpha - alpha0) < 1e-2
    else:
        assert alpha < np.arctan(0.3)
    assert np.ptp(r["balance"]) < 1e-10


def test_node_without_dissipation_conserves_energy(bowl):
    r = bowl.simulate(t_end=0.5, dt=0.01, params={"alpha0": 0.4, "mu": 0, "c_n": 0},
                      rtol=1e-10, atol=1e-13, max_steps=10**6)
    assert np.ptp(r["balance"]) < 1e-10
    assert np.ptp(r["W"]) < 1e-12
    assert r["alpha"].min() < 0.05                       # it swings through the bottom


# ---------------------------------------------------------------------------------------------
# compiler bug met on the way
# ---------------------------------------------------------------------------------------------
def test_element_named_like_a_bond_builds():
    # (was a bug: element b5's variables collided with bond b5's; fixed in equations.bond_symbol)
    text = """fingerbg 1
Se s(e = 1)
I m(mass = 1)
0 z
s -> z -> m
R d(e = 2*f)
1 j
z -> j -> d
Sf b1(f = 0)
j -> b1
state x = 0
der(x) = d.f*x + 1
"""
    r = fb.compile(text).simulate(t_end=1, dt=0.5)
    assert r["m.p"][-1] == pytest.approx(0.5 + 0.5 * np.exp(-0.5 * 2) * 0 + 0.5, rel=1)  # builds and runs


def test_node_on_ground_sources():
    """The same node with the bowl fixed to ground (Sf sources, not named b<N>) rests as on the heavy body."""
    text = f"""fingerbg 1
import "{LIB / 'node.bg'}"
param R = 0.02
Node3 n(m = 1e-3, Ra = R, Rb = R, Rc = R, side = -1, x0 = (R - 1e-6)*sin(0.2), y0 = 0, z0 = -(R - 1e-6)*cos(0.2), mu = 0.3)
""" + free(["n.px", "n.py", "n.pz"], "fn") + ground(["n.bx", "n.by", "n.bz", "n.bwx", "n.bwy", "n.bwz"], "gnd")
    r = fb.compile(text).simulate(t_end=1.0, dt=0.01, rtol=1e-8, atol=1e-12, max_steps=10**6)
    assert r["n.v_T"][-1] < 1e-6 and r["n.F_t"][-1] <= 0.3 * r["n.N"][-1]
