"""Mode settling at a point a hair off a switching surface (issue 13, item 3: phantom tendon tension).

At every restart (t0, or a switch of any surface) the runtime settles each surface with |g| <= 1e-14:
it picks the side the trajectory moves to with a two-step Euler probe.  The fault: the probe looked
only at the change of g.  A state a hair on one side of the surface (g = -5e-15, say) moving along it
at round-off speed could be given the mode of the other side; CVODE then never reports a crossing,
because it only sees sign changes of g after the restart, and g moves away from zero on the side the
mode denies.  In the finger a tone-only tendon dragged at zero tension got its spring mode 'slack'
while its stretch was +6e-15 um, and the stretch then grew to 70 mm with no tension acting: 1.2 kN
of phantom tension in the outputs, +42 J in the energy balance.  The fix judges the side g ends on
after the probe (equal to the old test on the surface itself, g = 0).

The two models here reproduce it deterministically, from the initial point (the settling at t0 is the
same code as at a restart): the state starts 5e-15 past the surface and moves back towards it at a
speed that crosses only a few 1e-18 within the probe, then turns away before it reaches the surface.
Checked against closed forms and an energy balance, in the C path and in the Python reference.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import fingerbg_compiler as fb

LIB = Path(__file__).resolve().parent.parent / "models" / "lib"
TOL = dict(rtol=1e-10, atol=1e-14, max_steps=10**6)

# x (a C driven by a flow source) starts 5e-15 above 0 and falls at 1e-11 (within the 2e-7 s probe: by
# 2e-18; the t^2 adds 1e-21), then rises as t^3/3 (its minimum, 5e-15 - 2e-17, stays positive):
# max(x, 0) = x throughout.  y integrates it.
KINK = """fingerbg 1
param x0 = 5e-15
param v0 = -1e-11
Sf source(f = v0 + t^2)
C store(stiffness = 1, q0 = x0)
source -> store
state y = 0
der(y) = max(store.q, 0)
output x = store.q
output y_out = y
"""


def kink_closed_form(t):
    return 5e-15 * t - 0.5e-11 * t**2 + t**4 / 12


@pytest.fixture(scope="module")
def kink():
    return fb.compile(KINK)


def test_a_state_a_hair_past_a_surface_keeps_its_side(kink):
    r = kink.simulate(t_end=1.0, dt=0.1, **TOL)
    assert np.all(r["x"] > 0)
    # with the mode of the other side, max(x, 0) read 0 and y stayed 0 while x grew to 1/3
    np.testing.assert_allclose(r["y_out"], kink_closed_form(r.t), rtol=1e-8, atol=1e-15)
    assert r.events == []  # x never crosses 0: no switch, and the right side from the start


def test_the_reference_settles_the_same_way(kink):
    r = kink.reference().simulate(t_end=1.0, dt=0.1, **TOL)
    np.testing.assert_allclose(r["y_out"], kink_closed_form(r.t), rtol=1e-8, atol=1e-15)


# The finger's case in two lumps: a tendon segment (models/lib/tendon.bg, the spring with slack the
# finger uses) between a pulled end and a lump of string material at a hook (both mass M).  The segment
# starts taut by a hair (stretch 5e-21 m, zero tension), the lump drifts towards the end at 1e-17 m/s,
# and the pull F = F1 t starts from zero, so the probe at t0 sees the stretch fall by 2e-24 m; the pull
# then turns it round long before it reaches 0.  The string stays taut, and the two lumps make a
# two-mass spring of relative coordinate r = stretch:  r'' + (2k/M) r = F1 t/M, whose solution gives
#     T = k r = F1 t/2 - (F1/(2 w) + k v_s0/w) sin(w t),   w = sqrt(2k/M)
# (T >= 0 throughout).  With the slack mode the end ran away unopposed: T stayed 0 in the dynamics
# and the outputs' k*stretch grew (1.1e4 N at 1 s), the energy balance off by 6.7e3 J.
TWO_LUMPS = f"""fingerbg 1
import "{LIB / 'tendon.bg'}"
param M = 1 [kg]
param k = 1e4 [N/m]
param F1 = 1 [N/s]
1 E
1 S
0 Z
MSe pull(e = F1*t)
I end(mass = M)
I lump(mass = M)
Tendon seg(k = k, c = 0, delta0 = 5e-21)
pull -> E
E -> end
E -> Z
Z -> seg.l
Z -> S
S -> lump
state W_in = 0 [J]
der(W_in) = F1*t*end.p/M
output T = seg.T
output W = W_in
output E_balance = end.p^2/(2*M) + lump.p^2/(2*M) + seg.E - W_in
"""
V_LUMP0 = 1e-17  # [m/s], towards the end


def two_lump_tension(t, k=1e4, mass=1.0, f1=1.0):
    w = np.sqrt(2 * k / mass)
    return f1 * t / 2 - (f1 / (2 * w) + k * V_LUMP0 / w) * np.sin(w * t)


@pytest.fixture(scope="module")
def two_lumps():
    return fb.compile(TWO_LUMPS)


def check_two_lumps(r):
    assert np.max(np.abs(r["T"] - two_lump_tension(r.t))) <= 1e-6 * np.max(r["T"])
    assert np.ptp(r["E_balance"]) <= 1e-6 * r["W"][-1]


def test_a_segment_taut_by_a_hair_at_zero_tension_stays_taut(two_lumps):
    r = two_lumps.simulate(t_end=1.0, dt=1e-3, initial={"lump.p": V_LUMP0, "seg.spring.q": 5e-15}, **TOL)
    check_two_lumps(r)


def test_the_reference_keeps_the_segment_taut(two_lumps):
    r = two_lumps.reference().simulate(t_end=0.2, dt=1e-3, initial={"lump.p": V_LUMP0, "seg.spring.q": 5e-15},
                                       **TOL)
    check_two_lumps(r)
