"""The analytic Jacobian of the state equations, derived through the assignment sequence.

Forward differentiation over the straight-line program: each assignment
`v = g(args)` gets a sparse gradient `dv/dx_j = sum_a dg/da * da/dx_j`, and every
non-trivial gradient entry becomes an assignment of its own.  The work and the code
grow with the program and its sparsity, never with a substituted expression, and the
nonzero pattern of df/dx comes out exactly (structurally).
"""
from __future__ import annotations

from dataclasses import dataclass

import sympy as sp

from .engine import Bridge, Unsupported, se
from .sequence import Assignment, LinearSolve, NewtonSolve, as_expr, prune, reads, share_subexpressions


class _Compressed:
    """The compressed-column (CSC) view of `entries` (row, column, value), sorted by column then row,
    in `n_cols` columns."""

    entries: tuple
    n_cols: int

    @property
    def nnz(self) -> int:
        return len(self.entries)

    def column_pointers(self) -> list[int]:
        pointers = [0] * (self.n_cols + 1)
        for _, col, _ in self.entries:
            pointers[col + 1] += 1
        for j in range(self.n_cols):
            pointers[j + 1] += pointers[j]
        return pointers

    def row_indices(self) -> list[int]:
        return [row for row, _, _ in self.entries]


@dataclass(frozen=True)
class Jacobian(_Compressed):
    """df/dx as assignments and nonzero entries, the entries in compressed-column order."""

    assignments: tuple[Assignment, ...]
    entries: tuple[tuple[int, int, sp.Expr], ...]  # (row, column, value), sorted by column then row
    n: int

    @property
    def n_cols(self) -> int:
        return self.n

    def bandwidths(self) -> tuple[int, int]:
        """(upper, lower) half-bandwidths of the pattern: entries only where -lower <= col - row <= upper
        (the runtime derives the same from the CSC arrays for the band solver)."""
        return (max((c - r for r, c, _ in self.entries), default=0),
                max((r - c for r, c, _ in self.entries), default=0))


def printable(expr: sp.Expr) -> sp.Expr:
    """Derivatives of min, max, abs bring Heaviside and sign; write them as piecewise."""
    if expr.has(sp.Heaviside):
        expr = expr.replace(sp.Heaviside, lambda x, *h: sp.Piecewise((1, x > 0), (0, True)))
    if expr.has(sp.sign):
        expr = expr.replace(sp.sign, lambda x: sp.Piecewise((1, x > 0), (-1, x < 0), (0, True)))
    if expr.has(sp.DiracDelta):
        expr = expr.replace(sp.DiracDelta, lambda *a: sp.Integer(0))  # zero almost everywhere
    return expr


class _Power(sp.Function):
    """b^e for differentiation only: d/db = e*b^(e - 1).

    sympy's own rule for a symbolic exponent gives e*b^e/b, which is 0/0 at b = 0 (a tendon at
    its slack length) and zoo where a max() branch makes b the constant 0."""

    def fdiff(self, argindex=1):
        base, exponent = self.args
        return exponent * _Power(base, exponent - 1) if argindex == 1 else self * sp.log(base)


def partial(expr: sp.Expr, symbol: sp.Symbol) -> sp.Expr:
    """d expr / d symbol, powers with symbolic exponents differentiated as `_Power`."""
    if not any(not p.exp.is_number for p in expr.atoms(sp.Pow)):
        return sp.diff(expr, symbol)
    wrapped = expr.replace(lambda e: e.is_Pow and not e.exp.is_number, lambda e: _Power(e.base, e.exp))
    return sp.diff(wrapped, symbol).replace(_Power, lambda base, exponent: sp.Pow(base, exponent))


def _differentiate_solve(step: LinearSolve, seed_names, gradient, gradient_of, program, tag="") -> None:
    """d/dx of u = A^-1 b: solve A du = db - dA u, with the same A, for each state that moves it."""
    n = len(step.targets)
    d_matrix = [gradient(e) for e in step.matrix]
    d_rhs = [gradient(e) for e in step.rhs]
    columns = sorted(set().union(*d_matrix, *d_rhs))
    for target in step.targets:
        gradient_of[target] = {}
    for j in columns:
        rhs = []
        for i in range(n):
            value = d_rhs[i].get(j, 0)
            for k in range(n):
                value -= d_matrix[i * n + k].get(j, 0) * step.targets[k]
            rhs.append(as_expr(value))
        if all(v == 0 for v in rhs):
            continue
        derivs = tuple(sp.Symbol(f"d{tag}({u.name})/d({seed_names[j]})", real=True) for u in step.targets)
        program.append(LinearSolve(derivs, step.matrix, tuple(rhs), step.origin + " (derivative)"))
        for u, d in zip(step.targets, derivs):
            gradient_of[u][j] = d


def _differentiate_newton(step: NewtonSolve, seed_names, gradient, gradient_of, program, tag="") -> None:
    """d/dx of the root u(x) of r(u, x) = 0: solve (dr/du) du = -dr/dx (implicit function theorem)."""
    d_residuals = [gradient(r) for r in step.residuals]  # dr/dx with u held fixed
    for target in step.targets:
        gradient_of[target] = {}
    for j in sorted(set().union(*d_residuals)):
        rhs = tuple(-d.get(j, sp.Integer(0)) for d in d_residuals)
        derivs = tuple(sp.Symbol(f"d{tag}({u.name})/d({seed_names[j]})", real=True) for u in step.targets)
        program.append(LinearSolve(derivs, step.jacobian, rhs, step.origin + " (derivative)"))
        for u, d in zip(step.targets, derivs):
            gradient_of[u][j] = d


def _is_plain(expr: sp.Expr) -> bool:
    """A value that needs no name of its own: a number, a symbol or a negated symbol (the C is as short)."""
    return expr.is_Number or expr.is_Symbol or (expr.is_Mul and len(expr.args) == 2 and expr.args[0] == -1
                                                 and expr.args[1].is_Symbol)


def _single_readers(assignments, results) -> set:
    """The targets of plain assignments read by exactly one later step and by no result: their
    gradients need not be named (vertex elimination, forward_gradients).  What the results read
    keeps its named gradient: the results' own gradients are then mostly copies of names, which
    the C writes as one loop (a result's gradient summed inline would make the one C function
    that stores the entries large, and gcc's time grows faster than a function's size)."""
    count: dict = {}
    for step in assignments:
        for s in reads(step):
            count[s] = count.get(s, 0) + 1
    for r in results:
        for s in as_expr(r).free_symbols:
            count[s] = count.get(s, 0) + 2
    return {a.target for a in assignments if isinstance(a, Assignment) and count.get(a.target) == 1}


class _Differentiator:
    """The local partials of expressions: in SymEngine where the bridge carries the expression,
    else by sympy (`partial`, `printable`); each comes back to sympy once."""

    def __init__(self) -> None:
        self.bridge = Bridge() if se is not None else None

    def partials(self, expr: sp.Expr, active) -> list[tuple[sp.Symbol, sp.Expr]]:
        """(symbol, d expr/d symbol) for the `active` symbols expr reads, by name, zeros left out."""
        reading = sorted((a for a in expr.free_symbols if active(a)), key=lambda s: s.name)
        engine = self.bridge.to_engine(expr) if self.bridge is not None and reading else None
        out = []
        if engine is not None:
            try:
                for a in reading:
                    d = self.bridge.to_sympy(engine.diff(self.bridge.symbol(a)))
                    if d != 0:
                        out.append((a, d))
                return out
            except Unsupported:  # e.g. a derivative SymEngine could not take
                out = []
        for a in reading:
            d = printable(partial(expr, a))
            if d != 0:
                out.append((a, d))
        return out


def forward_gradients(seeds: list, seed_names: list[str], assignments, tag: str = "", results=None):
    """Forward differentiation of a straight-line program with respect to `seeds`.

    Each assignment v = g(a, b, ...) names its local partials dg/da once (`D(v)/D(a)`), and its
    gradient entries dv/dx_j = sum_a dg/da * da/dx_j are sums of products of names.  With `results`
    (the expressions whose gradients will be asked for), an assignment read by one step only is
    eliminated instead (vertex elimination): it names no gradient entries, and its reader
    differentiates through it by the products of the partials on the way (`E(v)/E(b)`), which
    costs one product per edge instead of one entry per state.

    Returns the steps that compute the named partials and gradient entries (to run after
    `assignments`) and a function giving the sparse gradient {seed index: expression} of any
    expression over the program's symbols."""
    index = {s: j for j, s in enumerate(seeds)}
    gradient_of: dict[sp.Symbol, dict[int, sp.Expr]] = {}  # named gradients
    edges_of: dict[sp.Symbol, list] = {}  # eliminated assignments: [(seed or named symbol, weight)]
    support_of: dict[sp.Symbol, frozenset] = {}
    program: list = []
    differentiator = _Differentiator()
    eliminable = _single_readers(assignments, results) if results is not None else set()

    def active(a) -> bool:
        return a in index or bool(gradient_of.get(a)) or a in edges_of

    def name(label: str, value: sp.Expr, origin: str) -> sp.Expr:
        if _is_plain(value):
            return value
        symbol = sp.Symbol(label, real=True)
        program.append(Assignment(symbol, value, origin))
        return symbol

    def edges(target, expr: sp.Expr, origin: str | None) -> list:
        """[(source, weight)]: the seeds and named symbols expr depends on, through eliminated ones;
        with `origin` the partials and weights are named steps (else inline, for `gradient`)."""
        by_source: dict = {}
        for a, d in differentiator.partials(expr, active):
            if origin is not None:
                d = name(f"D{tag}({target.name})/D({a.name})", d, origin)
            if a in edges_of:
                for b, w in edges_of[a]:
                    by_source.setdefault(b, []).append(d * w)
            else:
                by_source.setdefault(a, []).append(d)
        out = []
        for b, ws in by_source.items():
            w = sp.Add(*ws)
            if origin is not None:  # (a single named partial is a name already)
                w = name(f"E{tag}({target.name})/E({b.name})", w, origin)
            if w != 0:
                out.append((b, w))
        return out

    def accumulate(sources: list) -> dict[int, sp.Expr]:
        terms: dict[int, list] = {}
        for b, w in sources:
            if b in index:
                terms.setdefault(index[b], []).append(w)
            else:
                for j, g in gradient_of[b].items():
                    terms.setdefault(j, []).append(w * g)
        g = {j: sp.Add(*ts) for j, ts in sorted(terms.items())}
        return {j: e for j, e in g.items() if e != 0}

    def support(b) -> frozenset:
        """The seeds b depends on."""
        if b in index:
            return frozenset((b,))
        if b not in support_of:
            support_of[b] = frozenset(seeds[j] for j in gradient_of[b])
        return support_of[b]

    def gradient(expr: sp.Expr) -> dict[int, sp.Expr]:
        return accumulate(edges(None, as_expr(expr), None))

    for a in assignments:
        if isinstance(a, LinearSolve):
            _differentiate_solve(a, seed_names, gradient, gradient_of, program, tag)
            continue
        if isinstance(a, NewtonSolve):
            _differentiate_newton(a, seed_names, gradient, gradient_of, program, tag)
            continue
        sources = edges(a.target, a.expr, a.origin)
        reached = frozenset().union(*(support(b) for b, _ in sources))
        if a.target in eliminable and len(sources) <= len(reached):
            edges_of[a.target] = sources
            support_of[a.target] = reached
            continue
        gradient_of[a.target] = {j: name(f"d{tag}({a.target.name})/d({seed_names[j]})", e, a.origin)
                                 for j, e in accumulate(sources).items()}
    return program, gradient


def _compressed(assignments, expressions, seeds, seed_names, tag: str, extra=()):
    """The nonzero d(expressions)/d(seeds) in compressed-column order, with the steps they need
    (pruned, common subexpressions shared): forward differentiation along `assignments`.  `extra`:
    (row, column) entries stored even when structurally zero."""
    added, gradient = forward_gradients(list(seeds), list(seed_names), assignments, tag, results=expressions)
    program = list(assignments) + added
    entries = {}
    for row, d in enumerate(expressions):
        for col, e in gradient(d).items():
            entries[(row, col)] = e
    for rc in extra:
        entries.setdefault(rc, sp.Integer(0))
    entries = sorted(((r, c, e) for (r, c), e in entries.items()), key=lambda rce: (rce[1], rce[0]))
    values = [e for _, _, e in entries]
    needed = prune(program, values)
    needed, values = share_subexpressions(needed, values, "z")
    return tuple(needed), tuple((r, c, v) for (r, c, _), v in zip(entries, values))


@dataclass(frozen=True)
class DerivativeMatrix(_Compressed):
    """d(expressions)/d(seeds), rectangular, as assignments and nonzero entries in compressed-column
    order: the Jacobian's construction for any columns (parameters, inputs, states and time)."""

    assignments: tuple
    entries: tuple[tuple[int, int, sp.Expr], ...]  # (row, column, value), sorted by column then row
    n_rows: int
    n_cols: int


def derive_matrix(assignments, expressions, seeds, seed_names, tag: str = "") -> DerivativeMatrix:
    """d(expressions)/d(seeds) along the straight-line program `assignments` (seeds: symbols the
    program reads: states, parameters, inputs, t)."""
    needed, entries = _compressed(assignments, expressions, seeds, seed_names, tag)
    return DerivativeMatrix(needed, entries, len(expressions), len(seeds))


def derive_jacobian(states: tuple, assignments: tuple[Assignment, ...],
                    derivatives: tuple[sp.Expr, ...]) -> Jacobian:
    # The diagonal is always stored (as an explicit zero if need be): CVODE forms I - gamma*J
    # in place, so a sparse matrix then keeps its pattern.
    needed, entries = _compressed(assignments, derivatives, [s.symbol for s in states], [s.name for s in states],
                                  "", extra=[(j, j) for j in range(len(states))])
    return Jacobian(needed, entries, len(states))
