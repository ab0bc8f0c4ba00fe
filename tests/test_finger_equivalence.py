"""The finger written by hand in the language (models/finger/finger.bg, through its entry files
index_finger.bg and index_finger_planar.bg) against the generated finger it replaced
(tests/fixtures/finger_reference/, the generated models and the library files they imported,
taken from main just before the rewrite; issue 12's acceptance test).

The rewrite changes how the finger is written, not its equations:
- the same interface (parameters with the same defaults, outputs, states);
- the same right-hand sides: at states along a reference trajectory, dx/dt of the two models agree
  to rounding (the rewrite differs only in the order of floating-point operations, e.g. through the
  multibond junctions of its point ports and the reductions of its energy totals);
- the same trajectories in scenario 1 (EDC 4 N + EIP 3 N ramped over 0.2 s) and with FDP 10 N
  alone, 0.6 s each: for each of theta_MCP/PIP/DIP, T_ES, T_TE and E_total,
  max|a - b| <= 1e-8 max|b| (a the rewrite, b the reference).

Why the trajectories are compared at rtol 1e-12 / atol 1e-14, not at the issue's 1e-10 / 1e-12
(measured on the reference: bench/finger_noise.py, bench/results/finger_noise.md).  Two
computations of the same equations that differ by one rounding take different step sequences,
and their outputs then differ by the integration error, which scales with the tolerance, not with
the rounding.  The reference with F moved by one ulp
(10 -> 10 + 1.8e-15) differs from itself, in T_TE of the planar variant, by 5.7e-9 (scenario 1)
and 5.2e-8 (FDP alone) at 1e-10 / 1e-12, by 4.9e-10 and 1.5e-8 at 1e-11 / 1e-13, by 6.0e-11 and
1.9e-10 at 1e-12 / 1e-14 (3-D: 2.1e-9 / 2.2e-8, 4.3e-10 / 2.6e-9, 1.8e-11 / 4.2e-10): the
tensions of slack extensors are small (the resting tone) and carried by stiff segments that go
slack and taut again (about 15,000 switching events in 0.6 s of FDP alone, 3-D), so their
integration error is large relative to their own maximum.  At the issue's tolerances no rewrite
that is not bit for bit the same computation can be held to 1e-8 there.

No allowance is left.  The rewrite's right-hand sides differ from the reference's by rounding only
where the order of a sum's terms differs: the generated C sums a junction's bonds in the order they
were made (codegen._print_Add), so the point ports' extra junctions, which shift the bond numbers,
no longer reorder a node's force sum (3-D: max relative difference of dx/dt 1.9e-10 before that,
6.9e-14 after; planar 4.0e-14), and at 1e-12 / 1e-14 the 3-D T_ES of FDP alone differs by 3.4e-11
(it was 1.1e-8, which needed an allowance of 1e-7; T_TE 4.1e-10; scenario 1 <= 1.8e-11).
An intended change of the finger's equations replaces the reference files, in a commit of its own.

The retinacular tissue (issue 16: finger.bg's structural `tissue`, table tissues) is a structure the
reference does not have: the rewrite is compared with it off (its default, given explicitly here), which
leaves every other equation as it was."""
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
TOLERANCES = dict(rtol=1e-12, atol=1e-14)  # see the docstring
WITHOUT_TISSUE = {"tissue": False}  # see the docstring


# Issue 16's calibration changed these defaults (models/finger/calibrate.py); the reference is run at its own
# values of them, the rewrite at the same values (the segment stiffnesses k_<segment> derive from EA_<band>).
CALIBRATED = ("A_lim", "B_lim", "EA_CS", "EA_RM", "EA_ES", "EA_LB_r")


def reference_values(ref) -> dict:
    """The reference's values of the calibrated parameters (the bands' EA_<band> were all EA)."""
    return {name: ref.defaults.get(name, ref.defaults["EA"]) for name in CALIBRATED}


@pytest.fixture(scope="module", params=sorted(FILES))
def pair(request):
    name = FILES[request.param]
    return request.param, fb.compile(FINGER / name, define=WITHOUT_TISSUE), fb.compile(REFERENCE / name)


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


def test_same_right_hand_sides(pair):
    """dx/dt of both models at the reference's states of a run with every tendon pulled (bones,
    nodes, hooks and joints all loaded), each state's difference against its largest |dx/dt|."""
    variant, new, ref = pair
    params = {"F_EDC": 4.0, "F_EIP": 3.0, "F_LUM": 1.0, "F_DI": 1.5, "F_PI": 1.0, "F_FDP": 10.0, "F_FDS": 5.0,
              "t_ramp": 0.2}
    run = ref.simulate(t_end=0.4, dt=0.02, params=params, rtol=1e-8, atol=1e-10, max_steps=500_000)
    order = [ref.state_names.index(n) for n in new.state_names]
    states = np.column_stack([run[n] for n in ref.state_names])
    f_ref = np.array([ref.rhs(t, x, params)[order] for t, x in zip(run.t, states)])
    f_new = np.array([new.rhs(t, x[order], params | reference_values(ref)) for t, x in zip(run.t, states)])
    scale = np.max(np.abs(f_ref), axis=0)
    deviation = np.max(np.abs(f_new - f_ref), axis=0) / np.where(scale > 0, scale, 1.0)
    print(variant, f"max relative difference of dx/dt {deviation.max():.2e} "
          f"({new.state_names[int(np.argmax(deviation))]})")
    assert deviation.max() <= 1e-9, new.state_names[int(np.argmax(deviation))]


def relative_deviations(new, ref, params):
    """max|a - b| / max|b| of each compared output, on a common time grid."""
    common = {**{f: 0.0 for f in FORCES}, **params}
    runs = [m.simulate(t_end=0.6, dt=0.002, params=common | extra, max_steps=2_000_000, **TOLERANCES)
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
        assert deviation <= 1e-8, (variant, run, name, deviation)
