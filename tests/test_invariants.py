"""Invariants (`invariant name = constant(value, tolerance)`, `invariant name = a >= b`): checked by
the C runtime on every output row (fbg_check_invariants), reported in result.violations with an
InvariantWarning, or raised with strict=True.  Checked against models whose conservation holds or
is broken on purpose, and against the reference's numpy check of the same rule."""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

import fingerbg_compiler as fb
from fingerbg_compiler.errors import ModelError
from fingerbg_compiler.simulation import ArgumentError, InvariantError, InvariantWarning

EXAMPLES = Path(__file__).resolve().parent.parent / "models" / "examples"

OSCILLATOR = """fingerbg 1
param k = 4
param c = 0
C spring(stiffness = k, q0 = 1)
I m(mass = 1)
R r(resistance = c)
1 v
spring -> v -> m, r
output E = m.p^2/2 + k*spring.q^2/2
invariant energy = constant(E, 1e-6*2)
invariant above = spring.q >= -0.5
"""


def test_a_conserved_energy_holds_and_a_damped_one_is_flagged():
    model = fb.compile(OSCILLATOR)
    assert model.output_names == ("E", "energy", "energy.tol", "above")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        quiet = model.simulate(t_end=0.5, dt=0.01, rtol=1e-10, atol=1e-12)  # q = cos(2t) > 0.5 up to 0.52
    assert quiet.violations == []
    with pytest.warns(InvariantWarning, match=r"<string>:10: invariant 'energy' violated"):
        damped = model.simulate(t_end=2, dt=0.01, params={"c": 0.5}, rtol=1e-10, atol=1e-12)
    energy = {v.invariant: v for v in damped.violations}["energy"]
    assert energy.rows == 200 and energy.t_first == pytest.approx(0.01)  # every row after the first
    drift = np.abs(damped["E"] - damped["E"][0]) - 2e-6
    assert energy.excess == pytest.approx(drift.max()) and energy.t_worst == pytest.approx(damped.t[drift.argmax()])


def test_a_condition_is_flagged_where_it_fails_against_the_closed_form():
    model = fb.compile(OSCILLATOR)
    with pytest.warns(InvariantWarning):
        result = model.simulate(t_eval=np.linspace(0, np.pi, 3001), rtol=1e-10, atol=1e-12)
    above = {v.invariant: v for v in result.violations}["above"]
    # q = cos(2 t) < -0.5 for t in (pi/3, 2 pi/3): the closed form's count of grid points
    t = result.t
    assert above.rows == int(np.sum(np.cos(2 * t) + 0.5 < -1e-9))
    assert above.t_first == pytest.approx(np.pi / 3, abs=2e-3) and above.excess == pytest.approx(0.5, abs=1e-6)


def test_strict_raises_with_the_whole_result():
    model = fb.compile(OSCILLATOR)
    with pytest.raises(InvariantError) as info:
        model.simulate(t_end=2, dt=0.01, params={"c": 0.5}, strict=True)
    assert info.value.result.t[-1] == 2.0 and {v.invariant for v in info.value.violations} == {"energy", "above"}


def test_the_c_check_and_the_reference_check_agree():
    model = fb.compile(OSCILLATOR)
    with pytest.warns(InvariantWarning):
        c = model.simulate(t_end=2, dt=0.01, params={"c": 0.5}, rtol=1e-10, atol=1e-12)
    with pytest.warns(InvariantWarning):
        ref = model.reference().simulate(t_end=2, dt=0.01, params={"c": 0.5}, rtol=1e-10, atol=1e-12)
    for a, b in zip(c.violations, ref.violations):
        assert (a.invariant, a.rows, a.t_first, a.t_worst) == (b.invariant, b.rows, b.t_first, b.t_worst)
        assert a.excess == pytest.approx(b.excess, rel=1e-6)
    y = c.outputs.copy()
    y[5, 1] = np.nan  # a value that is not finite violates
    assert model.invariant_check(y)[0][0] == 200


@pytest.mark.parametrize("name", ["lc_undamped", "tumbling_body", "tumbling_body_multibond", "string_over_hooks"])
def test_the_examples_declare_their_conservation_laws_and_keep_them(name):
    model = fb.compile(EXAMPLES / f"{name}.bg")
    assert model.invariants
    with warnings.catch_warnings():
        warnings.simplefilter("error", InvariantWarning)
        assert model.simulate(t_end=2.0, dt=0.01, rtol=1e-9, atol=1e-12).violations == []


def test_invariant_arrays_and_errors():
    text = ("fingerbg 1\nstructural N = 3\nC c[i in 1:N](stiffness = 1, q0 = i)\nR r[N](resistance = 1)\n"
            "1 j[N]\nfor i in 1:N\n    c[i] -> j[i] -> r[i]\nend\n"
            "invariant positive[i in 1:N] = c[i].q > 0\n")
    model = fb.compile(text)
    assert [row[0] for row in model.invariants] == ["positive[1]", "positive[2]", "positive[3]"]
    assert model.simulate(t_end=1, dt=0.1).violations == []
    with pytest.raises(ModelError, match="an invariant is constant"):
        fb.compile("fingerbg 1\nSe s(e = 1)\nR r(resistance = 1)\ns -> r\ninvariant bad = r.f\n")


FINGER = Path(__file__).resolve().parent.parent / "models" / "finger" / "index_finger_planar.bg"
PHANTOM = Path(__file__).resolve().parent / "fixtures" / "phantom_run_203dcb1.csv"


@pytest.mark.finger
def test_the_fingers_energy_invariant_flags_the_phantom_run_and_not_a_sound_one():
    """The phantom-tension run of issue 13 as the 203dcb1 runtime computed it (fixture) violates the
    finger's declared energy invariant; today's run of the same call keeps it."""
    model = fb.compile(FINGER)
    (name, kind, value, tol, where) = model.invariants[0]
    assert (name, kind) == ("energy_balance", "constant") and where.endswith("finger.bg:" + where.split(":")[-1])
    data = np.loadtxt(PHANTOM, delimiter=",", skiprows=1)
    t, balance, w_in = data[:, 0], data[:, 1], data[:, 2]
    y = np.zeros((len(t), len(model.output_names)))
    y[:, value] = balance
    y[:, tol] = 1e-6 * w_in + 1e-9  # the declaration's tolerance, on the fixture's own W_in
    counts, first, worst, excess = model.invariant_check(y)
    assert counts[0] > 700 and 0.08 < t[first[0]] < 0.3  # the wrong mode was set at t = 0.0803
    assert excess[0] == pytest.approx(41.6, abs=0.1)
    assert t[worst[0]] == 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("error", InvariantWarning)
        sound = model.simulate(t_end=1, dt=1e-3, params={"F_FDS": 14.4}, rtol=1e-6, atol=1e-9)
    assert sound.violations == [] and np.ptp(sound["E_balance"]) < 1e-6 * sound["W_in"][-1]


# ----------------------------------------------------------------------------- refinement
# bench/soft_stop.bg without its damper: m dv/dt = F - k x - A exp(B (x - x_lim)), so
# H = p^2/(2 m) + k x^2/2 + A/B exp(B (x - x_lim)) - F x is exactly conserved (the drive's work is F x).
SOFT_STOP = Path(__file__).resolve().parent.parent / "bench" / "soft_stop.bg"
SOFT_STOP_TOL = 1e-6  # J: 20x below the drift of a plain run at rtol 1e-6 (2.2e-5 J, 1e-3 of the energy)
UNDAMPED = dict(b=0.0)
RUN = dict(t_end=1.0, dt=1e-3, params=UNDAMPED, rtol=1e-6, atol=1e-9, max_steps=10**6)


@pytest.fixture(scope="module")
def soft_stop():
    return fb.compile(SOFT_STOP.read_text() + f"\ninvariant balance = constant(E_balance, {SOFT_STOP_TOL!r})\n")


def closed_form_energy(model, result) -> np.ndarray:
    """H(t) from the states, by the closed form above (not the model's outputs)."""
    x = dict(zip(model.state_names, result.states.T))
    m, k, F, A, B, x_lim = 0.01, 10.0, 1.0, 0.1, 500.0, 0.02  # bench/soft_stop.bg's values
    q, p = x["stop.q"], x["mass.p"]
    return p**2 / (2 * m) + k * q**2 / 2 + A / B * np.exp(B * (q - x_lim)) - F * q


def closed_form_drift(model, result) -> np.ndarray:
    """|H(t) - H(0)|."""
    h = closed_form_energy(model, result)
    return np.abs(h - h[0])


def test_refinement_brings_a_stiff_soft_stops_drift_under_its_declared_tolerance(soft_stop):
    with pytest.warns(InvariantWarning, match="invariant 'balance' violated"):
        plain = soft_stop.simulate(**RUN, refine=False)
    assert closed_form_drift(soft_stop, plain).max() > 10 * SOFT_STOP_TOL
    assert plain.stats["refinements"] == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error", InvariantWarning)
        refined = soft_stop.simulate(**RUN)  # refine=None: on, the model declares a constant invariant
    assert refined.violations == []
    # the rule's guarantee is on the spread over the run (docs/language.md, "Refinement"), stronger
    # than the declaration's |H - H(0)| <= tol: the closed form's peak to peak within the tolerance
    assert np.ptp(closed_form_energy(soft_stop, refined)) <= SOFT_STOP_TOL
    stats = refined.stats
    assert 0 < stats["refined_intervals"] <= stats["refinements"] <= 3 * stats["refined_intervals"]
    assert stats["refine_tightest"] == pytest.approx(1e-3) and stats["steps"] > plain.stats["steps"]
    again = soft_stop.simulate(**RUN)  # deterministic: the same refinements, the same numbers
    assert np.array_equal(again.states, refined.states) and again.stats["refinements"] == stats["refinements"]


def test_refinement_off_and_unneeded_leave_the_run_bit_identical(soft_stop):
    """refine=False is the run without the invariant, bit for bit; so is a refined run in which no
    interval overspends (a tolerance the run keeps)."""
    bare = fb.compile(SOFT_STOP)  # no invariant: nothing to refine on
    reference = bare.simulate(**RUN)
    with pytest.warns(InvariantWarning):
        off = soft_stop.simulate(**RUN, refine=False)
    assert np.array_equal(off.states, reference.states) and np.array_equal(off.outputs[:, :reference.outputs.shape[1]], reference.outputs)
    loose = fb.compile(SOFT_STOP.read_text() + "\ninvariant balance = constant(E_balance, 1e-3)\n")
    kept = loose.simulate(**RUN, refine=True)
    assert kept.violations == [] and kept.stats["refinements"] == 0
    assert np.array_equal(kept.states, reference.states)


def test_an_early_drift_within_the_budget_at_once_is_not_refined(soft_stop):
    """Half the tolerance is the budget from the start (FBG_REFINE_AT_ONCE): a run whose spread stays
    below it at every row is not refined, though its drift comes earlier than a line in time from
    zero would allow (the rule before, which refined such runs' starts)."""
    bare = fb.compile(SOFT_STOP)
    plain = bare.simulate(**RUN)
    h = closed_form_energy(bare, plain)
    tol = float(2.5 * np.ptp(h))  # the spread is 0.4 of it at every row
    spread = np.maximum.accumulate(h) - np.minimum.accumulate(h)
    assert np.any(spread > tol * (plain.t - plain.t[0]) / (plain.t[-1] - plain.t[0]))  # early: over a line
    model = fb.compile(SOFT_STOP.read_text() + f"\ninvariant balance = constant(E_balance, {tol!r})\n")
    kept = model.simulate(**RUN, refine=True)
    assert kept.violations == [] and kept.stats["refinements"] == 0
    assert np.array_equal(kept.states, plain.states)


def test_a_drift_that_is_no_integration_error_is_not_refined_away_and_is_reported():
    """A damped oscillator declared lossless: tighter tolerances do not shrink the loss, so each
    interval takes one attempt (its drift not halved) and the violation is reported as without."""
    model = fb.compile(OSCILLATOR)
    with pytest.warns(InvariantWarning, match="invariant 'energy' violated"):
        plain = model.simulate(t_end=2, dt=0.01, params={"c": 0.5}, rtol=1e-8, atol=1e-10, refine=False)
    with pytest.warns(InvariantWarning, match="invariant 'energy' violated"):
        tried = model.simulate(t_end=2, dt=0.01, params={"c": 0.5}, rtol=1e-8, atol=1e-10, refine=True)
    energy = {v.invariant: v for v in tried.violations}["energy"]
    assert energy.rows == {v.invariant: v for v in plain.violations}["energy"].rows == 200
    # the loss is the damper's: E(t) against the closed form of the damped oscillator's energy
    assert tried.stats["refine_unresolved"] == tried.stats["refined_intervals"] == tried.stats["refinements"] == 200
    omega = np.sqrt(4 - 0.25 ** 2)  # x'' + 0.5 x' + 4 x = 0, x(0) = 1, x'(0) = 0
    t = tried.t
    q = np.exp(-0.25 * t) * (np.cos(omega * t) + 0.25 / omega * np.sin(omega * t))
    v = -np.exp(-0.25 * t) * (4 / omega) * np.sin(omega * t)
    assert np.allclose(tried["E"], v**2 / 2 + 2 * q**2, atol=1e-6)


def test_refinement_is_refused_clearly_where_it_cannot_apply(soft_stop):
    with pytest.raises(ArgumentError, match="refine=True: the model declares no `constant"):
        fb.compile(SOFT_STOP).simulate(t_end=0.1, dt=0.01, refine=True)
    with pytest.raises(ArgumentError, match="refine=True: the Python reference does not refine"):
        soft_stop.reference().simulate(t_end=0.1, dt=0.01, refine=True)
    with pytest.raises(ArgumentError, match="refine must be None"):
        soft_stop.simulate(t_end=0.1, dt=0.01, refine="yes")
    with pytest.raises(ArgumentError, match="max_refinements"):
        soft_stop.simulate(t_end=0.1, dt=0.01, max_refinements=-1)
    with pytest.warns(InvariantWarning):
        unrefined = soft_stop.reference().simulate(t_end=0.1, dt=0.01, params=UNDAMPED)  # None: off there
    assert "refinements" not in unrefined.stats or unrefined.stats["refinements"] == 0


def test_refinement_and_sensitivities_are_not_combined(soft_stop):
    with pytest.raises(ArgumentError, match="refine=True: refinement cannot be combined with sensitivities"):
        soft_stop.simulate(t_end=0.1, dt=0.01, sensitivities=["k"], refine=True)
