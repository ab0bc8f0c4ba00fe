"""models/lib/tissue.bg: the recruited tether (a node tied to a bone by tissue whose stiffness grows with a
span across a joint), against closed forms.

The test model: a node (mass m, a force F on it) tethered to a fixed anchor in the plane, and the span a
free coordinate d (a mass m2 pulled by a force F_d).  At rest the tether holds the node at
q = F/k_d with k_d = k (d/d_ref)^n, and the span is held by F_d = dE/dd = n k_d |q|^2/(2 d) = n |F|^2/(2 d k_d);
without damping E = k_d |q|^2/2 + kinetic energies changes by exactly the work of F and F_d.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import fingerbg_compiler as fb

LIB = Path(__file__).resolve().parent.parent / "models" / "lib" / "tissue.bg"
K, D_REF, M, M2 = 2e3, 0.01, 0.01, 0.02

MODEL = f"""fingerbg 1
import "{LIB}"
param Fx = 0.5 [N]
param Fy = -0.2 [N]
param Fd = 0 [N]
param ct = 0 [N*s/m]
param cd = 0 [N*s/m]
param nr = 2
state x_d = 0.012 [m]
der(x_d) = Dj.f
RecruitedTether tis(n = 2, k = {K}, c = ct, d_ref = {D_REF}, n_rec = nr, d = x_d)
Sf[2] anchor(f = 0)
1[2] Bj
I[2] node(mass = {M})
Se[2] push(e = [Fx, Fy])
tis.a -> anchor
tis.b -> Bj
push -> Bj
Bj -> node
1 Dj
I span_mass(mass = {M2})
Se pull(e = Fd)
R span_drag(damping = cd)
pull -> Dj
Dj -> span_mass
Dj -> span_drag
Dj -> tis.l
state W = 0 [J]
der(W) = Fx*Bj.f[1] + Fy*Bj.f[2] + Fd*Dj.f - span_drag.e*span_drag.f - tis.power_diss
output E = tis.energy + dot(node.p, node.p)/(2*{M}) + span_mass.p^2/(2*{M2}) [J]
output balance = E - W [J]
output E_tether = tis.energy [J]
output qx = tis.spring.q[1]
output qy = tis.spring.q[2]
output Td = tis.T_span [N]
output Fa = tis.F_1 [N]
"""


@pytest.fixture(scope="module")
def tether(tmp_path_factory, fingerbg_cache):
    path = tmp_path_factory.mktemp("tissue") / "tether.bg"
    path.write_text(MODEL)
    return fb.compile(path)


@pytest.mark.parametrize("n_rec, d", [(2.0, 0.012), (1.0, 0.015), (3.0, 0.008)])
def test_rest_is_the_closed_form(tether, n_rec, d):
    F = np.array([0.5, -0.2])
    k_d = K * (d / D_REF) ** n_rec
    F_d = n_rec * float(F @ F) / (2 * d * k_d)    # the span force that holds d at rest
    params = {"nr": n_rec, "Fd": F_d, "ct": 1.0, "cd": 1.0}
    ss = tether.steady_state(params=params, guess={"x_d": 1.05 * d, "tis.spring[1].q": 1.1 * F[0] / k_d,
                                                   "tis.spring[2].q": 0.9 * F[1] / k_d})
    assert ss["x_d"] == pytest.approx(d, rel=1e-8)
    assert [ss["qx"], ss["qy"]] == pytest.approx(list(F / k_d), rel=1e-8)
    assert ss["Td"] == pytest.approx(F_d, rel=1e-8)
    assert ss["Fa"] == pytest.approx(F[0], rel=1e-8)    # the anchor takes the whole force


def test_energy_is_conserved_while_the_span_moves(tether):
    # (a wrong span tension T_d would miss the change of the tether's energy, which doubles here)
    t = np.linspace(0, 0.2, 201)
    run = tether.simulate(t_eval=t, params={"Fd": 0.01, "nr": 2.0}, rtol=1e-11, atol=1e-14, max_steps=10**6)
    assert np.ptp(run["x_d"]) > 0.003    # the span moves (from 12 to 8 mm: k_d halves) ...
    assert np.ptp(run["Td"]) > 1e-4      # ... under a tether that carries load
    stored = np.max(run["E_tether"])
    assert np.max(np.abs(run["balance"])) < 1e-6 * stored    # (measured 1e-9 of it; the error falls with rtol)


def test_the_damper_dissipates_what_the_balance_misses(tether):
    t = np.linspace(0, 0.2, 51)
    run = tether.simulate(t_eval=t, params={"Fd": 0.01, "ct": 2.0, "cd": 0.1}, rtol=1e-11, atol=1e-14,
                          max_steps=10**6)
    stored = np.max(run["E_tether"])
    assert np.max(np.abs(run["balance"])) < 1e-6 * stored
    undamped = tether.simulate(t_eval=t, params={"Fd": 0.01}, rtol=1e-11, atol=1e-14, max_steps=10**6)
    assert run["E"][-1] < undamped["E"][-1]    # the dampers took energy out


# Retinaculum (tissue.bg): the tether of a node to a free planar bone, recruited by the span between a fixed
# point (the ground side of the joint, as the finger's metacarpal) and a dorsal point of the bone, its anchor
# laid at the node's initial place.  The bone flies and spins freely (no gravity), the node is a point mass.
PLANAR = Path(__file__).resolve().parent.parent / "models" / "lib" / "planar"
BONE = dict(m=0.01, J=2e-6, L=0.04)
RETINACULUM = f"""fingerbg 1
import "{PLANAR / 'body.bg'}"
import "{PLANAR / 'point.bg'}"
import "{LIB}"
param vx0 = 0 [m/s]
param omega0 = 0 [rad/s]
param vnx = 0 [m/s]
param tau = 0 [s]
Body bone(m = {BONE['m']}, J = {BONE['J']}, g = 0, x0 = {BONE['L'] / 2}, y0 = 0, theta0 = 0, vx0 = vx0, omega0 = omega0)
1[3] bone_j
bone_j[1] -> bone.vx
bone_j[2] -> bone.vy
bone_j[3] -> bone.w
1[3] ground
Sf[3] fix(f = 0)
fix -> ground
1[2] node_v
I[2] node(mass = {M}, p0 = [{M}*vnx, 0])
node_v -> node
Retinaculum tis(n = 2, fixed = true, distal = true, k = {K}, n_rec = 3, tau = tau, half = 0.008, h = 0.004,
                La = 0.04, Lb = {BONE['L']}, x0 = 0.02, y0 = 0.006, Bx = 0, By = 0, ct = 1, st = 0,
                thb = bone.theta, ob = [bone.r_x, bone.r_y])
tis.pa -> ground
tis.pb -> bone_j
tis.ta -> bone_j
tis.node -> node_v
output E = bone.energy + dot(node.p, node.p)/(2*{M}) + tis.energy [J]
output E_tissue = tis.energy [J]
output d = tis.span.len [m]
output q = norm(tis.tether.spring.q) [m]
state x_node = 0.02 [m]
der(x_node) = node.p[1]/{M}
output node_x = x_node [m]
"""


@pytest.fixture(scope="module")
def retinaculum(tmp_path_factory, fingerbg_cache):
    path = tmp_path_factory.mktemp("retinaculum") / "retinaculum.bg"
    path.write_text(RETINACULUM)
    return fb.compile(path)


def test_retinaculum_is_unloaded_while_the_node_moves_with_its_anchor(retinaculum):
    # the bone and the node translate together along x: the span lengthens (its fixed end stays) but the
    # node stays on its anchor, so the tether carries nothing and the node keeps its speed
    t = np.linspace(0, 0.05, 51)
    run = retinaculum.simulate(t_eval=t, params={"vx0": 0.2, "vnx": 0.2}, rtol=1e-10, atol=1e-14)
    assert np.ptp(run["d"]) > 0.005                 # the span is recruited (0.016 -> 0.026 m) ...
    assert np.max(run["q"]) < 1e-12                 # ... and the tether stays unloaded
    assert run["node_x"][-1] == pytest.approx(0.02 + 0.2 * 0.05, rel=1e-9)


def test_retinaculum_conserves_energy_while_the_bone_spins(retinaculum):
    # the bone spins away from the node (the anchor moves, the span changes with the bone's angle): the
    # tether's elastic energy and its recruitment by the span exchange work with the two bodies only
    t = np.linspace(0, 0.05, 201)
    run = retinaculum.simulate(t_eval=t, params={"omega0": 20.0, "vx0": 0.05}, rtol=1e-11, atol=1e-15,
                               max_steps=10**6)
    stored = np.max(run["E_tissue"])
    assert stored > 0.02 * run["E"][0]      # the tether is loaded (measured 3.7 % of the energy) ...
    assert np.ptp(run["d"]) > 0.002         # ... and recruited
    drift = np.max(np.abs(run["E"] - run["E"][0]))
    print(f"energy drift {drift:.3g} J, {drift / stored:.3g} of the tether's largest energy")
    assert drift < 1e-6 * stored    # (measured 7e-8; with the span tension of a 1 % wrong length, it fails)
    damped = retinaculum.simulate(t_eval=t, params={"omega0": 20.0, "vx0": 0.05, "tau": 1e-3}, rtol=1e-11,
                                  atol=1e-15, max_steps=10**6)
    assert damped["E"][-1] < 0.999 * run["E"][-1]           # its damper (c = tau k) dissipates


# The gliding Retinaculum (glide = true): its anchor slides along the bone's axis by a coordinate g whose
# drag c_glide balances the tether's axial force (g' = F.e / c_glide), so the tether restrains the node
# across the bone only.  Closed forms on a bone held at an angle th (the node, mass M, pushed by (Fa, Ft)
# along and across the axis): the axial motion is linear, m v' = Fa - k q, q' = v - g', c g' = k q, so a
# constant axial pull makes the node drift at Fa/c_glide with q = Fa/k; a node launched along the axis at
# v0 comes to rest m v0/c_glide further on with the tether unloaded (m (v - v0) = -c g); a transverse
# force is held at q = Ft/k_d as by the non-gliding tether.
GLIDE_HELD = f"""fingerbg 1
import "{PLANAR / 'body.bg'}"
import "{PLANAR / 'point.bg'}"
import "{LIB}"
structural glide = true
param th = 0.3 [rad]
param Fa = 0 [N]
param Ft = 0 [N]
param vn0 = 0 [m/s]
param cg = 0.5 [N*s/m]
param tau = 0 [s]
1[3] bone_j
Sf[3] hold(f = 0)
hold -> bone_j
1[3] ground
Sf[3] fix(f = 0)
fix -> ground
1[2] node_v
I[2] node(mass = {M}, p0 = [{M}*vn0*cos(th), {M}*vn0*sin(th)])
Se[2] push(e = [Fa*cos(th) - Ft*sin(th), Fa*sin(th) + Ft*cos(th)])
push -> node_v
node_v -> node
Retinaculum tis(n = 2, fixed = true, distal = true, glide = glide, c_glide = cg, k = {K}, n_rec = 3, tau = tau,
                half = 0.008, h = 0.004, La = 0.04, Lb = {BONE['L']}, x0 = 0.02*cos(th) - 0.006*sin(th),
                y0 = 0.02*sin(th) + 0.006*cos(th), Bx = 0, By = 0, ct = cos(th), st = sin(th),
                thb = th, ob = [{BONE['L'] / 2}*cos(th), {BONE['L'] / 2}*sin(th)])
tis.pa -> ground
tis.pb -> bone_j
tis.ta -> bone_j
tis.node -> node_v
state s_node = 0 [m]
der(s_node) = (node.p[1]*cos(th) + node.p[2]*sin(th))/{M}
output v_axial = (node.p[1]*cos(th) + node.p[2]*sin(th))/{M} [m/s]
output q_axial = tis.tether.spring.q[1]*cos(th) + tis.tether.spring.q[2]*sin(th) [m]
output q_trans = -tis.tether.spring.q[1]*sin(th) + tis.tether.spring.q[2]*cos(th) [m]
output d = tis.span.len [m]
output E_tissue = tis.energy [J]
"""


def _held_span(th, half=0.008, h=0.004):
    """The span's length on the bone held at th: from ground's (-half, h) to the bone's dorsal point."""
    tip = np.array([half * np.cos(th) - h * np.sin(th), half * np.sin(th) + h * np.cos(th)])
    return float(np.linalg.norm(tip - np.array([-half, h])))


@pytest.fixture(scope="module")
def glide_held(tmp_path_factory, fingerbg_cache):
    path = tmp_path_factory.mktemp("glide") / "glide_held.bg"
    path.write_text(GLIDE_HELD)
    return fb.compile(path), fb.compile(path, define={"glide": False})


def test_gliding_anchor_drifts_at_the_pull_over_its_drag(glide_held):
    from scipy.linalg import expm
    model, _ = glide_held
    th, Fa, cg = 0.3, 0.4, 0.5
    k_d = K * (_held_span(th) / 0.016) ** 3
    t = np.linspace(0, 0.5, 51)    # (the slow mode's rate is about cg/M = 50/s)
    run = model.simulate(t_eval=t, params={"Fa": Fa, "cg": cg}, rtol=1e-10, atol=1e-14, max_steps=10**6)
    # the closed form of the linear axial system x = (v, q, g, s) from rest: x(t) = expm(t A) applied to the
    # constant forcing (an augmented matrix), independent of the integrator
    A = np.zeros((5, 5))
    A[0, 1], A[0, 4] = -k_d / M, Fa / M
    A[1, 0], A[1, 1] = 1.0, -k_d / cg
    A[2, 1] = k_d / cg
    A[3, 0] = 1.0
    exact = np.array([expm(ti * A)[:, 4] for ti in t])
    assert run["v_axial"] == pytest.approx(exact[:, 0], rel=1e-6, abs=1e-9)
    assert run["tis.g"] == pytest.approx(exact[:, 2], rel=1e-6, abs=1e-12)
    assert run["s_node"] == pytest.approx(exact[:, 3], rel=1e-6, abs=1e-12)
    assert run["v_axial"][-1] == pytest.approx(Fa / cg, rel=1e-6)    # the steady drift
    assert run["q_axial"][-1] == pytest.approx(Fa / k_d, rel=1e-6)
    assert np.max(np.abs(run["q_trans"])) < 1e-7 * Fa / k_d    # (measured 6e-9 of it: the integrator's error)
    assert run["d"] == pytest.approx(_held_span(th), rel=1e-12)    # (the bone is held: the span stays)


def test_gliding_anchor_leaves_no_axial_restraint_at_rest(glide_held):
    model, rigid = glide_held
    v0, cg = 0.1, 0.5
    t = np.linspace(0, 0.6, 61)
    run = model.simulate(t_eval=t, params={"vn0": v0, "cg": cg}, rtol=1e-10, atol=1e-14, max_steps=10**6)
    assert run["s_node"][-1] == pytest.approx(M * v0 / cg, rel=1e-6)    # the node stays where it stopped
    assert abs(run["q_axial"][-1]) < 1e-6 * np.max(np.abs(run["q_axial"]))    # ... with the tether unloaded
    assert run["tis.g"][-1] == pytest.approx(M * v0 / cg, rel=1e-6)
    held = rigid.simulate(t_eval=t, params={"vn0": v0, "tau": 1e-3}, rtol=1e-10, atol=1e-14, max_steps=10**6)
    assert abs(held["s_node"][-1]) < 1e-3 * M * v0 / cg    # (the non-gliding tether pulls it back)


@pytest.mark.parametrize("th", [0.0, 0.3, -0.7])
def test_gliding_anchor_keeps_the_transverse_stiffness(glide_held, th):
    model, rigid = glide_held
    Ft = 0.3
    k_d = K * (_held_span(th) / 0.016) ** 3
    params = {"th": th, "Ft": Ft, "tau": 1e-2}
    for compiled in glide_held:    # (s_node and g are free coordinates: held, they carry no load at rest)
        fixed = {"s_node": 0.0, "tis.g": 0.0} if compiled is model else {"s_node": 0.0}
        # (the guess 10 % short across the bone: q_axial - s_node (+ g) is conserved, so it starts at 0)
        guess = {"tis.tether.spring[1].q": -0.9 * Ft / k_d * np.sin(th), "tis.tether.spring[2].q": 0.9 * Ft / k_d * np.cos(th)}
        ss = compiled.steady_state(params=params, fixed=fixed, guess=guess)
        assert ss["q_trans"] == pytest.approx(Ft / k_d, rel=1e-8)
        assert abs(ss["q_axial"]) < 1e-12
        assert ss.holding == pytest.approx({name: 0.0 for name in fixed}, abs=1e-12)
    run = model.simulate(t_eval=np.linspace(0, 0.2, 21), params=params, rtol=1e-10, atol=1e-14, max_steps=10**6)
    assert run["q_trans"][-1] == pytest.approx(Ft / k_d, rel=1e-6)    # a transverse force makes no glide
    assert np.max(np.abs(run["tis.g"])) < 1e-12


# The gliding Retinaculum on the free spinning bone (RETINACULUM above, glide = true): with the tether's own
# damper off, the energy of the bodies and the tether changes only by the glide drag's dissipation (the MTFs
# of ratio e and the moving lever a = a0 + g are conservative).
def test_gliding_retinaculum_balances_energy_while_the_bone_spins(tmp_path_factory, fingerbg_cache):
    source = RETINACULUM.replace("tis(n = 2, fixed = true, distal = true,",
                                 "tis(n = 2, fixed = true, distal = true, glide = true, c_glide = 5,")
    source += ("state W_glide = 0 [J]\nder(W_glide) = tis.power_diss\n"
               "state y_node = 0.006 [m]\nder(y_node) = node.p[2]/{M}\n"
               # the tether's stretch q integrates v_node - v_anchor: it must equal the node's place minus the
               # anchor's, the bone's centre plus the lever R(theta) (a0 + g, b0) (a wrong lever fails this)
               "output gap_x = x_node - tis.tether.spring.q[1] - (bone.r_x + tis.anchor.lever_x) [m]\n"
               "output gap_y = y_node - tis.tether.spring.q[2] - (bone.r_y + tis.anchor.lever_y) [m]\n").format(M=M)
    path = tmp_path_factory.mktemp("glide_free") / "glide_free.bg"
    path.write_text(source)
    model = fb.compile(path)
    t = np.linspace(0, 0.05, 201)
    run = model.simulate(t_eval=t, params={"omega0": 20.0, "vx0": 0.05}, rtol=1e-11, atol=1e-15, max_steps=10**6)
    stored = np.max(run["E_tissue"])
    assert stored > 0.005 * run["E"][0]                 # the tether is loaded (measured 1.2 %) ...
    assert np.ptp(run["tis.g"]) > 5e-5                  # ... and its anchor glides (88 um)
    assert run["W_glide"][-1] > 0.01 * run["E"][0]      # ... taking energy out
    balance = run["E"] + run["W_glide"] - run["E"][0]
    print(f"balance {np.max(np.abs(balance)):.3g} J, {np.max(np.abs(balance)) / stored:.3g} of the tether's energy")
    assert np.max(np.abs(balance)) < 1e-6 * stored
    gap = np.hypot(run["gap_x"], run["gap_y"])
    print(f"anchor gap {np.max(gap):.3g} m against a glide of {np.ptp(run['tis.g']):.3g} m")
    assert np.max(gap) < 1e-6 * np.ptp(run["tis.g"])
