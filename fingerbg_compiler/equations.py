"""Stage 4: causal bond graph -> state equations.

The causal order of `CausalBondGraph.equations` becomes a straight-line
sequence of assignments `v = expr(earlier v, x, p, t)`: nothing is
substituted into one big expression, which is what makes symbolic compilers
blow up on large models.  Trivial copies (junction equalities, sign flips)
are folded away, common subexpressions are shared once over the whole
sequence, and assignments that no derivative (or output) needs are dropped.
"""
from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass

import sympy as sp

from .bondgraph import (
    DISPLACEMENT,
    EFFORT,
    FLOW,
    MOMENTUM,
    TIME,
    BondGraph,
    Element,
    Input,
    Parameter,
    output_symbol,
    port_symbol,
    signal_symbol,
)
from .causality import SIGNAL, AlgebraicLoop, CausalBondGraph, CausalEquation, Var
from .dependent import Dependent, solve_dependent
from .errors import Diagnostic, ModelError
from .jacobian import Jacobian, derive_jacobian, partial, printable
from .sequence import Assignment, LinearSolve, NewtonSolve, prune, share_subexpressions
from .switching import SwitchingSurface, extract_modes, piecewise_form, smooth


@dataclass(frozen=True)
class StateVariable:
    symbol: sp.Symbol
    element: str
    kind: str  # "q" (displacement of a C), "p" (momentum of an I) or "aux" (a `state`)
    initial: sp.Expr  # in parameters
    origin: str

    @property
    def name(self) -> str:
        return self.symbol.name


@dataclass(frozen=True)
class OutputVariable:
    name: str
    expr: sp.Expr
    origin: str


@dataclass(frozen=True)
class StateEquations:
    """dx/dt = f(x, u, p, t) as assignments, and outputs y = g(x, u, p, t)."""

    source: str
    time: sp.Symbol
    states: tuple[StateVariable, ...]
    parameters: tuple[Parameter, ...]
    assignments: tuple[Assignment, ...]  # evaluated in order before the derivatives
    derivatives: tuple[sp.Expr, ...]  # aligned with states
    output_assignments: tuple[Assignment, ...]
    outputs: tuple[OutputVariable, ...]
    jacobian: Jacobian  # df/dx, analytic and sparse
    # Exact switching: mode k is surfaces[k] (g_k > 0), frozen while CVODE steps; the root
    # functions g_k are computed by root_assignments then roots (with the current modes).
    surfaces: tuple[SwitchingSurface, ...] = ()
    root_assignments: tuple[Assignment, ...] = ()
    roots: tuple[sp.Expr, ...] = ()
    # The modes' values from the live conditions (at the start, and for checks).
    mode_assignments: tuple[Assignment, ...] = ()
    mode_values: tuple[sp.Expr, ...] = ()
    # Smoothing widths that read parameters, (description, width): checked when a run overrides
    # those parameters (at the defaults the bond-graph stage checked them already).
    widths: tuple[tuple[str, sp.Expr], ...] = ()
    # Top-level inputs u(t): symbols of their own (`u@input`), read by the steps like parameters; the
    # C code reads input j at p[len(parameters) + j], the modes after them.
    inputs: tuple[Input, ...] = ()

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(u.name for u in self.inputs)

    @property
    def state_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.states)

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    @property
    def output_names(self) -> tuple[str, ...]:
        return tuple(o.name for o in self.outputs)


def _origin(element: Element, what: str = "") -> str:
    loc = element.location
    text = f"{element.kind} {element.name} ({loc.file.rsplit('/', 1)[-1]}:{loc.line})"
    law = what or element.law_text
    return f"{text}: {law}" if law else text


def bond_symbol(graph: BondGraph, var: Var) -> sp.Symbol:
    index, kind = var
    bond = graph.bonds[index - 1]
    name = bond.name
    if bond.label is None and graph.has_element(name):
        name = f"bond {name}"  # an element may be called b5: its variables are b5.e, b5.f
    return sp.Symbol(f"{name}.{kind}", real=True)


def _orientation(graph: BondGraph, element: Element, index: int) -> int:
    """+1 if the bond's half-arrow has the element's standard direction (into C, I, R; out of sources)."""
    bond = graph.bonds[index - 1]
    points_in = bond.target == element.name
    standard_in = element.kind in ("C", "I", "R")
    return 1 if points_in == standard_in else -1


def _solve_law(element: Element, law: sp.Expr, have: sp.Symbol, want: sp.Symbol, value: sp.Expr) -> sp.Expr:
    """Invert a resistor law `have = law(want)` for `want`, only when it is linear in `want`."""
    slope = sp.diff(law, want)
    if want in slope.free_symbols or slope == 0 or isinstance(law, sp.Piecewise):
        raise ModelError(
            f"R '{element.name}' is in {'resistance' if want == EFFORT else 'conductance'} causality, but its law "
            f"'{element.law_text}' cannot be inverted (it is not linear)",
            element.location,
            notes=[(f"hint: write the law as '{'e' if want == EFFORT else 'f'} = ...', or set a causal preference "
                    "on its bond so that it receives the other variable", None)],
        )
    return (value - law.subs(want, 0)) / slope


def _element_equation(graph: BondGraph, eq: CausalEquation, state_of: dict) -> tuple[sp.Expr, str]:
    element = graph.element(eq.element)
    sym = lambda v: bond_symbol(graph, v)  # noqa: E731
    bonds = graph.bonds_of(element.name)
    target_index, target_kind = eq.target
    kind = element.kind
    if kind in ("Se", "Sf", "C", "I", "R"):
        s = _orientation(graph, element, target_index)
        e_b, f_b = sym((target_index, "e")), sym((target_index, "f"))
        if kind == "Se":
            return element.law, _origin(element)
        if kind == "Sf":
            return s * element.law, _origin(element)
        if kind == "C":
            return element.law.xreplace({DISPLACEMENT: state_of[element.name]}), _origin(element)
        if kind == "I":
            return s * element.law.xreplace({MOMENTUM: state_of[element.name]}), _origin(element)
        # R: element variables are e = e_b, f = s*f_b
        if target_kind == "e":
            if element.law_variable == "e":
                return element.law.xreplace({FLOW: s * f_b}), _origin(element)
            return _solve_law(element, element.law, FLOW, EFFORT, s * f_b), _origin(element)
        if element.law_variable == "f":
            return s * element.law.xreplace({EFFORT: e_b}), _origin(element)
        return s * _solve_law(element, element.law, EFFORT, FLOW, e_b), _origin(element)
    if kind in ("0", "1"):
        common = "e" if kind == "0" else "f"
        if target_kind == common:
            (src,) = eq.inputs
            return sym(src), _origin(element, f"common {'effort' if kind == '0' else 'flow'}")
        sign = {b.index: (1 if b.target == element.name else -1) for b in bonds}
        total = sp.Add(*[sign[i] * sym((i, k)) for i, k in eq.inputs])
        law = "flows sum to zero" if kind == "0" else "efforts sum to zero"
        return -total / sign[target_index], _origin(element, law)
    # two-ports: port 1 points in, port 2 points out; the first input is the structural one
    # (any others are what a modulated ratio reads)
    src = eq.inputs[0]
    port1 = next(b for b in bonds if b.target == element.name).index
    m = element.law
    if kind == "TF":  # e1 = m e2, f2 = m f1
        if target_index == port1:
            value = m * sym(src) if target_kind == "e" else sym(src) / m
        else:
            value = sym(src) / m if target_kind == "e" else m * sym(src)
        return value, _origin(element, f"e1 = ({element.law_text.split('=', 1)[1].strip()})*e2, f2 = ratio*f1")
    # GY: e1 = m f2, e2 = m f1
    value = m * sym(src) if target_kind == "e" else sym(src) / m
    return value, _origin(element, f"e1 = ({element.law_text.split('=', 1)[1].strip()})*f2, e2 = modulus*f1")


def _is_trivial(expr: sp.Expr) -> bool:
    if expr.is_Symbol or expr.is_Number:
        return True
    return expr.is_Mul and len(expr.args) == 2 and expr.args[0] == -1 and expr.args[1].is_Symbol


def _parameter_widths(graph) -> tuple[tuple[str, sp.Expr], ...]:
    widths = [] if graph.smoothing is None else [("the smoothing width (option switching)", graph.smoothing)]
    widths += [(f"the smoothing width of {e.kind} '{e.name}' ({e.location.file.rsplit('/', 1)[-1]}:{e.location.line})",
                e.smooth) for e in graph.elements if e.smooth is not None]
    return tuple((what, w) for what, w in widths if w.free_symbols)


def derive_equations(causal: CausalBondGraph) -> StateEquations:
    graph = causal.graph
    states, state_of = _states(causal)
    # Laws of modulated elements and signals read other elements' variables: as bond variables.
    raw_ports = _with_dependent_energies(causal, _port_definitions(graph, state_of, lambda symbol: symbol))
    sequence, alias, dependents = _causal_sequence(causal, state_of, raw_ports)
    derivatives = _derivatives(graph, states, alias, raw_ports)
    if dependents:
        dependents = [dataclasses.replace(d, driver=d.driver.xreplace(alias)) for d in dependents]
        sequence = solve_dependent(sequence, derivatives, states, TIME, dependents) + sequence
    if graph.smoothing is not None:
        sequence = [a.with_exprs([smooth(e, graph.smoothing) for e in a.exprs]) for a in sequence]
        derivatives = [smooth(d, graph.smoothing) for d in derivatives]
    moded, derivatives, surfaces = extract_modes(sequence, derivatives)
    # A Newton step's Jacobian must be that of its residuals as they now read (smoothed, moded).
    moded = [_rederive_newton(a) for a in moded]
    rhs, derivatives = share_subexpressions(prune(moded, derivatives), derivatives, "w")
    switching = _switching(sequence, moded, surfaces)
    out_assign, outputs = _outputs(causal, state_of, alias, sequence)
    return StateEquations(
        source=graph.path,
        time=TIME,
        states=tuple(states),
        parameters=graph.parameters,
        assignments=tuple(rhs),
        derivatives=tuple(derivatives),
        output_assignments=tuple(out_assign),
        outputs=tuple(outputs),
        jacobian=derive_jacobian(tuple(states), tuple(rhs), tuple(derivatives)),
        surfaces=surfaces,
        widths=_parameter_widths(graph),
        inputs=graph.inputs,
        **switching,
    )


def _states(causal: CausalBondGraph) -> tuple[list[StateVariable], dict[str, sp.Symbol]]:
    """One state per storage in integral causality (dependent ones have none), then the auxiliary
    states; and each storage's state symbol by element name."""
    graph = causal.graph
    states: list[StateVariable] = []
    state_of: dict[str, sp.Symbol] = {}
    dependent_names = {d.element for d in causal.dependent}
    for element in graph.elements:
        if element.kind in ("C", "I") and element.name not in dependent_names:
            var = "q" if element.kind == "C" else "p"
            symbol = port_symbol(element.name, var)
            state_of[element.name] = symbol
            states.append(StateVariable(symbol, element.name, var, element.initial, _origin(element)))
    for aux in graph.aux_states:
        states.append(StateVariable(aux.symbol, aux.name, "aux", aux.initial, f"state {aux.name} ({_where(aux)})"))
    return states, state_of


def _causal_sequence(causal: CausalBondGraph, state_of: dict, raw_ports: dict):
    """The causal equations as assignments in order, with copies folded into their uses (the
    aliases), algebraic loops solved, and the equations of dependent storages set aside."""
    graph = causal.graph
    dependent_names = {d.element for d in causal.dependent}
    signals = {x.name: x for x in graph.signals}
    alias: dict[sp.Symbol, sp.Expr] = {}
    sequence: list = []
    newton_index = itertools.count()

    def equation(eq: CausalEquation) -> tuple[sp.Symbol, sp.Expr, str]:
        """Target, right-hand side (aliases not yet applied) and origin of one causal equation."""
        if eq.target[1] == SIGNAL:
            signal = signals[eq.element]
            return (signal_symbol(signal.name), signal.expr.xreplace(raw_ports),
                    f"signal {signal.name} ({_where(signal)})")
        expr, origin = _element_equation(graph, eq, state_of)
        expr = expr.xreplace(raw_ports)
        element = graph.element(eq.element)
        if element.smooth is not None:
            expr = smooth(expr, element.smooth)
        if expr.has(sp.zoo, sp.oo, -sp.oo, sp.nan):
            cause = f"its {element.law_variable} is zero" if element.kind in ("TF", "GY") else "it divides by zero"
            raise ModelError(f"{element.kind} '{element.name}' gives a non-finite value for "
                             f"{bond_symbol(graph, eq.target)}: {cause} ({element.law_text})", element.location)
        return bond_symbol(graph, eq.target), expr, origin

    dependents: list[Dependent] = []
    for eq in causal.equations:
        if not isinstance(eq, AlgebraicLoop) and eq.element in dependent_names:
            dependents.append(_dependent(graph, eq))
            continue
        if isinstance(eq, AlgebraicLoop):
            sequence.extend(_solve_loop(eq, [equation(e) for e in eq.equations], alias, newton_index))
            continue
        target, expr, origin = equation(eq)
        expr = expr.xreplace(alias)
        if _is_trivial(expr):
            alias[target] = expr
        else:
            sequence.append(Assignment(target, expr, origin))
    return sequence, alias, dependents


def _derivatives(graph: BondGraph, states: list[StateVariable], alias: dict, raw_ports: dict) -> list:
    """dq/dt = the storage's flow, dp/dt = its effort (oriented), then the auxiliary states' laws."""
    derivatives = []
    for st in states[: len(states) - len(graph.aux_states)]:
        element = graph.element(st.element)
        (bond,) = graph.bonds_of(element.name)
        s = _orientation(graph, element, bond.index)
        variable = bond_symbol(graph, (bond.index, "f" if st.kind == "q" else "e"))
        derivatives.append((s if st.kind == "q" else 1) * alias.get(variable, variable))
    for aux in graph.aux_states:
        derivatives.append(aux.derivative.xreplace(raw_ports).xreplace(alias))
    return derivatives


def _switching(sequence: list, moded: list, surfaces) -> dict:
    """The root functions of the switching surfaces and the modes' values from the live conditions."""
    gs = [sf.expr for sf in surfaces]
    root_assignments, roots = share_subexpressions(prune(moded, gs), gs, "r")
    live = [(sp.Ge if sf.inclusive else sp.Gt)(sf.expr, 0) for sf in surfaces]
    mode_values = [sp.Piecewise((1, condition), (0, True)) for condition in live]
    mode_assignments, mode_values = share_subexpressions(prune([_rederive_newton(piecewise_live(a))
                                                                for a in sequence], gs),
                                                         mode_values, "s")
    return {"root_assignments": tuple(root_assignments), "roots": tuple(roots),
            "mode_assignments": tuple(mode_assignments), "mode_values": tuple(mode_values)}


def _outputs(causal: CausalBondGraph, state_of: dict, alias: dict, sequence: list):
    """Element variables in terms of bond variables, then the assignments the outputs need."""
    graph = causal.graph
    ports = _with_dependent_energies(causal, _port_definitions(graph, state_of, lambda symbol: alias.get(symbol, symbol)))
    out_assign: list = [_rederive_newton(piecewise_live(a)) for a in sequence]
    outputs: list[OutputVariable] = []
    for out in graph.outputs:
        expr = out.expr.xreplace(ports)
        origin = f"output {out.name} ({out.location.file.rsplit('/', 1)[-1]}:{out.location.line})"
        out_assign.append(Assignment(output_symbol(out.name), expr, origin))
        outputs.append(OutputVariable(out.name, output_symbol(out.name), origin))
    out_assign = prune(out_assign, [o.expr for o in outputs])
    out_assign, _ = share_subexpressions(out_assign, [], "u")
    return out_assign, outputs


def _with_dependent_energies(causal: CausalBondGraph, ports: dict) -> dict:
    """`ports` with the energy variable of each storage in derivative causality (it has no state):
    from the variable imposed on it, p = f / (d f/d p) of an I, q = e / (d e/d q) of a C."""
    graph = causal.graph
    for dep in causal.dependent:
        element = graph.element(dep.element)
        energy = MOMENTUM if element.kind == "I" else DISPLACEMENT
        slope = sp.diff(element.law, energy)
        imposed = ports[port_symbol(element.name, "f" if element.kind == "I" else "e")]
        ports[port_symbol(element.name, "p" if element.kind == "I" else "q")] = imposed / slope
    return ports


def _port_definitions(graph: BondGraph, state_of, resolved) -> dict:
    ports: dict[sp.Symbol, sp.Expr] = {}
    for element in graph.elements:
        bonds = graph.bonds_of(element.name)
        n = element.name
        e = lambda b: resolved(bond_symbol(graph, (b.index, "e")))  # noqa: E731
        f = lambda b: resolved(bond_symbol(graph, (b.index, "f")))  # noqa: E731
        if element.kind in ("Se", "Sf", "C", "I", "R"):
            (b,) = bonds
            s = _orientation(graph, element, b.index)
            ports[port_symbol(n, "e")] = e(b)
            ports[port_symbol(n, "f")] = s * f(b)
            if n in state_of:
                ports[state_of[n]] = state_of[n]
        elif element.kind == "0":
            ports[port_symbol(n, "e")] = e(bonds[0])
        elif element.kind == "1":
            ports[port_symbol(n, "f")] = f(bonds[0])
        else:
            p1 = next(b for b in bonds if b.target == n)
            p2 = next(b for b in bonds if b.source == n)
            ports.update({port_symbol(n, "e1"): e(p1), port_symbol(n, "f1"): f(p1),
                          port_symbol(n, "e2"): e(p2), port_symbol(n, "f2"): f(p2)})
    for b in graph.bonds:
        if b.label:
            ports[port_symbol(b.label, "e")] = resolved(bond_symbol(graph, (b.index, "e")))
            ports[port_symbol(b.label, "f")] = resolved(bond_symbol(graph, (b.index, "f")))
    for x in graph.signals:
        ports[signal_symbol(x.name)] = resolved(signal_symbol(x.name))
    return ports


def _dependent(graph: BondGraph, eq: CausalEquation) -> Dependent:
    """A C or I in derivative causality: what it returns, and from what."""
    element = graph.element(eq.element)
    (index, returned) = eq.target
    s = _orientation(graph, element, index)
    energy = MOMENTUM if element.kind == "I" else DISPLACEMENT
    slope = sp.diff(element.law, energy)
    if element.law != slope * energy or slope.free_symbols - {p.symbol for p in graph.parameters} or slope == 0:
        raise ModelError(f"{element.kind} '{element.name}' is in derivative causality, which needs a linear law "
                         f"with a constant {'mass' if element.kind == 'I' else 'compliance'} (it has "
                         f"'{element.law_text}')", element.location)
    imposed = "f" if returned == "e" else "e"
    return Dependent(bond_symbol(graph, eq.target), s / slope, bond_symbol(graph, (index, imposed)),
                     _origin(element), element.location)


def _solve_loop(loop: AlgebraicLoop, equations: list, alias: dict, newton_index) -> list:
    """The steps that compute the variables of an algebraic loop.

    Copies inside the loop are folded first; what remains, if linear in its unknowns, becomes
    one numerical solve A u = b in the generated code (one unknown: a division).  A nonlinear
    loop is reported: it needs an iterative solver."""
    pending = {target: expr.xreplace(alias) for target, expr, _ in equations}
    origins = {target: origin for target, _, origin in equations}
    folded: dict[sp.Symbol, sp.Expr] = {}
    changed = True
    while changed:
        changed = False
        for target, expr in list(pending.items()):
            if _is_trivial(expr) and target not in expr.free_symbols:
                folded[target] = expr
                del pending[target]
                pending = {t: e.xreplace({target: expr}) for t, e in pending.items()}
                folded = {t: e.xreplace({target: expr}) for t, e in folded.items()}
                changed = True
                break
    unknowns = tuple(pending)
    if not unknowns:
        raise ModelError([Diagnostic(
            "algebraic loop of pure copies: its variables are not determined (a structurally singular "
            "junction structure)", loop.diagnostic.location, notes=loop.diagnostic.notes)])
    residuals = [target - expr for target, expr in pending.items()]
    matrix = [[partial(r, u) for u in unknowns] for r in residuals]
    origin = loop.diagnostic.message + f"; {len(unknowns)} unknown{'s' if len(unknowns) > 1 else ''}"
    flat = tuple(e for row in matrix for e in row)
    if any(set(unknowns) & entry.free_symbols for entry in flat):
        # Nonlinear: Newton's method in the generated code, from u = 0.
        steps = [NewtonSolve(unknowns, tuple(residuals), flat, tuple(sp.Integer(0) for _ in unknowns),
                             origin + "; solved by Newton's method", next(newton_index))]
    else:
        zero = {u: 0 for u in unknowns}
        rhs = [-r.xreplace(zero) for r in residuals]
        if len(unknowns) == 1:
            steps = [Assignment(unknowns[0], rhs[0] / matrix[0][0], origin)]
        else:
            steps = [LinearSolve(unknowns, flat, tuple(rhs), origin)]
    for target, expr in folded.items():
        if _is_trivial(expr):
            alias[target] = expr
        else:
            steps.append(Assignment(target, expr, origins[target]))
    return steps


def _rederive_newton(step):
    if not isinstance(step, NewtonSolve):
        return step
    jacobian = tuple(printable(partial(r, u)) for r in step.residuals for u in step.targets)
    return dataclasses.replace(step, jacobian=jacobian)


def piecewise_live(a):
    """A step with its switches evaluated from the live conditions (max/abs as piecewise)."""
    return a.with_exprs([piecewise_form(e) for e in a.exprs])


def _where(declaration) -> str:
    return f"{declaration.location.file.rsplit('/', 1)[-1]}:{declaration.location.line}"
