"""Stage 3: flat bond graph -> causal bond graph (SCAP).

Sequential causality assignment: (1) sources, whose causality is fixed;
(2) storage elements in preferred integral causality; (3) bonds with a
causal preference written in the model; (4) remaining resistors, in
resistance causality; (5) any bond still free.  After every choice the
constraints of junctions, TF and GY are propagated.  Each bond records which
element sets its effort and *why* (the choice or the propagation that fixed
it), so a conflict can be explained at the bond.

The result also lists, for every element, which bond variables it computes
from which (`CausalEquation`); a cycle among them is an algebraic loop.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from .bondgraph import Bond, BondGraph, Element
from .errors import Diagnostic, Location, ModelError

Var = tuple[int, str]  # (bond index, "e" | "f")


@dataclass(frozen=True)
class Cause:
    """Why a bond has its causality: a choice at an element, or propagation through one."""

    kind: str  # "source", "integral", "preference", "resistor", "free", "propagated"
    element: str
    via_bond: int | None = None  # for "propagated": the bond whose causality forced this one

    def describe(self, graph: BondGraph) -> str:
        e = graph.element(self.element)
        label = f"{e.kind} '{e.name}'"
        return {
            "source": f"fixed causality of source {label}",
            "integral": f"integral causality of {label}",
            "preference": "the causal preference written on the bond",
            "resistor": f"resistance causality chosen for {label}",
            "free": "an arbitrary choice (no constraint fixed it)",
        }.get(self.kind, f"propagation through {label}")


@dataclass(frozen=True)
class BondCausality:
    bond: Bond
    effort_setter: str  # name of the element that sets the effort on this bond
    cause: Cause

    @property
    def flow_setter(self) -> str:
        b = self.bond
        return b.target if self.effort_setter == b.source else b.source


@dataclass(frozen=True)
class CausalEquation:
    """Element `element` computes bond variable `target` from `inputs` (and its state)."""

    element: str
    target: Var
    inputs: tuple[Var, ...]


@dataclass(frozen=True)
class CausalBondGraph:
    graph: BondGraph
    bonds: tuple[BondCausality, ...]  # aligned with graph.bonds
    equations: tuple  # CausalEquation | AlgebraicLoop, in a valid evaluation order
    warnings: tuple[Diagnostic, ...]
    dependent: tuple["DependentStorage", ...] = ()

    @property
    def loops(self) -> tuple["AlgebraicLoop", ...]:
        """The algebraic loops of the junction structure (not the linear systems of solve())."""
        return tuple(eq for eq in self.equations if isinstance(eq, AlgebraicLoop) and not eq.written_solve)

    def causality(self, bond_index: int) -> BondCausality:
        return self.bonds[bond_index - 1]


class _Conflict(Exception):
    def __init__(self, element: str, bonds: list[int], message: str):
        self.element, self.bonds, self.message = element, bonds, message


class _Assigner:
    def __init__(self, graph: BondGraph) -> None:
        self.graph = graph
        self.setter: dict[int, str] = {}
        self.cause: dict[int, Cause] = {}
        self.ports = {e.name: graph.bonds_of(e.name) for e in graph.elements}
        self.bond = {b.index: b for b in graph.bonds}

    @staticmethod
    def other(bond: Bond, name: str) -> str:
        return bond.target if bond.source == name else bond.source

    def assign(self, bond: Bond, setter: str, cause: Cause) -> None:
        """Fix a bond's causality and propagate; raises _Conflict."""
        queue = deque()
        self._set(bond, setter, cause, queue)
        while queue:
            name = queue.popleft()
            for b, s, why in self._implied(name):
                self._set(b, s, why, queue)

    def _set(self, bond: Bond, setter: str, cause: Cause, queue: deque) -> None:
        current = self.setter.get(bond.index)
        if current is not None:
            if current != setter:
                raise _Conflict(cause.element, [bond.index],
                                f"bond {bond.name} would need its effort set by both '{current}' and '{setter}'")
            return
        self.setter[bond.index] = setter
        self.cause[bond.index] = cause
        queue.extend((bond.source, bond.target))

    def _implied(self, name: str):
        """Assignments forced at element `name` by the causality of its assigned bonds."""
        element = self.graph.element(name)
        bonds = self.ports[name]
        known = [b for b in bonds if b.index in self.setter]
        free = [b for b in bonds if b.index not in self.setter]
        if not known or not free:
            if element.kind in ("0", "1") and not free:
                self._check_junction(element, bonds)
            return []
        kind = element.kind

        def by(b: Bond) -> Cause:
            return Cause("propagated", name, b.index)

        if kind in ("0", "1"):
            # 0: exactly one bond brings the effort in; 1: exactly one bond gets its effort from the junction.
            special = (lambda b: self.setter[b.index] != name) if kind == "0" else (lambda b: self.setter[b.index] == name)
            specials = [b for b in known if special(b)]
            self._check_junction(element, bonds)
            if specials:
                setter_of = (lambda b: name) if kind == "0" else (lambda b: self.other(b, name))
                return [(b, setter_of(b), by(specials[0])) for b in free]
            if len(free) == 1:
                b = free[0]
                return [(b, self.other(b, name) if kind == "0" else name, by(known[-1]))]
            return []
        if kind == "TF":  # exactly one port's effort is set by the TF
            (k,), (f,) = known, free
            tf_sets_k = self.setter[k.index] == name
            return [(f, self.other(f, name) if tf_sets_k else name, by(k))]
        if kind == "GY":  # both or neither
            (k,), (f,) = known, free
            gy_sets_k = self.setter[k.index] == name
            return [(f, name if gy_sets_k else self.other(f, name), by(k))]
        return []

    def _check_junction(self, element: Element, bonds) -> None:
        name = element.name
        if element.kind == "0":
            inward = [b.index for b in bonds if b.index in self.setter and self.setter[b.index] != name]
            if len(inward) > 1:
                raise _Conflict(name, inward, f"0-junction '{name}' has its common effort set by {len(inward)} bonds")
            if not inward and all(b.index in self.setter for b in bonds):
                raise _Conflict(name, [b.index for b in bonds], f"no bond sets the common effort of 0-junction '{name}'")
        else:
            strong = [b.index for b in bonds if b.index in self.setter and self.setter[b.index] == name]
            if len(strong) > 1:
                raise _Conflict(name, strong, f"1-junction '{name}' has its common flow set by {len(strong)} bonds")
            if not strong and all(b.index in self.setter for b in bonds):
                raise _Conflict(name, [b.index for b in bonds], f"no bond sets the common flow of 1-junction '{name}'")

    def check_two_ports(self) -> None:
        for element in self.graph.elements:
            if element.kind not in ("TF", "GY"):
                continue
            b1, b2 = self.ports[element.name]
            s1, s2 = self.setter[b1.index] == element.name, self.setter[b2.index] == element.name
            if element.kind == "TF" and s1 == s2:
                raise _Conflict(element.name, [b1.index, b2.index],
                                f"TF '{element.name}' must set the effort on exactly one of its bonds")
            if element.kind == "GY" and s1 != s2:
                raise _Conflict(element.name, [b1.index, b2.index],
                                f"GY '{element.name}' must set the effort on both of its bonds or on neither")


def _origin_chain(assigner: _Assigner, bond_index: int) -> list[tuple[int, Cause]]:
    """Follow propagation back to the choice that fixed a bond."""
    chain, seen = [], set()
    index = bond_index
    while index is not None and index not in seen:
        seen.add(index)
        cause = assigner.cause.get(index)
        if cause is None:
            break
        chain.append((index, cause))
        index = cause.via_bond if cause.kind == "propagated" else None
    return chain


def _explain(assigner: _Assigner, bond_index: int) -> list[tuple[str, Location | None]]:
    graph = assigner.graph
    notes = []
    for index, cause in _origin_chain(assigner, bond_index):
        bond = assigner.bond[index]
        notes.append((f"bond {bond.name} ({bond.source} -> {bond.target}): effort set by "
                      f"'{assigner.setter[index]}', by {cause.describe(graph)}", bond.location))
    origin = _origin_chain(assigner, bond_index)
    if origin:
        root = graph.element(origin[-1][1].element)
        notes.append((f"the chain starts at {root.kind} '{root.name}'", root.location))
    return notes


def _conflict_error(assigner: _Assigner, conflict: _Conflict, stage: str) -> ModelError:
    graph = assigner.graph
    element = graph.element(conflict.element)
    notes = []
    for index in conflict.bonds:
        notes.extend(_explain(assigner, index))
    notes.append((
        "hint: two sources (or a source and its constraints) fix the same effort or flow; "
        "remove one, or put a C, I or R element between them", None))
    return ModelError([Diagnostic(f"causal conflict while assigning {stage}: {conflict.message}",
                                  element.location, notes=tuple(notes))])


def assign_causality(graph: BondGraph) -> CausalBondGraph:
    a = _Assigner(graph)
    warnings: list[Diagnostic] = []

    def run(stage: str, bond: Bond, setter: str, cause: Cause) -> None:
        try:
            a.assign(bond, setter, cause)
        except _Conflict as conflict:
            raise _conflict_error(a, conflict, stage) from None

    # (1) sources
    for e in graph.elements:
        if e.kind in ("Se", "Sf"):
            (b,) = a.ports[e.name]
            run("sources", b, e.name if e.kind == "Se" else a.other(b, e.name), Cause("source", e.name))

    # (2) storage, preferring integral causality
    for e in graph.elements:
        if e.kind in ("C", "I"):
            (b,) = a.ports[e.name]
            if b.index not in a.setter:
                run("storage elements", b, e.name if e.kind == "C" else a.other(b, e.name), Cause("integral", e.name))
    derivative = []
    for e in graph.elements:
        if e.kind in ("C", "I"):
            (b,) = a.ports[e.name]
            integral = (a.setter[b.index] == e.name) == (e.kind == "C")
            if not integral:
                derivative.append((e, b))
    # Storages forced into derivative causality are dependent: their energy variable follows
    # from the other states, and the equations stage solves for them (M(x) dx/dt = f).
    dependent = tuple(DependentStorage(e.name, b.index, _derivative_diagnostic(a, e, b)) for e, b in derivative)

    # (3) causal preferences written on bonds
    for b in graph.bonds:
        if b.stroke is None:
            continue
        wanted = b.source if b.stroke == "target" else b.target
        if b.index in a.setter:
            if a.setter[b.index] != wanted:
                cause = a.cause[b.index]
                warnings.append(Diagnostic(
                    f"causal preference on bond {b.name} not honoured: its effort is set by "
                    f"'{a.setter[b.index]}' ({cause.describe(graph)})", b.location, severity="warning"))
            continue
        run("causal preferences", b, wanted, Cause("preference", b.source))

    # (4) resistors, then (5) anything still free
    for e in graph.elements:
        if e.kind == "R":
            (b,) = a.ports[e.name]
            if b.index not in a.setter:
                run("resistors", b, e.name, Cause("resistor", e.name))
    for b in graph.bonds:
        if b.index not in a.setter:
            run("free bonds", b, b.source, Cause("free", b.source))

    try:
        a.check_two_ports()
        for e in graph.elements:
            if e.kind in ("0", "1"):
                a._check_junction(e, a.ports[e.name])
    except _Conflict as conflict:
        raise _conflict_error(a, conflict, "the remaining bonds") from None

    bonds = tuple(BondCausality(b, a.setter[b.index], a.cause[b.index]) for b in graph.bonds)
    equations = _causal_equations(graph, a)
    ordered = _order(graph, a, equations)
    return CausalBondGraph(graph, bonds, ordered, tuple(warnings), dependent)


@dataclass(frozen=True)
class DependentStorage:
    """A C or I in derivative causality: its state is a function of the others."""

    element: str
    bond: int
    diagnostic: Diagnostic  # which assignment forced it, and what the user could change


def _derivative_diagnostic(a: _Assigner, e, b) -> Diagnostic:
    notes = _explain(a, b.index)
    notes.append((
        "this storage is not independent (it is rigidly tied to another storage or to a source): the "
        "compiler eliminates its state and solves M(x) dx/dt = f(x) numerically at each evaluation. To keep "
        "it independent instead, put a compliance (C), a small mass (I) or a resistor (R) between them, or "
        "merge the two into one element", None))
    what = "effort" if e.kind == "C" else "flow"  # integral causality would have it *set* this
    return Diagnostic(f"derivative causality: {e.kind} '{e.name}' has its {what} imposed through bond "
                      f"{a.bond[b.index].name}", e.location, severity="note", notes=tuple(notes))


def _causal_equations(graph: BondGraph, a: _Assigner) -> list[CausalEquation]:
    eqs: list[CausalEquation] = []
    for e in graph.elements:
        bonds = a.ports[e.name]
        n = e.name
        if e.kind in ("Se", "Sf", "C", "I", "R"):
            (b,) = bonds
            sets_effort = a.setter[b.index] == n
            # Se and integral C set the effort; a dependent I sets it from the flow it is given.
            if e.kind == "Se" or (e.kind in ("C", "I", "R") and sets_effort):
                inputs = ((b.index, "f"),) if e.kind in ("R", "I") else ()
                eqs.append(CausalEquation(n, (b.index, "e"), inputs))
            else:
                inputs = ((b.index, "e"),) if e.kind in ("R", "C") else ()
                eqs.append(CausalEquation(n, (b.index, "f"), inputs))
        elif e.kind == "0":
            (k,) = [b for b in bonds if a.setter[b.index] != n]
            others = [b for b in bonds if b is not k]
            for b in others:
                eqs.append(CausalEquation(n, (b.index, "e"), ((k.index, "e"),)))
            eqs.append(CausalEquation(n, (k.index, "f"), tuple((b.index, "f") for b in others)))
        elif e.kind == "1":
            (k,) = [b for b in bonds if a.setter[b.index] == n]
            others = [b for b in bonds if b is not k]
            for b in others:
                eqs.append(CausalEquation(n, (b.index, "f"), ((k.index, "f"),)))
            eqs.append(CausalEquation(n, (k.index, "e"), tuple((b.index, "e") for b in others)))
        elif e.kind in ("TF", "GY"):
            p1, p2 = sorted(bonds, key=lambda b: b.target != n)  # port 1 points in
            s1, s2 = a.setter[p1.index] == n, a.setter[p2.index] == n
            if e.kind == "TF":
                if s2:  # effort passes 1 -> 2, flow 2 -> 1
                    eqs += [CausalEquation(n, (p2.index, "e"), ((p1.index, "e"),)),
                            CausalEquation(n, (p1.index, "f"), ((p2.index, "f"),))]
                else:
                    eqs += [CausalEquation(n, (p1.index, "e"), ((p2.index, "e"),)),
                            CausalEquation(n, (p2.index, "f"), ((p1.index, "f"),))]
            else:
                if s1:  # GY sets both efforts from the flows
                    eqs += [CausalEquation(n, (p1.index, "e"), ((p2.index, "f"),)),
                            CausalEquation(n, (p2.index, "e"), ((p1.index, "f"),))]
                else:
                    eqs += [CausalEquation(n, (p2.index, "f"), ((p1.index, "e"),)),
                            CausalEquation(n, (p1.index, "f"), ((p2.index, "e"),))]
    # Modulation: a law that reads another element's effort or flow, or a signal, must be
    # evaluated after them.  Signals are equations of their own.
    lookups = _modulation_lookups(graph)  # once: a model has thousands of laws to read
    reads = lambda expr: modulation_inputs(graph, a, expr, lookups)  # noqa: E731
    eqs = [CausalEquation(eq.element, eq.target, eq.inputs + reads(graph.element(eq.element).law))
           if graph.element(eq.element).law is not None else eq for eq in eqs]
    for sig in graph.signals:
        eqs.append(CausalEquation(sig.name, (sig.name, SIGNAL), reads(sig.expr)))
    return eqs


SIGNAL = "signal"  # the kind of a signal's Var: (signal name, SIGNAL)


def _modulation_lookups(graph: BondGraph) -> tuple[set, dict]:
    """The graph's signal names and its bonds by label, for `modulation_inputs`."""
    return {s.name for s in graph.signals}, {b.label: b for b in graph.bonds if b.label}


def modulation_inputs(graph: BondGraph, a: "_Assigner", expr, lookups: tuple[set, dict] | None = None
                      ) -> tuple[Var, ...]:
    """The bond variables and signals an expression reads (states and parameters need no ordering).
    `lookups`: `_modulation_lookups(graph)`, when the caller reads many expressions of one graph."""
    if expr is None:
        return ()
    signals, labels = lookups if lookups is not None else _modulation_lookups(graph)
    found: list[Var] = []
    for symbol in sorted(expr.free_symbols, key=lambda x: x.name):
        name = symbol.name
        if name.endswith("@signal") and name[:-7] in signals:
            found.append((name[:-7], SIGNAL))
            continue
        if "." not in name:
            continue
        owner, var = name.rsplit(".", 1)
        if owner in labels:
            found.append((labels[owner].index, var))
        elif owner in a.ports and var in ("e", "f", "e1", "f1", "e2", "f2"):
            bonds = a.ports[owner]
            if var in ("e", "f"):
                found.append((bonds[0].index, var))
            else:
                port1 = next(b for b in bonds if b.target == owner)
                port2 = next(b for b in bonds if b.source == owner)
                found.append(((port1 if var[1] == "1" else port2).index, var[0]))
    return tuple(found)


def _order(graph: BondGraph, a: _Assigner, eqs: list[CausalEquation]) -> tuple[CausalEquation, ...]:
    """Topological order of the causal equations; a cycle is an algebraic loop."""
    producer = {eq.target: i for i, eq in enumerate(eqs)}
    deps = [[producer[v] for v in eq.inputs] for eq in eqs]
    # Tarjan's strongly connected components, iteratively (models can be large).
    index_of, low, on_stack, stack, components = {}, {}, set(), [], []
    counter = 0
    for root in range(len(eqs)):
        if root in index_of:
            continue
        work = [(root, 0)]
        while work:
            node, child = work.pop()
            if child == 0:
                index_of[node] = low[node] = counter
                counter += 1
                stack.append(node)
                on_stack.add(node)
            if child < len(deps[node]):
                work.append((node, child + 1))
                nxt = deps[node][child]
                if nxt not in index_of:
                    work.append((nxt, 0))
                elif nxt in on_stack:
                    low[node] = min(low[node], index_of[nxt])
                continue
            if low[node] == index_of[node]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == node:
                        break
                components.append(comp)
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
    # Tarjan emits components in reverse topological order of the "depends on" edges,
    # i.e. dependencies first -- exactly an evaluation order.  A component of several
    # equations (or one reading itself) is an algebraic loop, solved as one block.
    ordered = []
    systems_of = {x.name: x.system for x in graph.signals if x.system}
    for c in components:
        if len(c) > 1 or c[0] in deps[c[0]]:
            loop = tuple(eqs[i] for i in sorted(c))
            systems = {systems_of.get(eq.element) if eq.target[1] == SIGNAL else None for eq in loop}
            if len(systems) == 1 and None not in systems:
                (system,) = systems
                where = next(x.location for x in graph.signals if x.name == loop[0].element)
                ordered.append(AlgebraicLoop(loop, Diagnostic(f"linear system of {system}", where, severity="note"),
                                             written_solve=True))
            else:
                ordered.append(AlgebraicLoop(loop, _loop_diagnostic(graph, a, loop)))
        else:
            ordered.append(eqs[c[0]])
    return tuple(ordered)


@dataclass(frozen=True)
class AlgebraicLoop:
    """Causal equations that determine each other: solved together, numerically."""

    equations: tuple[CausalEquation, ...]
    diagnostic: Diagnostic  # names the elements and bonds, for reports and errors
    written_solve: bool = False  # the unknowns of one solve()/inv() in the model text, nothing else


def _loop_diagnostic(graph: BondGraph, a: _Assigner, loop) -> Diagnostic:
    element_names = [e.name for e in graph.elements]
    signals = sorted({eq.element for eq in loop if eq.target[1] == SIGNAL})
    elements = sorted({eq.element for eq in loop if eq.target[1] != SIGNAL}, key=element_names.index)
    bonds = sorted({eq.target[0] for eq in loop if eq.target[1] != SIGNAL})
    names = ", ".join([f"{graph.element(n).kind} '{n}'" for n in elements] + [f"signal '{n}'" for n in signals])
    bond_names = ", ".join(a.bond[i].name for i in bonds)
    where = (graph.element(elements[0]).location if elements
             else next(x.location for x in graph.signals if x.name == signals[0]))
    free = [a.bond[i] for i in bonds if a.cause[i].kind in ("resistor", "free", "preference")]
    notes = [(f"bond {a.bond[i].name}: effort set by '{a.setter[i]}' ({a.cause[i].describe(graph)})",
              a.bond[i].location) for i in bonds]
    hint = ("these relations determine each other with no storage in between; the generated code "
            "solves them together at each evaluation. To avoid the loop, add a small C or I element in it, "
            "or change the causal preference of " + (f"bond {free[0].name}" if free else "one of its bonds"))
    notes.append((hint, None))
    return Diagnostic(f"algebraic loop through {names} (bonds {bond_names})", where, severity="note",
                      notes=tuple(notes))
