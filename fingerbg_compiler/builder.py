"""Models in code: `ModelBuilder` builds the syntax tree a parsed `.bg` file gives.

    g = ModelBuilder("msd")
    g.param("m", 1.0, "kg")
    g.add("Se", "drive", e="F0*sin(w*t)")
    g.add("I", "mass", mass="m")
    g.add("1", "v")
    g.connect("drive", "v")
    model = g.compile()

Each call adds one node of `syntax.py` (a `ParamDecl`, an `ElementDecl`, a `BondDecl`, ...) to a
`ModelFile`; `model_file()` returns that tree.  Names and expressions given as strings are read
with the language's own expression parser (never `eval`), and a bad one is reported at once as a
`ModelError` naming the builder call.  Definitions from library files come in with
`g.use("muscle.bg")` (looked up on the library path, as `import` is); `g.definition(...)` writes a
definition of one's own.

`to_text(tree)` renders any `ModelFile`, parsed or built, as `.bg` text that parses back to the
same tree.  `compile()` and `equations()` hand that text to `compile`/`load_equations` (the cache
is keyed on model text), and an error found there is reported at the builder call that made the
offending statement.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
import re
import sys
from typing import TYPE_CHECKING, Any, Iterable

import lark

from . import syntax as ast
from .errors import Diagnostic, ErrorCollector, Location, ModelError

if TYPE_CHECKING:
    from .equations import StateEquations
    from .model import Model

__all__ = ["ModelBuilder", "DefinitionBuilder", "to_text"]

ExprLike = str | float | int | bool | ast.Expr  # what a value given to the builder may be

# ---------------------------------------------------------------- rendering

# Precedence levels of the grammar (grammar.lark, "expressions"), loosest first: what an operand
# must reach to be written without brackets.
_OR, _AND, _NOT, _COMPARE, _SUM, _PRODUCT, _UNARY, _POWER, _ATOM = range(1, 10)
_BINARY_LEVELS = {"or": (_OR, _OR, _AND), "and": (_AND, _AND, _NOT),
                  "+": (_SUM, _SUM, _PRODUCT), "-": (_SUM, _SUM, _PRODUCT),
                  "*": (_PRODUCT, _PRODUCT, _UNARY), "/": (_PRODUCT, _PRODUCT, _UNARY),
                  "^": (_POWER, _ATOM, _UNARY)}  # op: (its level, left operand's, right operand's)
_COMPARISONS = ("<", "<=", ">", ">=", "==", "!=")
_STROKE_ARROWS = {None: "->", "target": "->|", "source": "|->"}


def _expr(e, at_least: int = _OR) -> str:
    text, level = _expr_level(e)
    return text if level >= at_least else f"({text})"


def _expr_level(e) -> tuple[str, int]:
    """An expression as text, with the precedence level of its outermost operator."""
    if isinstance(e, ast.Number):
        return e.text, _ATOM
    if isinstance(e, ast.Name):
        return e.dotted, _ATOM
    if isinstance(e, ast.SubscriptedName):
        return _subscripted(e), _ATOM
    if isinstance(e, ast.Call):
        return f"{e.function}({', '.join(_expr(a) for a in e.args)})", _ATOM
    if isinstance(e, ast.Reduction):
        return f"{e.function}({_expr(e.body)} for {', '.join(_iterator(i) for i in e.iterators)})", _ATOM
    if isinstance(e, ast.Matrix):
        if all(len(row) == 1 for row in e.rows):
            return "[" + ", ".join(_expr(row[0]) for row in e.rows) + "]", _ATOM
        return "[" + ", ".join("[" + ", ".join(_expr(x) for x in row) + "]" for row in e.rows) + "]", _ATOM
    if isinstance(e, (ast.Index, ast.Subscript)):
        base = _expr(e.base, _ATOM)
        if isinstance(e.base, ast.Name) and isinstance(e, ast.Subscript):
            base = f"({base})"  # `v[i]` would be read as a subscripted name
        indices = e.indices if isinstance(e, ast.Subscript) else [ast.Number(str(i), e.location) for i in e.indices]
        return f"{base}[{', '.join(_expr(i) for i in indices)}]", _ATOM
    if isinstance(e, ast.Unary):
        if e.op == "not":
            return f"not {_expr(e.operand, _NOT)}", _NOT
        return f"{e.op}{_expr(e.operand, _UNARY)}", _UNARY
    if isinstance(e, ast.Binary):
        if e.op in _COMPARISONS:
            return f"{_expr(e.left, _SUM)} {e.op} {_expr(e.right, _SUM)}", _COMPARE
        level, left, right = _BINARY_LEVELS[e.op]
        return f"{_expr(e.left, left)} {e.op} {_expr(e.right, right)}", level
    raise TypeError(f"not an expression of the syntax tree: {e!r}")


def _subscripted(name: ast.SubscriptedName) -> str:
    return ".".join(p.name + (f"[{', '.join(_expr(i) for i in p.indices)}]" if p.indices else "")
                    for p in name.parts)


def _iterator(it: ast.Iterator) -> str:
    if isinstance(it.over, ast.Range):
        return f"{it.name} in {_expr(it.over.start, _SUM)}:{_expr(it.over.stop, _SUM)}"
    return f"{it.name} in {it.over.dotted}"


def _declared(name: str, array: tuple) -> str:
    if not array:
        return name
    return f"{name}[{', '.join(_iterator(a) if isinstance(a, ast.Iterator) else _expr(a) for a in array)}]"


def _unit(unit: str | None) -> str:
    return f" [{unit}]" if unit is not None else ""


def _arguments(arguments: tuple) -> str:
    if not arguments:
        return ""
    items = []
    for a in arguments:
        if isinstance(a, ast.ArgumentGroup):
            inner = ", ".join(f"{x.name} = {_expr(x.value)}" for x in a.arguments)
            items.append(f"({inner} for {', '.join(_iterator(i) for i in a.iterators)})")
        else:
            items.append(f"{a.name} = {_expr(a.value)}")
    return "(" + ", ".join(items) + ")"


def _cell(cell) -> str:
    if isinstance(cell, str):
        return cell
    if isinstance(cell, ast.Number):
        return cell.text
    if isinstance(cell, ast.Unary) and cell.op in "+-" and isinstance(cell.operand, ast.Number):
        return cell.op + cell.operand.text
    return f"({_expr(cell)})"


def _typed(port: ast.Port) -> str:
    return f"{port.connector} {port.name}" if port.connector else port.name


def _port(port) -> str:
    if isinstance(port, ast.Port):
        return _typed(port)
    names = ", ".join(_typed(p) for p in port.ports)
    if port.condition is not None:
        return f"({names} if {_expr(port.condition)})"
    return f"({names} for {', '.join(_iterator(i) for i in port.iterators)})"


def _statement_line(st) -> str:
    """A statement that is one line of text."""
    if isinstance(st, (ast.ParamDecl, ast.InputDecl)):
        keyword = "param" if isinstance(st, ast.ParamDecl) else "input"
        return f"{keyword} {_declared(st.name, st.array)} = {_expr(st.default)}{_unit(st.unit)}"
    if isinstance(st, ast.StateDecl):
        return f"state {_declared(st.name, st.array)} = {_expr(st.initial)}{_unit(st.unit)}"
    if isinstance(st, (ast.OutputDecl, ast.SignalDecl, ast.InvariantDecl)):
        keyword = {ast.OutputDecl: "output", ast.SignalDecl: "signal", ast.InvariantDecl: "invariant"}[type(st)]
        return f"{keyword} {_declared(st.name, st.array)} = {_expr(st.value)}{_unit(getattr(st, 'unit', None))}"
    if isinstance(st, ast.DerDecl):
        target = _subscripted(st.target) if st.target is not None else st.name
        return f"der({target}) = {_expr(st.value)}"
    if isinstance(st, ast.OptionDecl):
        return f"option {st.name} = {_expr(st.value)}"
    if isinstance(st, ast.StructuralDecl):
        return f"structural {st.name} = {_expr(st.value)}"
    if isinstance(st, ast.ElementDecl):
        dimension = ""
        if st.dimension is not None:
            dimension = f"[{st.dimension if isinstance(st.dimension, int) else _expr(st.dimension)}]"
        return f"{st.kind}{dimension} {_declared(st.name, st.array)}{_arguments(st.arguments)}"
    if isinstance(st, ast.BondDecl):
        label = f"{st.label}: " if st.label is not None else ""
        return f"{label}{_end(st, 'source')} {_STROKE_ARROWS[st.stroke]} {_end(st, 'target')}"
    if isinstance(st, ast.ImportDecl):
        return f'import "{st.path}"'
    if isinstance(st, ast.IncludeDecl):
        return f'include "{st.path}"{_arguments(st.arguments)}'
    if isinstance(st, ast.Specialisation):
        return f"model {st.name} = {st.base}{_arguments(st.arguments)}"
    if isinstance(st, ast.ConnectorDecl):
        members = ", ".join(name if size == 1 else f"{name}[{size}]" for name, size in st.members)
        return f"connector {st.name}[{st.dimension}]({members})"
    raise TypeError(f"not a statement of the syntax tree: {st!r}")


def _end(bond: ast.BondDecl, side: str) -> str:
    ref = getattr(bond, side + "_ref")
    return _subscripted(ref) if ref is not None else getattr(bond, side)


def _chain_text(bonds: list[ast.BondDecl]) -> str:
    """Bonds written on one line as `a -> b -> c, d`: a chain, its last link a fan-out."""
    text, k = _end(bonds[0], "source"), 0
    while k < len(bonds):
        fan = [bonds[k]]
        while k + len(fan) < len(bonds) and _end(bonds[k + len(fan)], "source") == _end(bonds[k], "source"):
            fan.append(bonds[k + len(fan)])
        text += f" {_STROKE_ARROWS[bonds[k].stroke]} " + ", ".join(_end(b, "target") for b in fan)
        k += len(fan)
    return text


def _joins(chain: list[ast.BondDecl], bond: ast.BondDecl) -> bool:
    """Whether `bond` continues a chain of unlabelled bonds written on one line (so that an element
    named like a keyword, `1 input`, is never the first word of a line, as in the file it came from)."""
    last = chain[-1]
    if bond.label is not None or last.label is not None or bond.location.line != last.location.line:
        return False
    if _end(bond, "source") == _end(last, "target"):  # a -> b then b -> c
        fan_out = len(chain) > 1 and _end(chain[-2], "source") == _end(last, "source")
        return not fan_out
    # a -> b then a -> c: a fan-out, the chain's last link, with one arrow
    return _end(bond, "source") == _end(last, "source") and bond.stroke == last.stroke


_BODY_KINDS = ("params", "inputs", "elements", "bonds", "outputs", "signals", "states", "ders", "options",
               "invariants", "structure")


def _in_order(scope, extra: tuple = ()) -> list:
    """The statements of a ModelFile or Definition in the order written (as elaborate.py reads them)."""
    statements = [s for kind in _BODY_KINDS for s in getattr(scope, kind, ())] + list(extra)
    return sorted(statements, key=lambda s: (s.location.line, s.location.column))


class _Writer:
    """Lines of text, and for each line the statement it renders."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self.origins: list[Location | None] = []  # origins[k]: the location of the statement on line k+1

    def line(self, text: str, depth: int, origin: Location | None) -> None:
        self.lines.append("    " * depth + text)
        self.origins.append(origin)

    def statements(self, statements: Iterable, depth: int) -> None:
        chain: list[ast.BondDecl] = []
        for st in statements:
            if isinstance(st, ast.BondDecl) and chain and _joins(chain, st):
                chain.append(st)
                continue
            self.bonds(chain, depth)
            chain = [st] if isinstance(st, ast.BondDecl) else []
            if not chain:
                self.statement(st, depth)
        self.bonds(chain, depth)

    def bonds(self, chain: list[ast.BondDecl], depth: int) -> None:
        if chain:
            self.line(_statement_line(chain[0]) if len(chain) == 1 else _chain_text(chain), depth, chain[0].location)

    def statement(self, st, depth: int) -> None:
        if isinstance(st, ast.ForBlock):
            self.line(f"for {', '.join(_iterator(i) for i in st.iterators)}", depth, st.location)
            self.statements(st.body, depth + 1)
            self.line("end", depth, st.location)
        elif isinstance(st, ast.IfBlock):
            for k, (condition, body) in enumerate(st.branches):
                head = "else" if condition is None else f"{'if' if k == 0 else 'elif'} {_expr(condition)}"
                self.line(head, depth, st.location)
                self.statements(body, depth + 1)
            self.line("end", depth, st.location)
        elif isinstance(st, ast.TableDecl):
            self.line(f"table {st.name}({', '.join(st.columns)})", depth, st.location)
            for row, where in zip(st.rows, st.row_locations):
                self.line("  ".join(_cell(c) for c in row), depth + 1, where)
            self.line("end", depth, st.location)
        elif isinstance(st, ast.Definition):
            self.line(f"model {st.name}({', '.join(_port(p) for p in st.ports)})", depth, st.location)
            self.statements(_in_order(st), depth + 1)
            self.line("end", depth, st.location)
        else:
            self.line(_statement_line(st), depth, st.location)


def _render(tree: ast.ModelFile) -> _Writer:
    writer = _Writer()
    writer.line(f"fingerbg {tree.version}", 0, None)
    writer.statements(_in_order(tree, tree.imports + tree.includes + tree.definitions + tree.connectors
                                + tree.specialisations), 0)
    return writer


def to_text(tree: ast.ModelFile) -> str:
    """A `ModelFile` (parsed or built) as `.bg` text: one statement a line, in the order written,
    which `syntax.parse_model` reads back to the same tree (up to locations and comments)."""
    return "\n".join(_render(tree).lines) + "\n"


# ---------------------------------------------------------------- building

_KEYWORDS = frozenset("fingerbg model connector end import include structural table for in if elif else signal state der "
                      "option param input output invariant not and or".split())
_ELEMENT_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*|[01]")


def _caller() -> str:
    """file:line of the code that called the builder (for messages)."""
    frame = sys._getframe(1)
    while frame is not None and frame.f_code.co_filename == __file__:
        frame = frame.f_back
    return f"{frame.f_code.co_filename}:{frame.f_lineno}" if frame is not None else "?"


def _call_text(method: str, args: tuple, kwargs: dict) -> str:
    shown = [repr(a) for a in args] + [f"{k}={v!r}" for k, v in kwargs.items()]
    return f"{method}({', '.join(shown)})"


class _Body:
    """The statements of one scope (the model, or one definition) and the calls that made them."""

    def __init__(self, root: "ModelBuilder | None", label: str) -> None:
        self._root = root if root is not None else self  # the ModelBuilder, which numbers the calls
        self._label = label  # "ModelBuilder('msd')", "definition Spring"
        self._statements: list = []
        self._elements: dict[str, ast.ElementDecl] = {}
        self._ports: tuple[str, ...] = ()

    # -- locations and errors

    def _here(self, method: str, args: tuple, kwargs: dict) -> Location:
        """The location of a new statement: the builder call, numbered in call order."""
        root = self._root
        root._calls.append(_caller())
        call = f"{self._label}.{_call_text(method, args, kwargs)}"
        return Location(root._file, len(root._calls), 1, None, call)

    def _called_at(self, location: Location) -> str:
        return f"called at {self._root._calls[location.line - 1]}"

    def _fail(self, location: Location, message: str, notes: tuple = ()) -> ModelError:
        """An error in a builder call, at that call (its text is the location's excerpt)."""
        return ModelError(message, location, notes=((self._called_at(location), None),) + tuple(notes))

    def _parse(self, value, what: str, location: Location) -> ast.Expr:
        """A Python number or bool, a syntax-tree expression, or expression text read by the grammar."""
        if isinstance(value, bool):
            return ast.Name(("true" if value else "false",), location)
        if isinstance(value, numbers.Integral):
            number = ast.Number(str(abs(int(value))), location)
            return ast.Unary("-", number, location) if value < 0 else number
        if isinstance(value, numbers.Real):
            if not math.isfinite(float(value)):
                raise self._fail(location, f"{what} is {value}: a model's numbers are finite")
            number = ast.Number(repr(abs(float(value))), location)
            return ast.Unary("-", number, location) if value < 0 else number
        if isinstance(value, (ast.Number, ast.Name, ast.Call, ast.Unary, ast.Binary, ast.Matrix, ast.Index,
                              ast.SubscriptedName, ast.Subscript, ast.Reduction)):
            return value
        if not isinstance(value, str):
            raise self._fail(location, f"{what} must be a number or an expression (a str), not "
                                       f"{type(value).__name__}")
        try:
            return _parse_expression(value, what, location)
        except ModelError as exc:
            raise self._fail(location, exc.diagnostics[0].message) from None

    def _new_name(self, name, what: str, location: Location) -> str:
        expr = self._parse(name, what, location) if isinstance(name, str) else None
        if not (isinstance(expr, ast.Name) and len(expr.parts) == 1) or name in _KEYWORDS:
            raise self._fail(location, f"{what} {name!r} is not a name (a letter or _, then letters, digits "
                                       f"or _; not a keyword)")
        return name

    def _unit(self, unit, location: Location) -> str | None:
        if unit is not None and (not isinstance(unit, str) or re.search(r"[\]\n]", unit)):
            raise self._fail(location, f"a unit is text without ']' or a newline, not {unit!r}")
        fault = ast.unit_fault(unit.strip()) if unit is not None else None
        if fault:
            raise self._fail(location, f"the unit [{unit}] {fault}")
        return unit

    # -- statements

    def param(self, name: str, default: ExprLike, unit: str | None = None) -> str:
        """`param name = default [unit]`: a parameter, settable at `simulate(params=...)`."""
        loc = self._here("param", (name, default) + ((unit,) if unit else ()), {})
        self._statements.append(ast.ParamDecl(self._new_name(name, "parameter", loc),
                                              self._parse(default, "the default", loc), self._unit(unit, loc),
                                              loc))
        return name

    def signal(self, name: str, value: ExprLike, unit: str | None = None) -> str:
        """`signal name = value [unit]`: a named algebraic value for laws, derivatives and outputs."""
        loc = self._here("signal", (name, value) + ((unit,) if unit else ()), {})
        self._statements.append(ast.SignalDecl(self._new_name(name, "signal", loc),
                                               self._parse(value, "the value", loc), loc, unit=self._unit(unit, loc)))
        return name

    def output(self, name: str, value: ExprLike, unit: str | None = None) -> str:
        """`output name = value [unit]`: computed at every output time (`result[name]`)."""
        loc = self._here("output", (name, value) + ((unit,) if unit else ()), {})
        self._statements.append(ast.OutputDecl(self._new_name(name, "output", loc),
                                               self._parse(value, "the value", loc), loc, unit=self._unit(unit, loc)))
        return name

    def invariant(self, name: str, condition: ExprLike) -> str:
        """`invariant name = constant(value, tol)` or `invariant name = a >= b`, checked by the runtime."""
        loc = self._here("invariant", (name, condition), {})
        self._statements.append(ast.InvariantDecl(self._new_name(name, "invariant", loc),
                                                  self._parse(condition, "the condition", loc), loc))
        return name

    def state(self, name: str, initial: ExprLike, unit: str | None = None, *, der: ExprLike | None = None) -> str:
        """`state name = initial [unit]`, an auxiliary state; `der=` gives its `der(name) = ...` too."""
        loc = self._here("state", (name, initial) + ((unit,) if unit else ()), {"der": der} if der else {})
        self._statements.append(ast.StateDecl(self._new_name(name, "state", loc),
                                              self._parse(initial, "the initial value", loc),
                                              self._unit(unit, loc), loc))
        if der is not None:
            self._statements.append(ast.DerDecl(name, self._parse(der, "the derivative", loc),
                                                dataclasses.replace(loc, column=2)))
        return name

    def der(self, name: str, value: ExprLike) -> None:
        """`der(name) = value`: the differential equation of a state declared with `state`."""
        loc = self._here("der", (name, value), {})
        self._statements.append(ast.DerDecl(self._new_name(name, "state", loc),
                                            self._parse(value, "the derivative", loc), loc))

    def option(self, name: str, value: ExprLike) -> None:
        """`option name = value`, e.g. `g.option("switching", "smooth(1e-4)")`."""
        loc = self._here("option", (name, value), {})
        self._statements.append(ast.OptionDecl(self._new_name(name, "option", loc),
                                               self._parse(value, "the value", loc), loc))

    def add(self, kind: str, name: str, dimension: int | None = None, **arguments: ExprLike) -> str:
        """`KIND name(arg = value, ...)`: a built-in element (Se Sf C I R TF GY 0 1) or an instance of a
        definition (`use`d from a library file, or written with `definition`); returns the name.
        `dimension=3` makes a multibond element (`I[3] name`)."""
        loc = self._here("add", (kind, name), ({"dimension": dimension} if dimension else {}) | arguments)
        kind = str(kind)
        if not _ELEMENT_NAME.fullmatch(kind):
            raise self._fail(loc, f"{kind!r} is not an element kind")
        self._new_name(name, "element", loc)
        if name in self._elements:
            raise self._fail(loc, f"'{name}' is declared twice",
                             notes=[("first declared here", self._elements[name].location)])
        self._root._check_kind(kind, arguments, loc)
        if dimension is not None and (isinstance(dimension, bool) or not isinstance(dimension, int)
                                      or dimension < 1):
            raise self._fail(loc, f"dimension must be a positive integer, not {dimension!r}")
        args = tuple(ast.Argument(self._new_name(k, "argument", loc), self._parse(v, f"argument {k}", loc), loc)
                     for k, v in arguments.items())
        element = ast.ElementDecl(kind, name, args, loc, loc, dimension if dimension != 1 else None)
        self._elements[name] = element
        self._statements.append(element)
        return name

    def connect(self, source: str, *targets: str, label: str | None = None, stroke: str | None = None) -> None:
        """Bonds from `source` to each target (power flows that way): `g.connect("loop", "res", "cap")` is
        `loop -> res, cap`.  An end is an element (`mass`) or an instance's port (`muscle.a`).
        `stroke="target"` (`->|`: source sets the effort on the target) or `"source"` (`|->`)."""
        loc = self._here("connect", (source,) + targets,
                         {k: v for k, v in (("label", label), ("stroke", stroke)) if v is not None})
        if not targets:
            raise self._fail(loc, "connect needs a source and at least one target")
        if stroke not in _STROKE_ARROWS:
            raise self._fail(loc, f"stroke is 'target', 'source' or None, not {stroke!r}")
        if label is not None:
            if len(targets) > 1:
                raise self._fail(loc, "a bond label names a single bond, not a fan-out")
            self._new_name(label, "bond label", loc)
        src = self._endpoint(source, loc)
        for column, target in enumerate(targets, start=1):
            where = dataclasses.replace(loc, column=column)
            tgt = self._endpoint(target, loc)
            self._statements.append(ast.BondDecl(label, src[0], tgt[0], stroke, where, where, where,
                                                 where if label is not None else None, src[1], tgt[1]))

    def _endpoint(self, end: str, loc: Location) -> tuple[str, ast.SubscriptedName | None]:
        """A bond end as the parser keeps it: its text, and the subscripted name if it has subscripts."""
        expr = self._parse(end, "a bond end", loc) if isinstance(end, str) else None
        if isinstance(expr, ast.Index) and isinstance(expr.base, ast.Name):
            *head, last = expr.base.parts
            expr = ast.SubscriptedName(tuple(ast.NamePart(p) for p in head) + (
                ast.NamePart(last, tuple(ast.Number(str(i), loc) for i in expr.indices)),), loc)
        if isinstance(expr, ast.Name):
            self._check_end(expr.parts, end, loc)
            return expr.dotted, None
        if isinstance(expr, ast.SubscriptedName):
            return ast._text_of(expr), expr
        raise self._fail(loc, f"a bond end is an element or an instance's port (`muscle.a`), not {end!r}")

    def _check_end(self, parts: tuple[str, ...], end: str, loc: Location) -> None:
        if "{" in end:
            return  # a name template: elaborate.py resolves it
        head = parts[0]
        if len(parts) == 1 and head in self._ports:
            return
        if head not in self._elements:
            raise self._fail(loc, f"no element or port '{head}' here (add it before connecting it)")
        element = self._elements[head]
        definition = self._root._definition(element.kind)
        if len(parts) == 1 and definition is not None:
            raise self._fail(loc, f"'{head}' is an instance of {element.kind}: connect one of its ports "
                                  f"({', '.join(_port(p) for p in definition.ports)})")
        if len(parts) > 1 and definition is None:
            raise self._fail(loc, f"'{head}' is an element of kind {element.kind}, which has no ports: connect "
                                  f"'{head}' itself")
        ports = [p.name for p in definition.ports if isinstance(p, ast.Port)] if definition else []
        plain = definition is not None and all(isinstance(p, ast.Port) for p in definition.ports)
        if len(parts) == 2 and plain and parts[1] not in ports:
            raise self._fail(loc, f"{element.kind} has no port '{parts[1]}'; its ports are {', '.join(ports)}")


def _parse_expression(text: str, what: str, location: Location) -> ast.Expr:
    """Expression text read by the language's grammar, every node located at the builder call."""
    try:
        tree = ast._parser().parse(text, start="expr")
    except lark.exceptions.UnexpectedInput as exc:
        reason = ast._syntax_error(ast._Source("<expression>", text), exc).diagnostics[0]
        column = reason.location.column if reason.location else 1
        raise ModelError(f"{what} {text!r}: {reason.message} at column {column}", location) from None
    return ast._Builder(ast._FixedSource(location)).expr(tree)


class DefinitionBuilder(_Body):
    """The body of a definition (`model Name(ports) ... end`), from `ModelBuilder.definition`:
    the same calls as the model, plus `input`."""

    def __init__(self, root: "ModelBuilder", name: str, ports: tuple[str, ...], location: Location) -> None:
        super().__init__(root, f"definition {name}")
        self.name = name
        self._ports = ports
        self._location = location

    def input(self, name: str, default: ExprLike, unit: str | None = None) -> str:
        """`input name = default [unit]`: a signal an instance may bind to an outside expression."""
        loc = self._here("input", (name, default) + ((unit,) if unit else ()), {})
        self._statements.append(ast.InputDecl(self._new_name(name, "input", loc),
                                              self._parse(default, "the default", loc), self._unit(unit, loc),
                                              loc))
        return name

    def tree(self) -> ast.Definition:
        """The `Definition` built so far."""
        body = _by_kind(self._statements)
        return ast.Definition(self.name, tuple(ast.Port(p, self._location) for p in self._ports),
                              body["params"], body["elements"], body["bonds"], body["outputs"], self._location,
                              body["signals"], body["states"], body["ders"], body["options"], body["inputs"],
                              body["structure"], body["invariants"])


def _by_kind(statements: list) -> dict[str, tuple]:
    out: dict[str, list] = {k: [] for k in _BODY_KINDS}
    for st in statements:
        out[ast._kind_of(st)].append(st)
    return {k: tuple(v) for k, v in out.items()}


class ModelBuilder(_Body):
    """A model built by calls, as a syntax tree (`model_file()`), text (`to_text()`) or a compiled
    `Model` (`compile()`).  See the module docstring for an example."""

    def __init__(self, name: str = "model") -> None:
        self.name = str(name)
        self._file = f"<ModelBuilder {self.name!r}>"
        self._calls: list[str] = []  # where each builder call was made, by call number
        self._imports: list[ast.ImportDecl] = []
        self._definitions: list[DefinitionBuilder] = []
        self._library = ErrorCollector()
        self._imported: dict[str, ast.Definition] = {}
        super().__init__(None, f"ModelBuilder({self.name!r})")

    def use(self, path: str) -> None:
        """`import "path"`: the definitions of a library file (the library path is searched as for an
        import: the current folder, the package's `models/lib`, then `FINGERBG_PATH`)."""
        from .elaborate import Library

        loc = self._here("use", (path,), {})
        if not isinstance(path, str) or '"' in path or "\n" in path:
            raise self._fail(loc, f"a library file is named by a path without quotes or newlines, not {path!r}")
        declaration = ast.ImportDecl(path, loc)
        errors = ErrorCollector()
        library = Library(errors)
        library.add_file(ast.ModelFile("<string>", ast.LANGUAGE_VERSION, (), (), (), (), imports=(declaration,)),
                         ())
        library.check_resolved()
        if errors.diagnostics:
            first = errors.diagnostics[0]
            errors.diagnostics[0] = Diagnostic(first.message, first.location,
                                               notes=((self._called_at(loc), None),) + first.notes)
            errors.raise_if_any()
        self._imported.update({name: d for name, (d, _path) in library.definitions.items()})
        self._imports.append(declaration)

    def structural(self, name: str, value: ExprLike) -> str:
        """`structural name = value`: a compile-time value, overridable with `compile(define=...)`."""
        loc = self._here("structural", (name, value), {})
        self._statements.append(ast.StructuralDecl(self._new_name(name, "structural parameter", loc),
                                                   self._parse(value, "the value", loc), loc))
        return name

    def definition(self, name: str, ports: Iterable[str]) -> DefinitionBuilder:
        """A definition of one's own, `model name(ports) ... end`: fill the returned builder, then
        `add(name, ...)` instances of it."""
        ports = tuple(ports)
        loc = self._here("definition", (name, list(ports)), {})
        self._new_name(name, "definition", loc)
        from .flatten import PRIMITIVE_KINDS

        if name in PRIMITIVE_KINDS or self._definition(name) is not None:
            raise self._fail(loc, f"'{name}' is already an element kind")
        for p in ports:
            self._new_name(p, "port", loc)
        built = DefinitionBuilder(self, name, ports, loc)
        self._definitions.append(built)
        return built

    def _definition(self, kind: str) -> ast.Definition | None:
        for d in self._definitions:
            if d.name == kind:
                return d.tree()
        return self._imported.get(kind)

    def _check_kind(self, kind: str, arguments: dict, loc: Location) -> None:
        from .flatten import PRIMITIVE_KINDS

        if kind in PRIMITIVE_KINDS:
            return
        definition = self._definition(kind)
        if definition is None:
            known = sorted(PRIMITIVE_KINDS) + sorted({d.name for d in self._definitions} | set(self._imported))
            raise self._fail(loc, f"unknown element kind '{kind}' (known: {', '.join(known)}; a library "
                                  f"definition comes in with use(\"file.bg\"))")
        names = [d.name for d in definition.params + definition.inputs] + [
            s.name for s in definition.structure if isinstance(s, ast.StructuralDecl)]
        if any("{" in n for n in names) or any(getattr(d, "array", ()) for d in definition.params):
            return  # templated or array parameters: elaborate.py checks the arguments
        unknown = [a for a in arguments if a not in names]
        if unknown:
            raise self._fail(loc, f"{kind} has no parameter or input '{unknown[0]}'; it has "
                                  f"{', '.join(names) or 'none'}")

    # -- results

    def model_file(self) -> ast.ModelFile:
        """The syntax tree: a `ModelFile` as `syntax.parse_model` gives for the same model."""
        body = _by_kind(self._statements)
        return ast.ModelFile(self._file, ast.LANGUAGE_VERSION, body["params"], body["elements"], body["bonds"],
                             body["outputs"], tuple(d.tree() for d in self._definitions), tuple(self._imports),
                             body["signals"], body["states"], body["ders"], body["options"], body["structure"],
                             (), body["invariants"])

    def to_text(self) -> str:
        """The model as `.bg` text (a valid model file)."""
        return to_text(self.model_file())

    def compile(self, **compile_kwargs: Any) -> "Model":
        """`fingerbg_compiler.compile` of this model (`cache_dir=`, `define=`); an error in the model is
        reported at the builder call that wrote the offending statement."""
        from .model import compile as compile_text

        return self._translated(compile_text, compile_kwargs)

    def equations(self, define: dict | None = None) -> "StateEquations":
        """The state equations (`fingerbg_compiler.load_equations` of this model)."""
        from .model import load_equations

        return self._translated(load_equations, {"define": define})

    def _translated(self, stage, kwargs: dict):
        writer = _render(self.model_file())
        try:
            return stage("\n".join(writer.lines) + "\n", **kwargs)
        except ModelError as exc:
            raise ModelError([self._at_call(d, writer) for d in exc.diagnostics]) from None

    def _at_call(self, diagnostic: Diagnostic, writer: _Writer) -> Diagnostic:
        """A diagnostic on the rendered text, moved to the builder call that made that line."""
        where = diagnostic.location
        if where is None or where.file != "<string>" or not 0 < where.line <= len(writer.origins):
            return diagnostic
        origin = writer.origins[where.line - 1]
        if origin is None or origin.file != self._file:
            return diagnostic
        notes = ((f"called at {self._calls[origin.line - 1]}; the statement reads", where),) + diagnostic.notes
        return Diagnostic(diagnostic.message, dataclasses.replace(origin, instances=where.instances),
                          diagnostic.severity, notes)

    def __repr__(self) -> str:
        return f"ModelBuilder({self.name!r}: {len(self._statements)} statements, {len(self._definitions)} definitions)"

