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

    @property
    def targets(self) -> tuple[sp.Symbol, ...]:
        return (self.target,)

    @property
    def exprs(self) -> tuple[sp.Expr, ...]:
        return (self.expr,)

    def with_exprs(self, exprs) -> "Assignment":
        return Assignment(self.target, exprs[0], self.origin)


@dataclass(frozen=True)
class LinearSolve:
    """`targets` = A^-1 b, with A (row-major, n x n) and b solved numerically where evaluated
    (an algebraic loop): never inverted symbolically."""

    targets: tuple[sp.Symbol, ...]
    matrix: tuple[sp.Expr, ...]  # n*n entries, row-major
    rhs: tuple[sp.Expr, ...]
    origin: str

    @property
    def exprs(self) -> tuple[sp.Expr, ...]:
        return self.matrix + self.rhs

    def with_exprs(self, exprs) -> "LinearSolve":
        n = len(self.targets)
        return LinearSolve(self.targets, tuple(exprs[: n * n]), tuple(exprs[n * n:]), self.origin)


@dataclass(frozen=True)
class NewtonSolve:
    """`targets` u with residuals(u) = 0, found by Newton's method where evaluated (a nonlinear
    algebraic loop).  The residuals and their Jacobian d residuals/du (row-major) are symbolic;
    each Newton step solves its linear system numerically.  `index` numbers the loop so a
    failure to converge can be reported by name; `guess` is the starting point."""

    targets: tuple[sp.Symbol, ...]
    residuals: tuple[sp.Expr, ...]
    jacobian: tuple[sp.Expr, ...]
    guess: tuple[sp.Expr, ...]
    origin: str
    index: int = 0

    @property
    def exprs(self) -> tuple[sp.Expr, ...]:
        return self.residuals + self.jacobian + self.guess

    def with_exprs(self, exprs) -> "NewtonSolve":
        n = len(self.targets)
        return NewtonSolve(self.targets, tuple(exprs[:n]), tuple(exprs[n:n + n * n]), tuple(exprs[n + n * n:]),
                           self.origin, self.index)


Step = Assignment | LinearSolve | NewtonSolve


def as_expr(value) -> sp.Expr:
    """A sympy expression from an internal value (plain numbers come from sparse sums' zeros).
    Never applied to model text: that is parsed by our own grammar (syntax.py)."""
    return value if isinstance(value, sp.Basic) else sp.Integer(value) if isinstance(value, int) else sp.Float(value)


def reads(step: Step) -> set:
    """The symbols a step needs from before it (a Newton step's own unknowns excluded)."""
    return set().union(*(e.free_symbols for e in step.exprs)) - set(step.targets)


def prune(assignments: list[Step], results) -> list[Step]:
    """Keep only the steps that `results` depend on (reverse sweep)."""
    needed = set().union(*(as_expr(r).free_symbols for r in results)) if results else set()
    kept = []
    for a in reversed(assignments):
        if any(t in needed for t in a.targets):
            kept.append(a)
            needed |= reads(a)
    return kept[::-1]


def share_subexpressions(assignments: list[Step], results: list[sp.Expr], prefix: str):
    """Common-subexpression elimination over a whole sequence, keeping it a valid sequence."""
    if not assignments and not results:
        return [], []
    # A Newton step's expressions read its own unknowns: sharing their subexpressions outside
    # the step would make them depend on the step, so they are left whole.
    shared = [a for a in assignments if not isinstance(a, NewtonSolve)]
    exprs = [e for a in shared for e in a.exprs] + list(results)
    # '$' keeps these names apart from every model name (a parameter may well be called w0)
    replacements, reduced = shared_subtrees(exprs, prefix + "$")
    out: list[Step] = [Assignment(s, e, "shared subexpression") for s, e in replacements]
    at = 0
    for a in assignments:
        if isinstance(a, NewtonSolve):
            out.append(a)
            continue
        out.append(a.with_exprs(reduced[at: at + len(a.exprs)]))
        at += len(a.exprs)
    return topological(out), reduced[at:]


def _repeated_subtrees(exprs) -> tuple[set, set]:
    """The compound subtrees met more than once, and the names of the symbols met.  A repeated
    subtree's own subtrees are not walked again: they are inside one name (sympy's tree_cse rule)."""
    seen, repeated, names = set(), set(), set()
    stack = list(exprs)
    while stack:
        e = stack.pop()
        if e.is_Atom:
            if e.is_Symbol:
                names.add(e.name)
        elif e in seen and not isinstance(e, sp.Tuple):  # (a tuple is no value to name)
            repeated.add(e)
        else:
            seen.add(e)
            stack.extend(e.args)
    return repeated, names


def shared_subtrees(exprs: list[sp.Expr], prefix: str):
    """(replacements, reduced): every repeated subtree of `exprs` named once (`prefix` + number,
    numbered in the order they complete, children first) and replaced by its name.

    The repeated subtrees alone, as sympy's tree_cse(order="none") without opt_cse, but linear:
    tree_cse rebuilds every sum and product above a replaced subtree through sympy's evaluating
    constructors (flatten, sort, collect: most of the Jacobian's CSE time), which only re-sort the
    arguments, since a fresh symbol combines with nothing.  Here they are rebuilt from their
    arguments as they stand (the same order as before, so deterministic), and each subtree once."""
    repeated, taken = _repeated_subtrees(exprs)
    counter = 0
    replacements: list[tuple[sp.Symbol, sp.Expr]] = []
    done: dict = {}  # subtree -> its rebuilt form (a name where repeated)

    def fresh() -> sp.Symbol:
        nonlocal counter
        while f"{prefix}{counter}" in taken:
            counter += 1
        counter += 1
        return sp.Symbol(f"{prefix}{counter - 1}", real=True)

    def rebuild(e):
        if e.is_Atom:
            return e
        if e in done:
            return done[e]
        args = [rebuild(a) for a in e.args]
        if all(a is b for a, b in zip(args, e.args)):
            new = e
        elif e.is_Add or e.is_Mul:
            new = e.func._from_args(args)
        else:
            new = e.func(*args)
        if e in repeated:
            symbol = fresh()
            replacements.append((symbol, new))
            new = symbol
        done[e] = new
        return new

    return replacements, [rebuild(e) for e in exprs]


def topological(assignments: list[Assignment]) -> list[Assignment]:
    """Stable topological order: each assignment after everything it reads."""
    defined_by = {t: i for i, a in enumerate(assignments) for t in a.targets}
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
            deps = sorted({defined_by[s] for s in reads(assignments[j]) if s in defined_by})
            stack.extend((d, False) for d in reversed(deps) if d not in done)
    return order
