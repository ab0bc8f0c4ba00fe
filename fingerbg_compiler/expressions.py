"""Expression syntax trees -> sympy, with every name resolved by the caller.

Model text never reaches `eval`, `sympify` or `parse_expr`: each node of our
own syntax tree is mapped to a sympy constructor here, and each name is
looked up in a `Scope` supplied by the stage that knows what names mean.
"""
from __future__ import annotations

import math
from typing import Callable

import mpmath
import sympy as sp

from . import syntax as ast
from .errors import ModelError


def _step(x):
    # Heaviside with step(0) = 1: a force switched on "at" t0 is on at t0.
    return sp.Piecewise((sp.Integer(1), x >= 0), (sp.Integer(0), True))


def _ramp(x):
    return sp.Piecewise((x, x >= 0), (sp.Integer(0), True))


def _if(cond, a, b):
    if not _is_condition(cond):
        raise TypeError("the first argument of if() must be a condition such as t < 1")
    return sp.Piecewise((a, cond), (b, True))


def _sign(x):
    return sp.Piecewise((sp.Integer(1), x > 0), (sp.Integer(-1), x < 0), (sp.Integer(0), True))


# name -> (allowed argument counts, constructor)
FUNCTIONS: dict[str, tuple[tuple[int, ...], Callable]] = {
    "sin": ((1,), sp.sin),
    "cos": ((1,), sp.cos),
    "tan": ((1,), sp.tan),
    "asin": ((1,), sp.asin),
    "acos": ((1,), sp.acos),
    "atan": ((1,), sp.atan),
    "atan2": ((2,), sp.atan2),
    "sinh": ((1,), sp.sinh),
    "cosh": ((1,), sp.cosh),
    "tanh": ((1,), sp.tanh),
    "asinh": ((1,), sp.asinh),
    "acosh": ((1,), sp.acosh),
    "atanh": ((1,), sp.atanh),
    "exp": ((1,), sp.exp),
    "log": ((1,), sp.log),
    "sqrt": ((1,), sp.sqrt),
    "abs": ((1,), sp.Abs),
    "sign": ((1,), _sign),
    "min": ((2, 3, 4, 5, 6, 7, 8), sp.Min),
    "max": ((2, 3, 4, 5, 6, 7, 8), sp.Max),
    "if": ((3,), _if),
    "step": ((1,), _step),
    "ramp": ((1,), _ramp),
}

CONSTANTS = {"pi": sp.pi}

_COMPARE = {"<": sp.Lt, "<=": sp.Le, ">": sp.Gt, ">=": sp.Ge, "==": sp.Eq, "!=": sp.Ne}

Scope = Callable[[ast.Name], sp.Basic]
"""Resolves a (possibly dotted) name to a sympy object or raises ModelError."""


def to_sympy(node: ast.Expr, scope: Scope) -> sp.Basic:
    if isinstance(node, ast.Number):
        text = node.text
        if all(c.isdigit() for c in text):
            return sp.Integer(int(text))
        value = float(text)
        if not math.isfinite(value):
            raise ModelError(f"number {text} is out of the range of double precision", node.location)
        if value == 0 and any(c in "123456789" for c in text.lower().split("e")[0]):
            # sympy would keep 1e-400 as a tiny nonzero number, which C reads as 0
            raise ModelError(f"number {text} is out of the range of double precision (it is 0 in C)",
                             node.location)
        return sp.Float(text, 17)
    if isinstance(node, ast.Name):
        if len(node.parts) == 1 and node.parts[0] in CONSTANTS:
            return CONSTANTS[node.parts[0]]
        return scope(node)
    if isinstance(node, ast.Call):
        if node.function not in FUNCTIONS:
            known = ", ".join(sorted(FUNCTIONS))
            raise ModelError(f"unknown function '{node.function}' (known: {known})", node.location)
        counts, make = FUNCTIONS[node.function]
        if len(node.args) not in counts:
            want = " or ".join(str(c) for c in counts) if len(counts) < 3 else f"{counts[0]} or more"
            raise ModelError(
                f"{node.function}() takes {want} argument{'s' if counts != (1,) else ''}, got {len(node.args)}",
                node.location,
            )
        args = [to_sympy(a, scope) for a in node.args]
        if node.function != "if":
            for a, src in zip(args, node.args):
                _require_number(a, src)
        try:
            return make(*args)
        except TypeError as exc:
            raise ModelError(str(exc), node.location) from None
    if isinstance(node, ast.Unary):
        value = to_sympy(node.operand, scope)
        if node.op == "not":
            _require_condition(value, node.operand)
            return sp.Not(value)
        _require_number(value, node.operand)
        return -value if node.op == "-" else value
    if isinstance(node, ast.Binary):
        left, right = to_sympy(node.left, scope), to_sympy(node.right, scope)
        if node.op in ("and", "or"):
            _require_condition(left, node.left)
            _require_condition(right, node.right)
            return sp.And(left, right) if node.op == "and" else sp.Or(left, right)
        _require_number(left, node.left)
        _require_number(right, node.right)
        if node.op in _COMPARE:
            return _COMPARE[node.op](left, right)
        if node.op == "+":
            return left + right
        if node.op == "-":
            return left - right
        if node.op == "*":
            return left * right
        if node.op == "/":
            if right == 0:
                raise ModelError("division by zero", node.location)
            return left / right
        if node.op == "^":
            return _power(left, right, node)
    raise ModelError("unsupported expression", getattr(node, "location", None))


# A power of two numbers is evaluated by sympy at once, exactly when both are exact:
# 10^10^10 would be an integer of ten billion digits.  Such a power is checked first.
MAX_EXACT_DIGITS = 1000  # beyond this an exact power is computed in floating point
_LOG10_DOUBLE_MAX = math.log10(1.7976931348623157e308)


def _power(base, exponent, node):
    if not (isinstance(base, sp.Number) and isinstance(exponent, sp.Number)) or base == 0:
        return base**exponent
    size = _mp(exponent) * mpmath.log10(abs(_mp(base)))  # log10 of the result's magnitude
    if size > _LOG10_DOUBLE_MAX:
        raise ModelError(f"{_short(base)}^{_short(exponent)} is out of the range of double precision (about "
                         f"10^{mpmath.nstr(size, 3)})", node.location)
    if isinstance(base, sp.Rational) and isinstance(exponent, sp.Rational):
        digits = abs(_mp(exponent)) * mpmath.log10(max(abs(base.p), base.q))
        if digits > MAX_EXACT_DIGITS:  # e.g. (1000000001/1000000000)^1000000000, near e
            return sp.Float(base, 17) ** sp.Float(exponent, 17)
    return base**exponent


def _mp(x: sp.Number) -> mpmath.mpf:
    """A sympy number as an mpmath float, without going through a double (which may overflow)."""
    return mpmath.mpf(x.p) / x.q if isinstance(x, sp.Rational) else mpmath.mpf(x)


def _short(x: sp.Number) -> str:
    """A number for a message: 10, (1/3), 1.5e+9, (-2)."""
    text = str(x) if isinstance(x, sp.Integer) and abs(x) < 10**15 else mpmath.nstr(_mp(x), 6)
    return f"({x})" if isinstance(x, sp.Rational) and not isinstance(x, sp.Integer) else (
        f"({text})" if text.startswith("-") else text)


def _is_condition(value) -> bool:
    # sympy's Symbol is itself a Boolean, so test for the logical types explicitly.
    return isinstance(value, (sp.core.relational.Relational, sp.logic.boolalg.BooleanFunction,
                              sp.logic.boolalg.BooleanAtom))


def _require_condition(value, node) -> None:
    if not _is_condition(value):
        raise ModelError("expected a condition (a comparison such as t < 1)", node.location)


def _require_number(value, node) -> None:
    if _is_condition(value):
        raise ModelError("a condition cannot be used as a number here; use if(condition, a, b)", node.location)


def names_in(node: ast.Expr):
    """Every Name node of an expression, in source order."""
    if isinstance(node, ast.Name):
        yield node
    elif isinstance(node, ast.Call):
        for a in node.args:
            yield from names_in(a)
    elif isinstance(node, ast.Unary):
        yield from names_in(node.operand)
    elif isinstance(node, ast.Binary):
        yield from names_in(node.left)
        yield from names_in(node.right)
    elif isinstance(node, ast.Matrix):
        for row in node.rows:
            for item in row:
                yield from names_in(item)
    elif isinstance(node, ast.Index):
        yield from names_in(node.base)
