"""fit() (fingerbg_compiler/fitting.py): known parameters recovered from synthetic noisy data of two
models within the reported confidence intervals, a linear steady-state fit against the closed-form
least-squares estimate and its standard error, and steady-state residuals that are a function of the
parameters on models with several equilibria known in closed form (a snap-through and a buckling
spring): the same bits after different histories, the branch check, the continuation from the fit's
start."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy import stats
from test_analysis import SPRING_CHAIN

import fingerbg_compiler as fb
from fingerbg_compiler import fitting
from fingerbg_compiler.simulation import ArgumentError

EXAMPLES = Path(__file__).resolve().parent.parent / "models" / "examples"

# A spring of compliance c under a load F, with a damper: at rest x = c F (linear in c).
COMPLIANT = """fingerbg 1
param c = 0.02
param F = 1.0
param b = 1.0
Se load(e = F)
I mass(mass = 0.1)
C spring(compliance = c)
R damper(resistance = b)
1 v
load -> v -> mass, spring, damper
output x = spring.q
"""


def noisy(result, names, sigma, seed):
    rng = np.random.default_rng(seed)
    return {"t": result.t, **{n: result[n] + sigma * rng.standard_normal(result.t.size) for n in names}}


def check_recovered(fit, truth):
    """The true values inside the reported intervals (the trajectory fits ask for 99 %: two parameters
    at 95 % each would miss one seed in ten)."""
    for name, value in truth.items():
        low, high = fit.confidence_intervals[name]
        assert low < value < high, f"{name}: {value} outside {low} .. {high} ({fit})"
        assert fit.stderr[name] > 0


def test_mass_spring_damper_trajectory():
    model = fb.compile(EXAMPLES / "mass_spring_damper.bg")
    truth = {"k": 40.0, "b": 0.8}
    sigma = 2e-3
    data = noisy(model.simulate(t_end=6.0, dt=0.02, params=truth, rtol=1e-10, atol=1e-12), ["x"], sigma, seed=7)
    fit = fb.fit(model, data, {"k": (10.0, 100.0, 30.0), "b": (0.05, 5.0, 2.0)}, weights=1 / sigma, level=0.99)
    assert fit.success and fit.names == ("k", "b") and fit.at_bounds == ()
    check_recovered(fit, truth)
    # the noise level is what the residuals say: chi2/dof within 4 standard deviations of 1
    assert abs(fit.chi2 / fit.dof - 1) < 4 * np.sqrt(2 / fit.dof)
    assert fit.report["x"]["n"] == data["t"].size and fit.report["x"]["rms"] == pytest.approx(sigma, rel=0.2)
    assert fit.covariance.shape == (2, 2) and np.allclose(np.diag(fit.correlation), 1)


def test_rlc_trajectory_two_outputs():
    model = fb.compile(EXAMPLES / "rlc_series.bg")
    truth = {"R": 2.0, "L": 0.5}
    run = model.simulate(t_end=2.0, dt=0.01, params=truth, rtol=1e-10, atol=1e-12)
    data = noisy(run, ["i", "v_C"], 1e-3, seed=11)
    fit = fb.fit(model, data, {"R": (0.5, 10.0, 1.0), "L": (0.1, 2.0, 0.8)}, outputs=["i", "v_C"],
                 weights={"i": 1e3, "v_C": 1e3}, absolute_sigma=True, level=0.99)
    assert fit.success
    check_recovered(fit, truth)
    assert set(fit.report) == {"i", "v_C"}
    # without noise the estimate is the truth, to the simulations' tolerance
    exact = fb.fit(model, {"t": run.t, "i": run["i"], "v_C": run["v_C"]}, {"R": (0.5, 10.0, 1.0), "L": (0.1, 2.0, 0.8)})
    assert exact.estimate == pytest.approx(truth, rel=1e-8)
    assert exact.chi2 < 1e-12


@pytest.mark.parametrize("example, truth, start, outputs", [
    ("mass_spring_damper.bg", {"k": 40.0, "b": 0.8}, {"k": (10.0, 100.0, 30.0), "b": (0.05, 5.0, 2.0)}, ["x"]),
    ("rlc_series.bg", {"R": 2.0, "L": 0.5}, {"R": (0.5, 10.0, 1.0), "L": (0.1, 2.0, 0.8)}, ["i", "v_C"]),
])
def test_sensitivity_jacobian_gives_the_same_fit(example, truth, start, outputs):
    """jacobian="sensitivities" (CVODES) against the finite differences: the same estimate (the minimum does
    not depend on the Jacobian) and the same standard errors to the differences' truncation error."""
    model = fb.compile(EXAMPLES / example)
    run = model.simulate(t_end=2.0, dt=0.02, params=truth, rtol=1e-10, atol=1e-12)
    data = noisy(run, outputs, 2e-3, seed=5)
    by_differences = fb.fit(model, data, start, outputs=outputs, weights=1 / 2e-3)
    by_sensitivities = fb.fit(model, data, start, outputs=outputs, weights=1 / 2e-3, jacobian="sensitivities")
    assert by_sensitivities.success
    assert by_sensitivities.estimate == pytest.approx(by_differences.estimate, rel=1e-6)
    assert by_sensitivities.stderr == pytest.approx(by_differences.stderr, rel=1e-4)
    check_recovered(by_sensitivities, truth)


def test_linear_steady_state_fit_matches_closed_form():
    """x_j = c F_j + noise: the least-squares c = sum F x / sum F^2, its standard error s / sqrt(sum F^2)."""
    model = fb.compile(COMPLIANT)
    loads = np.array([0.5, 1.0, 2.0, 3.0, 4.0, 6.0])
    rng = np.random.default_rng(3)
    x = 0.02 * loads + 1e-3 * rng.standard_normal(loads.size)
    data = [{"params": {"F": F}, "x": xj} for F, xj in zip(loads, x)]
    fit = fb.fit(model, data, {"c": (1e-3, 1.0, 0.05)}, kind="steady_state")
    c_hat = loads @ x / (loads @ loads)
    s = np.sqrt(np.sum((x - c_hat * loads) ** 2) / (loads.size - 1))
    assert fit.estimate["c"] == pytest.approx(c_hat, rel=1e-7)
    assert fit.stderr["c"] == pytest.approx(s / np.sqrt(loads @ loads), rel=1e-5)
    half = stats.t.ppf(0.975, loads.size - 1) * fit.stderr["c"]
    assert fit.confidence_intervals["c"] == pytest.approx((c_hat - half, c_hat + half), rel=1e-6)
    check_recovered(fit, {"c": 0.02})


def test_steady_state_fit_with_sensitivities():
    """jacobian="sensitivities" of a steady-state fit (the implicit function theorem at each equilibrium):
    the linear fit's closed form again, and a spring chain's two stiffnesses from its static deflections
    under four loads (s1.q = F/k1, s2.q = F/k2 plus noise: each stiffness the least-squares fit of its own
    spring, F_j/k = x_j, so 1/k = sum F x / sum F^2), the same estimate and standard errors as the finite
    differences' in fewer steady states."""
    model = fb.compile(COMPLIANT)
    loads = np.array([0.5, 1.0, 2.0, 3.0, 4.0, 6.0])
    rng = np.random.default_rng(3)
    x = 0.02 * loads + 1e-3 * rng.standard_normal(loads.size)
    data = [{"params": {"F": F}, "x": xj} for F, xj in zip(loads, x)]
    fit = fb.fit(model, data, {"c": (1e-3, 1.0, 0.05)}, kind="steady_state", jacobian="sensitivities")
    assert fit.estimate["c"] == pytest.approx(loads @ x / (loads @ loads), rel=1e-9)
    s = np.sqrt(np.sum((x - fit.estimate["c"] * loads) ** 2) / (loads.size - 1))
    assert fit.stderr["c"] == pytest.approx(s / np.sqrt(loads @ loads), rel=1e-8)

    chain = fb.compile(SPRING_CHAIN)
    loads = np.array([1.0, 2.0, 3.0, 5.0])
    sigma = 2e-4
    x1 = loads / 100.0 + sigma * rng.standard_normal(loads.size)
    x2 = loads / 40.0 + sigma * rng.standard_normal(loads.size)
    data = [{"params": {"F": F}, "s1.q": a, "s2.q": b} for F, a, b in zip(loads, x1, x2)]
    bounds = {"k1": (10.0, 1000.0, 60.0), "k2": (10.0, 1000.0, 60.0)}
    by_sensitivities = fb.fit(chain, data, bounds, kind="steady_state", jacobian="sensitivities", weights=1 / sigma)
    by_differences = fb.fit(chain, data, bounds, kind="steady_state", weights=1 / sigma)
    closed = {"k1": (loads @ loads) / (loads @ x1), "k2": (loads @ loads) / (loads @ x2)}
    assert by_sensitivities.success and by_sensitivities.estimate == pytest.approx(closed, rel=1e-8)
    assert by_differences.estimate == pytest.approx(closed, rel=1e-6)
    assert by_sensitivities.stderr == pytest.approx(by_differences.stderr, rel=1e-4)
    check_recovered(by_sensitivities, {"k1": 100.0, "k2": 40.0})


def test_bad_arguments():
    model = fb.compile(COMPLIANT)
    data = {"params": {"F": 1.0}, "x": 0.02}
    with pytest.raises(ArgumentError, match="unknown parameter 'kk'"):
        fb.fit(model, data, {"kk": (0, 1)}, kind="steady_state")
    with pytest.raises(ArgumentError, match="low < high"):
        fb.fit(model, data, {"c": (1, 0)}, kind="steady_state")
    with pytest.raises(ArgumentError, match="'y' is no state or output"):
        fb.fit(model, data, {"c": (0, 1)}, kind="steady_state", outputs=["y"])
    with pytest.raises(ArgumentError, match=r"needs its times, data\['t'\]"):
        fb.fit(model, {"x": [0.0, 0.1]}, {"c": (0, 1)})
    with pytest.raises(ArgumentError, match="jacobian must be one of"):
        fb.fit(model, data, {"c": (0, 1)}, kind="steady_state", jacobian="analytic")
    with pytest.raises(ArgumentError, match="kind must be one of"):
        fb.fit(model, data, {"c": (0, 1)}, kind="static")


def test_a_parameter_the_data_do_not_fix_has_no_finite_interval():
    """The damper b does not move a steady state: its column of the (sensitivity) Jacobian is zero, and
    its standard error is infinite, not the zero a pseudo-inverse gives; c's is unchanged."""
    model = fb.compile(COMPLIANT)
    loads = np.array([0.5, 1.0, 2.0, 4.0])
    x = 0.02 * loads + 1e-3 * np.random.default_rng(4).standard_normal(loads.size)
    data = [{"params": {"F": F}, "x": xj} for F, xj in zip(loads, x)]
    both = fb.fit(model, data, {"c": (1e-3, 1.0, 0.05), "b": (0.1, 10.0, 1.0)}, kind="steady_state",
                  jacobian="sensitivities")
    alone = fb.fit(model, data, {"c": (1e-3, 1.0, 0.05)}, kind="steady_state", jacobian="sensitivities")
    assert both.unidentified == ("b",) and alone.unidentified == ()
    assert both.stderr["b"] == np.inf and both.confidence_intervals["b"] == (-np.inf, np.inf)
    assert both.estimate["c"] == pytest.approx(alone.estimate["c"], rel=1e-9)
    assert "not identified by the data" in str(both)


# Two models with more than one equilibrium, known in closed form (the load F pushes a mass, with a damper,
# onto a spring whose force is not monotonic in its stretch q):
# a snap-through spring, k q + k3 q^3 with k < 0: wells at q = +-sqrt(-k/k3); three rests (roots of
# k3 q^3 + k q - F, the middle one unstable) while |F| < 2/(3 sqrt 3) |k| sqrt(-k/k3), beyond one;
SNAP_THROUGH = """fingerbg 1
param k = -50.0
param k3 = 5000.0
param F = 0.0
Se push(e = F)
I mass(mass = 0.1)
C spring(e = k*q + k3*q^3)
R damper(resistance = 1.0)
1 v
push -> v -> mass, spring, damper
output x = spring.q
"""
# a spring that softens past q1 and stiffens again past q2 (switching modes: two max()): e = k q below q1,
# 10 - 100 q between (k = 100), 200 q - 20 beyond q2; for 0 < F < 5 (k = 100) the stable rests are F/k
# (both switches off) and (F + 20)/200 (both on).
BUCKLING = SNAP_THROUGH.replace("param k3 = 5000.0", "param q1 = 0.05\nparam q2 = 0.1").replace(
    "param k = -50.0", "param k = 100.0").replace("C spring(e = k*q + k3*q^3)",
                                                  "C spring(e = k*q - 200*max(q - q1, 0) + 300*max(q - q2, 0))")


def real_roots(*coefficients):
    roots = np.roots(coefficients)
    return np.sort(roots[np.abs(roots.imag) < 1e-12].real)


def test_steady_residuals_do_not_depend_on_the_history():
    """The same parameters after different histories give the same residuals, bit for bit.  Under F = 0.5
    the snap-through spring with k3 = 5000 has three rests (roots of k3 q^3 - 50 q - 0.5), and the
    experiment's start (q = 0.1) leads to the upper one, whether or not k3 = 2e5 (a single rest, near
    0.019) was visited first.  From that rest as a warm start Newton goes to the unstable middle one,
    which the branch check reports."""
    model = fb.compile(SNAP_THROUGH)
    lower, middle, upper = real_roots(5000.0, 0.0, -50.0, -0.5)
    data = {"x": 0.0, "params": {"F": 0.5}, "guess": {"spring.q": 0.1}}
    bounds = {"k3": (100.0, 1e6, 5000.0)}
    fresh = fitting.objective(model, data, bounds, kind="steady_state")
    at_start = fresh([5000.0])
    assert at_start[0] == pytest.approx(upper, rel=1e-9)
    travelled = fitting.objective(model, data, bounds, kind="steady_state")
    for k3 in (2e4, 1e6, 5e4, 2e5):
        travelled([k3])
    assert travelled([2e5])[0] == pytest.approx(real_roots(2e5, 0.0, -50.0, -0.5)[0], rel=1e-9)
    assert np.array_equal(travelled([5000.0]), at_start)
    (disagreement,) = travelled.branch_check([5000.0])
    assert disagreement.cold["x"] == pytest.approx(upper, rel=1e-9)
    assert disagreement.warm["x"] == pytest.approx(middle, rel=1e-9) and disagreement.same_modes
    assert "from the previous solution" in str(disagreement)
    # from a point in the same well the warm start agrees: nothing reported
    travelled([4000.0])
    travelled([5000.0])
    assert travelled.branch_check([5000.0]) == ()
    # with the sensitivities as the Jacobian, the same: dx/dk3 = -x^3 / (3 k3 x^2 - 50) on the upper well
    slopes = fitting.objective(model, data, bounds, kind="steady_state", jacobian="sensitivities")
    slopes([2e5])
    assert slopes.jacobian([5000.0])[0, 0] == pytest.approx(-upper**3 / (3 * 5000.0 * upper**2 - 50.0), rel=1e-7)
    assert np.array_equal(slopes([5000.0]), at_start)


def test_steady_residuals_with_switching_modes_do_not_depend_on_the_history():
    """The buckling spring at k = 100, F = 2: from its start (q = 0) the lower rest F/k with both switches
    off, also after k = 15 was visited (whose only rest, (F + 20)/(k + 100), has them on); from that
    solution the upper rest (F + 20)/200, on other modes, which the branch check reports."""
    model = fb.compile(BUCKLING)
    data = {"x": 0.0, "params": {"F": 2.0}, "guess": {"spring.q": 0.0}}
    fresh = fitting.objective(model, data, {"k": (10.0, 400.0, 100.0)}, kind="steady_state")
    assert fresh([100.0])[0] == pytest.approx(2.0 / 100.0, rel=1e-12)
    travelled = fitting.objective(model, data, {"k": (10.0, 400.0, 100.0)}, kind="steady_state")
    assert travelled([15.0])[0] == pytest.approx(22.0 / 115.0, rel=1e-12)
    assert np.array_equal(travelled([100.0]), fresh([100.0]))
    (disagreement,) = travelled.branch_check([100.0])
    assert disagreement.warm["x"] == pytest.approx(22.0 / 200.0, rel=1e-12)
    assert disagreement.same_modes is False and "other switching modes" in str(disagreement)


def test_steady_state_fit_on_a_bistable_spring():
    """Rests on the buckling spring's lower branch, x_j = F_j / k + noise under four loads: the closed-form
    k = sum F^2 / sum F x, from two starts (the path of each through the parameters differs), and the
    branch check at the estimate finds nothing (the lower branch only, from each experiment's start)."""
    model = fb.compile(BUCKLING)
    loads = np.array([1.0, 2.0, 3.0, 4.0])
    x = loads / 100.0 + 2e-4 * np.random.default_rng(8).standard_normal(loads.size)
    data = [{"params": {"F": F}, "x": xj, "guess": {"spring.q": 0.0}} for F, xj in zip(loads, x)]
    closed = (loads @ loads) / (loads @ x)
    fits = [fb.fit(model, data, {"k": (85.0, 400.0, start)}, kind="steady_state") for start in (90.0, 350.0)]
    for result in fits:
        assert result.estimate["k"] == pytest.approx(closed, rel=1e-7)
        assert result.branches == ()
        assert "branch check: each steady state" in str(result)
    unchecked = fb.fit(model, data, {"k": (85.0, 400.0, 90.0)}, kind="steady_state", branch_check=False)
    assert unchecked.branches is None and unchecked.estimate == fits[0].estimate


def test_a_steady_state_that_fails_from_its_start_is_continued_from_the_fits_start():
    """The buckling spring (k = 100) under F = 6 from q = 0: the soft mode's rest lies past q1, the middle
    mode's below it, and the modes do not settle.  The fit's objective then continues the rest from its
    solution at the fit's start (F = 12, on the upper branch from q = 0) along the segment to F = 6: the
    upper rest (F + 20)/200, the same after any history; an experiment that fails from its start and at
    the fit's start is a FitError naming both."""
    model = fb.compile(BUCKLING)
    data = {"x": 0.0, "guess": {"spring.q": 0.0}}
    with pytest.raises(fb.SteadyStateError, match="do not settle"):
        model.steady_state(params={"F": 6.0}, guess={"spring.q": 0.0})
    fresh = fitting.objective(model, data, {"F": (-5.0, 20.0, 12.0)}, kind="steady_state")
    assert fresh([6.0])[0] == pytest.approx(26.0 / 200.0, rel=1e-12)
    travelled = fitting.objective(model, data, {"F": (-5.0, 20.0, 12.0)}, kind="steady_state")
    for F in (2.0, 15.0, 3.0):
        travelled([F])
    assert np.array_equal(travelled([6.0]), fresh([6.0]))
    # where the start solves it, no continuation: F = -2 from q = 0 is the lower rest F/k (the upper branch
    # ends at F = 0)
    assert fresh([-2.0])[0] == pytest.approx(-2.0 / 100.0, rel=1e-12)
    stuck = fitting.objective(model, {"x": 0.0, "guess": {"spring.q": 0.0}, "params": {"k": 100.0}},
                              {"F": (5.5, 9.0, 8.0)}, kind="steady_state")
    with pytest.raises(fitting.FitError, match="from its start: .*; at the fit.s start"):
        stuck([6.0])
