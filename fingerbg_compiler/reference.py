"""The pure-Python reference: the same `StateEquations`, lambdified to numpy.

It evaluates exactly the assignment sequence the C code evaluates (passed to
`sympy.lambdify` as its common-subexpression list), and integrates it with
scikits.odes CVODE (BDF, Newton, dense: the method of the C path) or with
scipy's `solve_ivp` BDF.  It is the correctness cross-check and the benchmark
baseline; the right-hand side runs in Python, once per call.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import sympy as sp

from .equations import StateEquations
from .errors import FingerbgError, SimulationError
from .info import default_functions, encoded_widths, width_functions
from .inputs import InputFeed
from .sequence import Assignment, LinearSolve, NewtonSolve, as_expr
from .simulation import Event, Simulator, SolverOptions
from .switching import mode_symbol
from .timescales import surface_timescales

# The scan of the surfaces of time alone, as in the C runtime (csrc/fbg_runtime.c: timed_spacing,
# timed_floor, FBG_TIMED_STUCK): samples half a radian of the local frequency apart, never closer
# than 1e-12 max(1, |t|); a surface that keeps the scan at that floor is left to CVODE and reported.
TIMED_FRACTION = 0.5
TIMED_STUCK = 1000


def _safe_symbols(equations: StateEquations):
    """Rename every symbol to a plain identifier (model names like 'spring.q' are not).

    The inputs come after the parameters and the modes of switching surfaces after them, as in the C code."""
    t = sp.Symbol("t", real=True)
    xs = [sp.Symbol(f"x_{i}", real=True) for i in range(len(equations.states))]
    n_slots = len(equations.parameters) + len(equations.inputs)
    ps = [sp.Symbol(f"p_{i}", real=True) for i in range(n_slots + len(equations.surfaces))]
    table = {equations.time: t}
    table.update({s.symbol: x for s, x in zip(equations.states, xs)})
    table.update({p.symbol: q for p, q in zip(equations.parameters + equations.inputs, ps)})
    table.update({mode_symbol(k): ps[n_slots + k] for k in range(len(equations.surfaces))})
    return t, xs, ps, table


def _function(args, steps, results, table, prefix):
    """f(t, x, p) evaluating a straight-line program and returning `results`.

    Plain assignments are handed to lambdify as its common-subexpression list, so Python runs
    exactly the sequence the C code runs; an algebraic loop (LinearSolve) splits the program
    into stages around a numerical solve (numpy.linalg.solve)."""
    names = dict(table)
    for i, target in enumerate(t for a in steps for t in a.targets):
        names[target] = sp.Symbol(f"{prefix}{i}", real=True)
    outputs = [as_expr(r).xreplace(names) for r in results]
    if not any(isinstance(a, (LinearSolve, NewtonSolve)) for a in steps):
        sequence = [(names[a.target], a.expr.xreplace(names)) for a in steps]
        return sp.lambdify(args, outputs, modules=["math"], cse=lambda exprs: (sequence, list(exprs)))

    known: list[sp.Symbol] = []  # values computed by earlier stages, passed to later ones
    stages = []
    run: list[Assignment] = []

    def close_run():
        if run:
            sequence = [(names[a.target], a.expr.xreplace(names)) for a in run]
            targets = [names[a.target] for a in run]
            stages.append(("run", sp.lambdify(args + [list(known)], targets, modules=["math"],
                                              cse=lambda exprs, seq=sequence: (seq, list(exprs)))))
            known.extend(targets)
            run.clear()

    for a in steps:
        if isinstance(a, LinearSolve):
            close_run()
            entries = [e.xreplace(names) for e in a.exprs]
            stages.append(("solve", len(a.targets), sp.lambdify(args + [list(known)], entries, modules=["math"])))
            known.extend(names[u] for u in a.targets)
        elif isinstance(a, NewtonSolve):
            close_run()
            unknowns = [names[u] for u in a.targets]
            system = [e.xreplace(names) for e in a.residuals + a.jacobian]
            guess = sp.lambdify(args + [list(known)], [g.xreplace(names) for g in a.guess], modules=["math"])
            stages.append(("newton", len(a.targets), guess,
                           sp.lambdify(args + [list(known), unknowns], system, modules=["math"]), a.origin))
            known.extend(unknowns)
        else:
            run.append(a)
    close_run()
    final = sp.lambdify(args + [list(known)], outputs, modules=["math"])

    def evaluate(t, x, p):
        values: list[float] = []
        for stage in stages:
            if stage[0] == "run":
                values.extend(stage[1](t, x, p, values))
            elif stage[0] == "newton":
                values.extend(_newton(stage, t, x, p, values))
            else:
                n, entries = stage[1], stage[2](t, x, p, values)
                matrix = np.array(entries[: n * n], dtype=float).reshape(n, n)
                try:
                    values.extend(np.linalg.solve(matrix, np.array(entries[n * n:], dtype=float)))
                except np.linalg.LinAlgError:
                    raise FingerbgError(f"the algebraic loop's matrix is singular at t = {t}") from None
        return final(t, x, p, values)

    return evaluate


def _newton(stage, t, x, p, values) -> list[float]:
    """Damped Newton's method for a nonlinear algebraic loop, as in the generated C."""
    from .codegen import NEWTON_MAX_ITERATIONS, NEWTON_RESIDUAL, NEWTON_STALL, NEWTON_TOLERANCE

    _, n, guess, system, origin = stage

    def evaluate(u):
        try:
            entries = np.array(system(t, x, p, values, list(u)), dtype=float)
        except (OverflowError, ValueError, ZeroDivisionError):
            return np.full(n, np.inf), None
        return entries[:n], entries[n:].reshape(n, n)

    u = np.array(guess(t, x, p, values), dtype=float)
    first, change, norm = None, np.inf, np.inf
    for _ in range(NEWTON_MAX_ITERATIONS + 1):
        r, jac = evaluate(u)
        norm = np.max(np.abs(r)) if n else 0.0
        first = norm if first is None else first
        if not np.isfinite(norm):
            break
        try:
            d = np.linalg.solve(jac, r)
        except np.linalg.LinAlgError:
            break
        lam = 1.0
        for halving in range(41):
            w = u - lam * d
            change = np.max(np.abs(lam * d) / (1 + np.abs(w)))
            trial = np.max(np.abs(evaluate(w)[0]))
            if (np.isfinite(trial) and trial <= norm) or change <= NEWTON_TOLERANCE:
                break
            lam *= 0.5
        else:
            break
        u = w
        if change <= NEWTON_TOLERANCE:
            return list(u)
    if first is not None and np.isfinite(norm) and (change <= NEWTON_STALL or norm <= NEWTON_RESIDUAL * first):
        return list(u)  # stalled at round-off: accept, as the C code does
    raise FingerbgError(f"Newton's method did not converge in the {origin.split('; ')[0]} at t = {t}")


@dataclass
class _TimedScan:
    """The scan's record over one run: samples at the floor spacing per surface of time alone, and
    the surfaces given up on (surface -> from when)."""

    stuck: list
    unresolved: dict


def _timed_floor(t: float) -> float:
    return 1e-12 * max(1.0, abs(t))


def _timed_spacing(d, t: float) -> float:
    """The sample spacing of a surface of time alone from g and its first three time derivatives, as
    timed_spacing in csrc/fbg_runtime.c: half a radian of the local frequency."""
    g, d1, d2, d3 = (float(v) for v in d)
    if g == 0.0 and d1 == 0.0:
        return _timed_floor(t)
    w2 = max(abs(d2 / g) if g else 0.0, abs(d3 / d1) if d1 else 0.0)
    if not np.isfinite(w2):
        return _timed_floor(t)
    return np.inf if w2 == 0.0 else max(TIMED_FRACTION / np.sqrt(w2), _timed_floor(t))


def _cause(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def _recoverable_rhs(f, plist, failure: dict):
    """The CVODE right-hand side callback of scikits.odes.  A law that cannot be evaluated at a trial
    point (math.sqrt of a negative value inside a Newton iteration, an overflow, a singular algebraic
    loop) or gives a non-finite value returns 1, CVODE's recoverable failure: it retries with a
    smaller step, as it does when the C right-hand side gives NaN.  Any other exception is fatal (-1).
    The last failure is kept in `failure` (t, cause) for the message if CVODE gives up."""
    def rhs(t, x, xdot):
        try:
            xdot[:] = f(t, list(x), plist)
        except (ArithmeticError, ValueError, FingerbgError) as exc:
            failure.update(t=t, cause=f"the right-hand side could not be evaluated ({_cause(exc)})")
            return 1
        except Exception as exc:  # (escaping the callback, it would become an opaque SystemError)
            failure.update(t=t, cause=f"the right-hand side raised {_cause(exc)}")
            return -1
        if not np.isfinite(xdot).all():
            failure.update(t=t, cause="the right-hand side produced a non-finite value")
            return 1
        return 0
    return rhs


class ReferenceModel(Simulator):
    def __init__(self, equations: StateEquations, method: str = "cvode") -> None:
        super().__init__(equations.state_names, equations.parameter_names, equations.output_names,
                         default_functions(equations), width_functions(encoded_widths(equations)),
                         equations.input_names)
        self.equations = equations
        if method not in ("cvode", "scipy"):
            raise FingerbgError(f"unknown reference method {method!r}; use 'cvode' or 'scipy'")
        self.method = method
        t, xs, ps, table = _safe_symbols(equations)
        args = [t, xs, ps]
        self._feed: InputFeed | None = None  # the input tables of the run in progress
        self._rhs = self._fed(_function(args, equations.assignments, equations.derivatives, table, "v"))
        self._outputs = _function(args, equations.output_assignments, [o.expr for o in equations.outputs], table, "u")
        self._initial = sp.lambdify([ps], [s.initial.xreplace(table) for s in equations.states], modules="math")
        jac = equations.jacobian
        self._jac_values = self._fed(_function(args, jac.assignments, [e for _, _, e in jac.entries], table, "z"))
        self._jac_rows = np.array([r for r, _, _ in jac.entries], dtype=int)
        self._jac_cols = np.array([c for _, c, _ in jac.entries], dtype=int)
        self._roots = self._fed(_function(args, equations.root_assignments, equations.roots, table, "r"))
        self._modes = self._fed(_function(args, equations.mode_assignments, equations.mode_values, table, "s"))
        self.n_surfaces = len(equations.surfaces)
        scales = surface_timescales(equations)
        self._timed = [(k, sp.lambdify([t, ps], [d.xreplace(table) for d in ds], modules="math"))
                       for k, ds in zip(scales.timed, scales.derivatives)]

    def _fed(self, f):
        """f(t, x, p), the tabulated inputs written into p at t first (during a run with tables)."""
        def evaluate(t, x, p):
            if self._feed is not None:
                self._feed.write(t, p)
            return f(t, x, p)
        return evaluate

    def _with_modes(self, t: float, x, p) -> list:
        modes = [float(m) for m in self._modes(t, list(x), list(p) + [0.0] * self.n_surfaces)]
        return list(p) + modes

    def jacobian(self, t: float, x, params: dict | None = None) -> np.ndarray:
        """The analytic Jacobian df/dx, evaluated in Python, as a dense array."""
        return self._dense_jacobian(float(t), list(x), self._with_modes(t, x, self.parameter_vector(params)))

    def _dense_jacobian(self, t, x, plist) -> np.ndarray:
        n = len(self.state_names)
        dense = np.zeros((n, n))
        dense[self._jac_rows, self._jac_cols] = self._jac_values(t, x, plist)
        return dense

    def initial_state(self, p: np.ndarray) -> np.ndarray:
        return np.array(self._initial(list(p) + [0.0] * self.n_surfaces), dtype=float).reshape(len(self.state_names))

    def rhs(self, t: float, x, params: dict | None = None) -> np.ndarray:
        p = self._with_modes(t, x, self.parameter_vector(params))
        return np.array(self._rhs(float(t), list(x), p), dtype=float)

    def _integrate(self, times, x0, p, options: SolverOptions, t0: float, progress: bool | None = False,
                   inputs: list | None = None):
        """Integrate segment by segment: each switching event and each breakpoint of the input tables
        ends a segment and restarts the integrator there (as the C runtime does).  `progress` is not
        shown here."""
        self._feed = InputFeed(inputs, len(self.parameter_names)) if inputs else None
        try:
            if self._feed is not None:
                self._feed.piece(t0)
            return self._integrate_segments(times, x0, p, options, t0)
        finally:
            self._feed = None

    def _integrate_segments(self, times, x0, p, options: SolverOptions, t0: float):
        n = len(self.state_names)
        plist = self._with_modes(t0, x0, p)  # the RHS closures read the current modes from here
        segment = self._cvode if self.method == "cvode" else self._scipy
        states = np.empty((len(times), n))
        events, info = [], {}
        t, x, i = t0, np.array(x0, dtype=float), 0
        if self.n_surfaces:  # starting exactly on a surface: the side the trajectory moves to
            g = self._surface_values(t0, x, plist)
            for k in self._settle(t0, x, plist, [k for k in range(self.n_surfaces) if abs(g[k]) <= 1e-14]):
                events.append(Event(float(t0), k, 1 if plist[len(p) + k] else -1, self.equations.surfaces[k].describe()))
        while i < len(times) and times[i] <= t:
            states[i] = x
            i += 1
        # (A model without states has nothing to integrate: scikits.odes would crash on a system
        # of size 0; its outputs are functions of t and the parameters.)
        scan = _TimedScan([0] * len(self._timed), {})
        while i < len(times) and n > 0:
            values, root, stats = self._segment(segment, times[i:], t, x, plist, options, scan)
            for key, value in stats.items():
                info[key] = info.get(key, 0) + value if isinstance(value, (int, np.integer)) else value
            states[i:i + len(values)] = values
            i += len(values)
            if root is None:
                break
            t, x, crossed = root
            if crossed is None:  # a breakpoint of the input tables: the next piece, and the surfaces its jump crossed
                self._feed.piece(t)
                g = self._surface_values(t, x, plist) if self.n_surfaces else []
                crossed = [k for k in range(self.n_surfaces) if ((g[k] < 0) if plist[len(p) + k] else (g[k] > 0))]
            before = plist[len(p):]
            for k in crossed:
                plist[len(p) + k] = 1.0 - plist[len(p) + k]
            g = self._surface_values(t, x, plist)
            self._settle(t, x, plist, sorted(set(crossed) | {k for k in range(self.n_surfaces) if abs(g[k]) <= 1e-14}))
            for k in range(self.n_surfaces):
                if plist[len(p) + k] != before[k]:
                    events.append(Event(float(t), k, 1 if plist[len(p) + k] else -1,
                                        self.equations.surfaces[k].describe()))
            # an output time on the switch itself, or within roundoff of it (as is_initial_time in C)
            while i < len(times) and times[i] - t <= 4 * np.finfo(float).eps * max(abs(t), abs(times[i])):
                states[i] = x
                i += 1
        info["events"] = events
        info["n_events"] = len(events)
        info["warnings"] = [f"switching surface {k} ({self.equations.surfaces[k].describe()}) changes faster than its "
                            f"crossings can be followed from t = {t_k:.9g} on; crossings closer together than one "
                            f"solver step may have been missed" for k, t_k in scan.unresolved.items()]
        outputs = np.array([self._output_row(t, x, plist) for t, x in zip(times, states)], dtype=float)
        outputs = outputs.reshape(len(times), len(self.output_names))
        return states, outputs, info

    def _output_row(self, t, x, plist) -> list:
        if self._feed is not None:
            self._feed.piece(t)
            self._feed.write(t, plist)
        return self._outputs(t, list(x), plist)

    def _segment(self, segment, times, t, x, plist, options: SolverOptions, scan: "_TimedScan"):
        """One segment of `segment` (scikits.odes or scipy) from (t, x) over the output `times`, ended
        early at the next crossing of a surface of time alone: CVODE sees roots only at the ends of its
        steps and misses two crossings within one (issue 13), so these are found from g itself."""
        stop = self._next_timed_crossing(t, float(times[-1]), plist, scan) if self._timed else None
        feed = self._feed
        if feed is not None and feed.piece_end <= float(times[-1]) and (stop is None or feed.piece_end < stop[0]):
            stop = (feed.piece_end, None)  # a breakpoint: no integrator step spans it
        if stop is None:
            return segment(times, t, x, plist, options)
        t_stop, k = stop
        values, root, stats = segment(np.append(times[times < t_stop], t_stop), t, x, plist, options)
        if root is not None:  # a surface of the states first (its rows all come before t_stop)
            return values, root, stats
        return values[:-1], (t_stop, values[-1], None if k is None else [k]), stats

    def _timed_disagrees(self, j: int, g: float, plist) -> bool:
        """Has the j-th surface of time alone, at value g, the other sign than its frozen mode says?"""
        return g < 0.0 if plist[len(plist) - self.n_surfaces + self._timed[j][0]] != 0.0 else g > 0.0

    def _next_timed_crossing(self, t_from: float, t_to: float, plist, scan: "_TimedScan"):
        """(a time just past the first crossing after t_from, its surface) among the surfaces of time
        alone, or None before t_to.  Sampled as the C runtime scans, then bracketed by bisection."""
        previous, a = t_from, t_from + _timed_floor(t_from)
        while True:
            samples = [(j, self._timed[j][1](a, plist)) for j, (k, _) in enumerate(self._timed) if k not in scan.unresolved]
            crossed = [j for j, d in samples if self._timed_disagrees(j, d[0], plist)]
            if crossed:
                return min((self._bracket(j, previous, a, plist), self._timed[j][0]) for j in crossed)
            if a >= t_to or not samples:
                return None
            spacing, narrowest = min((_timed_spacing(d, a), j) for j, d in samples)
            if spacing <= _timed_floor(a):
                scan.stuck[narrowest] += 1
                if scan.stuck[narrowest] > TIMED_STUCK:  # left to CVODE's own root finding, and reported
                    scan.unresolved[self._timed[narrowest][0]] = a
            previous, a = a, min(a + spacing, t_to)

    def _bracket(self, j: int, agrees: float, disagrees: float, plist) -> float:
        """A time within 1e-12 max(1, |t|) past the crossing of surface j between the two times."""
        while disagrees - agrees > _timed_floor(disagrees):
            middle = 0.5 * (agrees + disagrees)
            if self._timed_disagrees(j, self._timed[j][1](middle, plist)[0], plist):
                disagrees = middle
            else:
                agrees = middle
        return disagrees

    def _settle(self, t, x, plist, surfaces) -> list[int]:
        """On surface k (|g_k| <= 1e-14) take the side the trajectory moves to, as the C runtime
        does: mode 1 needs g > 0 after a probe with mode 1's dynamics, mode 0 needs g <= 0 after
        one with mode 0's, two explicit Euler steps (two, so that a state at rest, whose g moves
        only through the acceleration, is judged too).  The side g ends on counts, not only the
        way it moves: a state a hair off the surface and moving along it must keep the side it
        is on, or no later crossing is ever seen (fbg_runtime.c, settle_mode).  Returns the
        surfaces changed."""
        base, changed = len(plist) - self.n_surfaces, []
        h = 1e-7 * max(1.0, abs(t))
        for k in surfaces:
            original, g_after = plist[base + k], []
            for side in (0.0, 1.0):
                plist[base + k] = side
                x1 = np.asarray(x) + h * np.asarray(self._rhs(t, list(x), plist), dtype=float)
                x2 = x1 + h * np.asarray(self._rhs(t + h, list(x1), plist), dtype=float)
                g_after.append(self._surface_values(t + 2 * h, x2, plist)[k])
            if g_after[1] > 0:
                plist[base + k] = 1.0
            elif g_after[0] <= 0:
                plist[base + k] = 0.0
            else:
                plist[base + k] = original
                raise SimulationError(f"sliding on switching surface {k} ({self.equations.surfaces[k].describe()}): "
                                      "neither side of the switch is consistent, so the law chatters; smooth this "
                                      "law (argument smooth = width) or model the stick phase", 1, "FBG_ERR_CHATTER",
                                      float(t))
            if plist[base + k] != original:
                changed.append(k)
        return changed

    def _surface_values(self, t, x, plist) -> np.ndarray:
        return np.asarray(self._roots(t, list(x), plist), dtype=float).reshape(self.n_surfaces)

    def _cvode(self, times, t0, x0, plist, options: SolverOptions):
        """One segment with scikits.odes CVODE: up to the last time, or to the first switching event."""
        from scikits.odes import ode

        n = len(x0)
        failure: dict = {}
        rhs = _recoverable_rhs(self._rhs, plist, failure)

        atol = options.atol[0] if options.atol.size == 1 else options.atol
        extra = {}
        if options.h_max:
            extra["max_step_size"] = options.h_max
        if options.h_init:
            extra["first_step_size"] = options.h_init
        if options.max_order:
            extra["max_order_bdf"] = options.max_order
        if self.n_surfaces:
            def roots(t, x, g):
                try:
                    g[:] = self._surface_values(t, x, plist)
                except Exception as exc:  # (an exception inside the callback would be a SystemError)
                    failure.update(t=t, cause=f"the switching surfaces could not be evaluated: {_cause(exc)}")
                    return -1
                return 0
            extra.update(rootfn=roots, nr_rootfns=self.n_surfaces)
        solver = ode("cvode", rhs, old_api=False, lmm_type="BDF", nonlinsolver="newton", linsolver="dense",
                     rtol=options.rtol, atol=atol, max_steps=options.max_steps, **extra)
        try:
            sol = solver.solve(np.concatenate([[t0], times]), np.array(x0, dtype=float))
        except SystemError as exc:  # a Python exception that escaped a callback all the same
            raise SimulationError(f"a model function raised {_cause(exc.__context__ or exc)}", -1, "CVODE",
                                  float(failure.get("t", t0))) from None
        values = np.asarray(sol.values.y, dtype=float).reshape(-1, n)[1:]
        stats = {"solver": "scikits.odes CVODE BDF, Newton, dense (Python RHS)"}
        info = solver.get_info() if hasattr(solver, "get_info") else None  # older releases lack it
        if info:
            stats.update(steps=info.get("NumSteps"), rhs_evals=info.get("NumRhsEvals"),
                         err_test_fails=info.get("NumErrTestFails"))
        if sol.flag == 2:  # ROOT_RETURN: a surface crossed zero
            t_root = float(np.atleast_1d(sol.roots.t)[0])
            x_root = np.asarray(sol.roots.y, dtype=float).reshape(-1, n)[0]
            g = np.abs(self._surface_values(t_root, x_root, plist))
            crossed = [k for k in range(self.n_surfaces) if g[k] <= max(1e-9, 10 * g.min())]
            return values[times[: len(values)] < t_root], (t_root, x_root, crossed), stats
        if sol.flag < 0:
            t_reached = float(sol.errors.t) if sol.errors.t is not None else float(t0)
            message = str(sol.message)
            if failure:
                message = f"{failure['cause']} at t = {failure['t']:.17g} (the last failure); {message}"
            raise SimulationError(message, int(sol.flag), "CVODE", t_reached)
        return values, None, stats

    def _scipy(self, times, t0, x0, plist, options: SolverOptions):
        """One segment with scipy's BDF: up to the last time, or to the first switching event."""
        from scipy.integrate import solve_ivp

        f = self._rhs
        atol = options.atol[0] if options.atol.size == 1 else options.atol
        extra = {"max_step": options.h_max} if options.h_max else {}
        if options.h_init:
            extra["first_step"] = options.h_init
        if options.linear_solver != "dense-fd":  # the analytic Jacobian, unless asked for differences
            extra["jac"] = lambda t, x: self._dense_jacobian(t, list(x), plist)
        events = []
        for k in range(self.n_surfaces):
            # only the crossing that leaves the current mode: mode 1 (g > 0) ends when g falls below
            # 0, mode 0 when g rises above it.  scipy counts g = 0 -> 0 as a crossing, so a segment
            # that starts on the surface would end at once: the event is offset by a hair (1e-12)
            # towards the side being left.
            on = plist[len(plist) - self.n_surfaces + k]
            offset = 1e-12 if on else -1e-12

            def event(t, x, k=k, offset=offset):
                return self._surface_values(t, x, plist)[k] + offset
            event.terminal = True
            event.direction = -1 if on else 1
            events.append(event)
        last = {"t": t0}

        def rhs(t, x):
            last["t"] = t
            return f(t, list(x), plist)
        try:
            sol = solve_ivp(rhs, (t0, float(times[-1])), np.array(x0, dtype=float), method="BDF", t_eval=times,
                            rtol=options.rtol, atol=atol, events=events or None, **extra)
        except (ArithmeticError, ValueError, FingerbgError) as exc:  # scipy has no recoverable failure
            raise SimulationError(f"the right-hand side could not be evaluated at t = {last['t']:.17g}: "
                                  f"{_cause(exc)}", -1, "solve_ivp", float(last["t"])) from None
        stats = {"solver": "scipy solve_ivp BDF (Python RHS" + (", analytic Jacobian)" if "jac" in extra else ")"),
                 "rhs_evals": int(sol.nfev), "jac_evals": int(sol.njev)}
        if sol.status == -1:
            raise SimulationError(str(sol.message), int(sol.status), "solve_ivp",
                                  float(sol.t[-1]) if len(sol.t) else t0)
        # no output time before an event: scipy returns an empty list
        values = np.asarray(sol.y, dtype=float).reshape(len(x0), -1).T.copy()
        if sol.status == 1:  # a terminal event
            hits = [(float(te[0]), k) for k, te in enumerate(sol.t_events) if len(te)]
            t_root = min(t for t, _ in hits)
            crossed = [k for t, k in hits if t == t_root]
            x_root = sol.y_events[crossed[0]][0]
            return values, (t_root, np.asarray(x_root, dtype=float), crossed), stats
        return values, None, stats
