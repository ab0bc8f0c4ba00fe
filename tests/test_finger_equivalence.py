"""The finger written by hand in the language (models/finger/finger.bg, through its entry files
index_finger.bg and index_finger_planar.bg) against the generated finger it replaced
(tests/fixtures/finger_reference/, the generated models and the library files they imported,
taken from main just before the rewrite; issue 12's acceptance test).

The rewrite changes how the finger is written, not its equations: the same interface (parameters
with the same defaults, outputs, states), and the same trajectories in scenario 1 (EDC 4 N + EIP 3 N
ramped over 0.2 s) and with FDP 10 N alone, 0.6 s each, at rtol 1e-10 / atol 1e-12: for each of
theta_MCP/PIP/DIP, T_ES, T_TE and E_total, max|a - b| <= 1e-8 max|b| (a the rewrite, b the
reference).  One exception, measured: with FDP alone the extensor tensions T_ES and T_TE (small, the
tone of slack extensors) change by 2.6e-8 and 5.2e-8 of their maximum in the REFERENCE itself when
F_FDP is moved by one ulp (10 -> 10 + 1.8e-15), planar variant; no rewrite that is not bit for bit
the same computation can be held to less than that noise, so there the bound is 1e-7.  (The rewrite
has the same elements, bonds and states in the same order; it differs in the order of floating-point
operations through its named intermediates, the point positions r_<point>_<axis> and segment
directions u_<segment>_<axis>.)  An intended change of the finger's equations replaces the reference files, in a
commit of its own."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import fingerbg_compiler as fb

ROOT = Path(__file__).resolve().parent.parent
FINGER = ROOT / "models" / "finger"
REFERENCE = Path(__file__).resolve().parent / "fixtures" / "finger_reference" / "finger"
FILES = {"3d": "index_finger.bg", "planar": "index_finger_planar.bg"}
COMPARED = ("theta_MCP", "theta_PIP", "theta_DIP", "T_ES", "T_TE", "E_total")
FORCES = ("F_EDC", "F_EIP", "F_LUM", "F_DI", "F_PI", "F_FDP", "F_FDS")
RUNS = {"scenario1": {"F_EDC": 4.0, "F_EIP": 3.0, "t_ramp": 0.2},
        "FDP_alone": {"F_FDP": 10.0, "t_ramp": 0.2}}


# Issue 16's calibration changed these defaults (models/finger/calibrate.py); the reference is run at its own
# values of them, the rewrite at the same values (the segment stiffnesses k_<segment> derive from EA_<band>).
CALIBRATED = ("A_lim", "B_lim", "EA_CS", "EA_RM", "EA_ES", "EA_LB_r")


def reference_values(ref) -> dict:
    """The reference's values of the calibrated parameters (the bands' EA_<band> were all EA)."""
    return {name: ref.defaults.get(name, ref.defaults["EA"]) for name in CALIBRATED}


@pytest.fixture(scope="module", params=sorted(FILES))
def pair(request):
    name = FILES[request.param]
    return request.param, fb.compile(FINGER / name), fb.compile(REFERENCE / name)


def test_same_interface(pair):
    _, new, ref = pair
    assert len(new.state_names) == len(ref.state_names)
    assert sorted(new.state_names) == sorted(ref.state_names)
    # the declared energy invariant (issue 13), the slip force ratio (issue 16)
    added_outputs = {"energy_balance", "energy_balance.tol", "TE_per_ES"}
    assert set(new.output_names) - added_outputs == set(ref.output_names)
    # every parameter of the reference, with its default (the rewrite adds the initial positions
    # <hook>_x0 .. of the fixed hooks, derived from their coordinates), at the reference's values of
    # the calibrated ones
    new_defaults = dict(zip(new.parameter_names, new.parameter_vector(reference_values(ref)).tolist()))
    for name, value in ref.defaults.items():
        assert new_defaults[name] == pytest.approx(value, rel=1e-14, abs=0), name


def relative_deviations(new, ref, params):
    """max|a - b| / max|b| of each compared output, on a common time grid."""
    common = {**{f: 0.0 for f in FORCES}, **params}
    runs = [m.simulate(t_end=0.6, dt=0.002, params=common | extra, rtol=1e-10, atol=1e-12, max_steps=500_000)
            for m, extra in ((new, reference_values(ref)), (ref, {}))]
    a, b = runs
    assert np.array_equal(a.t, b.t)
    return {name: float(np.max(np.abs(a[name] - b[name])) / np.max(np.abs(b[name]))) for name in COMPARED}


@pytest.mark.parametrize("run", sorted(RUNS))
def test_same_trajectories(pair, run):
    variant, new, ref = pair
    deviations = relative_deviations(new, ref, RUNS[run])
    print(variant, run, {k: f"{v:.2e}" for k, v in deviations.items()})
    for name, deviation in deviations.items():
        bound = 1e-7 if run == "FDP_alone" and name in ("T_ES", "T_TE") else 1e-8  # see the docstring
        assert deviation <= bound, (variant, run, name, deviation)
