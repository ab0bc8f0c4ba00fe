"""The input variants of the 3-D library (HingeIn, Node3In; FString reads its points through its Point
ports): the same models as test_lib_spatial3d.py with the other bodies' quaternions / pose bound as
inputs instead of integrated copies.  Each must reproduce its copy-integrating original (the copies equal the bodies to
the integration error) with fewer states, and keep the original's physical checks.
"""
from __future__ import annotations

import re

import numpy as np
import pytest
from test_lib_spatial3d import A0, BOWL, D_P, J3_P, M_P, G, hanging, pendulum

import fingerbg_compiler as fb

RUN = dict(rtol=1e-9, atol=1e-12, max_steps=10**6)


def test_hinge_in_pendulum_matches_hinge_with_eight_states_less():
    theta0 = -np.pi / 2 + 0.02
    copies = fb.compile(pendulum(theta0))
    text = re.sub(r"qb0_0 = \S+, qb3_0 = \S+ ", "qb0 = b.core.q0, qb1 = b.core.q1, qb2 = b.core.q2, qb3 = b.core.q3",
                  pendulum(theta0, joint="HingeIn"))
    inputs = fb.compile(text)
    assert len(copies.state_names) - len(inputs.state_names) == 8
    r = inputs.simulate(t_end=1.0, dt=1e-3, **RUN)
    rc = copies.simulate(t_end=1.0, dt=1e-3, **RUN)
    assert np.max(np.abs(r["h.theta_geo"] - rc["h.theta_geo"])) < 1e-7
    x = r["h.theta_geo"] + np.pi / 2
    up = np.flatnonzero((x[:-1] < 0) & (x[1:] >= 0))
    crossings = r.t[up] - x[up] * (r.t[up + 1] - r.t[up]) / (x[up + 1] - x[up])
    exact = 2 * np.pi * np.sqrt((J3_P + M_P * D_P**2) / (M_P * G * D_P))
    assert np.diff(crossings).mean() == pytest.approx(exact, rel=2e-4)
    assert np.max(np.abs(r["h.psi_geo"])) < 1e-12 and np.max(np.abs(r["h.twist_geo"])) < 1e-12
    assert np.max(np.abs(r["h.theta"] - r["h.theta_geo"])) < 1e-8
    assert np.ptp(r["E"]) < 1e-7 * M_P * G * D_P


def test_pulled_string_reads_its_points_and_has_no_states_of_its_own_but_its_springs():
    """FString with Point ports reads the positions of its points (no copies of them): a pulled
    string over one hook has one state, the spring of segment 1; the mass is pulled up, the string
    slips over the hook, and the energy balance holds."""
    model = fb.compile(hanging("FPulled1", b=0.01, drag=10.0))
    assert [s for s in model.state_names if s.startswith("str.")] == ["str.K1.q"]
    r = model.simulate(t_end=0.5, dt=0.01, **RUN)
    assert r["str.slip1"][-1] < -1e-3
    assert np.ptp(r["balance"]) < 1e-8
    assert r["b.rz"][-1] > A0[2]                                     # pulled up


@pytest.mark.slow
def test_node_in_bowl_matches_the_copies_with_seven_states_less():
    copies = fb.compile(BOWL)
    inputs = fb.compile(BOWL.replace("Node3 n(", "Node3In n(o_x = bowl.rx, o_y = bowl.ry, o_z = bowl.rz, "
                                     "o0 = bowl.q0, o1 = bowl.q1, o2 = bowl.q2, o3 = bowl.q3, "))
    assert len(copies.state_names) - len(inputs.state_names) == 7
    kw = dict(t_end=1, dt=0.01, params={"alpha0": 0.6}, rtol=1e-8, atol=1e-12, max_steps=10**6)
    r, rc = inputs.simulate(**kw), copies.simulate(**kw)
    assert np.max(np.abs(r["alpha"] - rc["alpha"])) < 1e-6
    assert r["n.v_T"][-1] < 1e-6 and r["n.F_t"][-1] <= 0.3 * r["n.N"][-1] * (1 + 1e-6)
    assert np.tan(r["alpha"][-1]) <= 0.3 * (1 + 1e-6)
    assert np.ptp(r["balance"]) < 1e-10
