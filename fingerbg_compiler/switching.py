"""Nonsmooth laws: smoothing, or exact switching with modes and root functions.

`max`, `min`, `abs`, `sign`, `step`, `ramp` and `if` all become piecewise
expressions.  Each piecewise law is then treated one of two ways:

* **smoothed** (per model with `option switching = smooth(w)`, or per element with the
  argument `smooth = w`): the condition g > 0 is replaced by the blend
  H(g) = (1 + tanh(g/w))/2, `abs(x)` by sqrt(x^2 + w^2), `max(a, b)` by
  (a + b + sqrt((a - b)^2 + w^2))/2.  The error is of order w where the law switches.
* **exact** (the default): every condition g > 0 becomes a *mode*, a discrete value
  frozen while CVODE steps, and g becomes a root function.  CVODE stops where g
  crosses zero, the mode flips, and the integrator restarts there, so no step ever
  spans a kink or a jump.  Event times are reported with the results.
"""
from __future__ import annotations

from dataclasses import dataclass

import sympy as sp
from sympy.core.relational import Relational



@dataclass(frozen=True)
class SwitchingSurface:
    """Mode k is `expr > 0` (or `expr >= 0` when `inclusive`); expr is the root function."""

    expr: sp.Expr
    inclusive: bool
    origin: str

    def describe(self) -> str:
        return f"{self.expr} {'>=' if self.inclusive else '>'} 0  ({self.origin})"


def mode_symbol(k: int) -> sp.Symbol:
    return sp.Symbol(f"mode[{k}]")


def piecewise_form(expr: sp.Expr) -> sp.Expr:
    """Write max, min and abs as piecewise expressions, so every switch has a condition."""
    def max2(a, b):
        return sp.Piecewise((a, a >= b), (b, True))

    def min2(a, b):
        return sp.Piecewise((a, a <= b), (b, True))

    def fold(pair):
        def build(*args):
            out = args[0]
            for a in args[1:]:
                out = pair(out, a)
            return out
        return build

    if expr.has(sp.Max):
        expr = expr.replace(sp.Max, fold(max2))
    if expr.has(sp.Min):
        expr = expr.replace(sp.Min, fold(min2))
    if expr.has(sp.Abs):
        expr = expr.replace(sp.Abs, lambda x: sp.Piecewise((x, x >= 0), (-x, True)))
    return expr


def _blend(condition, width):
    """A smooth stand-in in [0, 1] for a condition."""
    if condition is sp.true:
        return sp.Integer(1)
    if condition is sp.false:
        return sp.Integer(0)
    if isinstance(condition, sp.And):
        out = sp.Integer(1)
        for c in condition.args:
            out *= _blend(c, width)
        return out
    if isinstance(condition, sp.Or):
        out = sp.Integer(1)
        for c in condition.args:
            out *= 1 - _blend(c, width)
        return 1 - out
    if isinstance(condition, sp.Not):
        return 1 - _blend(condition.args[0], width)
    if isinstance(condition, (sp.Gt, sp.Ge)):
        g = condition.lhs - condition.rhs
    elif isinstance(condition, (sp.Lt, sp.Le)):
        g = condition.rhs - condition.lhs
    else:  # == and != have no useful smooth form: keep them exact
        return sp.Piecewise((1, condition), (0, True))
    return (1 + sp.tanh(g / width)) / 2


def smooth(expr: sp.Expr, width: sp.Expr) -> sp.Expr:
    """Replace every switch in `expr` by a smooth blend of width `width`."""
    if expr.has(sp.Abs):
        expr = expr.replace(sp.Abs, lambda x: sp.sqrt(x**2 + width**2))
    if expr.has(sp.Max):
        expr = expr.replace(sp.Max, lambda *a: _smooth_fold(a, width, +1))
    if expr.has(sp.Min):
        expr = expr.replace(sp.Min, lambda *a: _smooth_fold(a, width, -1))

    def blend_piecewise(*pairs):
        out = pairs[-1][0] if pairs[-1][1] is sp.true else sp.Integer(0)
        for value, condition in reversed(pairs[:-1] if pairs[-1][1] is sp.true else pairs):
            h = _blend(condition, width)
            out = h * value + (1 - h) * out
        return out

    if expr.has(sp.Piecewise):
        expr = expr.replace(sp.Piecewise, lambda *pairs: blend_piecewise(*[tuple(p) for p in pairs]))
    return expr


def _smooth_fold(args, width, sign):
    out = args[0]
    for a in args[1:]:
        out = (out + a + sign * sp.sqrt((out - a) ** 2 + width**2)) / 2
    return out


def extract_modes(assignments: list, derivatives: list[sp.Expr]):
    """Replace each relational inside a piecewise by a mode symbol; return the surfaces."""
    surfaces: list[SwitchingSurface] = []
    index: dict[sp.Expr, int] = {}

    def mode_of(relation: Relational, origin: str):
        if isinstance(relation, (sp.Gt, sp.Ge)):
            g = relation.lhs - relation.rhs
        else:
            g = relation.rhs - relation.lhs
        inclusive = isinstance(relation, (sp.Ge, sp.Le))
        key = (g, inclusive)
        if key not in index:
            index[key] = len(surfaces)
            surfaces.append(SwitchingSurface(g, inclusive, origin))
        return mode_symbol(index[key])

    def rewrite(expr: sp.Expr, origin: str) -> sp.Expr:
        expr = piecewise_form(expr)
        if not expr.has(sp.Piecewise):
            return expr

        def moded_piecewise(*pairs):
            new = []
            for value, condition in pairs:
                cond = condition.replace(
                    lambda c: isinstance(c, (sp.Gt, sp.Ge, sp.Lt, sp.Le)),
                    lambda c: mode_of(c, origin))
                new.append((value, cond))
            return sp.Piecewise(*new)

        return expr.replace(sp.Piecewise, moded_piecewise)

    out = [a.with_exprs([rewrite(e, a.origin) for e in a.exprs]) for a in assignments]
    ders = [rewrite(d, "state derivative") for d in derivatives]
    return out, ders, tuple(surfaces)
