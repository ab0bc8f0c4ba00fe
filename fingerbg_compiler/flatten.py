"""Stage 2: elaborated syntax tree with submodels -> one flat syntax tree.

Word bond graph objects (`model Name(port, ...) ... end`, possibly imported from
other files) are expanded in place: every name inside an instance gets the
instance's hierarchical prefix (`finger.proximal.hook3.T`), parameter overrides
replace defaults, and each port disappears by joining the bond outside it to the
bond inside it.  Every location inside an instance remembers the chain of
instances it came through, so errors found by later stages name both the
definition line and the instance line.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from . import syntax as ast
from .errors import ErrorCollector, Location, ModelError

# Names an expression may use without declaring them.
_GLOBAL_NAMES = {"t", "pi"}
_LAW_VARIABLES = {"e", "f", "p", "q"}
PRIMITIVE_KINDS = {"Se", "Sf", "C", "I", "R", "TF", "GY", "0", "1"}


def _relocate(node, context: tuple):
    """Copy a syntax subtree, adding an instance chain to every Location in it."""
    if isinstance(node, Location):
        return dataclasses.replace(node, instances=node.instances + context)
    if isinstance(node, tuple):
        return tuple(_relocate(n, context) for n in node)
    if dataclasses.is_dataclass(node) and not isinstance(node, type):
        changes = {f.name: _relocate(getattr(node, f.name), context) for f in dataclasses.fields(node)}
        return dataclasses.replace(node, **changes)
    return node


def _rename(node, rename):
    """Copy an expression with every Name passed through `rename`."""
    if isinstance(node, ast.Name):
        return rename(node)
    if isinstance(node, ast.Call):
        return dataclasses.replace(node, args=tuple(_rename(a, rename) for a in node.args))
    if isinstance(node, ast.Unary):
        return dataclasses.replace(node, operand=_rename(node.operand, rename))
    if isinstance(node, ast.Binary):
        return dataclasses.replace(node, left=_rename(node.left, rename), right=_rename(node.right, rename))
    if isinstance(node, ast.Matrix):
        return dataclasses.replace(node, rows=tuple(tuple(_rename(x, rename) for x in row) for row in node.rows))
    if isinstance(node, ast.Index):
        return dataclasses.replace(node, base=_rename(node.base, rename))
    return node


@dataclass
class _FlatBond:
    decl: ast.BondDecl
    scope: str  # prefix of the scope that declared it ("" at top level)


@dataclass
class _Output:
    params: list = field(default_factory=list)
    elements: list = field(default_factory=list)
    bonds: list = field(default_factory=list)
    outputs: list = field(default_factory=list)
    invariants: list = field(default_factory=list)
    signals: list = field(default_factory=list)
    states: list = field(default_factory=list)
    ders: list = field(default_factory=list)
    ports: dict = field(default_factory=dict)  # flat port name -> (scope prefix, Port, instance location)


def load_definitions(model: ast.ModelFile, errors: ErrorCollector) -> dict[str, tuple[ast.Definition, str]]:
    """The definitions of an elaborated model (elaborate.py has read its imports)."""
    if model.imports or model.includes or model.structure:
        raise ModelError("internal error: flatten() takes an elaborated model (elaborate.elaborate)",
                         Location(model.path, 1, 1))
    return {d.name: (d, model.path) for d in model.definitions}


def flatten(model: ast.ModelFile) -> ast.ModelFile:
    """Expand every instance of a definition; the result has only primitive elements."""
    errors = ErrorCollector()
    definitions = load_definitions(model, errors)
    errors.raise_if_any()
    if not definitions:
        return model
    out = _Output()
    # (the top-level inputs stay inputs of the model: they are no signals of an instance)
    top = ast.Definition("<top>", (), model.params, model.elements, model.bonds, model.outputs,
                         Location(model.path, 1, 1), model.signals, model.states, model.ders,
                         invariants=model.invariants)
    _expand(top, "", {}, (), definitions, out, errors, stack=())
    bonds = _join_ports(out, errors)
    errors.raise_if_any()
    return ast.ModelFile(model.path, model.version, tuple(out.params), tuple(out.elements), tuple(bonds),
                         tuple(out.outputs), signals=tuple(out.signals), states=tuple(out.states),
                         ders=tuple(out.ders), options=model.options, invariants=tuple(out.invariants),
                         inputs=model.inputs)


def _expand(scope: ast.Definition, prefix: str, overrides: dict, context: tuple, definitions, out: _Output,
            errors: ErrorCollector, stack: tuple) -> None:
    local = ({p.name for p in scope.params} | {x.name for x in scope.inputs} | {e.name for e in scope.elements}
             | {p.name for p in scope.ports}
             | {b.label for b in scope.bonds if b.label} | {o.name for o in scope.outputs}
             | {x.name for x in scope.signals} | {x.name for x in scope.states})
    inside = bool(prefix)

    def rename(name: ast.Name) -> ast.Name:
        first = name.parts[0]
        if first in local and not (len(name.parts) == 1 and first in _LAW_VARIABLES):
            return dataclasses.replace(name, parts=tuple(prefix.split(".")[:-1]) + name.parts)
        if inside and first not in _GLOBAL_NAMES and not (len(name.parts) == 1 and first in _LAW_VARIABLES):
            errors.error(f"unknown name '{name.dotted}' in definition {scope.name} (a definition sees only its "
                         "own parameters, elements, ports and outputs)", _relocate(name.location, context))
        return name

    def here(node):
        return _relocate(node, context) if context else node

    for p in scope.params:
        default = overrides.pop(p.name).value if p.name in overrides else _rename(p.default, rename)
        out.params.append(here(dataclasses.replace(p, name=prefix + p.name, default=default)))
    for x in scope.inputs:  # a signal, bound by the instance to an outside expression
        value = overrides.pop(x.name).value if x.name in overrides else _rename(x.default, rename)
        out.signals.append(here(ast.SignalDecl(prefix + x.name, value, x.location, member=x.member, unit=x.unit)))
    for name, arg in overrides.items():
        errors.error(f"{scope.name} has no parameter or input '{name}'", arg.location,
                     notes=[(f"{scope.name} is defined here", scope.location)])

    for e in scope.elements:
        if e.kind in definitions:
            definition, _ = definitions[e.kind]
            if e.kind in stack:
                errors.error(f"definition {e.kind} contains itself (through {' -> '.join(stack + (e.kind,))})",
                             here(e.kind_location))
                continue
            args = {a.name: dataclasses.replace(a, value=here(_rename(a.value, rename))) for a in e.arguments}
            inner = ((prefix + e.name, e.kind, here(e.location)),) + context
            _expand(definition, prefix + e.name + ".", args, inner, definitions, out, errors, stack + (e.kind,))
            continue
        arguments = tuple(dataclasses.replace(a, value=_rename(a.value, rename)) for a in e.arguments)
        out.elements.append(here(dataclasses.replace(e, name=prefix + e.name, arguments=arguments)))

    for port in scope.ports:
        out.ports[prefix + port.name] = (prefix, here(port), context[0][2] if context else None)

    for b in scope.bonds:
        ends = []
        for end, loc in ((b.source, b.source_location), (b.target, b.target_location)):
            first = end.split(".", 1)[0]
            if inside and first not in local and first.rpartition("[")[0] not in local:  # (V[2]: a component)
                errors.error(f"bond to '{end}', which is not declared in definition {scope.name}", here(loc))
            ends.append(prefix + end)
        decl = dataclasses.replace(b, source=ends[0], target=ends[1],
                                   label=prefix + b.label if b.label else None)
        out.bonds.append(_FlatBond(here(decl), prefix))

    for o in scope.outputs:
        out.outputs.append(here(dataclasses.replace(o, name=prefix + o.name, value=_rename(o.value, rename))))
    for x in scope.invariants:  # their outputs are among the outputs above
        out.invariants.append(here(dataclasses.replace(x, name=prefix + x.name, value=_rename(x.value, rename))))
    for x in scope.signals:
        out.signals.append(here(dataclasses.replace(x, name=prefix + x.name, value=_rename(x.value, rename))))
    for x in scope.states:
        out.states.append(here(dataclasses.replace(x, name=prefix + x.name, initial=_rename(x.initial, rename))))
    for x in scope.options if inside else ():
        errors.error("options apply to a whole model; put them at the top level", here(x.location))
    for x in scope.ders:
        out.ders.append(here(dataclasses.replace(x, name=prefix + x.name, value=_rename(x.value, rename))))


def _join_ports(out: _Output, errors: ErrorCollector) -> list[ast.BondDecl]:
    """Replace each pair (bond outside a port, bond inside it) by one bond."""
    bonds: list = list(out.bonds)  # joined-away bonds become None
    at: dict[str, set[int]] = {}  # endpoint name -> positions in `bonds` (large models have many ports)
    for k, b in enumerate(bonds):
        at.setdefault(b.decl.source, set()).add(k)
        at.setdefault(b.decl.target, set()).add(k)
    for port_name, (scope, port, instance_loc) in out.ports.items():
        touching = [bonds[k] for k in sorted(at.get(port_name, ()))]
        inner = [b for b in touching if b.scope == scope]
        outer = [b for b in touching if b.scope != scope]
        short = port_name.rsplit(".", 1)
        what = f"port '{short[1]}' of instance '{short[0]}'"
        if len(inner) != 1:
            errors.error(f"{what} needs exactly one bond inside its definition, found {len(inner)}",
                         port.location)
            continue
        if len(outer) != 1:
            errors.error(f"{what} needs exactly one bond outside, found {len(outer)}"
                         + (" (it is not connected)" if not outer else ""),
                         instance_loc or port.location,
                         notes=[(f"bond {b.decl.source} -> {b.decl.target} here", b.decl.location) for b in outer])
            continue
        (i,), (o,) = inner, outer
        if o.decl.target == port_name and i.decl.source == port_name:
            source, target = o.decl.source, i.decl.target
        elif o.decl.source == port_name and i.decl.target == port_name:
            source, target = i.decl.source, o.decl.target
        else:
            errors.error(f"the power direction through {what} disagrees: the bonds outside and inside both point "
                         f"{'into' if o.decl.target == port_name else 'out of'} the port",
                         o.decl.location, notes=[("the bond inside the definition", i.decl.location)])
            continue
        if o.decl.label and i.decl.label:
            errors.error(f"the bonds outside and inside {what} are both labelled; keep one label",
                         o.decl.location, notes=[("the bond inside", i.decl.location)])
            continue
        if o.decl.stroke and i.decl.stroke and o.decl.stroke != i.decl.stroke:
            errors.error(f"the causal preferences on the bonds outside and inside {what} disagree",
                         o.decl.location, notes=[("the bond inside", i.decl.location)])
            continue
        joined = dataclasses.replace(
            o.decl, source=source, target=target, label=o.decl.label or i.decl.label,
            stroke=o.decl.stroke or i.decl.stroke,
            source_location=(o.decl if o.decl.source == source else i.decl).source_location,
            target_location=(o.decl if o.decl.target == target else i.decl).target_location)
        index = next(k for k in at[port_name] if bonds[k] is o)
        gone = next(k for k in at[port_name] if bonds[k] is i)
        bonds[index] = _FlatBond(joined, o.scope)
        bonds[gone] = None
        for end in (i.decl.source, i.decl.target, o.decl.source, o.decl.target):
            at[end].discard(gone)
            at[end].discard(index)
        at.setdefault(joined.source, set()).add(index)
        at.setdefault(joined.target, set()).add(index)
    return [b.decl for b in bonds if b is not None]
