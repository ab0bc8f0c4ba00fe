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
