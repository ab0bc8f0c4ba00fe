"""Elaboration, last step: typed ports (connectors) -> inputs bound by instance arguments.

A connector (`connector Point[3](r[3])`) is a port type: a bond of a dimension with signals, its
members, that travel with it.  A definition's port `Point a` is one multibond port, and `a.r`
inside the definition is the member r: a definition that declares `signal a.r = ...` gives it (a
material point of a body knows its position), one that does not reads it (a string segment
needs the positions of its ends), and for that one `a.r` becomes an input of the definition.

Which port gives the value a reader reads is found from the bonds: a bond between two typed
ports joins them, and so does a 1-junction (common flow: one velocity, one point) of the
connector's dimension, with every 1-junction bonded to it.  In each group of joined ports each
member has exactly one giver (an instance's port that gives it, or in a definition its own port
that reads it from outside); every reader in the group gets the instance argument
`port.member = giver.member`, the binding one could have written by hand.  So after this step
the model is today's syntax: flatten, vectors and every later stage know nothing of connectors.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from . import syntax as ast
from .errors import ErrorCollector, Location, ModelError

_ONE_PORTS = {"0", "C", "I", "R", "Se", "Sf", "MR", "MSe", "MSf"}
_TRANSFORMERS = {"TF", "GY", "MTF", "MGY"}


@dataclass(frozen=True)
class TypedPort:
    """A port of a definition typed by a connector; `gives` names the members the definition
    declares (`signal a.r = ...`), the others it reads."""

    connector: ast.ConnectorDecl
    gives: frozenset


def port_types(definition: ast.Definition, connectors: dict, errors: ErrorCollector) -> dict[str, TypedPort]:
    """The typed ports of an elaborated definition, and a check of its dotted signals."""
    typed = {}
    for p in definition.ports:
        if p.connector is None:
            continue
        if p.connector not in connectors:
            known = ", ".join(sorted(connectors)) or "none is declared"
            errors.error(f"port '{p.name}' of {definition.name}: unknown connector '{p.connector}' (connectors: "
                         f"{known})", p.location)
            continue
        typed[p.name] = connectors[p.connector]
    gives: dict[str, set] = {name: set() for name in typed}
    for s in definition.signals:
        if "." not in s.name:
            continue
        port, _, member = s.name.partition(".")
        if port not in typed or member not in dict(typed[port].members):
            what = f"'{port}' is not a typed port of {definition.name}" if port not in typed else \
                f"connector {typed[port].name} has no member '{member}'"
            errors.error(f"signal '{s.name}': a dotted signal declares a member of a typed port; {what}", s.location)
            continue
        gives[port].add(member)
    return {name: TypedPort(c, frozenset(gives[name])) for name, c in typed.items()}


def with_inputs(definition: ast.Definition, typed: dict[str, TypedPort]) -> ast.Definition:
    """The definition with an input `a.r` for each member its typed ports read."""
    inputs = []
    for name, port in typed.items():
        location = next(p.location for p in definition.ports if p.name == name)
        for member, size in port.connector.members:
            if member not in port.gives:
                default = ast.Number("0", location) if size == 1 else \
                    ast.Call("zeros", (ast.Number(str(size), location),), location)
                inputs.append(ast.InputDecl(f"{name}.{member}", default, None, location,
                                            member=(port.connector.name, size)))
    signals = tuple(_sized(s, typed) for s in definition.signals)
    return dataclasses.replace(definition, inputs=definition.inputs + tuple(inputs), signals=signals)


def _sized(signal: ast.SignalDecl, typed: dict[str, TypedPort]) -> ast.SignalDecl:
    """A signal that gives a member, marked with the member's size (vectors.py checks it)."""
    port, _, member = signal.name.partition(".")
    if port not in typed or member not in typed[port].gives:
        return signal
    return dataclasses.replace(signal, member=(typed[port].connector.name, dict(typed[port].connector.members)[member]))


def dotted_signals_at_top(signals, errors: ErrorCollector) -> None:
    for s in signals:
        if "." in s.name:
            errors.error(f"signal '{s.name}': a dotted signal declares a member of a typed port, and the model "
                         "has no ports (only a definition has)", s.location)


class _Points:
    """The groups of joined typed ports of one scope (a model body or a definition)."""

    def __init__(self, elements, types: dict, own: dict[str, TypedPort], untyped: frozenset, where: str,
                 errors) -> None:
        self.elements = {e.name: e for e in elements}
        self.untyped = untyped  # the definition's own ports without a connector
        self.types, self.own, self.where, self.errors = types, own, where, errors
        self.parent: dict[str, str] = {}
        self.first_bond: dict[str, Location] = {}  # typed end -> the first bond at it
        self.failed: set[str] = set()  # typed ends with a wrong bond (reported once, not bound)

    def find(self, x: str) -> str:
        while self.parent.setdefault(x, x) != x:
            self.parent[x] = self.parent[self.parent[x]]
            x = self.parent[x]
        return x

    def typed(self, end: str) -> tuple[str, TypedPort] | None:
        """("own", port) for this definition's own typed port, ("instance", port) for an instance's."""
        if end in self.own:
            return "own", self.own[end]
        instance, _, port = end.rpartition(".")
        e = self.elements.get(instance)
        if e is not None and port in self.types.get(e.kind, {}):
            return "instance", self.types[e.kind][port]
        return None

    def junction(self, end: str) -> ast.ElementDecl | None:
        e = self.elements.get(end)
        return e if e is not None and e.kind == "1" else None

    def bond(self, b: ast.BondDecl) -> None:
        ends = (b.source, b.target)
        typed = [self.typed(x) for x in ends]
        for x, t in zip(ends, typed):
            if t is not None:
                self.first_bond.setdefault(x, b.location)
        if typed[0] and typed[1]:
            if typed[0][1].connector.name != typed[1][1].connector.name:
                raise ModelError(f"bond {b.source} -> {b.target} joins a {typed[0][1].connector.name} port to a "
                                 f"{typed[1][1].connector.name} port (in {self.where})", b.location)
            self.parent[self.find(b.source)] = self.find(b.target)
        elif typed[0] or typed[1]:
            k = 0 if typed[0] else 1
            try:
                self.typed_to_other(b, ends[k], typed[k][1].connector, ends[1 - k])
            except ModelError:
                self.failed.add(ends[k])
                raise
        elif self.junction(b.source) and self.junction(b.target):
            self.parent[self.find(b.source)] = self.find(b.target)

    def typed_to_other(self, b: ast.BondDecl, end: str, connector: ast.ConnectorDecl, other: str) -> None:
        """A typed port bonded to a junction or element (checked for its dimension), or to a port."""
        e = self.elements.get(other)
        what = f"the {connector.name} port '{end}' (a bond of dimension {connector.dimension})"
        if e is not None and (e.kind == "1" or e.kind in _ONE_PORTS):
            n = e.dimension or 1
            if n != connector.dimension:
                raise ModelError(f"bond {b.source} -> {b.target} joins {what} to {e.kind} '{other}' of dimension {n} "
                                 f"(in {self.where})", b.location)
            if e.kind == "1":
                self.parent[self.find(end)] = self.find(other)
            return
        if e is not None:
            return  # a transformer (vectors.py checks its dimensions), or an instance (flatten reports it)
        instance = self.elements.get(other.rpartition(".")[0])
        if other in self.untyped or (instance is not None and instance.kind in self.types):
            raise ModelError(f"bond {b.source} -> {b.target} joins {what} to '{other}', which is not a "
                             f"{connector.name} port (in {self.where})", b.location)

    def bindings(self) -> dict[str, list[ast.Argument]]:
        """The arguments `port.member = giver.member` each instance gets, by instance name."""
        groups: dict[str, list[str]] = {}
        for end in self.first_bond:
            groups.setdefault(self.find(end), []).append(end)
        added: dict[str, list[ast.Argument]] = {}
        for ends in groups.values():
            connector = self.typed(ends[0])[1].connector
            for member, _ in connector.members:
                try:
                    self.bind_member(ends, member, added)
                except ModelError as exc:
                    self.errors.diagnostics.extend(exc.diagnostics)
        return added

    def bind_member(self, ends: list[str], member: str, added: dict) -> None:
        givers, readers = [], []
        if self.failed.intersection(ends):
            return
        for end in ends:
            kind, port = self.typed(end)
            gives = (member in port.gives) == (kind == "instance")  # (an own port that reads, gives inside)
            (givers if gives else readers).append(end)
        readers = [r for r in readers if r not in self.own]
        if len(givers) > 1:
            raise ModelError(f"the {member} of the ports joined here is given twice, by '{givers[0]}' and "
                             f"'{givers[1]}' (in {self.where}); a point has one {member}",
                             self.first_bond[givers[1]])
        for end in readers:
            instance, _, port = end.rpartition(".")
            explicit = any(a.name == f"{port}.{member}" for a in self.elements[instance].arguments)
            if givers and explicit:
                raise ModelError(f"the {member} of the port '{end}' is given twice: by '{givers[0]}', which it is "
                                 f"connected to, "
                                 f"and by the argument {port}.{member} of {instance} (in {self.where})",
                                 self.first_bond[end])
            if not givers and not explicit:
                raise ModelError(f"the {member} of the port '{end}' is given by nothing it is connected to (no port that "
                                 f"gives it shares its 1-junctions, in {self.where}); connect it to one, or set it: "
                                 f"{instance}({port}.{member} = ...)", self.first_bond[end])
            if givers:
                value = ast.Name(tuple(givers[0].split(".")) + (member,), self.first_bond[end])
                added.setdefault(instance, []).append(ast.Argument(f"{port}.{member}", value, self.first_bond[end]))


def bind_points(elements, bonds, types: dict, own: dict[str, TypedPort], untyped: frozenset, where: str,
                errors: ErrorCollector) -> tuple:
    """The elements of a scope with every reading typed port bound to the port that gives it."""
    if not own and not any(types.get(e.kind) for e in elements):
        return tuple(elements)
    points = _Points(elements, types, own, untyped, where, errors)
    for b in bonds:
        try:
            points.bond(b)
        except ModelError as exc:
            errors.diagnostics.extend(exc.diagnostics)
    added = points.bindings()
    return tuple(dataclasses.replace(e, arguments=e.arguments + tuple(added[e.name])) if e.name in added else e
                 for e in elements)
