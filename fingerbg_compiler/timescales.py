"""The time scales of switching surfaces that depend on time, for the runtime's crossing search.

CVODE looks for a root of g_k only at the ends of each step: a step over which g_k changes sign
twice shows no change and the two switches are lost.  With the modes frozen, the right-hand side
of a model driven by a fast switch (a PWM source, `sign(sin(w*t))`) is often constant, so CVODE's
steps grow far past the switching period.  The states do not tell the integrator how fast such a
surface moves; the surface itself does.

Each surface is classified:

* TIMED: g depends on t (and parameters and modes) only, and not linearly.  The generated C gives
  dg/dt, d2g/dt2 and d3g/dt3 in closed form, and the runtime scans g ahead of the integrator with
  a spacing taken from them (see timed_spacing in csrc/fbg_runtime.c), then stops CVODE just past
  the first crossing it finds, so no step spans two.
* MIXED: g depends on the states and on t, not as a rational function of t.  Its crossings are
  only as well resolved as the states; Python reports it in `result.warnings` (unless the step is
  bounded by h_max).
* OTHER: g depends on the states only, or is linear in t, or depends on the states and is a
  rational function of t (a ramped muscle activation): a bounded number of crossings of the t
  part, and the states' own error control resolves the rest.
"""
from __future__ import annotations

from dataclasses import dataclass

import sympy as sp

from .sequence import Assignment, prune

OTHER, TIMED, MIXED = 0, 1, 2
DERIVATIVE_OPS_LIMIT = 2000  # a larger third derivative is not emitted: the surface counts as MIXED


@dataclass(frozen=True)
class SurfaceTimescales:
    """kinds[k] for every surface; for the TIMED ones (in `timed` order), g and its first three
    time derivatives as expressions of t, the parameters and the modes."""

    kinds: tuple[int, ...]
    timed: tuple[int, ...]
    derivatives: tuple[tuple[sp.Expr, sp.Expr, sp.Expr, sp.Expr], ...]


def _expanded_roots(equations) -> list[sp.Expr | None]:
    """The root functions with the plain assignments before them substituted; a loop's unknowns
    (LinearSolve, NewtonSolve) stay symbols, so a surface reading them is never TIMED.  None for a
    root that reads no t through the plain assignments (its expansion would have no t): most
    surfaces of a large model (contacts, tendon slack), whose expansion was most of the C
    generation's time on the 3-D finger.  Only the assignments the other roots read are expanded."""
    t = equations.time
    with_time = set()  # targets of plain assignments that read t, directly or through earlier ones
    for step in equations.root_assignments:
        if isinstance(step, Assignment) and any(s == t or s in with_time for s in step.expr.free_symbols):
            with_time.add(step.target)
    reads_time = [any(s == t or s in with_time for s in g.free_symbols) for g in equations.roots]
    values: dict[sp.Symbol, sp.Expr] = {}
    for step in prune(list(equations.root_assignments), [g for g, r in zip(equations.roots, reads_time) if r]):
        if isinstance(step, Assignment):
            values[step.target] = step.expr.xreplace(values)
    return [g.xreplace(values) if r else None for g, r in zip(equations.roots, reads_time)]


def _rational_in(g: sp.Expr, t: sp.Symbol) -> bool:
    """Is g a rational function of t (a bounded number of crossings) for every choice of the modes?
    A piecewise law whose conditions are modes (frozen between switches) is each of its branches in
    turn.  sympy's is_rational_function rules, node by node over the tree with each shared subtree
    judged once: no rebuilt copy of the tree (rebuilding the expanded tendon surfaces with their
    laws' branches replaced was most of surface_timescales' time on the 3-D finger)."""
    seen: dict[sp.Basic, tuple[bool, bool]] = {}

    def judge(e) -> tuple[bool, bool]:  # (reads t, is a rational function of t)
        known = seen.get(e)
        if known is not None:
            return known
        if e.is_Symbol or e.is_Atom:
            verdict = (e == t, True)
        elif isinstance(e, (sp.Add, sp.Mul)):
            parts = [judge(a) for a in e.args]
            verdict = (any(h for h, _ in parts), all(r for _, r in parts))
        elif isinstance(e, sp.Pow):
            (base_t, base_rational), (exp_t, _) = judge(e.base), judge(e.exp)
            verdict = (base_t or exp_t, not exp_t and (not base_t or (base_rational and e.exp.is_Integer)))
        elif isinstance(e, sp.Piecewise) and not any(isinstance(c, sp.Basic) and t in c.free_symbols
                                                     for _, c in e.args):
            parts = [judge(value) for value, _ in e.args]
            verdict = (any(h for h, _ in parts), all(r for _, r in parts))
        else:  # any other function of t is not rational in it
            reads_t = t in e.free_symbols
            verdict = (reads_t, not reads_t)
        seen[e] = verdict
        return verdict

    return judge(g)[1]


def surface_timescales(equations) -> SurfaceTimescales:
    t = equations.time
    constants = {p.symbol for p in equations.parameters}
    kinds, timed, derivatives = [], [], []
    for g in _expanded_roots(equations):
        if g is None:  # no t in it
            kinds.append(OTHER)
            continue
        symbols = g.free_symbols
        others = {s for s in symbols - constants - {t} if not s.name.startswith("mode[")}
        if others and _rational_in(g, t):
            # A rational function of t (a ramped activation and the states) has a bounded number of
            # crossings through its t part; a transcendental one (sin(w t) - x) can switch at any rate.
            # (Asked first: a linear one is OTHER too, and the second derivative of a large surface
            # was 10 s of the 3-D finger's C generation.)
            kinds.append(OTHER)
            continue
        if t not in symbols or sp.diff(g, t, 2) == 0:  # linear in t
            kinds.append(OTHER)
            continue
        if others:
            kinds.append(MIXED)
            continue
        d1 = sp.diff(g, t)
        d2 = sp.diff(d1, t)
        d3 = sp.diff(d2, t)
        if d3.has(sp.Derivative, sp.Subs) or sp.count_ops(d3) > DERIVATIVE_OPS_LIMIT:
            kinds.append(MIXED)  # no closed form to give the runtime
            continue
        kinds.append(TIMED)
        timed.append(len(kinds) - 1)
        derivatives.append((g, d1, d2, d3))
    return SurfaceTimescales(tuple(kinds), tuple(timed), tuple(derivatives))
