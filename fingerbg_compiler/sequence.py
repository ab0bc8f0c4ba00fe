"""Straight-line programs: sequences of assignments `v = expr(earlier v, x, p, t)`.

The state equations, the outputs and the Jacobian are all such sequences; these
helpers keep them small (pruning, shared subexpressions) without ever
substituting one assignment into another.
"""
from __future__ import annotations

from dataclasses import dataclass

import sympy as sp


@dataclass(frozen=True)
class Assignment:
    target: sp.Symbol
    expr: sp.Expr
    origin: str  # which element and model line this comes from, for comments


def prune(assignments: list[Assignment], results) -> list[Assignment]:
    """Keep only the assignments that `results` depend on (reverse sweep)."""
    needed = set().union(*(sp.sympify(r).free_symbols for r in results)) if results else set()
    kept = []
    for a in reversed(assignments):
        if a.target in needed:
            kept.append(a)
            needed |= a.expr.free_symbols
    return kept[::-1]


def share_subexpressions(assignments: list[Assignment], results: list[sp.Expr], prefix: str):
    """Common-subexpression elimination over a whole sequence, keeping it a valid sequence."""
    if not assignments and not results:
        return [], []
    exprs = [a.expr for a in assignments] + list(results)
    symbols = sp.numbered_symbols(prefix, real=True)
    replacements, reduced = sp.cse(exprs, symbols=symbols, order="none")
    out = [Assignment(s, e, "shared subexpression") for s, e in replacements]
    out += [Assignment(a.target, r, a.origin) for a, r in zip(assignments, reduced)]
    return topological(out), reduced[len(assignments):]


def topological(assignments: list[Assignment]) -> list[Assignment]:
    """Stable topological order: each assignment after everything it reads."""
    defined_by = {a.target: i for i, a in enumerate(assignments)}
    done, order = set(), []
    for i in range(len(assignments)):
        stack = [(i, False)]
        while stack:
            j, expanded = stack.pop()
            if j in done:
                continue
            if expanded:
                done.add(j)
                order.append(assignments[j])
                continue
            stack.append((j, True))
            deps = sorted(defined_by[s] for s in assignments[j].expr.free_symbols if s in defined_by)
            stack.extend((d, False) for d in reversed(deps) if d not in done)
    return order
