"""The 3-D finger kept in its sagittal plane agrees with the planar finger (issue #5).

models/finger/finger.bg writes both variants with the same tables and parameters; the 3-D variant's
parameter `lateral` scales every lateral (z) offset.  With lateral = 0 every point, force and surface
normal lies in the plane z = 0, so the out-of-plane velocities and rotations stay exactly zero and the
3-D model must reproduce the planar one: the same joint angles, tensions, node paths, energies and
switching events, to the integration tolerance.  The two models share no generated equation (the 3-D
bodies carry quaternions and the couplings measure angles from them; the planar ones integrate an
angle), so this is a check of both against each other.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import fingerbg_compiler as fb

ROOT = Path(__file__).resolve().parent.parent
FINGER = ROOT / "models" / "finger"
TIGHT = dict(rtol=1e-8, atol=1e-10, max_steps=10**6)


@pytest.fixture(scope="module")
def models():
    return fb.compile(FINGER / "index_finger_planar.bg"), fb.compile(FINGER / "index_finger.bg")


@pytest.mark.parametrize("drive", [
    dict(F_EDC=4.0, F_EIP=3.0, t_ramp=0.2),                         # scenario 1: long extensors
    dict(F_FDP=1.5, F_LUM=1.0, F_DI=1.0, F_PI=1.0, t_ramp=0.1),     # flexor with intrinsic load
])
def test_sagittal_3d_finger_equals_the_planar_finger(models, drive):
    planar, spatial = models
    a = planar.simulate(t_end=0.3, dt=0.01, params=drive, **TIGHT)
    b = spatial.simulate(t_end=0.3, dt=0.01, params=dict(drive, lateral=0.0), **TIGHT)
    for name in ("theta_MCP", "theta_PIP", "theta_DIP"):
        assert np.max(np.abs(a[name] - b[name])) < 1e-6, name
        assert np.ptp(a[name]) > 0.02  # the finger moved
    for name in ("T_ES", "T_TE", "T_EDC", "T_FDP", "T_LB_r_1", "T_RM", "tau_PIP", "MCP_Fx", "MCP_Fy",
                 "node_hood_x", "node_r_y", "node_CS_x", "node_TE_y", "tip_x", "tip_y", "W_diss", "W_in"):
        scale = np.max(np.abs(a[name]))
        assert np.max(np.abs(a[name] - b[name])) <= 1e-5 * scale + 1e-12, name
    # E_total up to a constant: the 3-D MCP's ab/adduction limits store A/B e^(-B psi_max) each at psi = 0
    limits = 2 * 1e-3 / 20 * np.exp(-20 * 0.35)
    assert np.max(np.abs(b["E_total"] - a["E_total"] - limits)) <= 1e-5 * np.max(np.abs(a["E_total"]))
    # nothing leaves the plane
    for name in ("abd_MCP", "tip_z", "node_r_z", "node_TE_z", "hook_LB_r_z", "MCP_Fz"):
        assert np.max(np.abs(b[name])) == 0.0, name
    # the same switches (tendons taking up and losing their slack), at the same times
    assert [e.description.split("(")[0] for e in a.events] == [e.description.split("(")[0] for e in b.events]
    np.testing.assert_allclose([e.t for e in a.events], [e.t for e in b.events], rtol=0, atol=1e-6)


def test_out_of_plane_geometry_changes_the_result(models):
    """With the lateral offsets on (the default) the 3-D finger differs from the planar one: the check
    above is not passing because the 3-D model ignores z."""
    planar, spatial = models
    drive = dict(F_EDC=2.0, F_DI=1.5, t_ramp=0.1)
    a = planar.simulate(t_end=0.3, dt=0.01, params=drive, **TIGHT)
    b = spatial.simulate(t_end=0.3, dt=0.01, params=drive, **TIGHT)
    assert abs(b["abd_MCP"][-1]) > 0.01
    assert np.max(np.abs(a["theta_MCP"] - b["theta_MCP"])) > 1e-3
