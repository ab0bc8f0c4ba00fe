"""Foreign tools on the same state equations, for bench/run_bench.py: CasADi's cvodes and JiTCODE.

Optional.  To measure them, install (JiTCODE also needs symengine, which pip brings, and a C compiler):

    pip install casadi jitcode

(measured with casadi 3.8.2, jitcode 1.7.3, jitcxde_common 1.5.6, symengine 0.15.0).  Without them the
benchmark still runs and its table says "not installed".

Both tools get exactly what our C path gets: the `StateEquations` of a model, the parameters as run-time
inputs (not folded in as numbers), the initial state, the output grid and the tolerances.

* CasADi: the straight-line program is walked node by node into SX, in order (each assignment's
  target becomes the SX expression of its right-hand side, so later steps share it: no symbolic
  substitution beyond what SX's own expression graph does).  `casadi.integrator("F", "cvodes", ...)`
  then builds the SX function and its Jacobian by AD and runs SUNDIALS CVODES (BDF, Newton; CasADi's
  default linear solver).  Construction time = translation + integrator construction; optionally with
  the oracle functions JIT-compiled to C (`jit` on, through CasADi's "shell" compiler plugin).
* JiTCODE: it takes one symengine expression per derivative, so the program is substituted into each
  derivative (the expression-swell approach the project avoids; fine for these small models; JiTCODE's
  `helpers` would take a straight-line program, but that is not what is measured here).  The
  parameters are `control_pars`.  With its defaults JiTCODE simplifies f (n <= 10) and the symbolic
  Jacobian through sympy, writes C and compiles it (its own flags: -O3 -ffast-math -march=native).
  (Without the simplification gcc took over a minute on tumbling_body's unsimplified Jacobian.)
  Integration: `set_integrator("LSODA")`, scipy's solve_ivp LSODA stepped from Python with the
  compiled f and Jacobian, one `integrate(t)` call per output time.  ("vode" with method="bdf", the
  closest to CVODE, was tried and dropped: on pendulum_compliant it ran ~300 s and missed the answer.)

Neither tool has our exact switching (root functions, modes frozen between events, restarts).  A
model with switching surfaces is given to them smoothed instead: `smoothed_text` rewrites the model
with the language's model-wide `option switching = smooth(w)`, which replaces every switch by a
smooth blend of width w (switching.py), so the equations have no surfaces; the benchmark runs our C
path on the same smoothed model as the row they are compared with.  Models with algebraic-loop
solves (`LinearSolve`, `NewtonSolve` steps) are skipped for both tools, with the reason, and so is
JiTCODE where the derivatives with the program substituted in would be too large (`jitcode_size`).
"""
from __future__ import annotations

import contextlib
import math
import os
import re
import sys
import time
from pathlib import Path

import numpy as np
import sympy as sp

from fingerbg_compiler.sequence import Assignment, LinearSolve, NewtonSolve


class Unsupported(Exception):
    """The translator cannot express this model (the message says why)."""


def versions() -> dict[str, str | None]:
    """Installed versions of the foreign tools (None: not installed)."""
    found: dict[str, str | None] = {}
    try:
        import casadi
        found["casadi"] = casadi.__version__
    except Exception:  # ImportError, or a broken binary wheel
        found["casadi"] = None
    try:
        import importlib
        from importlib.metadata import version

        import symengine
        importlib.import_module("jitcode")  # importable, not only installed
        found["jitcode"] = f"{version('jitcode')} (symengine {symengine.__version__})"
    except Exception:
        found["jitcode"] = None
    return found


def loop_reason(equations) -> str | None:
    """Why the foreign tools cannot take these equations even smoothed (an algebraic loop), or None."""
    if any(isinstance(a, LinearSolve) for a in equations.assignments):
        return "skipped: algebraic loop (LinearSolve step)"
    if any(isinstance(a, NewtonSolve) for a in equations.assignments):
        return "skipped: nonlinear algebraic loop (NewtonSolve step)"
    return None


def skip_reason(equations) -> str | None:
    """Why the foreign tools do not run these equations as they are, or None."""
    if equations.surfaces:
        return f"skipped: {len(equations.surfaces)} switching surface(s) (needs events and mode flips)"
    return loop_reason(equations)


_IMPORT = re.compile(r'^([ \t]*import[ \t]+)"([^"\n]*)"', re.MULTILINE)
_OPTION = re.compile(r'^[ \t]*option[ \t]+switching[ \t]*=.*$', re.MULTILINE)


def smoothed_text(source, width: float) -> str:
    """The model (a path, or model text whose imports are absolute) with every switch smoothed:
    its imports made absolute (so the text compiles from anywhere) and its own `option switching`
    replaced by `option switching = smooth(width)`, the language's model-wide smoothing."""
    if isinstance(source, os.PathLike):
        base, text = Path(source).resolve().parent, Path(source).read_text(encoding="utf-8")
        text = _IMPORT.sub(lambda m: f'{m.group(1)}"{(base / m.group(2)).resolve()}"', text)
    else:
        text = str(source)
    return _OPTION.sub("", text).rstrip("\n") + f"\noption switching = smooth({float(width)!r})\n"


JITCODE_MAX_OPS = 20_000  # tumbling_body (~4e3) already takes JiTCODE a minute of symbolic work


def jitcode_size(equations) -> int:
    """A lower bound on the size (operations) of the derivatives with the program substituted in, as
    JiTCODE gets them: each target counts the operations of its right-hand side plus the size of every
    target it reads (once per target read, not per occurrence), without building the trees."""
    size: dict = {}

    def of(expr) -> int:
        return int(sp.count_ops(expr)) + sum(size.get(s, 0) for s in expr.free_symbols)

    for a in equations.assignments:
        if isinstance(a, Assignment):
            size[a.target] = of(a.expr)
    return sum(of(d) for d in equations.derivatives)


# ---------------------------------------------------------------------------------------------
# sympy -> another symbolic library, by walking the tree


def _number(node) -> float:
    value = float(node)
    if not math.isfinite(value):
        raise Unsupported(f"non-finite constant {node}")
    return value


class _Walker:
    """Translate sympy trees node by node; `env` maps sympy symbols to target expressions.

    `ops` names the target library's operations; memoised per node so a subtree shared inside
    one sympy tree is translated once."""

    def __init__(self, env: dict, ops: dict):
        self.env = env
        self.ops = ops
        self.memo: dict = {}

    def __call__(self, node):
        try:
            return self.memo[node]
        except KeyError:
            pass
        out = self._walk(node)
        self.memo[node] = out
        return out

    def _walk(self, node):
        ops = self.ops
        if node.is_Symbol:
            if node not in self.env:
                raise Unsupported(f"unknown symbol {node}")
            return self.env[node]
        if node.is_Number or node.is_NumberSymbol:  # Integer, Rational, Float, pi, E
            return ops["const"](_number(node))
        if node is sp.true:
            return ops["const"](1.0)
        if node is sp.false:
            return ops["const"](0.0)
        if isinstance(node, sp.Add):
            args = [self(a) for a in node.args]
            total = args[0]
            for a in args[1:]:
                total = total + a
            return total
        if isinstance(node, sp.Mul):
            args = [self(a) for a in node.args]
            product = args[0]
            for a in args[1:]:
                product = product * a
            return product
        if isinstance(node, sp.Pow):
            base, exponent = node.args
            b = self(base)
            if exponent == sp.S.Half:
                return ops["sqrt"](b)
            if exponent == -sp.S.Half:
                return 1.0 / ops["sqrt"](b)
            if exponent == -1:
                return 1.0 / b
            if exponent.is_Integer and abs(int(exponent)) <= 4:  # short products, as a C compiler would
                k = int(exponent)
                result = b
                for _ in range(abs(k) - 1):
                    result = result * b
                return 1.0 / result if k < 0 else result
            return ops["pow"](b, self(exponent))
        if isinstance(node, sp.Piecewise):
            result = None
            for expr, cond in reversed(node.args):
                value = self(expr)
                if result is None:
                    if cond is not sp.true:
                        raise Unsupported("Piecewise without an otherwise branch")
                    result = value
                else:
                    result = ops["if_else"](self(cond), value, result)
            return result
        if isinstance(node, (sp.Max, sp.Min)):
            fn = ops["fmax" if isinstance(node, sp.Max) else "fmin"]
            args = [self(a) for a in node.args]
            result = args[0]
            for a in args[1:]:
                result = fn(result, a)
            return result
        if isinstance(node, sp.Rel):
            a, b = self(node.lhs), self(node.rhs)
            return ops[type(node).__name__](a, b)
        if isinstance(node, (sp.And, sp.Or)):
            args = [self(a) for a in node.args]
            fn = ops["and" if isinstance(node, sp.And) else "or"]
            result = args[0]
            for a in args[1:]:
                result = fn(result, a)
            return result
        if isinstance(node, sp.Not):
            return ops["not"](self(node.args[0]))
        name = type(node).__name__
        if name in ops.get("functions", {}):
            return ops["functions"][name](*[self(a) for a in node.args])
        raise Unsupported(f"no translation for sympy node {name} ({node})")


def _casadi_ops():
    import casadi as ca

    functions = {name: getattr(ca, name) for name in
                 ("sin", "cos", "tan", "exp", "log", "tanh", "sinh", "cosh", "asin", "acos", "atan")}
    functions.update(Abs=ca.fabs, sign=ca.sign, atan2=ca.atan2, Heaviside=lambda x: ca.if_else(x > 0, 1, 0))
    return {
        "const": lambda v: ca.SX(v), "sqrt": ca.sqrt, "pow": lambda a, b: a ** b,
        "if_else": lambda c, a, b: ca.if_else(c, a, b), "fmax": ca.fmax, "fmin": ca.fmin,
        "StrictLessThan": lambda a, b: a < b, "LessThan": lambda a, b: a <= b,
        "StrictGreaterThan": lambda a, b: a > b, "GreaterThan": lambda a, b: a >= b,
        "Equality": lambda a, b: a == b, "Unequality": lambda a, b: a != b,
        "and": ca.logic_and, "or": ca.logic_or, "not": ca.logic_not, "functions": functions,
    }


def _symengine_ops():
    import symengine as se

    functions = {name: getattr(se, name) for name in
                 ("sin", "cos", "tan", "exp", "log", "tanh", "sinh", "cosh", "asin", "acos", "atan")}
    functions.update(Abs=se.Abs, sign=se.sign, atan2=se.atan2)

    def if_else(c, a, b):
        return se.Piecewise((a, c), (b, True))

    return {
        "const": lambda v: se.Integer(int(v)) if float(v).is_integer() and abs(v) < 2**53 else se.RealDouble(v),
        "sqrt": se.sqrt, "pow": lambda a, b: a ** b, "if_else": if_else,
        "fmax": lambda a, b: se.Max(a, b), "fmin": lambda a, b: se.Min(a, b),
        "StrictLessThan": se.Lt, "LessThan": se.Le, "StrictGreaterThan": se.Gt, "GreaterThan": se.Ge,
        "Equality": se.Eq, "Unequality": se.Ne, "and": se.And, "or": se.Or, "not": se.Not,
        "functions": functions,
    }


def _run_program(equations, env: dict, ops: dict) -> list:
    """Evaluate the assignments in order in the target library; return the derivatives there."""
    for a in equations.assignments:
        if not isinstance(a, Assignment):
            raise Unsupported(f"algebraic loop ({type(a).__name__} step)")
        env[a.target] = _Walker(env, ops)(a.expr)
    walk = _Walker(env, ops)
    return [walk(d) for d in equations.derivatives]


@contextlib.contextmanager
def _quiet():
    """Silence the C-level stdout and stderr (file descriptors 1 and 2) of a tool's compiler chatter,
    which Python-level redirection cannot catch."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    with open(os.devnull, "wb") as sink:
        os.dup2(sink.fileno(), 1)
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            for fd, copy in zip((1, 2), saved):
                os.dup2(copy, fd)
                os.close(copy)


@contextlib.contextmanager
def _in_dir(folder):
    """Run a tool's compiler in a scratch folder: CasADi's shell compiler writes its C file and
    objects in the working directory, and setuptools (under JiTCODE) reads a pyproject.toml there."""
    cwd = os.getcwd()
    if folder:
        os.chdir(folder)
    try:
        yield
    finally:
        os.chdir(cwd)


# ---------------------------------------------------------------------------------------------
# CasADi


def casadi_cvodes(equations, x0, p, times, rtol, atol, max_steps, jit=False, workdir=None):
    """Build CasADi's cvodes integrator on the equations.

    Returns (run, setup_seconds, info): `run()` integrates once and returns (states, stats)."""
    import casadi as ca

    start = time.perf_counter()
    n, m = len(equations.states), len(equations.parameters)
    x = ca.SX.sym("x", n)
    p_sym = ca.SX.sym("p", m)
    t = ca.SX.sym("t")
    env = {equations.time: t}
    env.update({s.symbol: x[i] for i, s in enumerate(equations.states)})
    env.update({q.symbol: p_sym[i] for i, q in enumerate(equations.parameters)})
    rhs = ca.vertcat(*_run_program(equations, env, _casadi_ops()))
    translate_s = time.perf_counter() - start
    dae = {"x": x, "p": p_sym, "t": t, "ode": rhs}
    opts = {"abstol": float(atol), "reltol": float(rtol), "max_num_steps": int(max_steps),
            "disable_internal_warnings": True}
    if jit:  # CasADi >= 3.6: the integrator's own "jit" compiles its oracle functions (dae, daeF, jacF)
        opts.update(jit=True, compiler="shell",
                    jit_options={"flags": ["-O2", "-g0", "-fno-math-errno"], "verbose": False})  # our C flags
    with _in_dir(workdir), _quiet():
        integrator = ca.integrator("F", "cvodes", dae, float(times[0]), [float(v) for v in times], opts)
    setup_s = time.perf_counter() - start
    x0 = np.asarray(x0, dtype=float)
    p = np.asarray(p, dtype=float)

    def run():
        out = integrator(x0=x0, p=p)
        stats = integrator.stats()
        if not stats.get("success", True):
            raise RuntimeError(f"CasADi cvodes failed: {stats.get('return_status', stats)}")
        return np.array(out["xf"]).T.reshape(len(times), n), {
            "steps": stats.get("nsteps"), "rhs_evals": stats.get("nfevals"), "jac_evals": stats.get("n_call_jacF")}

    info = {"translate_seconds": translate_s, "sx_nodes": int(ca.Function("f", [t, x, p_sym], [rhs]).n_nodes())}
    return run, setup_s, info


# ---------------------------------------------------------------------------------------------
# JiTCODE


def _count_ops(exprs) -> int:
    import symengine as se

    return int(sum(se.count_ops(e) for e in exprs))


def jitcode_ode(equations, x0, p, times, rtol, atol, max_steps, method="LSODA", workdir=None):
    """Build and compile a JiTCODE ODE on the equations (the program substituted into each derivative).

    Returns (run, setup_seconds, info)."""
    import symengine as se
    from jitcode import jitcode
    from jitcode import t as jt
    from jitcode import y as jy

    start = time.perf_counter()
    n = len(equations.states)
    pars = [se.Symbol(f"p{i}") for i in range(len(equations.parameters))]
    env = {equations.time: jt}
    env.update({s.symbol: jy(i) for i, s in enumerate(equations.states)})
    env.update({q.symbol: pars[i] for i, q in enumerate(equations.parameters)})
    # Each target is bound to its full expression, so each derivative is one tree with the
    # whole program substituted in: the expression-swell approach.
    derivatives = _run_program(equations, env, _symengine_ops())
    ode = jitcode(derivatives, n=n, control_pars=pars, verbose=False)
    with _in_dir(workdir), _quiet():  # set_integrator derives the Jacobian and compiles f and J
        ode.set_integrator(method, rtol=rtol, atol=atol)
    ode.set_parameters(*[float(v) for v in p])
    setup_s = time.perf_counter() - start
    x0 = np.asarray(x0, dtype=float)

    def run():
        ode.set_initial_value(x0, float(times[0]))
        states = np.empty((len(times), n))
        states[0] = x0
        for i in range(1, len(times)):
            states[i] = ode.integrate(float(times[i]))
        stats = {}
        backend = getattr(ode.integrator, "backend", None)  # solve_ivp methods count their calls
        if backend is not None and hasattr(backend, "nfev"):
            stats["rhs_evals"] = int(backend.nfev)
        if backend is not None and hasattr(backend, "njev"):
            stats["jac_evals"] = int(backend.njev)
        return states, stats

    program_ops = sum(sp.count_ops(e) for a in equations.assignments for e in a.exprs) \
        + sum(sp.count_ops(d) for d in equations.derivatives)
    info = {"program_ops": int(program_ops), "substituted_ops": _count_ops(derivatives)}
    return run, setup_s, info
