"""Parameter estimation: `fit(model, data, params={"k": (lo, hi)}, ...)`.

Weighted nonlinear least squares with scipy.optimize.least_squares (trust-region reflective, within
the bounds) on the residuals w (model - data) of one or more experiments: simulated trajectories
(`kind="trajectory"`) or steady states (`kind="steady_state"`, `Model.steady_state`).  The Jacobian
of the residuals is taken by finite differences of the simulations, or, with
`jacobian="sensitivities"`, from the forward sensitivities integrated with them (CVODES:
`simulate(sensitivities=...)`) or, for steady states, from the implicit function theorem at each
equilibrium (`steady_state(sensitivities=...)`: one sparse linear solve), one simulation or
steady state per Jacobian instead of one per parameter and without the finite differences'
truncation error.  The covariance is the Gauss-Newton one,
(J^T J)^-1 scaled by the residual variance (or not, `absolute_sigma=True`, when the weights are
1/sigma of a known noise), with t-distribution confidence intervals.

Steady states are a function of the parameters.  A model can have several equilibria (a snap-through
spring, a band slack or taut, a friction contact that sticks anywhere), and the one a solver reaches
depends on where it starts.  Warm-starting each evaluation from the last one's solution made the
residuals depend on the order least_squares visited the parameters (a branch left once was never
found again), so the rule is: every steady state of a fit is solved from its experiment's own start
(its "guess", or without one the model's initial state at those parameters), whatever was evaluated
before.  Only if that solve fails is the steady state continued, in CONTINUATION_STEPS equal steps
(then four times as many), along the straight segment from the fit's start parameters (where it is
solved from the experiment's start) to those asked for, each step from the last one's solution: a
fixed path, so again a function of the parameters.  The same parameters give the same residuals,
bit for bit (`objective` builds the function least_squares sees, to call it yourself).  The finite
differences of a steady-state fit solve theta + h from theta's solution (`difference_jacobian`): from
the experiment's start each solve has an error of the solver's tolerance, which the step would divide
(measured on the planar finger: with scipy's differences of such solves the fit stopped after 20
evaluations at cost 0.1795, against 0.1660 with the sensitivities).

A branch check (`fit(branch_check=True)`, the default) then solves each experiment at the estimate
again from the solution at the point evaluated before it (the warm start a continuation would use)
and reports in `FitResult.branches` where the two disagree: other switching modes, or an observed
value apart by more than BRANCH_TOLERANCE (relative).  A disagreement
says the estimate's equilibria are not the only ones near the fit's path: the estimate is that of the
branch reached from the experiments' starts, and a start nearer the wanted branch is the remedy.
"""
from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from .analysis import SteadyStateError
from .errors import FingerbgError
from .simulation import ArgumentError, brief, real_number

KINDS = ("trajectory", "steady_state")
JACOBIANS = ("finite-differences", "sensitivities")
# Defaults for the simulations of a fit (tighter than simulate's: a finite difference divides their error by
# the parameter step): overridden by the caller's own simulate keywords.
FIT_SIMULATION = {"rtol": 1e-10, "atol": 1e-12, "max_steps": 10**6}
# The branch check's bound on |warm - cold| / max(|warm|, |cold|) of an observed value: the same equilibrium
# solved from two starts agrees to about the solver's tolerance (steady_state's tol 1e-9 on the rates), the
# equilibria of another branch differ at O(1) (tests/test_fitting.py's springs: 10 % and more).
BRANCH_TOLERANCE = 1e-6
CONTINUATION_STEPS = (4, 16)  # a steady state that fails from its start: continued from the fit's start (docstring)


@dataclass(frozen=True)
class Experiment:
    """One experiment: its conditions (fixed parameters, initial states or held states), its
    times (trajectory) and the observed values by name."""

    conditions: dict
    initial: dict | None
    fixed: dict | None
    t: np.ndarray | None
    observed: dict  # name -> array (trajectory: one per time; steady state: one value)


@dataclass(frozen=True)
class BranchDisagreement:
    """One steady-state experiment whose equilibrium at the estimate depends on the start: `cold` the
    observed values from its own start (what the fit used), `warm` those from the solution at the
    point evaluated before ({} if that solve failed: `note` says why)."""

    experiment: int
    cold: dict
    warm: dict
    same_modes: bool
    note: str = ""

    def __str__(self) -> str:
        if not self.warm:
            return f"experiment {self.experiment}: {self.note}"
        values = ", ".join(f"{n} {self.cold[n]:.6g} (from its start) vs {self.warm[n]:.6g}" for n in self.cold)
        return (f"experiment {self.experiment}: {values} (from the previous solution)"
                f"{'' if self.same_modes else '; other switching modes'}")


@dataclass(frozen=True)
class FitResult:
    """The estimate, its covariance and confidence intervals, and how well the model fits."""

    names: tuple[str, ...]
    estimate: dict
    covariance: np.ndarray
    stderr: dict
    confidence_intervals: dict  # name -> (low, high) at `level`
    level: float
    correlation: np.ndarray
    residuals: np.ndarray  # weighted, model - data, all experiments
    report: dict  # per observed name: n, rms, max_abs (unweighted), weighted_rms
    cost: float  # sum of squared weighted residuals / 2
    chi2: float
    dof: int
    nfev: int
    njev: int
    success: bool
    message: str
    at_bounds: tuple[str, ...]  # parameters the estimate sits on a bound of (their intervals are not reliable)
    seconds: float
    unidentified: tuple[str, ...] = ()  # parameters along a null direction of J (the data do not fix them): infinite stderr
    # steady states: the experiments whose equilibrium at the estimate depends on the start (module docstring);
    # None: not checked (trajectories, branch_check=False, or a fit of one evaluation)
    branches: tuple[BranchDisagreement, ...] | None = None

    def __str__(self) -> str:
        lines = [(f"fit: {self.message} ({self.nfev} evaluations, {self.seconds:.3g} s); chi2 = {self.chi2:.4g}, "
                  f"dof = {self.dof}")]
        for n in self.names:
            low, high = self.confidence_intervals[n]
            lines.append(f"  {n} = {self.estimate[n]:.6g} +- {self.stderr[n]:.3g}  ({self.level:.0%}: {low:.6g} .. "
                         f"{high:.6g}){'  at a bound' if n in self.at_bounds else ''}"
                         f"{'  not identified by the data' if n in self.unidentified else ''}")
        for n, r in self.report.items():
            lines.append(f"  residual {n}: rms {r['rms']:.3g}, max {r['max_abs']:.3g} over {r['n']} points")
        if self.branches:
            lines.append(f"  branch check: {len(self.branches)} steady state(s) depend on the start at the estimate "
                         "(another equilibrium near the fit's path):")
            lines += [f"    {b}" for b in self.branches]
        elif self.branches is not None:
            lines.append("  branch check: each steady state at the estimate is the same from the previous solution")
        return "\n".join(lines)


def fit(model, data, params: Mapping, *, outputs=None, weights=None, kind: str = "trajectory",
        jacobian: str = "finite-differences", absolute_sigma: bool = False, level: float = 0.95,
        diff_step: float = 1e-5, tolerance: float = 1e-10, max_nfev: int | None = None, branch_check: bool = True,
        **simulate_kwargs) -> FitResult:
    """Estimate `params` ({name: (low, high)} or {name: (low, high, start)}; the start defaults to
    the model's value, or the middle of the bounds) from `data`.

    `data`: one experiment or a list of them.  A trajectory experiment is a Result, or a mapping with
    "t" (the times) and observed series by name (states or outputs; NaN: not observed), plus optional
    "params" (the experiment's own fixed parameter values) and "initial" (initial states).  A steady-state
    experiment is a mapping of observed values by name, plus optional "params", "fixed" (held states,
    `Model.steady_state`) and "guess".  `outputs`: the names fitted (default: every name observed).
    `weights`: 1/sigma, one number, or by name a number or an array like the data.  The remaining
    keywords go to `simulate` (trajectory) or `steady_state`.  `diff_step`: the relative parameter
    step of the finite differences; `tolerance`: least_squares' ftol, xtol and gtol.  Steady states are
    each solved from their experiment's start; `branch_check` reports those that another start (the
    previous solution) takes to another equilibrium at the estimate (`FitResult.branches`; module
    docstring)."""
    level = real_number("level", level)
    if not 0 < level < 1:
        raise ArgumentError(f"level must be between 0 and 1, got {level}")
    problem = objective(model, data, params, outputs=outputs, weights=weights, kind=kind, jacobian=jacobian,
                        **simulate_kwargs)
    low, high, start = problem.low, problem.high, problem.start
    scale = np.where(start != 0, np.abs(start), np.where(np.isfinite(high - low), high - low, 1.0))
    began = time.perf_counter()
    from scipy.optimize import least_squares

    if problem.sensitivities:
        jac = problem.jacobian
    elif kind == "steady_state":
        jac = lambda theta: problem.difference_jacobian(theta, diff_step)  # noqa: E731 (see the method)
    else:
        jac = "2-point"
    solution = least_squares(problem, start, jac=jac,
                             bounds=(low, high), method="trf", x_scale=scale,
                             diff_step=diff_step, ftol=tolerance, xtol=tolerance, gtol=tolerance, max_nfev=max_nfev)
    seconds = time.perf_counter() - began
    result = _result(problem.names, solution, problem, low, high, absolute_sigma, level, seconds)
    if branch_check and kind == "steady_state":
        result = replace(result, branches=problem.branch_check(solution.x))
    return result


def objective(model, data, params: Mapping, *, outputs=None, weights=None, kind: str = "trajectory",
              jacobian: str = "finite-differences", **simulate_kwargs) -> Residuals:
    """The function `fit` minimises: theta (the values of `params`, in their order) -> the weighted
    residuals, with its `jacobian(theta)` (jacobian="sensitivities"), `branch_check(theta)`, and the
    bounds and start (`names`, `low`, `high`, `start`).  The arguments are fit's."""
    if kind not in KINDS:
        raise ArgumentError(f"kind must be one of {', '.join(KINDS)}, got {brief(kind)}")
    if jacobian not in JACOBIANS:
        raise ArgumentError(f"jacobian must be one of {', '.join(JACOBIANS)}, got {brief(jacobian)}")
    names, low, high, start = _parameter_bounds(model, params)
    experiments = [_experiment(model, e, kind, i) for i, e in enumerate(_experiment_list(data))]
    fitted = _fitted_names(model, experiments, outputs)
    weight_of = _weights(weights, fitted, experiments)
    options = {**FIT_SIMULATION, **simulate_kwargs} if kind == "trajectory" else dict(simulate_kwargs)
    problem = Residuals(model, kind, names, experiments, fitted, weight_of, options, jacobian == "sensitivities")
    problem.low, problem.high, problem.start = low, high, start
    return problem


def _parameter_bounds(model, params):
    if not isinstance(params, Mapping) or not params:
        raise ArgumentError(f"params must be a dict of parameter names to (low, high) bounds, got {brief(params)}")
    defaults = model.defaults
    names, low, high, start = [], [], [], []
    for name, spec in params.items():
        if name not in defaults:
            raise ArgumentError(f"params: unknown parameter {name!r}; the model's parameters are: "
                                f"{', '.join(model.parameter_names) or 'none'}")
        if not isinstance(spec, Sequence) or isinstance(spec, str) or len(spec) not in (2, 3):
            raise ArgumentError(f"params[{name!r}] must be (low, high) or (low, high, start), got {brief(spec)}")
        lo = real_number(f"the low bound of {name!r}", spec[0], finite=False)
        hi = real_number(f"the high bound of {name!r}", spec[1], finite=False)
        if not lo < hi or math.isnan(lo) or math.isnan(hi):
            raise ArgumentError(f"params[{name!r}]: the bounds must have low < high, got {spec[0]}, {spec[1]}")
        if len(spec) == 3:
            x0 = real_number(f"the start of {name!r}", spec[2])
        else:
            x0 = defaults[name] if lo <= defaults[name] <= hi else (lo + hi) / 2 if math.isfinite(hi - lo) else None
        if x0 is None or not lo <= x0 <= hi:
            raise ArgumentError(f"params[{name!r}]: give a start within the bounds ({lo}, {hi}, start)")
        names.append(name)
        low.append(lo)
        high.append(hi)
        start.append(x0)
    return tuple(names), np.array(low), np.array(high), np.array(start, dtype=float)


def _experiment_list(data) -> list:
    if isinstance(data, Mapping) or hasattr(data, "state_names"):
        return [data]
    if isinstance(data, Sequence) and data and not isinstance(data, str):
        return list(data)
    raise ArgumentError(f"data must be an experiment (a Result or a dict of observed values) or a list of them, "
                        f"got {brief(data)}")


def _experiment(model, data, kind: str, index: int) -> Experiment:
    where = f"data[{index}]"
    if hasattr(data, "state_names") and hasattr(data, "t"):  # a Result: every series it holds
        if kind != "trajectory":
            raise ArgumentError(f"{where}: a simulation result is a trajectory, but kind is {kind!r}")
        observed = {n: np.asarray(data[n], dtype=float) for n in data.names}
        defaults = model.defaults  # (its own conditions: the parameters it was run with that are not defaults)
        conditions = {k: v for k, v in data.parameters.items() if k in defaults and v != defaults[k]}
        initial = dict(zip(data.state_names, data.states[0]))
        return Experiment(conditions, initial, None, np.asarray(data.t, dtype=float), observed)
    if not isinstance(data, Mapping):
        raise ArgumentError(f"{where} must be a dict of observed values (or a Result), got {brief(data)}")
    conditions = data.get("params") or {}
    if not isinstance(conditions, Mapping):
        raise ArgumentError(f"{where}['params'] must be a dict of parameter values, got {brief(conditions)}")
    special = {"t", "params", "initial", "fixed", "guess"}
    observed = {}
    for name, values in data.items():
        if name in special:
            continue
        try:
            observed[name] = np.asarray(values, dtype=float)
        except (TypeError, ValueError):
            raise ArgumentError(f"{where}[{name!r}] must be numbers, got {brief(values)}") from None
    if kind == "steady_state":
        for name, values in observed.items():
            if values.ndim:
                raise ArgumentError(f"{where}[{name!r}]: a steady state is observed as one number, got {values.shape}")
        return Experiment(dict(conditions), data.get("guess"), data.get("fixed"), None, observed)
    if "t" not in data:
        raise ArgumentError(f"{where}: a trajectory needs its times, data['t']")
    t = np.asarray(data["t"], dtype=float).reshape(-1)
    for name, values in observed.items():
        if values.shape != t.shape:
            raise ArgumentError(f"{where}[{name!r}] has shape {values.shape}; the times have {t.shape}")
    return Experiment(dict(conditions), data.get("initial"), None, t, observed)


def _fitted_names(model, experiments, outputs) -> tuple[str, ...]:
    known = set(model.state_names) | set(model.output_names)
    observed = [n for e in experiments for n in e.observed]
    if outputs is None:
        names = [n for n in dict.fromkeys(observed) if n in known]
        if not names:
            raise ArgumentError(f"the data observe no state or output of the model (they have {', '.join(observed) or 'nothing'})")
        return tuple(names)
    names = [outputs] if isinstance(outputs, str) else list(outputs)
    for name in names:
        if name not in known:
            raise ArgumentError(f"outputs: {name!r} is no state or output of the model")
        if name not in observed:
            raise ArgumentError(f"outputs: {name!r} is not in the data")
    return tuple(names)


def _weights(weights, names, experiments) -> dict:
    """1/sigma by name, as given (a number, or an array the shape of each experiment's data)."""
    if weights is None:
        return {n: 1.0 for n in names}
    if not isinstance(weights, Mapping):
        w = real_number("weights", weights)
        if w <= 0:
            raise ArgumentError(f"weights must be positive (1/sigma), got {w}")
        return {n: w for n in names}
    unknown = [n for n in weights if n not in names]
    if unknown:
        raise ArgumentError(f"weights: {unknown[0]!r} is not among the fitted names ({', '.join(names)})")
    out = {}
    for n in names:
        w = np.asarray(weights.get(n, 1.0), dtype=float)
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ArgumentError(f"weights[{n!r}] must be non-negative and finite (1/sigma)")
        out[n] = w
    return out


class Residuals:
    """theta -> the weighted residuals of every experiment (a failed simulation is a FitError).

    A function of theta alone: each steady state is solved from its experiment's own start, never from
    an earlier evaluation's solution (module docstring), so the last evaluation can be reused when
    theta comes again (least_squares asks the Jacobian, and `_result` the report, at points it has
    evaluated).  The steady states of the evaluation before the last are kept for `branch_check`."""

    def __init__(self, model, kind, names, experiments, fitted, weights, options, sensitivities=False) -> None:
        self.model, self.kind, self.names = model, kind, names
        self.experiments, self.fitted, self.weights, self.options = experiments, fitted, weights, options
        self.sensitivities = sensitivities  # simulate with them: the Jacobian comes with the residuals
        self.last: tuple | None = None  # (theta, predictions, their derivatives, steady states) of the last evaluation
        self.previous: tuple | None = None  # (theta, steady states) of the evaluation before it
        self.origins: dict[int, object] = {}  # experiment -> its steady state at the start (continuation's origin)
        self.low = self.high = self.start = None  # (set by `objective`)

    def predictions(self, theta) -> list[dict]:
        theta = np.array(theta, dtype=float)
        if self.last is not None and np.array_equal(self.last[0], theta):
            return self.last[1]
        values = dict(zip(self.names, map(float, theta)))
        out, slopes, states = [], [], []
        for k, e in enumerate(self.experiments):
            params = {**e.conditions, **values}
            try:
                if self.kind == "trajectory":
                    (predicted, slope), state = self._trajectory(e, params), None
                else:
                    state = self.steady(k, e, values)
                    predicted, slope = self._observed(e, state)
            except FingerbgError as exc:
                raise FitError(f"experiment {k} failed at {values}: {exc}") from exc
            out.append(predicted)
            slopes.append(slope)
            states.append(state)
        if self.last is not None and self.kind == "steady_state":
            self.previous = (self.last[0], self.last[3])
        self.last = (theta, out, slopes, states)
        return out

    def _trajectory(self, e: Experiment, params: dict):
        extra = {"sensitivities": self.names} if self.sensitivities else {}
        run = self.model.simulate(t_eval=e.t, t0=min(0.0, float(e.t[0])), params=params, initial=e.initial,
                                  **extra, **self.options)
        predicted = {n: run[n] for n in self.fitted if n in e.observed}
        if not self.sensitivities:
            return predicted, None
        return predicted, {n: np.stack([run.sensitivity(n, q) for q in self.names], axis=-1) for n in predicted}

    def solve(self, e: Experiment, params: dict, guess=None, sensitivities: bool = False):
        """The steady state of experiment `e` at `params`, from its own start (or from `guess`)."""
        extra = {"sensitivities": self.names} if sensitivities else {}
        return self.model.steady_state(params=params, guess=e.initial if guess is None else guess, fixed=e.fixed,
                                       **extra, **self.options)

    def steady(self, k: int, e: Experiment, values: dict):
        """Experiment k's steady state at the fitted `values`, by the rule of the module docstring: from
        its own start, or, if that fails, continued from its solution at the fit's start."""
        try:
            return self.solve(e, {**e.conditions, **values}, sensitivities=self.sensitivities)
        except SteadyStateError as exc:
            failure = exc
        origin = None if self.start is None else dict(zip(self.names, map(float, self.start)))
        if origin is None or origin == values:
            raise failure
        try:
            if k not in self.origins:
                self.origins[k] = self.solve(e, {**e.conditions, **origin})
        except SteadyStateError as exc:
            raise _both(failure, f"at the fit's start {origin}", exc) from exc
        for steps in CONTINUATION_STEPS:
            try:
                return self._continued(e, self.origins[k], origin, values, steps)
            except SteadyStateError as exc:
                last = exc
        raise _both(failure, f"continued from the fit's start {origin} in {CONTINUATION_STEPS[-1]} steps", last)

    def _continued(self, e: Experiment, ss, origin: dict, values: dict, steps: int):
        for i in range(1, steps + 1):
            partway = {n: origin[n] + i / steps * (values[n] - origin[n]) for n in values}
            ss = self.solve(e, {**e.conditions, **partway}, guess=ss, sensitivities=self.sensitivities and i == steps)
        return ss

    def _observed(self, e: Experiment, ss):
        predicted = {n: np.asarray(ss[n]) for n in self.fitted if n in e.observed}
        if not self.sensitivities:
            return predicted, None
        return predicted, {n: np.array([ss.sensitivity(n, q) for q in self.names]) for n in predicted}

    def branch_check(self, theta) -> tuple[BranchDisagreement, ...] | None:
        """Each steady state at theta solved again from the solution at the point evaluated before theta
        (the warm start of a continuation) against the one from its experiment's start: the experiments
        where the two are not the same equilibrium (other modes, or an observed value apart by more than
        BRANCH_TOLERANCE relative).  None if no other point was evaluated."""
        self.predictions(theta)
        if self.kind != "steady_state" or self.previous is None:
            return None
        values = dict(zip(self.names, map(float, theta)))
        disagree = []
        for k, (e, cold, start) in enumerate(zip(self.experiments, self.last[3], self.previous[1])):
            observed = {n: float(cold[n]) for n in self.fitted if n in e.observed}
            try:
                warm = self.solve(e, {**e.conditions, **values}, guess=start)
            except FingerbgError as exc:
                disagree.append(BranchDisagreement(k, observed, {}, False, f"from the previous solution: {exc}"))
                continue
            same_modes = bool(np.array_equal(warm.modes, cold.modes))
            again = {n: float(warm[n]) for n in observed}
            apart = [n for n in observed if abs(again[n] - observed[n])
                     > BRANCH_TOLERANCE * max(abs(again[n]), abs(observed[n]), 1e-300)]
            if apart or not same_modes:
                disagree.append(BranchDisagreement(k, observed, again, same_modes))
        return tuple(disagree)

    def difference_jacobian(self, theta, diff_step: float) -> np.ndarray:
        """d residuals / d theta by forward differences (scipy's step, diff_step max(1, |theta_i|), backward
        at an upper bound), each steady state at theta + h solved from its solution at theta: a solve from
        the experiment's start carries an error of the solver's tolerance, which the step would divide,
        and from theta's solution the difference follows theta's branch (as the sensitivities do)."""
        theta = np.array(theta, dtype=float)
        base = self(theta)
        states = self.last[3]
        columns = []
        for i in range(len(theta)):
            h = diff_step * max(1.0, abs(theta[i]))
            if self.high is not None and theta[i] + h > self.high[i]:
                h = -h
            moved = theta.copy()
            moved[i] += h
            values = dict(zip(self.names, map(float, moved)))
            predicted = []
            for k, (e, state) in enumerate(zip(self.experiments, states)):
                try:
                    ss = self.solve(e, {**e.conditions, **values}, guess=state)
                except FingerbgError as exc:
                    raise FitError(f"experiment {k} failed at {values} (a difference step): {exc}") from exc
                predicted.append({n: np.asarray(ss[n]) for n in self.fitted if n in e.observed})
            parts = [w * r for _, r, w in self.split(predicted)]
            columns.append((np.concatenate(parts) - base) / (moved[i] - theta[i]))
        return np.column_stack(columns) if columns else np.zeros((base.size, 0))

    def jacobian(self, theta) -> np.ndarray:
        """d residuals / d theta from the sensitivities, in the order of the residuals (least_squares
        asks at the point it has just evaluated: that simulation's sensitivities are used)."""
        self.predictions(theta)  # (the last evaluation's, when theta is its point)
        rows = []
        for e, slopes in zip(self.experiments, self.last[2]):
            for n, d in slopes.items():
                data = e.observed[n]
                mask = np.isfinite(data)
                w = np.broadcast_to(self.weights[n], data.shape)[mask]
                rows.append(w[:, None] * d[mask])
        return np.concatenate(rows) if rows else np.zeros((0, len(self.names)))

    def split(self, predictions):
        """Per experiment and name: (model - data, weight), NaN data left out."""
        for e, predicted in zip(self.experiments, predictions):
            for n, y in predicted.items():
                data = e.observed[n]
                w = np.broadcast_to(self.weights[n], data.shape)
                mask = np.isfinite(data)
                yield n, (y - data)[mask], w[mask]

    def __call__(self, theta) -> np.ndarray:
        parts = [w * r for _, r, w in self.split(self.predictions(theta))]
        return np.concatenate(parts) if parts else np.zeros(0)


def _both(failure: SteadyStateError, where: str, second: SteadyStateError) -> SteadyStateError:
    """A steady state that failed from its experiment's start and again `where`."""
    prefix = "error: no steady state found: "
    return SteadyStateError(f"from its start: {str(failure).removeprefix(prefix)}; {where}: "
                            f"{str(second).removeprefix(prefix)}", failure.residual_norm, failure.x, failure.modes)


class FitError(FingerbgError):
    """A simulation or steady state inside a fit failed."""


def _result(names, solution, problem, low, high, absolute_sigma, level, seconds) -> FitResult:
    from scipy import stats

    J, r = solution.jac, solution.fun
    m, n = J.shape
    dof = max(m - n, 0)
    chi2 = float(r @ r)
    JtJ = J.T @ J
    covariance = np.linalg.pinv(JtJ, rcond=1e-12, hermitian=True)
    if not absolute_sigma:
        covariance = covariance * (chi2 / dof if dof else np.inf)
    unidentified = _null_parameters(JtJ, np.where(solution.x != 0, np.abs(solution.x), 1.0))
    covariance[unidentified, :] = covariance[:, unidentified] = np.inf  # (pinv would give them zero variance)
    stderr = np.sqrt(np.clip(np.diag(covariance), 0, None))
    quantile = stats.norm.ppf((1 + level) / 2) if absolute_sigma or not dof else stats.t.ppf((1 + level) / 2, dof)
    estimate = solution.x
    with np.errstate(invalid="ignore", divide="ignore"):
        correlation = covariance / np.outer(stderr, stderr)
    report: dict = {}
    for name, res, w in problem.split(problem.predictions(estimate)):
        entry = report.setdefault(name, {"n": 0, "sum2": 0.0, "max_abs": 0.0, "wsum2": 0.0})
        entry["n"] += res.size
        entry["sum2"] += float(res @ res)
        entry["wsum2"] += float((w * res) @ (w * res))
        entry["max_abs"] = max(entry["max_abs"], float(np.max(np.abs(res), initial=0.0)))
    report = {k: {"n": v["n"], "rms": math.sqrt(v["sum2"] / v["n"]) if v["n"] else math.nan,
                  "max_abs": v["max_abs"], "weighted_rms": math.sqrt(v["wsum2"] / v["n"]) if v["n"] else math.nan}
              for k, v in report.items()}
    span = np.where(np.isfinite(high - low), high - low, np.maximum(np.abs(estimate), 1.0))
    at_bounds = tuple(nm for nm, x, lo, hi, s in zip(names, estimate, low, high, span)
                      if x - lo <= 1e-8 * s or hi - x <= 1e-8 * s)
    return FitResult(names, dict(zip(names, map(float, estimate))), covariance, dict(zip(names, map(float, stderr))),
                     {nm: (float(x - quantile * s), float(x + quantile * s)) for nm, x, s in zip(names, estimate, stderr)},
                     level, correlation, r, report, float(solution.cost), chi2, dof, int(solution.nfev),
                     int(solution.njev or 0), bool(solution.success), str(solution.message), at_bounds, seconds,
                     tuple(nm for nm, null in zip(names, unidentified) if null))


def _null_parameters(JtJ: np.ndarray, scale: np.ndarray, rcond: float = 1e-12) -> np.ndarray:
    """The parameters with a share in a null direction of J^T J in relative parameters (theta/scale;
    eigenvalue below rcond of the largest): the residuals do not depend on them there, so their
    variance is unbounded."""
    if not JtJ.size:
        return np.zeros(0, dtype=bool)
    values, vectors = np.linalg.eigh(JtJ * np.outer(scale, scale))
    null = vectors[:, values <= rcond * max(float(values.max()), 0.0)]
    return np.any(np.abs(null) > 1e-6, axis=1) if null.size else np.zeros(JtJ.shape[0], dtype=bool)
