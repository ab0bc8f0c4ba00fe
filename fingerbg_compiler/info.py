"""What a loaded model library needs from the front end, small enough to cache next to it.

`ModelInfo` holds the names of the states, parameters and outputs, the parameter defaults, the
descriptions of the switching surfaces and Newton loops (for events and error messages), the
causality warnings and the Jacobian's sparsity pattern.  It is written as JSON when a model is
compiled, so that compiling it again loads the library without any symbolic work.

A default that is an expression of earlier parameters is stored as a small tree of our own
(`["+", a, b]`, `["p", 3]` for parameter 3, numbers, a few functions) and evaluated with `math`:
nothing in the cache is ever executed as Python.  A default outside that vocabulary makes the
model uncacheable (it is then compiled as usual).
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass

import sympy as sp

from .sequence import NewtonSolve

_FUNCTIONS = {sp.sin: math.sin, sp.cos: math.cos, sp.tan: math.tan, sp.asin: math.asin, sp.acos: math.acos,
              sp.atan: math.atan, sp.atan2: math.atan2, sp.sinh: math.sinh, sp.cosh: math.cosh,
              sp.tanh: math.tanh, sp.exp: math.exp, sp.log: math.log, sp.Abs: abs, sp.Min: min, sp.Max: max}
_BY_NAME = {f.__name__: g for f, g in _FUNCTIONS.items()}


class Unsupported(Exception):
    pass


def encode(expr: sp.Expr, index: dict) -> object:
    """A parameter default as a JSON tree over the parameters' positions."""
    if not expr.free_symbols:
        value = float(expr)
        if not math.isfinite(value):
            raise Unsupported(str(expr))
        return value
    if expr.is_Symbol:
        return ["p", index[expr]]
    if isinstance(expr, sp.Add):
        return ["+", *[encode(a, index) for a in expr.args]]
    if isinstance(expr, sp.Mul):
        return ["*", *[encode(a, index) for a in expr.args]]
    if isinstance(expr, sp.Pow):
        return ["^", encode(expr.base, index), encode(expr.exp, index)]
    if expr.func in _FUNCTIONS:
        return [expr.func.__name__, *[encode(a, index) for a in expr.args]]
    raise Unsupported(type(expr).__name__)


def evaluate(tree, values) -> float:
    if isinstance(tree, (int, float)):
        return float(tree)
    op, *args = tree
    if op == "p":
        return float(values[args[0]])
    items = [evaluate(a, values) for a in args]
    if op == "+":
        return math.fsum(items)
    if op == "*":
        return math.prod(items)
    if op == "^":
        return items[0] ** items[1]
    return float(_BY_NAME[op](*items))


@dataclass(frozen=True)
class ModelInfo:
    library_key: str
    state_names: tuple
    parameter_names: tuple
    output_names: tuple
    defaults: tuple  # a number, or [tree, [indices of the parameters it reads]]
    surfaces: tuple  # descriptions, by index
    newton_loops: tuple  # where each Newton loop is, by index
    warnings: tuple  # formatted causality warnings
    jacobian_rows: tuple
    jacobian_cols: tuple
    cacheable: bool = True

    @classmethod
    def of(cls, front, library_key: str) -> "ModelInfo":
        eq = front.equations
        index = {p.symbol: i for i, p in enumerate(eq.parameters)}
        defaults, cacheable = [], True
        for p in eq.parameters:
            try:
                tree = encode(p.default, index)
            except Unsupported:
                tree, cacheable = 0.0, False
            used = sorted({index[s] for s in p.default.free_symbols if s in index})
            defaults.append(tree if isinstance(tree, float) else [tree, used])
        newton = [a.origin.split("; ")[0] for a in eq.assignments if isinstance(a, NewtonSolve)]
        return cls(library_key, eq.state_names, eq.parameter_names, eq.output_names, tuple(defaults),
                   tuple(s.describe() for s in eq.surfaces), tuple(newton),
                   tuple(d.format() for d in front.causal.warnings),
                   tuple(r for r, _, _ in eq.jacobian.entries), tuple(c for _, c, _ in eq.jacobian.entries),
                   cacheable)

    def default_functions(self) -> list:
        """The defaults in the form `Simulator` takes: numbers, or (function, indices)."""
        out = []
        for d in self.defaults:
            if isinstance(d, (int, float)):
                out.append(float(d))
            else:
                tree, used = d
                out.append((lambda *values, tree=tree, used=tuple(used):
                            evaluate(tree, dict(zip(used, values))), list(used)))
        return out

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> "ModelInfo":
        data = json.loads(text)
        tuples = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**tuples)
