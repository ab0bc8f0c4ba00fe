"""Human-readable views of the pipeline's data: causality tables, DOT drawings, equations."""
from __future__ import annotations

import re

import sympy as sp

from .causality import CausalBondGraph
from .equations import StateEquations
from .sequence import Assignment, LinearSolve, NewtonSolve, reads


def causality_table(causal: CausalBondGraph) -> str:
    rows = [("bond", "from", "to", "effort set by", "flow set by", "why")]
    for bc in causal.bonds:
        b = bc.bond
        rows.append((b.name, b.source, b.target, bc.effort_setter, bc.flow_setter,
                     bc.cause.describe(causal.graph)))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    storages = [e for e in causal.graph.elements if e.kind in ("C", "I")]
    dependent = len(causal.dependent)
    summary = (f"{len(causal.bonds)} bonds, {len(storages) - dependent} storage elements in integral causality"
               + (f", {dependent} in derivative causality (dependent, eliminated)" if dependent else "")
               + (f", {len(causal.loops)} algebraic loop{'s' if len(causal.loops) > 1 else ''}" if causal.loops else ""))
    out = "\n".join(lines) + "\n" + summary + "\n"
    for dep in causal.dependent:
        out += dep.diagnostic.format() + "\n"
    for loop in causal.loops:
        out += loop.diagnostic.format() + "\n"
    for w in causal.warnings:
        out += w.format() + "\n"
    return out


def _dot_id(name: str) -> str:
    return '"' + re.sub(r'["\\]', "_", name) + '"'


def causal_dot(causal: CausalBondGraph) -> str:
    """Graphviz DOT of the causally augmented graph.

    The half-arrow is drawn as an open arrowhead at the power target; the causal stroke is a bar
    ('tee') at the end whose element has the effort imposed on it.  Strokes that came from a
    choice (integral causality, a source, a preference) are solid; propagated ones are dashed.
    """
    lines = ["digraph bondgraph {", "  rankdir=LR;", '  node [shape=plaintext, fontname="Helvetica"];']
    dependent = {d.element for d in causal.dependent}
    for e in causal.graph.elements:
        mark = ', fontcolor="blue", label="' + f"{e.kind}: {e.name} (dependent)" + '"' if e.name in dependent else ""
        lines.append(f'  {_dot_id(e.name)} [label="{e.kind}: {e.name}"{mark}];')
    # Bonds of algebraic loops are drawn in colour, one colour per loop.
    palette = ["red", "darkorange", "purple", "brown", "magenta"]
    loop_colour = {}
    for k, loop in enumerate(causal.loops):
        for eq in loop.equations:
            if isinstance(eq.target[0], int):
                loop_colour[eq.target[0]] = palette[k % len(palette)]
    for bc in causal.bonds:
        b = bc.bond
        stroke_at_target = bc.effort_setter == b.source
        head = "teelnormal" if stroke_at_target else "lnormal"
        tail = "none" if stroke_at_target else "tee"
        # solid: the stroke was chosen (source, integral causality, a preference); dashed: forced
        style = "dashed" if bc.cause.kind == "propagated" else "solid"
        colour = f', color="{loop_colour[b.index]}", penwidth=2' if b.index in loop_colour else ""
        lines.append(f'  {_dot_id(b.source)} -> {_dot_id(b.target)} [label="{b.name}", dir=both, '
                     f'arrowhead={head}, arrowtail={tail}, style={style}{colour}];')
    lines.append("}")
    return "\n".join(lines) + "\n"


def _display_names(equations: StateEquations) -> dict:
    """LaTeX names: spring.q -> q_{spring}, b3.e -> e_{b3}."""
    names = {}
    symbols = set()
    for a in equations.assignments + equations.output_assignments:
        symbols |= reads(a) | set(a.targets)
    for d in equations.derivatives:
        symbols |= d.free_symbols
    escape = lambda text: text.replace("_", r"\_").replace("$", r"\$")  # noqa: E731
    for s in symbols:
        if "." in s.name:
            owner, var = s.name.rsplit(".", 1)
            names[s] = f"{var}_{{\\mathrm{{{escape(owner)}}}}}"
        elif s.name.endswith(("@output", "@signal", "@input")):
            names[s] = f"\\mathrm{{{escape(s.name.rsplit('@', 1)[0])}}}"
        elif "$" in s.name:
            names[s] = f"\\mathrm{{{escape(s.name)}}}"
    return names


def equations_text(equations: StateEquations) -> str:
    out = [f"# state equations of {equations.source}",
           f"# {len(equations.states)} states, {len(equations.parameters)} parameters, "
           f"{len(equations.outputs)} outputs", "", "parameters:"]
    for p in equations.parameters:
        unit = f" [{p.unit}]" if p.unit else ""
        default = f"{float(p.default):.10g}" if p.default.is_Number else str(p.default)
        out.append(f"  {p.name} = {default}{unit}")
    if equations.inputs:
        out += ["", "inputs (u@input in the equations; the default while no signal is given):"]
        for u in equations.inputs:
            default = f"{float(u.default):.10g}" if u.default.is_Number else str(u.default)
            out.append(f"  {u.name} = {default}" + (f" [{u.unit}]" if u.unit else ""))
    out += ["", "states (initial value):"]
    for s in equations.states:
        out.append(f"  {s.name}(0) = {s.initial}    # {s.origin}")
    out += ["", "assignments, in causal order:"]
    for a in equations.assignments:
        out += _step_text(a, str)
    out += ["", "state derivatives:"]
    for s, d in zip(equations.states, equations.derivatives):
        out.append(f"  d{s.name}/dt = {d}")
    if equations.outputs:
        shown = lambda e: e.xreplace({o.expr: sp.Symbol(o.name) for o in equations.outputs})  # noqa: E731
        out += ["", "outputs:"]
        for a in equations.output_assignments:
            if isinstance(a, Assignment) and a.target.name.endswith("@output"):
                out.append(f"  {a.target.name[:-7]} = {shown(a.expr)}")
        helpers = [a for a in equations.output_assignments
                   if not (isinstance(a, Assignment) and a.target.name.endswith("@output"))]
        if helpers:
            out.append("  where")
            for a in helpers:
                out += ["  " + line for line in _step_text(a, shown)]
    return "\n".join(out) + "\n"


def _step_text(a, show) -> list[str]:
    if isinstance(a, LinearSolve):
        n = len(a.targets)
        rows = [f"    [{', '.join(str(show(e)) for e in a.matrix[i * n:(i + 1) * n])}] | {show(a.rhs[i])}"
                for i in range(n)]
        return [f"  solve A u = b for u = ({', '.join(str(t) for t in a.targets)})    # {a.origin}", *rows]
    if isinstance(a, NewtonSolve):
        rows = [f"    0 = {show(r)}" for r in a.residuals]
        return [f"  find u = ({', '.join(str(t) for t in a.targets)}) by Newton's method    # {a.origin}", *rows]
    return [f"  {a.target} = {show(a.expr)}    # {a.origin}"]


def equations_latex(equations: StateEquations) -> str:
    names = _display_names(equations)
    tex = lambda e: sp.latex(e, symbol_names=names)  # noqa: E731

    def row(a) -> str:
        if isinstance(a, LinearSolve):
            n = len(a.targets)
            matrix = sp.Matrix(n, n, list(a.matrix))
            return (f"{tex(sp.Matrix(a.targets))} &= {tex(matrix)}^{{-1}} {tex(sp.Matrix(a.rhs))}"
                    " \\quad\\text{(solved numerically)}")
        if isinstance(a, NewtonSolve):
            return (f"0 &= {tex(sp.Matrix(a.residuals))} \\quad\\text{{(Newton's method for }} "
                    f"{tex(sp.Matrix(a.targets))}\\text{{)}}")
        return f"{tex(a.target)} &= {tex(a.expr)}"

    rows = [row(a) for a in equations.assignments]
    rows += [f"\\dot{{{tex(s.symbol)}}} &= {tex(d)}" for s, d in zip(equations.states, equations.derivatives)]
    rows += [row(a) for a in equations.output_assignments]
    return "\\begin{align*}\n" + " \\\\\n".join(rows) + "\n\\end{align*}\n"
