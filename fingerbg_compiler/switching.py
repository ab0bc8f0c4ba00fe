"""Nonsmooth laws: smoothing, or exact switching with modes and root functions.

`max`, `min`, `abs`, `sign`, `step`, `ramp` and `if` all become piecewise
expressions.  Each piecewise law is then treated one of two ways:

* **smoothed** (per model with `option switching = smooth(w)`, or per element with the
  argument `smooth = w`): each law gets a smooth stand-in with the symmetry of the law itself
  (docs/language.md lists them): a condition g > 0 becomes H(g) = (1 + tanh(g/w))/2, so
  `step(x)` is H(x) (step_s(x) + step_s(-x) = 1) and `sign(x)` is tanh(x/w) (odd, sign_s(0) = 0:
  the branch x = 0 of sign has no width and is dropped rather than blended); `abs(x)` becomes
  sqrt(x^2 + w^2) (even; never below w, so sqrt(abs(x)) and 1/abs(x) stay smooth), and
  `max(a, b)`, `min(a, b)` become (a + b +- sqrt((a - b)^2 + w^2))/2 (abs's smoothing of
  max = (a + b + |a - b|)/2: symmetric in a and b, min(a, b) = -max(-a, -b), min + max = a + b).
  The error is of order w where the law switches.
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


def _half_space(condition):
    """g for a condition g > 0 or g >= 0 (written either way round), else None."""
    if isinstance(condition, (sp.Gt, sp.Ge)):
        return condition.lhs - condition.rhs
    if isinstance(condition, (sp.Lt, sp.Le)):
        return condition.rhs - condition.lhs
    return None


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
    g = _half_space(condition)
    if g is None:  # == and != have no useful smooth form: keep them exact
        return sp.Piecewise((1, condition), (0, True))
    return (1 + sp.tanh(g / width)) / 2


def _signed_blend(condition, width):
    """2 H - 1 for the blend H of a condition: in [-1, 1], tanh(g/w) for g > 0 itself (written
    so, a blend of two values is exactly symmetric about the switch)."""
    g = _half_space(condition)
    return sp.tanh(g / width) if g is not None else 2 * _blend(condition, width) - 1


def _flat_pairs(pairs):
    """The (value, condition) pairs of a piecewise, with a piecewise in its last ("otherwise")
    branch spliced in: if(x > 0, 1, if(x < 0, -1, 0)) is the three-way sign(x)."""
    pairs = list(pairs)
    while pairs and pairs[-1][1] is sp.true and isinstance(pairs[-1][0], sp.Piecewise):
        pairs = pairs[:-1] + [tuple(p) for p in pairs[-1][0].args]
    return pairs


def _spliced(pairs) -> sp.Expr:
    nested = pairs[-1][1] is sp.true and isinstance(pairs[-1][0], sp.Piecewise)
    return sp.Piecewise(*_flat_pairs(pairs)) if nested else sp.Piecewise(*pairs)


def _without_null_branches(pairs):
    """Cut a piecewise after two complementary half-spaces, g > 0 then g < 0 (either inclusive):
    what is left is the surface g = 0 itself, which has no width to blend over.  This keeps
    sign(x) = (1 if x > 0, -1 if x < 0, 0) odd when smoothed: tanh(x/w), not blended factor by
    factor around a zero-width middle branch (which gave sign_s(0) = 1/4)."""
    for i in range(len(pairs) - 1):
        g, h = _half_space(pairs[i][1]), _half_space(pairs[i + 1][1])
        if g is not None and h is not None and g + h == 0:
            return pairs[:i + 1] + [(pairs[i + 1][0], sp.true)]
    return pairs


def _blend_piecewise(pairs, width):
    """Blend the values of a piecewise: from the last branch back, value if the condition
    holds, else what follows, as (value + rest)/2 + (value - rest)/2 * (2 H - 1)."""
    pairs = _without_null_branches(_flat_pairs(pairs))
    if pairs[-1][1] is sp.true:
        out, pairs = pairs[-1][0], pairs[:-1]
    else:
        out = sp.Integer(0)
    for value, condition in reversed(pairs):
        out = (value + out) / 2 + (value - out) / 2 * _signed_blend(condition, width)
    return out


def smooth(expr: sp.Expr, width: sp.Expr) -> sp.Expr:
    """Replace every switch in `expr` by a smooth blend of width `width` (see the module's text)."""
    if expr.has(sp.Abs):
        expr = expr.replace(sp.Abs, lambda x: sp.sqrt(x**2 + width**2))
    if expr.has(sp.Max):
        expr = expr.replace(sp.Max, lambda *a: _smooth_fold(a, width, +1))
    if expr.has(sp.Min):
        expr = expr.replace(sp.Min, lambda *a: _smooth_fold(a, width, -1))
    if expr.has(sp.Piecewise):
        # sympy replaces bottom up, so a piecewise nested in an "otherwise" branch is spliced
        # into its parent first (a written sign), then each is blended as a whole
        expr = expr.replace(sp.Piecewise, lambda *pairs: _spliced(pairs))
        expr = expr.replace(sp.Piecewise, lambda *pairs: _blend_piecewise([tuple(p) for p in pairs], width))
    return expr


def _smooth_fold(args, width, sign):
    """max (sign +1) or min (sign -1) of two or more values: (a + b +- sqrt((a - b)^2 + w^2))/2,
    which is abs's smoothing applied to max(a, b) = (a + b + |a - b|)/2."""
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
