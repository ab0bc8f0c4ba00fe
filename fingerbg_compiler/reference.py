"""The pure-Python reference: the same `StateEquations`, lambdified to numpy.

It evaluates exactly the assignment sequence the C code evaluates (passed to
`sympy.lambdify` as its common-subexpression list), and integrates it with
scikits.odes CVODE (BDF, Newton, dense: the method of the C path) or with
scipy's `solve_ivp` BDF.  It is the correctness cross-check and the benchmark
baseline; the right-hand side runs in Python, once per call.
"""
from __future__ import annotations

import numpy as np
import sympy as sp

from .equations import StateEquations
from .errors import FingerbgError, SimulationError
from .simulation import Result, Simulator, SolverOptions


def _safe_symbols(equations: StateEquations):
    """Rename every symbol to a plain identifier (model names like 'spring.q' are not)."""
    t = sp.Symbol("t", real=True)
    xs = [sp.Symbol(f"x_{i}", real=True) for i in range(len(equations.states))]
    ps = [sp.Symbol(f"p_{i}", real=True) for i in range(len(equations.parameters))]
    table = {equations.time: t}
    table.update({s.symbol: x for s, x in zip(equations.states, xs)})
    table.update({p.symbol: q for p, q in zip(equations.parameters, ps)})
    return t, xs, ps, table


def _function(args, assignments, results, table, prefix):
    names = dict(table)
    for i, a in enumerate(assignments):
        names[a.target] = sp.Symbol(f"{prefix}{i}", real=True)
    sequence = [(names[a.target], a.expr.xreplace(names)) for a in assignments]
    outputs = [sp.sympify(r).xreplace(names) for r in results]
    return sp.lambdify(args, outputs, modules=["math", "numpy"], cse=lambda exprs: (sequence, list(exprs)))


class ReferenceModel(Simulator):
    def __init__(self, equations: StateEquations, method: str = "cvode") -> None:
        super().__init__(equations)
        if method not in ("cvode", "scipy"):
            raise FingerbgError(f"unknown reference method {method!r}; use 'cvode' or 'scipy'")
        self.method = method
        t, xs, ps, table = _safe_symbols(equations)
        args = [t, xs, ps]
        self._rhs = _function(args, equations.assignments, equations.derivatives, table, "v")
        self._outputs = _function(args, equations.output_assignments, [o.expr for o in equations.outputs], table, "u")
        self._initial = sp.lambdify([ps], [s.initial.xreplace(table) for s in equations.states], modules="math")
        jac = equations.jacobian
        self._jac_values = _function(args, jac.assignments, [e for _, _, e in jac.entries], table, "z")
        self._jac_rows = np.array([r for r, _, _ in jac.entries], dtype=int)
        self._jac_cols = np.array([c for _, c, _ in jac.entries], dtype=int)

    def jacobian(self, t: float, x, params: dict | None = None) -> np.ndarray:
        """The analytic Jacobian df/dx, evaluated in Python, as a dense array."""
        return self._dense_jacobian(float(t), list(x), list(self.parameter_vector(params)))

    def _dense_jacobian(self, t, x, plist) -> np.ndarray:
        n = len(self.state_names)
        dense = np.zeros((n, n))
        dense[self._jac_rows, self._jac_cols] = self._jac_values(t, x, plist)
        return dense

    def initial_state(self, p: np.ndarray) -> np.ndarray:
        return np.array(self._initial(list(p)), dtype=float).reshape(len(self.state_names))

    def rhs(self, t: float, x, params: dict | None = None) -> np.ndarray:
        p = list(self.parameter_vector(params))
        return np.array(self._rhs(float(t), list(x), p), dtype=float)

    def _integrate(self, times, x0, p, options: SolverOptions, t0: float):
        plist = list(p)
        if self.method == "cvode":
            states, info = self._cvode(times, x0, plist, options, t0)
        else:
            states, info = self._scipy(times, x0, plist, options, t0)
        outputs = np.array([self._outputs(t, list(x), plist) for t, x in zip(times, states)], dtype=float)
        outputs = outputs.reshape(len(times), len(self.output_names))
        return states, outputs, info

    def _cvode(self, times, x0, plist, options: SolverOptions, t0: float):
        from scikits.odes import ode

        f = self._rhs
        n = len(x0)

        def rhs(t, x, xdot):
            xdot[:] = f(t, list(x), plist)
            return 0

        atol = options.atol[0] if options.atol.size == 1 else options.atol
        extra = {}
        if options.h_max:
            extra["max_step_size"] = options.h_max
        if options.h_init:
            extra["first_step_size"] = options.h_init
        if options.max_order:
            extra["max_order_bdf"] = options.max_order
        solver = ode("cvode", rhs, old_api=False, lmm_type="BDF", nonlinsolver="newton", linsolver="dense",
                     rtol=options.rtol, atol=atol, max_steps=options.max_steps, **extra)
        grid = np.concatenate([[t0], times]) if times[0] > t0 else times
        sol = solver.solve(grid, np.array(x0, dtype=float))
        values = np.asarray(sol.values.y, dtype=float).reshape(-1, n)
        if times[0] > t0:
            values = values[1:]
        info = {"solver": "scikits.odes CVODE BDF, Newton, dense (Python RHS)"}
        try:
            s = solver.get_info()
            info.update(steps=s.get("NumSteps"), rhs_evals=s.get("NumRhsEvals"), jac_evals=s.get("DlsNumJacEvals"),
                        err_test_fails=s.get("NumErrTestFails"))
        except Exception:  # statistics are a courtesy; older releases lack get_info
            pass
        if not sol.flag >= 0:
            t_reached = float(sol.errors.t) if sol.errors.t is not None else float(t0)
            partial = Result(times[: len(values)], self.state_names, self.output_names, values,
                             np.zeros((len(values), len(self.output_names))), info)
            raise SimulationError(str(sol.message), int(sol.flag), "CVODE", t_reached, partial)
        return values, info

    def _scipy(self, times, x0, plist, options: SolverOptions, t0: float):
        from scipy.integrate import solve_ivp

        f = self._rhs
        atol = options.atol[0] if options.atol.size == 1 else options.atol
        extra = {"max_step": options.h_max} if options.h_max else {}
        if options.h_init:
            extra["first_step"] = options.h_init
        t_end = float(times[-1])
        if t_end == t0:
            return np.tile(x0, (len(times), 1)), {"solver": "scipy solve_ivp BDF"}
        if options.linear_solver != "dense-fd":  # the analytic Jacobian, unless asked for differences
            extra["jac"] = lambda t, x: self._dense_jacobian(t, list(x), plist)
        sol = solve_ivp(lambda t, x: f(t, list(x), plist), (t0, t_end), np.array(x0, dtype=float), method="BDF",
                        t_eval=times, rtol=options.rtol, atol=atol, **extra)
        info = {"solver": "scipy solve_ivp BDF (Python RHS" + (", analytic Jacobian)" if "jac" in extra else ")"),
                "rhs_evals": int(sol.nfev), "jac_evals": int(sol.njev)}
        if not sol.success:
            raise SimulationError(str(sol.message), int(sol.status), "solve_ivp",
                                  float(sol.t[-1]) if len(sol.t) else t0)
        return sol.y.T.copy(), info
