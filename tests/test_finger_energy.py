"""Phantom tendon tension and the energy balance of the finger (issue 13, item 3), both variants.

Slow finger tests (marker `slow_finger`; deselect with `-m "not slow_finger"`): each compiles a finger
(cold ~20 s planar, ~60 s 3-D on 2 cores) and runs it for up to 1 s.

Before the fix, a tendon carrying only its resting tone F_tone was dragged at zero tension along its
slack switch; at a restart its spring was set 'slack' while its stretch was +6e-15 um (the mode
settling looked at the change of g, not the side it ends on; tests/test_mode_settling.py), CVODE never
saw a crossing, and the stretch grew to ~70 mm without acting: the outputs' tension reached kN and
E_balance drifted by tens of J.  The four runs of the issue, at the issue's tolerances:
  * FDS 14.4 N: T_FDP_0 grew to 1,178 N, E_balance by +41.6 J (W_in 0.39 J);
  * FDP 14.4 N, mu_hook = 0: T_FDS_0 to 1,375 N (the issue: 456 N at an earlier time), +56.7 J;
  * EDC 12 N: T_EIP_0 to 1,474 N, +65.1 J;
  * F_tone = 0, EDC + EIP 4 N for 0.6 s: +3.4e-4 J (0.35 % of W_in) at rtol 1e-6 and 1e-8 alike.
Checked against the energy balance E_total + W_diss - W_in = const (the model's own outputs, an
independent conservation law: the switching logic cannot fake it) and the statics of a tone-only
tendon (at rest it carries F_tone).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

import fingerbg_compiler as fb

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))
import energy_balance  # noqa: E402  (bench/energy_balance.py: the window of one sign)

pytestmark = pytest.mark.slow_finger

ROOT = Path(__file__).resolve().parent.parent
MODELS = {"planar": ROOT / "models" / "finger" / "index_finger_planar.bg",
          "3d": ROOT / "models" / "finger" / "index_finger.bg"}
F_TONE = 0.05  # [N], the model's default resting tone
ISSUE_TOL = dict(rtol=1e-6, atol=1e-9)
TIGHT_TOL = dict(rtol=1e-8, atol=1e-11)

# name: (params, t_end, dt, tolerances, the tone-only tendon the issue names)
RUNS = {
    "FDS_14.4": (dict(F_FDS=14.4), 1.0, 1e-3, ISSUE_TOL, "T_FDP_0"),
    "FDP_14.4_frictionless": (dict(F_FDP=14.4, mu_hook=0.0), 1.0, 1e-3, ISSUE_TOL, "T_FDS_0"),
    "EDC_12": (dict(F_EDC=12.0), 1.0, 1e-3, ISSUE_TOL, "T_EIP_0"),
    "no_tone_EDC_EIP_4": (dict(F_tone=0.0, F_EDC=4.0, F_EIP=4.0), 0.6, 2e-3, ISSUE_TOL, None),
    "no_tone_EDC_EIP_4_tight": (dict(F_tone=0.0, F_EDC=4.0, F_EIP=4.0), 0.6, 2e-3, TIGHT_TOL, None),
    # the last point of scenario 3's sweep (scenario3_ratio_sweep.py's defaults: EDC alone, 6 N ramped
    # over 0.15 s), its worst run
    "scenario3_EDC_6": (dict(F_EDC=6.0, t_ramp=0.15), 0.4, 2e-3, ISSUE_TOL, None),
}
# Runs that miss the bound at rtol 1e-6 by integration error, not switching
# (test_the_drift_is_local_error_within_the_tolerance).  Before the calibration of issue 16 (joint
# limits A_lim 0.1 N m, B_lim 50 /rad; band stiffnesses) these were planar EDC 12 N and scenario 3
# (3.3e-6 W_in each, bench/results/energy_balance.md: the balance drifted in one stretch without
# events, at one sign, each step well inside the error test, as the MCP ran into its soft extension
# limit).  With the calibrated finger those two hold it (6.1e-8 and 1.0e-8 W_in in CI), and the 3-D
# FDP 14.4 N frictionless run misses it by 2 % (1.02e-6 W_in): the same mechanism, on another run, as
# the PIP flexes at ~90 rad/s onto its flexion limit (0.016-0.018 s, its limit moment 0.001 -> 0.085
# N m, BDF order 3, 60 steps).  96 % of that drift is the stored energy E_total(x) of states that err,
# not the accumulators W_in, W_diss: integrating those as quadratures of their power on CVODE's dense
# output moves it by 2 %; capping BDF's order at 4 passes this run (1.1e-7) but puts 6 of the 84 runs
# of bench/energy_balance.py above the bound, against 4 at CVODE's 5 (bench/results/energy_balance.md,
# --mechanism, and energy_balance_max_order4.md).  The fix is global error control on the declared
# invariant: simulate() refines by default an output interval whose drift of `energy_balance`
# overspends its share of the declared tolerance, 1e-6 W_in + 1e-9 J (models/finger/finger.bg), by
# integrating it again at 10x tighter tolerances (docs/language.md, "Invariants").  The mechanism
# tests below are the plain integrator's (refine=False).
INTEGRATION_ERROR = {("3d", "FDP_14.4_frictionless")}


@pytest.fixture(scope="module", params=sorted(MODELS))
def finger(request):
    model = fb.compile(MODELS[request.param])
    model.variant = request.param
    return model


def simulate(finger, name, **override):
    params, t_end, dt, tol, _ = RUNS[name]
    return finger.simulate(t_end=t_end, dt=dt, params=params, max_steps=10**6, **{**tol, **override})


@pytest.mark.parametrize("name", sorted(RUNS))
def test_energy_balance_holds(finger, name):
    """Issue 13's bound, at the run's own tolerances, with simulate's default refinement; the runs
    whose plain drift is integration error are refined."""
    r = simulate(finger, name)
    assert np.ptp(r["E_balance"]) <= 1e-6 * r["W_in"][-1], np.ptp(r["E_balance"]) / r["W_in"][-1]
    assert r.violations == []
    if (finger.variant, name) in INTEGRATION_ERROR:
        assert r.stats["refined_intervals"] > 0


@pytest.mark.parametrize("name", [n for n in sorted(RUNS) if RUNS[n][4]])
def test_a_tone_only_tendon_carries_its_tone(finger, name):
    tension = simulate(finger, name)[RUNS[name][4]]
    # transients (the end's damper while the finger moves) stay below ~1 N; the phantom reached kN
    assert np.max(np.abs(tension)) < 30 * F_TONE
    assert abs(tension[-1] - F_TONE) < 0.1 * F_TONE  # at rest it holds exactly its tone


def energy_gradient(finger, t: float, x: np.ndarray, p: np.ndarray) -> np.ndarray:
    """d E_balance / d x at (t, x), by central differences of the compiled outputs."""
    pm = np.concatenate([p, finger.mode_vector(t, x, p)])
    k = finger.output_names.index("E_balance")
    g = np.empty(len(x))
    for i in range(len(x)):
        h = 1e-7 * max(abs(x[i]), 1e-3)
        up, down = x.copy(), x.copy()
        up[i] += h
        down[i] -= h
        g[i] = (finger.outputs_with_modes(t, up, pm)[k] - finger.outputs_with_modes(t, down, pm)[k]) / (2 * h)
    return g


@pytest.mark.parametrize("name", sorted({name for _, name in INTEGRATION_ERROR}))
def test_the_drift_is_local_error_within_the_tolerance(finger, name):
    """The drift is BDF's local error in the states, summed over a few dozen steps that each pass the
    error test: checked against a run at rtol 1e-11 (which holds the balance to 1e-9 W_in), against
    runs at rtol 1e-11 restarted from the run's own state (the local error of each output interval,
    and which part of it is the stored energy's) and against the change of E_balance that the error
    test admits in one step."""
    if (finger.variant, name) not in INTEGRATION_ERROR:
        pytest.skip(f"the {finger.variant} run meets the bound at rtol 1e-6 (test_energy_balance_holds)")
    r = simulate(finger, name, refine=False)
    tight = simulate(finger, name, rtol=1e-11, atol=1e-14, refine=False)
    w_in = tight["W_in"][-1]
    assert np.ptp(tight["E_balance"]) <= 1e-9 * w_in
    # The drift builds up in one stretch without events, at one sign: the output intervals around
    # its largest change, while it keeps that sign, hold >= 80 % of the spread.
    error = r["E_balance"] - tight["E_balance"]
    first, last = energy_balance.loss_window(error)
    assert not [e for e in r.events if r.t[first] < e.t <= r.t[last]]
    assert abs(error[last] - error[first]) >= 0.8 * np.ptp(r["E_balance"])
    # The window's local error is the stored energy's, E_total(x): the states err, not the
    # accumulators (measured 96 %), so no other way of integrating W_in and W_diss removes it.
    split = energy_balance.local_split(finger, RUNS[name][0], r, range(first, last), w_in)  # (refine=False)
    local = sum(d["E_balance"] for d in split)
    assert abs(local) >= 0.8 * np.ptp(r["E_balance"]) / w_in
    assert sum(d["E_total"] for d in split) / local >= 0.9
    # The error test admits a step whose every state errs by its tolerance, rtol |x| + atol (its
    # weighted RMS norm is 1); with the signs of dE/dx, that step alone changes E_balance by
    # sum |dE/dx| tol, more than twice the whole bound (measured 2.5e-6 and 5.2e-6 W_in).
    x = tight.states[first]
    g = energy_gradient(finger, float(tight.t[first]), x, finger.parameter_vector(RUNS[name][0]))
    assert np.sum(np.abs(g) * (1e-6 * np.abs(x) + 1e-9)) >= 2e-6 * w_in


def test_the_planar_edc_drift_falls_with_the_tolerance(finger):
    if finger.variant != "planar":
        pytest.skip("measured on the planar variant")
    # measured: 3.3e-6, 2.9e-8, 1.1e-8 at rtol 1e-6, 1e-7, 1e-8 before the calibration, 4.3e-7,
    # 4.4e-8, 6.4e-9 with it (CI); below ~1e-8 round-off takes over, so not in proportion all the way
    # down: the test asks that it falls, by more than a decade over two decades of rtol
    ratios = []
    for rtol in (1e-6, 1e-7, 1e-8):
        r = simulate(finger, "EDC_12", rtol=rtol, atol=rtol * 1e-3, refine=False)  # (the plain integrator's)
        ratios.append(np.ptp(r["E_balance"]) / r["W_in"][-1])
    assert ratios[1] <= 1e-6 and ratios[2] <= 1e-7
    assert ratios[0] > ratios[1] > ratios[2] and ratios[0] > 10 * ratios[2]
