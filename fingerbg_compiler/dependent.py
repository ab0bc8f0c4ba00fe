"""Storages in derivative causality: eliminated, with M(x) dx/dt = f(x) solved numerically.

A dependent I is handed its flow f_D(x, t) by the rest of the graph; its momentum is
p_D = m f_D, so the effort it returns is w_D = m df_D/dt = m (G_D dx/dt + G_Dt), where
G_D = df_D/dx.  The state derivatives depend on those efforts, linearly through the
junction structure: dx/dt = g0 + H w.  Together,

    (I - diag(m) G H) w = diag(m) (G g0 + G_t),

a small linear system in the unknown efforts w (one per dependent storage), solved
numerically where the right-hand side is evaluated.  A dependent C is the same with
effort and flow exchanged (q = c e, so its flow is c de/dt).  G, H and g0 come from forward
differentiation of the assignment sequence and from a copy of it evaluated at w = 0, so
nothing is substituted into one big expression and no matrix is inverted symbolically.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import sympy as sp

from .errors import ModelError
from .jacobian import forward_gradients
from .sequence import Assignment, LinearSolve, reads


@dataclass(frozen=True)
class Dependent:
    """One dependent storage: unknown `target` = coefficient * d(driver)/dt."""

    target: sp.Symbol  # the bond variable it returns (an I's effort, a C's flow)
    coefficient: sp.Expr  # m (I) or c (C), with the bond's orientation
    driver: sp.Expr  # the variable imposed on it, as an expression of the sequence
    origin: str
    location: object


def solve_dependent(sequence: list, derivatives: list, states: list, time: sp.Symbol,
                    dependents: list[Dependent]) -> list:
    """Steps computing the dependent storages' returned variables; they go before their uses."""
    unknowns = [d.target for d in dependents]
    k = len(dependents)
    _check_drivers(sequence, dependents, set(unknowns))

    # G: how each imposed variable moves with the states and with time.
    seeds = [s.symbol for s in states] + [time]
    g_steps, gradient = forward_gradients(seeds, [s.name for s in states] + ["t"], sequence, tag="G")
    G = [gradient(d.driver) for d in dependents]
    n = len(states)

    # g0 and H: the derivatives with the unknowns at zero, and their slopes in the unknowns,
    # from a copy of the part of the sequence that reads the unknowns.
    copy, renamed = _copy_downstream(sequence, set(unknowns))
    probes = [sp.Symbol(f"{u.name}@probe", real=True) for u in unknowns]
    probe_of = dict(zip(unknowns, probes))
    probed = [a.with_exprs([e.xreplace(probe_of) for e in a.exprs]) for a in copy]
    h_steps, slope = forward_gradients(probes, [u.name for u in unknowns], probed, tag="H")
    zero = {p: sp.Integer(0) for p in probes}
    g_copy = [d.xreplace(renamed).xreplace(probe_of) for d in derivatives]
    H = [{j: e.xreplace(zero) for j, e in slope(g).items()} for g in g_copy]
    g0 = [g.xreplace(zero) for g in g_copy]
    at_zero = [a.with_exprs([e.xreplace(zero) for e in a.exprs]) for a in probed + h_steps]
    for g in H:
        if any(set(probes) & e.free_symbols for e in g.values()):
            raise ModelError("the dependent storages enter the equations nonlinearly; this version solves "
                             "derivative causality only through linear junction structures",
                             dependents[0].location)

    matrix, rhs = [], []
    for a, dep in enumerate(dependents):
        for b in range(k):
            coupling = sp.Add(*[G[a].get(j, 0) * H[j].get(b, 0) for j in range(n)])
            matrix.append(sp.Integer(int(a == b)) - dep.coefficient * coupling)
        rhs.append(dep.coefficient * (sp.Add(*[G[a].get(j, 0) * g0[j] for j in range(n)]) + G[a].get(n, 0)))
    origin = "dependent storages " + ", ".join(d.origin for d in dependents) + ": M(x) dx/dt = f(x)"
    if k == 1:
        solve = [Assignment(unknowns[0], rhs[0] / matrix[0], origin)]
    else:
        solve = [LinearSolve(tuple(unknowns), tuple(matrix), tuple(rhs), origin)]
    return g_steps + at_zero + solve


def _check_drivers(sequence, dependents, unknowns) -> None:
    """What is imposed on a dependent storage must not depend on another one's answer."""
    defined = {t: a for a in sequence for t in a.targets}
    for dep in dependents:
        seen, todo = set(), set(dep.driver.free_symbols)
        while todo:
            s = todo.pop()
            if s in unknowns:
                raise ModelError("a storage in derivative causality is driven through another one "
                                 "(a higher-index system); add a compliance or a small mass between them",
                                 dep.location)
            if s in defined and s not in seen:
                seen.add(s)
                todo |= reads(defined[s])


def _copy_downstream(sequence, unknowns):
    """The steps that read the unknowns (transitively), copied with their targets renamed."""
    tainted = set(unknowns)
    downstream = []
    for a in sequence:
        if reads(a) & tainted:
            downstream.append(a)
            tainted |= set(a.targets)
    renamed = {t: sp.Symbol(f"{t.name}@0", real=True) for a in downstream for t in a.targets}
    copy = []
    for a in downstream:
        step = a.with_exprs([e.xreplace(renamed) for e in a.exprs])
        if isinstance(step, Assignment):
            step = dataclasses.replace(step, target=renamed[a.target])
        else:
            step = dataclasses.replace(step, targets=tuple(renamed[t] for t in a.targets))
        copy.append(step)
    return copy, renamed
