"""Stage 2: syntax tree -> flat bond graph.

`build_bond_graph` checks names, element kinds, arguments and bond counts,
turns every law into a sympy expression of the element's own variables
(`EFFORT`, `FLOW`, `DISPLACEMENT`, `MOMENTUM`), parameters and time, and
returns an immutable `BondGraph`.  All errors of a file are reported together.
"""
from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass

import sympy as sp

from . import syntax as ast
from .errors import ErrorCollector, Location, ModelError
from .expressions import CONSTANTS, to_sympy

TIME = sp.Symbol("t", real=True)

# Placeholders for an element's own port variables inside its law.
EFFORT = sp.Symbol("<e>", real=True)
FLOW = sp.Symbol("<f>", real=True)
DISPLACEMENT = sp.Symbol("<q>", real=True)
MOMENTUM = sp.Symbol("<p>", real=True)
LAW_VARIABLES = {"e": EFFORT, "f": FLOW, "q": DISPLACEMENT, "p": MOMENTUM}

RESERVED = {"t", *CONSTANTS}
# A parameter may not take the name of a law variable: `C c(e = k*q)` must mean the state.
RESERVED_FOR_PARAMETERS = set(LAW_VARIABLES)
AUTOMATIC_BOND_NAME = re.compile(r"b[1-9][0-9]*")


def parameter_symbol(name: str) -> sp.Symbol:
    return sp.Symbol(name, real=True)


def port_symbol(element: str, variable: str) -> sp.Symbol:
    """A variable of an element seen from outside (`spring.e`, `gear.f2`, `mass.p`)."""
    return sp.Symbol(f"{element}.{variable}", real=True)


def output_symbol(name: str) -> sp.Symbol:
    return sp.Symbol(f"{name}@output", real=True)


@dataclass(frozen=True)
class ElementKind:
    """What the language knows about one kind of element."""

    name: str
    description: str
    ports: int | None  # None: any number >= 2 (junctions)
    # argument -> (law variable it defines, local names it may use, builder)
    laws: dict
    initial: str | None = None  # name of the initial-value argument (q0, p0)
    state: str | None = None  # "q" or "p"
    port_variables: tuple[str, ...] = ("e", "f")


def _linear(var_in, factor_is_inverse=False):
    def build(value):
        return var_in / value if factor_is_inverse else value * var_in
    return build


def _identity(value):
    return value


KINDS: dict[str, ElementKind] = {
    k.name: k
    for k in [
        ElementKind("Se", "effort source", 1, {"e": ("e", (), _identity)}),
        ElementKind("Sf", "flow source", 1, {"f": ("f", (), _identity)}),
        ElementKind(
            "C", "capacitor (spring, compliance)", 1,
            {
                "stiffness": ("e", (), _linear(DISPLACEMENT)),
                "compliance": ("e", (), _linear(DISPLACEMENT, True)),
                "capacitance": ("e", (), _linear(DISPLACEMENT, True)),
                "e": ("e", ("q",), _identity),
            },
            initial="q0", state="q", port_variables=("e", "f", "q"),
        ),
        ElementKind(
            "I", "inertia (mass, inductance)", 1,
            {
                "mass": ("f", (), _linear(MOMENTUM, True)),
                "inertia": ("f", (), _linear(MOMENTUM, True)),
                "inductance": ("f", (), _linear(MOMENTUM, True)),
                "f": ("f", ("p",), _identity),
            },
            initial="p0", state="p", port_variables=("e", "f", "p"),
        ),
        ElementKind(
            "R", "resistor (damper)", 1,
            {
                "resistance": ("e", (), _linear(FLOW)),
                "damping": ("e", (), _linear(FLOW)),
                "conductance": ("f", (), _linear(EFFORT)),
                "e": ("e", ("f",), _identity),
                "f": ("f", ("e",), _identity),
            },
        ),
        ElementKind("TF", "transformer: e1 = ratio*e2, f2 = ratio*f1", 2,
                    {"ratio": ("ratio", (), _identity), "modulus": ("ratio", (), _identity)},
                    port_variables=("e1", "f1", "e2", "f2")),
        ElementKind("GY", "gyrator: e1 = modulus*f2, e2 = modulus*f1", 2,
                    {"modulus": ("modulus", (), _identity)}, port_variables=("e1", "f1", "e2", "f2")),
        ElementKind("0", "0-junction (common effort)", None, {}, port_variables=("e",)),
        ElementKind("1", "1-junction (common flow)", None, {}, port_variables=("f",)),
    ]
}


# Modulated elements are the same elements with laws that use other variables of the model;
# the M-names are accepted for readers used to them.
KIND_ALIASES = {"MTF": "TF", "MGY": "GY", "MR": "R", "MSe": "Se", "MSf": "Sf"}


def signal_symbol(name: str) -> sp.Symbol:
    return sp.Symbol(f"{name}@signal", real=True)


def input_symbol(name: str) -> sp.Symbol:
    """A top-level input of the model (`input u = 0`): `u@input`, set by the runtime at each time."""
    return sp.Symbol(f"{name}@input", real=True)


def state_symbol(name: str) -> sp.Symbol:
    """An auxiliary state (declared with `state`), named as in the model."""
    return sp.Symbol(name, real=True)


@dataclass(frozen=True)
class Signal:
    name: str
    expr: sp.Expr  # in parameters, TIME, states, element variables, other signals
    location: Location
    system: str | None = None  # an unknown of a numerical solve() (see vectors.py): where it was written


@dataclass(frozen=True)
class AuxState:
    name: str
    initial: sp.Expr  # in parameters
    derivative: sp.Expr  # like a signal's expression
    unit: str | None
    location: Location

    @property
    def symbol(self) -> sp.Symbol:
        return state_symbol(self.name)


@dataclass(frozen=True)
class Parameter:
    name: str
    default: sp.Expr  # a number or an expression of earlier parameters
    unit: str | None
    location: Location

    @property
    def symbol(self) -> sp.Symbol:
        return parameter_symbol(self.name)


@dataclass(frozen=True)
class Input:
    """A top-level input: a function of time given at run time; `default` (an expression of the
    parameters) is its value when none is given."""

    name: str
    default: sp.Expr
    unit: str | None
    location: Location

    @property
    def symbol(self) -> sp.Symbol:
        return input_symbol(self.name)


@dataclass(frozen=True)
class Element:
    name: str
    kind: str
    law_variable: str | None  # which variable the law gives: e, f, ratio, modulus
    law: sp.Expr | None  # in EFFORT/FLOW/DISPLACEMENT/MOMENTUM, parameters and TIME
    law_text: str  # the law as written, for comments and reports
    initial: sp.Expr | None  # initial q or p, in parameters
    location: Location
    smooth: sp.Expr | None = None  # width of smoothing for this element's switches, None: exact events

    @property
    def spec(self) -> ElementKind:
        return KINDS[self.kind]


@dataclass(frozen=True)
class Bond:
    index: int  # 1-based, in order of declaration
    label: str | None
    source: str  # power flows from source to target
    target: str
    stroke: str | None  # preferred causal stroke end: "source", "target" or None
    location: Location

    @property
    def name(self) -> str:
        return self.label or f"b{self.index}"


@dataclass(frozen=True)
class Output:
    name: str
    expr: sp.Expr  # in port symbols, parameters, TIME and earlier output symbols
    location: Location
    unit: str | None = None  # as written, or that of the name it is (see output_unit)


@dataclass(frozen=True)
class BondGraph:
    path: str
    parameters: tuple[Parameter, ...]
    elements: tuple[Element, ...]
    bonds: tuple[Bond, ...]
    outputs: tuple[Output, ...]
    signals: tuple[Signal, ...] = ()
    aux_states: tuple[AuxState, ...] = ()
    smoothing: sp.Expr | None = None  # model-wide smoothing width; None: exact switching with events
    inputs: tuple[Input, ...] = ()

    def element(self, name: str) -> Element:
        return self._elements[name]

    def has_element(self, name: str) -> bool:
        return name in self._elements

    def bonds_of(self, name: str) -> tuple[Bond, ...]:
        return self._bonds_of.get(name, ())

    # Lookup tables, built once (the graph is immutable); large models look names up often.
    @functools.cached_property
    def _elements(self) -> dict[str, Element]:
        return {e.name: e for e in self.elements}

    @functools.cached_property
    def _bonds_of(self) -> dict[str, tuple[Bond, ...]]:
        table: dict[str, list[Bond]] = {}
        for b in self.bonds:
            table.setdefault(b.source, []).append(b)
            if b.target != b.source:
                table.setdefault(b.target, []).append(b)
        return {k: tuple(v) for k, v in table.items()}


def _unparse(node: ast.Expr) -> str:
    """Readable text of an expression (for comments and reports)."""
    if isinstance(node, ast.Number):
        return node.text
    if isinstance(node, ast.Name):
        return node.dotted
    if isinstance(node, ast.Call):
        return f"{node.function}({', '.join(_unparse(a) for a in node.args)})"
    if isinstance(node, ast.Unary):
        inner = _unparse(node.operand)
        if isinstance(node.operand, ast.Binary):
            inner = f"({inner})"
        return f"{'not ' if node.op == 'not' else node.op}{inner}"
    if isinstance(node, ast.Binary):
        left, right = _unparse(node.left), _unparse(node.right)
        if isinstance(node.left, ast.Binary):
            left = f"({left})"
        if isinstance(node.right, ast.Binary):
            right = f"({right})"
        sep = f" {node.op} " if node.op in ("+", "-", "and", "or", "<", "<=", ">", ">=", "==", "!=") else node.op
        return f"{left}{sep}{right}"
    return "?"


class _Resolver:
    """Name lookup for expressions, with the context's allowed names."""

    def __init__(self, params: dict[str, Parameter], errors: ErrorCollector, broken: set[str]) -> None:
        self.params = params
        self.errors = errors
        self.broken = broken  # declared, but in error: stand-ins keep later errors from cascading
        self.element_kinds: dict[str, ElementKind] = {}
        self.labels: set[str] = set()
        self.signals: set[str] = set()
        self.aux_states: set[str] = set()
        self.inputs: set[str] = set()

    def convert(self, node: ast.Expr, lookup, context: str) -> sp.Expr | None:
        def scope(name: ast.Name):
            value = lookup(name)
            if value is None:
                raise ModelError(f"unknown name '{name.dotted}' in {context}", name.location)
            return value
        try:
            value = to_sympy(node, scope)
        except ModelError as exc:
            self.errors.diagnostics.extend(exc.diagnostics)
            return None
        return value

    def variable(self, name: ast.Name):
        """Anything a law, signal, derivative or output may read: parameters, t, signals, auxiliary
        states, and the variables of elements and labelled bonds (modulation)."""
        value = self.parameter(name)
        if value is not None:
            return value
        if name.dotted in self.signals:
            return signal_symbol(name.dotted)
        if name.dotted in self.inputs:
            return input_symbol(name.dotted)
        if name.dotted in self.aux_states:
            return state_symbol(name.dotted)
        if len(name.parts) < 2:
            return None
        owner, var = ".".join(name.parts[:-1]), name.parts[-1]
        if owner in self.element_kinds:
            spec = self.element_kinds[owner]
            if var in spec.port_variables:
                return port_symbol(owner, var)
            raise ModelError(f"{spec.name} '{owner}' has no variable '{var}' (it has {', '.join(spec.port_variables)})",
                             name.location)
        if owner in self.labels:
            if var in ("e", "f"):
                return port_symbol(owner, var)
            raise ModelError(f"bond '{owner}' has variables e and f, not '{var}'", name.location)
        if owner in self.broken:
            return sp.Symbol(name.dotted, real=True)
        return None

    def width(self, node: ast.Expr, what: str) -> sp.Expr | None:
        """A smoothing width: parameters only, and positive and finite at their defaults (a
        negative width flips every switch it smooths, zero divides by zero)."""
        value = self.convert(node, lambda n: self.parameter(n) if n.parts != ("t",) else None,
                             f"{what} (parameters only)")
        if value is None:
            return None
        defaults = {p.symbol: p.default for p in self.params.values()}
        number = value
        for _ in range(len(defaults) + 1):  # a default reads earlier parameters only
            if not number.free_symbols & defaults.keys():
                break
            number = number.xreplace(defaults)
        if number.free_symbols:
            return value  # reads a parameter in error, reported where it is declared
        try:
            number = complex(number)
        except (TypeError, ValueError):  # zoo, nan: no number at all
            number = complex(math.nan, 0)
        if number.imag == 0 and math.isfinite(number.real) and number.real > 0:
            return value
        shown = f"{number.real:g}" if number.imag == 0 else "not a real number"
        text = _unparse(node)
        got = shown if text == shown else f"{text} = {shown}"
        at = " at the parameters' defaults" if value.free_symbols else ""
        self.errors.error(f"{what} must be positive and finite, got {got}{at}", node.location)
        return None

    def parameter(self, name: ast.Name):
        if name.dotted in self.params:  # hierarchical names (s1.k) from submodels included
            return self.params[name.dotted].symbol
        if name.parts == ("t",):
            return TIME
        if name.dotted in self.broken or name.parts[0] in self.broken:
            return sp.Symbol(name.dotted, real=True)
        return None


def build_bond_graph(model: ast.ModelFile) -> BondGraph:
    """Resolve every name of a flat scalar model and check the graph; all errors at once."""
    build = _GraphBuilder(model)
    build.parameters()
    inputs = build.inputs()
    build.resolver.element_kinds = {d.name: KINDS[KIND_ALIASES.get(d.kind, d.kind)] for d in model.elements
                                    if KIND_ALIASES.get(d.kind, d.kind) in KINDS}
    # What laws may refer to, wherever it is declared (a law may read an element declared later).
    build.resolver.labels = {d.label for d in model.bonds if d.label}
    build.resolver.signals = {d.name for d in model.signals}
    build.resolver.aux_states = {d.name for d in model.states}
    elements = build.elements()
    bonds = build.bonds(elements)
    outputs = build.outputs()
    signals = build.signals()
    aux_states = build.aux_states()
    smoothing = build.smoothing()
    build.errors.raise_if_any()
    if not elements:
        raise ModelError("the model has no elements", Location(model.path, 1, 1))
    return BondGraph(model.path, tuple(build.params.values()), tuple(elements), tuple(bonds), tuple(outputs),
                     tuple(signals), tuple(aux_states), smoothing, tuple(inputs))


class _GraphBuilder:
    """The sections of build_bond_graph, sharing the names declared so far and the resolver."""

    def __init__(self, model: ast.ModelFile) -> None:
        self.model = model
        self.errors = ErrorCollector()
        self.declared: dict[str, Location] = {}
        self.params: dict[str, Parameter] = {}
        # Names whose declaration failed, so that their uses are not reported again as unknown.
        self.broken: set[str] = set()
        self.resolver = _Resolver(self.params, self.errors, self.broken)

    def declare(self, name: str, loc: Location, what: str, bond_index: int | None = None) -> bool:
        errors = self.errors
        article = "an" if what[0] in "aeiou" else "a"
        if name in RESERVED or (what in ("parameter", "input") and name in RESERVED_FOR_PARAMETERS):
            errors.error(f"'{name}' is reserved and cannot name {article} {what}", loc)
            return False
        if (what == "bond" and AUTOMATIC_BOND_NAME.fullmatch(name) and name != f"b{bond_index}"
                and 1 <= int(name[1:]) <= len(self.model.bonds)):
            errors.error(f"bond label '{name}' is the automatic name of bond {name[1:]} (unlabelled bonds "
                         "are b1, b2, ... in order); choose another label", loc)
            return False
        if name in self.declared:
            errors.error(f"duplicate name '{name}'", loc, notes=[("first declared here", self.declared[name])])
            return False
        self.declared[name] = loc
        return True

    def parameter_only(self, name: ast.Name):
        return self.resolver.parameter(name) if name.parts != ("t",) else None

    def parameters(self) -> None:
        """In order: a default may use earlier parameters."""
        for decl in self.model.params:
            if not self.declare(decl.name, decl.location, "parameter"):
                continue
            value = self.resolver.convert(
                decl.default, self.parameter_only,
                f"the default of parameter '{decl.name}' (it may use earlier parameters only)")
            if value is not None:
                _check_finite_constant(value, decl.default.location, self.errors)
                self.params[decl.name] = Parameter(decl.name, value, decl.unit, decl.location)
            else:
                self.broken.add(decl.name)

    def inputs(self) -> list[Input]:
        """The top-level inputs; a default reads parameters only (it is the value while no signal
        is given, so it cannot follow the states or time)."""
        inputs = []
        for decl in self.model.inputs:
            if not self.declare(decl.name, decl.location, "input"):
                continue
            self.resolver.inputs.add(decl.name)
            value = self.resolver.convert(
                decl.default, self.parameter_only,
                f"the default of input '{decl.name}' (it may use parameters only, not states, signals or t)")
            if value is not None:
                inputs.append(Input(decl.name, value, decl.unit, decl.location))
        return inputs

    def elements(self) -> list[Element]:
        elements: list[Element] = []
        for decl in self.model.elements:
            spec = KINDS.get(KIND_ALIASES.get(decl.kind, decl.kind))
            if spec is None:
                known = ", ".join(KINDS)
                self.errors.error(f"unknown element kind '{decl.kind}' (known kinds: {known})", decl.kind_location)
                self.declare(decl.name, decl.location, "element")
                self.broken.add(decl.name)
                continue
            if not self.declare(decl.name, decl.location, "element"):
                continue
            element = _build_element(decl, spec, self.resolver, self.errors)
            if element is not None:
                elements.append(element)
            else:
                self.broken.add(decl.name)
        return elements

    def bonds(self, elements: list[Element]) -> list[Bond]:
        by_name = {e.name: e for e in elements}
        bonds: list[Bond] = []
        for i, decl in enumerate(self.model.bonds, start=1):
            if decl.label is not None and not self.declare(decl.label, decl.label_location or decl.location,
                                                           "bond", i):
                continue
            ok = all([self.bond_end(end, loc, by_name) for end, loc in
                      ((decl.source, decl.source_location), (decl.target, decl.target_location))])
            if ok and decl.source == decl.target:
                self.errors.error(f"bond from element '{decl.source}' to itself", decl.location)
                ok = False
            if ok:
                bonds.append(Bond(i, decl.label, decl.source, decl.target, decl.stroke, decl.location))
        # Count every bond written, even one whose other end is in error, so that one mistake
        # does not also make its neighbour look unconnected.
        written = [Bond(i, d.label, d.source, d.target, d.stroke, d.location)
                   for i, d in enumerate(self.model.bonds, 1)]
        _check_bond_counts(elements, written, self.errors)
        return bonds

    def bond_end(self, end: str, loc: Location, by_name: dict) -> bool:
        if end in by_name:
            return True
        if end in self.broken:
            pass  # already reported at its declaration
        elif end in self.params:
            self.errors.error(f"'{end}' is a parameter, not an element; a bond joins two elements", loc)
        elif end not in self.declared:
            self.errors.error(f"bond to undeclared element '{end}'", loc)
        return False

    def outputs(self) -> list[Output]:
        """Expressions of element variables, parameters, time and earlier outputs."""
        outputs: list[Output] = []
        earlier: dict[str, sp.Symbol] = {}

        def output_lookup(name: ast.Name):
            if name.dotted in earlier:
                return earlier[name.dotted]
            return self.resolver.variable(name)

        units = {d.name: d.unit for d in self.model.params + self.model.signals + self.model.states if d.unit}
        for decl in self.model.outputs:
            if not self.declare(decl.name, decl.location, "output"):
                continue
            value = self.resolver.convert(decl.value, output_lookup, f"output '{decl.name}'")
            if value is not None:
                outputs.append(Output(decl.name, value, decl.location, output_unit(decl, units)))
                earlier[decl.name] = output_symbol(decl.name)
                if outputs[-1].unit:
                    units[decl.name] = outputs[-1].unit
        return outputs

    def signals(self) -> list[Signal]:
        signals = []  # (their units stay in the declarations: outputs read them there, see output_unit)
        for decl in self.model.signals:
            if self.declare(decl.name, decl.location, "signal"):
                value = self.resolver.convert(decl.value, self.resolver.variable, f"signal '{decl.name}'")
                if value is not None:
                    signals.append(Signal(decl.name, value, decl.location, decl.system))
        return signals

    def aux_states(self) -> list[AuxState]:
        errors, resolver = self.errors, self.resolver
        ders = {}
        for decl in self.model.ders:
            if decl.name not in resolver.aux_states:
                errors.error(f"der({decl.name}): '{decl.name}' is not declared as an auxiliary state "
                             f"(declare it with 'state {decl.name} = <initial value>')", decl.location)
            elif decl.name in ders:
                errors.error(f"der({decl.name}) given twice", decl.location,
                             notes=[("first given here", ders[decl.name].location)])
            else:
                ders[decl.name] = decl
        aux_states = []
        for decl in self.model.states:
            if not self.declare(decl.name, decl.location, "state"):
                continue
            initial = resolver.convert(decl.initial, self.parameter_only,
                                       f"the initial value of state '{decl.name}' (it may use parameters only)")
            if decl.name not in ders:
                errors.error(f"auxiliary state '{decl.name}' has no differential equation; add "
                             f"'der({decl.name}) = ...'", decl.location)
                continue
            derivative = resolver.convert(ders[decl.name].value, resolver.variable, f"der({decl.name})")
            if initial is not None and derivative is not None:
                aux_states.append(AuxState(decl.name, initial, derivative, decl.unit, decl.location))
        return aux_states

    def smoothing(self):
        smoothing = None
        for decl in self.model.options:
            if decl.name != "switching":
                self.errors.error(f"unknown option '{decl.name}' (known: switching)", decl.location)
            elif isinstance(decl.value, ast.Name) and decl.value.parts == ("events",):
                smoothing = None
            elif isinstance(decl.value, ast.Call) and decl.value.function == "smooth" and len(decl.value.args) == 1:
                smoothing = self.resolver.width(decl.value.args[0], "the smoothing width")
            else:
                self.errors.error("option switching is 'events' (exact, the default) or 'smooth(width)'",
                                  decl.value.location)
        return smoothing


def _check_finite_constant(value: sp.Expr, loc: Location, errors: ErrorCollector) -> None:
    if value.free_symbols:
        return
    try:
        number = float(value)
    except TypeError:
        errors.error("a parameter default must be a real number", loc)
        return
    if not math.isfinite(number):
        errors.error(f"a parameter default must be finite, got {number}", loc)


def _build_element(decl: ast.ElementDecl, spec: ElementKind, resolver: _Resolver, errors: ErrorCollector):
    law_args = [a for a in decl.arguments if a.name in spec.laws]
    initial_args = [a for a in decl.arguments if spec.initial and a.name == spec.initial]
    seen: set[str] = set()
    unknown_arguments = False
    for a in decl.arguments:
        if a.name in seen:
            errors.error(f"argument '{a.name}' given twice", a.location)
        seen.add(a.name)
        if a.name not in spec.laws and a.name != spec.initial and not (a.name == "smooth" and spec.laws):
            allowed = list(spec.laws) + ([spec.initial] if spec.initial else []) + (["smooth"] if spec.laws else [])
            hint = f" (it takes {', '.join(allowed)})" if allowed else " (it takes no arguments)"
            errors.error(f"{spec.description} '{decl.name}' has no argument '{a.name}'{hint}", a.location)
            unknown_arguments = True
    if spec.laws and not law_args and unknown_arguments:
        return None  # the misspelt argument was most likely its law: one error is enough
    if spec.laws and len(law_args) != 1:
        options = " or ".join(spec.laws)
        if not law_args:
            errors.error(f"{spec.name} '{decl.name}' needs its law: give {options}", decl.location)
        else:
            errors.error(
                f"{spec.name} '{decl.name}' has {len(law_args)} laws; give exactly one of {options}",
                law_args[1].location,
            )
        return None

    law_variable = law = None
    law_text = ""
    if law_args:
        arg = law_args[0]
        law_variable, local_names, build = spec.laws[arg.name]

        def lookup(name: ast.Name):
            if len(name.parts) == 1 and name.parts[0] in local_names:
                return LAW_VARIABLES[name.parts[0]]
            if len(name.parts) == 1 and name.parts[0] in LAW_VARIABLES and name.parts[0] not in local_names:
                usable = f"{', '.join(local_names)}, parameters and t" if local_names else "only parameters and t"
                raise ModelError(
                    f"the law '{arg.name} = ...' of {spec.name} '{decl.name}' cannot use '{name.parts[0]}'"
                    f" (it may use {usable})",
                    name.location,
                )
            return resolver.variable(name)

        value = resolver.convert(arg.value, lookup, f"the law of {spec.name} '{decl.name}'")
        if value is None:
            return None
        law = build(value)
        law_text = f"{arg.name} = {_unparse(arg.value)}"

    initial = sp.Integer(0) if spec.initial else None
    if initial_args:
        arg = initial_args[0]
        initial = resolver.convert(
            arg.value,
            lambda n: resolver.parameter(n) if n.parts != ("t",) else None,
            f"the initial value of {spec.name} '{decl.name}' (it may use parameters only)",
        )
        if initial is None:
            return None
    width = None
    for a in decl.arguments:
        if a.name == "smooth":
            width = resolver.width(a.value, f"the smoothing width of {spec.name} '{decl.name}'")
            if width is None:
                return None
    return Element(decl.name, spec.name, law_variable, law, law_text, initial, decl.location, width)


def _check_bond_counts(elements: list[Element], bonds: list[Bond], errors: ErrorCollector) -> None:
    attached_to: dict[str, list[Bond]] = {}  # each element's bonds in bond order (one pass: large models)
    for b in bonds:
        attached_to.setdefault(b.source, []).append(b)
        if b.target != b.source:
            attached_to.setdefault(b.target, []).append(b)
    for element in elements:
        spec = element.spec
        attached = attached_to.get(element.name, [])
        n = len(attached)
        if spec.ports is None:
            if n < 2:
                errors.error(
                    f"{spec.description} '{element.name}' has {n} bond{'s' if n != 1 else ''}; a junction needs at least 2",
                    element.location,
                )
            continue
        if n != spec.ports:
            where = [(f"bond {b.name} here", b.location) for b in attached]
            errors.error(
                f"{spec.name} '{element.name}' has {n} bond{'s' if n != 1 else ''}; it needs exactly {spec.ports}",
                element.location,
                notes=where,
            )
            continue
        if spec.ports == 2:
            into = [b for b in attached if b.target == element.name]
            if len(into) != 1:
                direction = "into" if len(into) == 2 else "out of"
                errors.error(
                    f"{spec.name} '{element.name}' needs one bond pointing in (port 1) and one pointing out (port 2);"
                    f" both point {direction} it",
                    element.location,
                    notes=[(f"bond {b.name} here", b.location) for b in attached],
                )


def output_unit(decl: ast.OutputDecl, units: dict) -> str | None:
    """The unit an output declares, else that of the one parameter, signal, auxiliary state or
    earlier output it is, up to its sign (`output F = T_ES`, `output theta = -joint.theta`):
    nothing else is derived (the bond graph's efforts and flows carry no domain, so no unit)."""
    if decl.unit:
        return decl.unit
    value = decl.value
    while isinstance(value, ast.Unary) and value.op in ("+", "-"):
        value = value.operand
    return units.get(value.dotted) if isinstance(value, ast.Name) else None
