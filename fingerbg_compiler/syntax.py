"""Stage 1: model text -> syntax tree.

`parse_model` reads a `.bg` file with the lark grammar in `grammar.lark` and
returns a `ModelFile`: plain frozen dataclasses that keep every name and
expression with its `Location`.  Nothing is resolved here; names are checked
by the next stage (`bondgraph.build_bond_graph`).
"""
from __future__ import annotations

import dataclasses
import math
import os
import re
import stat
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import lark

from .errors import Location, ModelError

LANGUAGE_VERSION = 1
_GRAMMAR = Path(__file__).with_name("grammar.lark")

# Limits of the language, checked where the text is read so that no input can exhaust the
# stack, the memory or the time of a later stage (docs/language.md, "Limits").
MAX_NESTING = 100  # levels of operators and function calls in one expression (brackets are free)
MAX_VECTOR_ENTRIES = 10_000  # entries of one vector or matrix, and the dimension of a multibond
MAX_MODEL_BYTES = 16 * 1024 * 1024  # the size of one model file (the 3-D finger is 80 kB)
_BALANCE_ABOVE = 16  # operand chains longer than this are built as balanced trees

# ---------------------------------------------------------------- expressions


@dataclass(frozen=True)
class Number:
    text: str
    location: Location


@dataclass(frozen=True)
class Name:
    parts: tuple[str, ...]  # ("spring", "q") for spring.q
    location: Location

    @property
    def dotted(self) -> str:
        return ".".join(self.parts)


@dataclass(frozen=True)
class Call:
    function: str
    args: tuple["Expr", ...]
    location: Location


@dataclass(frozen=True)
class Unary:
    op: str  # "+", "-", "not"
    operand: "Expr"
    location: Location


@dataclass(frozen=True)
class Binary:
    op: str  # + - * / ^ < <= > >= == != and or
    left: "Expr"
    right: "Expr"
    location: Location


@dataclass(frozen=True)
class Matrix:
    """A literal `[a, b, c]` (a column: rows ((a,), (b,), (c,))) or `[[a, b], [c, d]]` (by rows)."""

    rows: tuple[tuple["Expr", ...], ...]
    location: Location


@dataclass(frozen=True)
class Index:
    """`v[2]` or `A[1, 3]`: indices from 1, integer literals."""

    base: "Expr"
    indices: tuple[int, ...]
    location: Location


@dataclass(frozen=True)
class Range:
    """`a:b`, the integers a, a+1, ..., b (inclusive, as in Modelica)."""

    start: "Expr"
    stop: "Expr"
    location: Location


@dataclass(frozen=True)
class Iterator:
    """`i in 1:N` (over a range) or `h in hooks` (over the rows of a table)."""

    name: str
    over: "Range | Name"
    location: Location


@dataclass(frozen=True)
class NamePart:
    name: str  # may hold `{...}` templates
    indices: tuple["Expr", ...] = ()


@dataclass(frozen=True)
class SubscriptedName:
    """A name with structural subscripts, `seg[i].T` or `v[k+1]`: elaborate.py turns it into a
    `Name` (an element of an array of instances) or an `Index` (a component of a vector)."""

    parts: tuple[NamePart, ...]
    location: Location


@dataclass(frozen=True)
class Subscript:
    """`f(x)[i]` with a structural (not literal) index."""

    base: "Expr"
    indices: tuple["Expr", ...]
    location: Location


@dataclass(frozen=True)
class Reduction:
    """`sum(seg[i].E for i in 1:N)`: sum, product, min or max over structural iterators."""

    function: str
    body: "Expr"
    iterators: tuple[Iterator, ...]
    location: Location


Expr = Number | Name | Call | Unary | Binary | Matrix | Index | SubscriptedName | Subscript | Reduction

# ---------------------------------------------------------------- statements


@dataclass(frozen=True)
class Argument:
    name: str
    value: Expr
    location: Location


@dataclass(frozen=True)
class ArgumentGroup:
    """`(x{i} = B[i].r3x for i in 1:N)` in an instance's arguments: one argument per name and
    iteration (expanded by elaborate.py)."""

    arguments: tuple[Argument, ...]  # names with templates
    iterators: tuple["Iterator", ...]
    location: Location


@dataclass(frozen=True)
class ParamDecl:
    name: str
    default: Expr
    unit: str | None
    location: Location
    array: tuple = ()  # `param L[N]`, `param L[i in 1:N]`: sizes or Iterators (until elaborated)


@dataclass(frozen=True)
class InputDecl:
    """`input x1 = 0 [m]`: in a definition, a signal an instance may bind to an outside expression; at
    the top level, an input of the model (its value given by simulate(inputs=...), else the default)."""

    name: str
    default: Expr
    unit: str | None
    location: Location
    array: tuple = ()
    member: "tuple[str, int] | None" = None  # a typed port's member `a.r`: (its connector, its size)


@dataclass(frozen=True)
class OutputDecl:
    name: str
    value: Expr
    location: Location
    array: tuple = ()
    unit: str | None = None  # `output x = spring.q [m]`


@dataclass(frozen=True)
class InvariantDecl:
    """`invariant name = constant(value, tolerance)` or `invariant name = a >= b`."""

    name: str
    value: Expr
    location: Location
    array: tuple = ()


@dataclass(frozen=True)
class SignalDecl:
    name: str
    value: Expr
    location: Location
    # Set on the unknowns of a numerical solve() (written by vectors.py, never by the parser):
    # the signals of one system are solved together, and that is not reported as a loop.
    system: str | None = None
    array: tuple = ()
    member: "tuple[str, int] | None" = None  # a typed port's member (`p.r`): (its connector, its size)
    unit: str | None = None  # `signal T = Z.e [N]`


@dataclass(frozen=True)
class StateDecl:
    """An auxiliary state (not an energy variable): `state theta = 0 [rad]`."""

    name: str
    initial: Expr
    unit: str | None
    location: Location
    array: tuple = ()


@dataclass(frozen=True)
class DerDecl:
    """The differential equation of an auxiliary state: `der(theta) = omega.f`."""

    name: str
    value: Expr
    location: Location
    target: "SubscriptedName | None" = None  # `der(x[i])`, until elaborated


@dataclass(frozen=True)
class OptionDecl:
    name: str
    value: Expr
    location: Location


@dataclass(frozen=True)
class ElementDecl:
    kind: str
    name: str
    arguments: tuple[Argument, ...]
    location: Location
    kind_location: Location
    dimension: "int | Expr | None" = None  # a multibond element `I[3] h`: None for a scalar one
    array: tuple = ()  # `I m[N]`, `Segment seg[i in 1:N](...)`: sizes or Iterators (until elaborated)


@dataclass(frozen=True)
class BondDecl:
    """One bond; power flows from `source` to `target` (the half-arrow's side).

    `stroke` is the preferred causal stroke: "target" (`a ->| b`, a sets the
    effort on b), "source" (`a |-> b`) or None.
    """

    label: str | None
    source: str
    target: str
    stroke: str | None
    location: Location
    source_location: Location
    target_location: Location
    label_location: Location | None = None
    # Subscripted ends (`seg[i].a`), until elaborated: the end's SubscriptedName, else None.
    source_ref: "SubscriptedName | None" = None
    target_ref: "SubscriptedName | None" = None


@dataclass(frozen=True)
class Port:
    name: str
    location: Location
    connector: str | None = None  # `Point a`: the connector type whose signals travel with the bond


@dataclass(frozen=True)
class ConnectorDecl:
    """`connector Point[3](r[3])`: a port type, a bond of `dimension` with signals (members) that
    travel with it; each member is (name, size), size 1 for a scalar."""

    name: str
    dimension: int
    members: tuple[tuple[str, int], ...]
    location: Location


@dataclass(frozen=True)
class PortGroup:
    """`(Point p{i}, s{i} for i in 0:n+1)` in a definition's ports: one port per name and iteration
    (expanded by elaborate.py)."""

    ports: tuple[Port, ...]  # names with templates
    iterators: tuple["Iterator", ...]
    location: Location
    condition: "Expr | None" = None  # `(s if pulled)`: the ports only where it holds


@dataclass(frozen=True)
class Definition:
    """A word bond graph object: `model Name(port, ...) ... end`."""

    name: str
    ports: tuple  # Port, or PortGroup until elaborated
    params: tuple[ParamDecl, ...]
    elements: tuple[ElementDecl, ...]  # elements and instances of other definitions
    bonds: tuple[BondDecl, ...]
    outputs: tuple[OutputDecl, ...]
    location: Location
    signals: tuple[SignalDecl, ...] = ()
    states: tuple[StateDecl, ...] = ()
    ders: tuple[DerDecl, ...] = ()
    options: tuple[OptionDecl, ...] = ()
    inputs: tuple[InputDecl, ...] = ()
    structure: tuple = ()  # structural parameters, tables, loops and conditionals, in order
    invariants: tuple = ()


@dataclass(frozen=True)
class Specialisation:
    """`model HingeIn = Hinge(copies = false)`: the definition `base` with the defaults of some of its
    parameters, inputs and structural parameters replaced (each value is read in `base`'s own scope)."""

    name: str
    base: str
    arguments: tuple[Argument, ...]
    location: Location


@dataclass(frozen=True)
class ImportDecl:
    path: str  # as written, relative to the importing file
    location: Location


@dataclass(frozen=True)
class StructuralDecl:
    """`structural N = 5`: a value known at compile time."""

    name: str
    value: Expr
    location: Location


@dataclass(frozen=True)
class TableDecl:
    """Structural data with named columns; each row is a tuple of cells (Exprs, or names as str)."""

    name: str
    columns: tuple[str, ...]
    rows: tuple[tuple, ...]
    row_locations: tuple[Location, ...]
    location: Location


@dataclass(frozen=True)
class ForBlock:
    iterators: tuple[Iterator, ...]
    body: tuple  # statements in order (blocks included)
    location: Location


@dataclass(frozen=True)
class IfBlock:
    branches: tuple[tuple[Expr, tuple], ...]  # (condition, statements) in order; `else` is (None, ...)
    location: Location


@dataclass(frozen=True)
class IncludeDecl:
    """`include "body.bg"(N = 3)`: the body of another model file, its structural values set."""

    path: str
    arguments: tuple[Argument, ...]
    location: Location


@dataclass(frozen=True)
class ModelFile:
    path: str
    version: int
    params: tuple[ParamDecl, ...]
    elements: tuple[ElementDecl, ...]
    bonds: tuple[BondDecl, ...]
    outputs: tuple[OutputDecl, ...]
    definitions: tuple[Definition, ...] = ()
    imports: tuple[ImportDecl, ...] = ()
    signals: tuple[SignalDecl, ...] = ()
    states: tuple[StateDecl, ...] = ()
    ders: tuple[DerDecl, ...] = ()
    options: tuple[OptionDecl, ...] = ()
    structure: tuple = ()  # as in Definition; empty once elaborated
    includes: tuple[IncludeDecl, ...] = ()
    invariants: tuple[InvariantDecl, ...] = ()
    connectors: tuple[ConnectorDecl, ...] = ()
    inputs: tuple[InputDecl, ...] = ()  # top-level inputs of the model
    specialisations: tuple[Specialisation, ...] = ()  # resolved into definitions by elaborate.py


# ---------------------------------------------------------------- parsing


class ParenthesisNewlines:
    """Post-lexer that drops newlines inside (...) and [...], so arguments and matrices may span lines."""

    always_accept = ("_NL",)

    def process(self, stream):
        depth = 0
        for token in stream:
            if token.type in ("LPAR", "LSQB"):
                depth += 1
            elif token.type in ("RPAR", "RSQB"):
                depth = max(depth - 1, 0)
            elif token.type == "_NL" and depth > 0:
                continue
            yield token


@lru_cache(maxsize=1)
def _parser() -> lark.Lark:
    return lark.Lark(
        _GRAMMAR.read_text(),
        parser="lalr",
        lexer="contextual",
        propagate_positions=True,
        postlex=ParenthesisNewlines(),
        maybe_placeholders=True,
        start=["start", "expr"],
    )


_TOKEN_DESCRIPTIONS = {
    "NAME": "a name",
    "NUMBER": "a number",
    "INT": "an integer",
    "_NL": "end of line",
    "$END": "end of file",
    "ARROW": "a bond arrow (->, ->|, |->)",
    "LPAR": "'('",
    "RPAR": "')'",
    "LSQB": "'['",
    "RSQB": "']'",
    "EQUAL": "'='",
    "COMMA": "','",
    "COLON": "':'",
    "UNIT": "a unit in brackets",
    "COMPARE": "a comparison",
    "ADD_OP": "'+' or '-'",
    "MUL_OP": "'*' or '/'",
    "POW_OP": "'^'",
    "DOT": "'.'",
}


def _describe(token_type: str) -> str:
    if token_type in _TOKEN_DESCRIPTIONS:
        return _TOKEN_DESCRIPTIONS[token_type]
    return token_type.lower().replace("_", " ")


class _Source:
    def __init__(self, path: str, text: str) -> None:
        self.path = path
        self.lines = text.splitlines()

    def line(self, n: int) -> str:
        return self.lines[n - 1] if 0 < n <= len(self.lines) else ""

    def at(self, line: int, column: int, end_column: int | None = None) -> Location:
        return Location(self.path, line, column, end_column, self.line(line))

    def of_token(self, token: lark.Token) -> Location:
        end = token.end_column if token.end_line == token.line else None
        return self.at(token.line, token.column, end)

    def of_meta(self, meta) -> Location:
        end = meta.end_column if getattr(meta, "end_line", None) == meta.line else None
        return self.at(meta.line, meta.column, end)


def _syntax_error(source: _Source, exc: lark.exceptions.UnexpectedInput) -> ModelError:
    line = getattr(exc, "line", 1) or 1
    column = getattr(exc, "column", 1) or 1
    if line < 1 or column < 1:  # unexpected end of input
        line = max(len(source.lines), 1)
        column = len(source.line(line)) + 1
    if isinstance(exc, lark.exceptions.UnexpectedCharacters):
        char = source.line(line)[column - 1 : column] or "end of line"
        msg = f"unexpected character {char!r}"
    elif isinstance(exc, lark.exceptions.UnexpectedToken):
        token = exc.token
        found = "end of file" if token.type == "$END" else (
            "end of line" if token.type == "_NL" else f"{str(token)!r}")
        expected = sorted({_describe(t) for t in exc.accepts or exc.expected if not t.startswith("__")})
        msg = f"unexpected {found}"
        if expected and len(expected) <= 6:
            msg += "; expected " + " or ".join(expected)
        if token.type == "$END":
            line = max(len(source.lines), 1)
            column = len(source.line(line)) + 1
    else:
        msg = "unexpected end of file"
    return ModelError(f"syntax error: {msg}", source.at(line, column))


def read_model_text(path: str | Path) -> str:
    """Read a model file as UTF-8 text.  Only a regular file of at most MAX_MODEL_BYTES is read (a
    device such as /dev/zero never ends, a FIFO blocks); binary or unreadable files are model errors."""
    p = Path(path)
    data = _read_regular_file(p)

    def place(offset: int) -> Location:
        line_start = data.rfind(b"\n", 0, offset) + 1
        return Location(str(p), data.count(b"\n", 0, offset) + 1, offset - line_start + 1)

    if b"\x00" in data:
        raise ModelError("not a text file (contains NUL bytes)", place(data.index(b"\x00")))
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ModelError(f"not a UTF-8 text file (invalid byte 0x{data[exc.start]:02x})", place(exc.start)) from None
    return text.removeprefix("\ufeff")  # a byte-order mark some editors write


def _read_regular_file(p: Path) -> bytes:
    try:  # (non-blocking: opening a FIFO for reading would wait for a writer)
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK)
    except FileNotFoundError:
        raise ModelError(f"no such model file: {p}") from None
    except IsADirectoryError:
        raise ModelError(f"{p} is a directory, not a model file") from None
    except OSError as exc:
        raise ModelError(f"cannot read {p}: {exc.strerror}") from None
    try:
        mode, size = os.fstat(fd).st_mode, os.fstat(fd).st_size
        if stat.S_ISDIR(mode):
            raise ModelError(f"{p} is a directory, not a model file")
        if not stat.S_ISREG(mode):
            raise ModelError(f"{p} is not a regular file (a device, FIFO or socket); a model is read from a file")
        chunks, total = [], 0
        while size <= MAX_MODEL_BYTES and total <= MAX_MODEL_BYTES:  # (a file may grow while read)
            chunk = os.read(fd, MAX_MODEL_BYTES + 1 - total)
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
        data = b"".join(chunks)
    except OSError as exc:
        raise ModelError(f"cannot read {p}: {exc.strerror}") from None
    finally:
        os.close(fd)
    if size > MAX_MODEL_BYTES or len(data) > MAX_MODEL_BYTES:
        raise ModelError(f"{p} has {max(size, len(data))} bytes, more than the limit of {MAX_MODEL_BYTES} "
                         f"({MAX_MODEL_BYTES // 2**20} MiB) for a model file")
    return data


def parse_model(text: str, path: str = "<string>") -> ModelFile:
    """Parse model text into a `ModelFile`; raises `ModelError` on bad input."""
    source = _Source(path, text)
    if not text.strip() or all(not line.strip() or line.lstrip().startswith("#") for line in source.lines):
        raise ModelError("empty model file: expected a version line 'fingerbg 1'", source.at(1, 1))
    first = next(i for i, line in enumerate(source.lines, 1) if line.strip() and not line.lstrip().startswith("#"))
    if not source.line(first).lstrip().startswith("fingerbg"):
        column = len(source.line(first)) - len(source.line(first).lstrip()) + 1
        raise ModelError(f"missing version line: a model file starts with 'fingerbg {LANGUAGE_VERSION}'",
                         source.at(first, column))
    try:
        tree = _parser().parse(text, start="start")
    except lark.exceptions.UnexpectedInput as exc:
        raise _syntax_error(source, exc) from None
    return _Builder(source).model(tree)


_PLAIN_KINDS = ("params", "elements", "bonds", "outputs", "signals", "states", "ders", "options", "inputs",
                "invariants")


class _FixedSource(_Source):
    """A source whose every location is one place: the `{...}` of a name template."""

    def __init__(self, location: Location) -> None:
        super().__init__(location.file, "")
        self.location = location

    def at(self, line: int, column: int, end_column: int | None = None) -> Location:
        return self.location


def parse_expression(text: str, location: Location) -> Expr:
    """An expression written inside a name template (`T_{t.name}`), located at the template."""
    try:
        tree = _parser().parse(text, start="expr")
    except lark.exceptions.UnexpectedInput:
        raise ModelError(f"syntax error in the name template {{{text}}}", location) from None
    return _Builder(_FixedSource(location)).expr(tree)


class _Builder:
    """Turns the lark tree into our dataclasses, attaching locations."""

    def __init__(self, source: _Source) -> None:
        self.src = source
        self.in_definition = False
        self.level = 0  # expr() calls inside expr() (subscripted names, reductions): bounded too

    def model(self, tree: lark.Tree) -> ModelFile:
        version_token = tree.children[0].children[0]
        if str(version_token).lstrip("0") != str(LANGUAGE_VERSION):
            raise ModelError(
                f"unsupported language version {_abbreviated(version_token)}; this compiler reads version "
                f"{LANGUAGE_VERSION}",
                self.src.of_token(version_token),
            )
        definitions, imports, includes, statements, connectors, specialisations = [], [], [], [], [], []
        for st in tree.children[1:]:
            if st.data == "definition":
                definitions.append(self.definition(st))
            elif st.data == "specialisation":
                specialisations.append(self.specialisation(st))
            elif st.data == "connector":
                connectors.append(self.connector(st))
            elif st.data == "import_":
                token = st.children[0]
                imports.append(ImportDecl(str(token)[1:-1], self.src.of_token(token)))
            elif st.data == "include":
                token, args = st.children
                includes.append(IncludeDecl(str(token)[1:-1], self.arguments(args), self.src.of_token(token)))
            else:
                statements.append(st)
        body = self.statements(statements)
        return ModelFile(self.src.path, LANGUAGE_VERSION, body["params"], body["elements"], body["bonds"], body["outputs"],
                         tuple(definitions), tuple(imports), body["signals"], body["states"], body["ders"],
                         body["options"], body["structure"], tuple(includes), body["invariants"],
                         tuple(connectors), body["inputs"], tuple(specialisations))

    def specialisation(self, st: lark.Tree) -> Specialisation:
        name, base, args = st.children
        arguments = self.arguments(args)
        for a in arguments:
            if not isinstance(a, Argument) or "." in a.name or "{" in a.name:
                raise ModelError("a specialisation sets parameters by name (`model HingeIn = Hinge(copies = "
                                 "false)`): no groups, templates or port members", a.location)
        return Specialisation(str(name), str(base), arguments, self.src.of_token(name))

    def connector(self, st: lark.Tree) -> ConnectorDecl:
        name, dimension, *members = st.children
        sizes = []
        for m in [None, *members]:
            member, size = m.children if m is not None else (None, dimension)
            n = int(size) if size is not None else 1
            if not 1 <= n <= MAX_VECTOR_ENTRIES:
                raise ModelError(f"a size is an integer in 1..{MAX_VECTOR_ENTRIES}", self.src.of_token(size))
            if member is None:
                continue
            if any(str(member) == other for other, _ in sizes):
                raise ModelError(f"connector {name} names the member '{member}' twice", self.src.of_token(member))
            sizes.append((str(member), n))
        return ConnectorDecl(str(name), int(dimension), tuple(sizes), self.src.of_token(name))

    def statements(self, statements) -> dict[str, tuple]:
        """Plain statements by kind; structural ones (and blocks) in order under "structure"."""
        out = {k: [] for k in _PLAIN_KINDS + ("structure",)}
        for st in statements:
            for built in self.statement(st):
                out[_kind_of(built)].append(built)
        return {k: tuple(v) for k, v in out.items()}

    def block(self, statements) -> tuple:
        """The statements of a loop or conditional, in order."""
        return tuple(built for st in statements for built in self.statement(st))

    def statement(self, st: lark.Tree) -> list:
        kind = st.data
        if kind == "param":
            return [self.param(st)]
        if kind == "input":
            decl = self.param(st)
            if not self.in_definition and decl.array:
                raise ModelError(f"a top-level input is a scalar; declare one input per component instead of "
                                 f"the array '{decl.name}[...]'", decl.location)
            return [InputDecl(decl.name, decl.default, decl.unit, decl.location, decl.array)]
        if kind in ("output", "signal", "option", "invariant"):
            if kind != "signal" and kind != "option":
                self.undotted(st.children[0])
            return [self.named_value(st)]
        if kind == "der":
            return [self.der(st)]
        if kind == "state":
            declared, value, unit = st.children
            self.undotted(declared)
            name, array, loc = self.declared(declared)
            return [StateDecl(name, self.expr(value), self.unit(unit), loc, array)]
        if kind == "element":
            return [self.element(st)]
        if kind == "bonds":
            return self.bonds(st)
        return [self.structure(st)]

    def named_value(self, st: lark.Tree):
        target, value, *unit = st.children
        if st.data == "option":
            return OptionDecl(str(target), self.expr(value), self.src.of_token(target))
        name, array, loc = self.declared(target)
        if st.data == "invariant":
            return InvariantDecl(name, self.expr(value), loc, array=array)
        kind = {"output": OutputDecl, "signal": SignalDecl}[st.data]
        return kind(name, self.expr(value), loc, array=array, unit=self.unit(unit[0]))

    def unit(self, unit) -> str | None:
        """The text of `[unit]`, checked: it reaches plots, HTML, netCDF attributes and FMU XML."""
        if unit is None:
            return None
        token = unit.children[0]
        text = str(token)[1:-1].strip()
        fault = unit_fault(text)
        if fault:
            raise ModelError(f"the unit [{text}] {fault}", self.src.of_token(token))
        return text

    def der(self, st: lark.Tree) -> DerDecl:
        target, value = st.children
        ref = self.expr(target)
        loc = self.src.of_meta(target.meta)
        if isinstance(ref, Name) and len(ref.parts) == 1:
            return DerDecl(ref.parts[0], self.expr(value), ref.location)
        if isinstance(ref, (SubscriptedName, Index)):
            if isinstance(ref, Index):
                ref = SubscriptedName((NamePart(ref.base.dotted, tuple(Number(str(i), ref.location)
                                                                      for i in ref.indices)),), ref.location)
            return DerDecl(_text_of(ref), self.expr(value), loc, target=ref)
        raise ModelError("der() takes the name of a state declared in this model", loc)

    def structure(self, st: lark.Tree):
        kind = st.data
        if kind == "structural":
            name, value = st.children
            return StructuralDecl(str(name), self.expr(value), self.src.of_token(name))
        if kind == "table":
            return self.table(st)
        if kind == "for_block":
            iterators = [self.iterator(c) for c in st.children if c.data == "iterator"]
            body = self.block([c for c in st.children if c.data != "iterator"])
            return ForBlock(tuple(iterators), body, self.src.of_meta(st.meta))
        if kind == "if_block":
            return self.if_block(st)
        raise ModelError(f"unsupported statement {kind}", self.src.of_meta(st.meta))

    def if_block(self, st: lark.Tree) -> IfBlock:
        condition, *rest = st.children
        body = [c for c in rest if c is not None and c.data not in ("elif_part", "else_part")]
        branches = [(self.expr(condition), self.block(body))]
        for part in rest:
            if part is not None and part.data == "elif_part":
                cond, *stmts = part.children
                branches.append((self.expr(cond), self.block(stmts)))
            elif part is not None and part.data == "else_part":
                branches.append((None, self.block(part.children)))
        return IfBlock(tuple(branches), self.src.of_meta(st.meta))

    def table(self, st: lark.Tree) -> TableDecl:
        name, *rest = st.children
        columns = [c for c in rest if isinstance(c, lark.Token)]
        rows, locations = [], []
        for row in (c for c in rest if isinstance(c, lark.Tree)):
            cells = tuple(self.cell(c) for c in row.children)
            loc = self.src.of_meta(row.meta)
            if len(cells) != len(columns):
                raise ModelError(f"a row of table {name} has {len(cells)} cells; its columns are "
                                 f"{', '.join(map(str, columns))} ({len(columns)})", loc)
            rows.append(cells)
            locations.append(loc)
        if len({str(c) for c in columns}) != len(columns):
            raise ModelError(f"table {name} names a column twice", self.src.of_token(name))
        return TableDecl(str(name), tuple(str(c) for c in columns), tuple(rows), tuple(locations),
                         self.src.of_token(name))

    def cell(self, node):
        if isinstance(node, lark.Tree) and node.data == "name_cell":
            return str(node.children[0])  # a name: spliced into names, or a structural symbol
        if isinstance(node, lark.Tree) and node.data == "number_cell":
            tok = node.children[0]
            return Number(str(tok), self.src.of_token(tok))
        if isinstance(node, lark.Tree) and node.data == "signed_cell":
            sign, tok = node.children
            return Unary(str(sign), Number(str(tok), self.src.of_token(tok)), self.src.of_token(sign))
        return self.expr(node)

    def iterator(self, node: lark.Tree) -> Iterator:
        name, over = node.children
        loc = self.src.of_token(name)
        if isinstance(over, lark.Token):
            return Iterator(str(name), Name((str(over),), self.src.of_token(over)), loc)
        start, stop = over.children
        return Iterator(str(name), Range(self.expr(start), self.expr(stop), self.src.of_meta(over.meta)), loc)

    def declared(self, node: lark.Tree) -> tuple[str, tuple, Location]:
        """A declared name: (text, array sizes or iterators, location); `p.r` for a port's member."""
        token, member, *ranges = node.children
        array = tuple(self.iterator(r) if isinstance(r, lark.Tree) and r.data == "iterator" else self.expr(r)
                      for r in ranges if r is not None)
        name = str(token) + (f".{member.children[0]}" if member is not None else "")
        return name, array, self.src.of_token(token)

    def undotted(self, node: lark.Tree) -> None:
        """Only a signal declares a typed port's member (`signal p.r = ...`)."""
        member = node.children[1] if isinstance(node, lark.Tree) and node.data == "declared" else None
        if member is not None:
            raise ModelError("a dotted name is declared only by a signal, for a member of a typed port "
                             "(signal p.r = ...)", self.src.of_token(node.children[0]))

    def definition(self, st: lark.Tree) -> Definition:
        name, *rest = st.children
        port_kinds = ("port_group", "typed_port")
        ports = tuple(Port(str(c), self.src.of_token(c)) if isinstance(c, lark.Token) else
                      self.port_group(c) if c.data == "port_group" else self.typed_port(c.children)
                      for c in rest if isinstance(c, lark.Token) or (c is not None and c.data in port_kinds))
        self.in_definition = True
        body = self.statements([c for c in rest if isinstance(c, lark.Tree) and c.data not in port_kinds])
        self.in_definition = False
        return Definition(str(name), ports,
                          body["params"], body["elements"], body["bonds"], body["outputs"], self.src.of_token(name),
                          body["signals"], body["states"], body["ders"], body["options"], body["inputs"],
                          body["structure"], body["invariants"])

    def param(self, st: lark.Tree) -> ParamDecl:
        declared, value, unit = st.children
        self.undotted(declared)
        name, array, loc = self.declared(declared)
        return ParamDecl(name, self.expr(value), self.unit(unit), loc, array)

    def arguments(self, args) -> tuple[Argument, ...]:
        if args is None:
            return ()
        return tuple(self.argument_group(a) if a.data == "argument_group" else self.argument(a)
                     for a in args.children if a is not None)

    def argument(self, a: lark.Tree) -> Argument:
        name, member, value = a.children
        text = str(name) + (f".{member.children[0]}" if member is not None else "")
        return Argument(text, self.expr(value), self.src.of_token(name))

    def argument_group(self, node: lark.Tree) -> ArgumentGroup:
        arguments = tuple(self.argument(c.children[0]) for c in node.children if c.data == "group_argument")
        iterators = tuple(self.iterator(c) for c in node.children if c.data == "iterator")
        return ArgumentGroup(arguments, iterators, arguments[0].location)

    def typed_port(self, children) -> Port:
        connector, name = children
        if connector is None:
            return Port(str(name), self.src.of_token(name))
        return Port(str(name), self.src.of_token(name), str(connector))

    def port_group(self, node: lark.Tree) -> PortGroup:
        ports = tuple(self.typed_port(c.children) for c in node.children if c.data == "group_port")
        trees = [c for c in node.children if c.data != "group_port"]
        if trees and trees[0].data != "iterator":
            return PortGroup(ports, (), ports[0].location, self.expr(trees[0]))
        return PortGroup(ports, tuple(self.iterator(c) for c in trees), ports[0].location)

    def element(self, st: lark.Tree) -> ElementDecl:
        kind, dimension, declared, args = st.children
        self.undotted(declared)
        size = None
        if dimension is not None:
            size = self.expr(dimension.children[0])
            if isinstance(size, Number) and size.text.isdigit():
                if int(size.text) < 1:
                    raise ModelError("the dimension of a multibond element is a positive integer", size.location)
                if int(size.text) > MAX_VECTOR_ENTRIES:
                    raise ModelError(f"dimension {_abbreviated(size.text)} is too large: a multibond has at most "
                                     f"{MAX_VECTOR_ENTRIES} bonds", size.location)
                size = int(size.text) if int(size.text) != 1 else None
        name, array, loc = self.declared(declared)
        return ElementDecl(str(kind), name, self.arguments(args), loc, self.src.of_token(kind), size, array)

    def bonds(self, st: lark.Tree) -> list[BondDecl]:
        children = list(st.children)
        label = None
        if isinstance(children[0], lark.Token):  # the optional `label:`
            label = children.pop(0)
        current = self.endpoint(children.pop(0))
        links = children
        out: list[BondDecl] = []
        for i, link in enumerate(links):
            arrow, *targets = link.children
            targets = [self.endpoint(t) for t in targets]
            if len(targets) > 1 and i < len(links) - 1:
                raise ModelError(
                    "a fan-out 'a -> b, c' must be the last link of a bond chain", targets[1][1])
            if label is not None and (len(links) > 1 or len(targets) > 1):
                raise ModelError("a bond label names a single bond, not a chain", self.src.of_token(label))
            stroke = {"->|": "target", "|->": "source", "->": None}[str(arrow)]
            for target in targets:
                out.append(BondDecl(
                    str(label) if label is not None else None, current[0], target[0], stroke,
                    # In a fan-out the target names tell the bonds apart.
                    self.src.of_token(arrow) if len(targets) == 1 else target[1],
                    current[1], target[1], self.src.of_token(label) if label is not None else None,
                    current[2], target[2]))
            current = targets[0]
        return out

    def endpoint(self, tree: lark.Tree) -> tuple[str, Location, "SubscriptedName | None"]:
        """A bond end `name`, `instance.port` or `seg[i].a`: (its text, its location, the subscripted
        name when it has subscripts)."""
        parts = [self.name_part(p) for p in tree.children]
        first, last = tree.children[0].children[0], tree.children[-1].children[0]
        end = last.end_column if last.end_line == first.line else None
        loc = self.src.at(first.line, first.column, end)
        if any(p.indices for p in parts):
            ref = SubscriptedName(tuple(parts), self.src.of_meta(tree.meta))
            return _text_of(ref), self.src.of_meta(tree.meta), ref
        return ".".join(p.name for p in parts), loc, None

    def name_part(self, node: lark.Tree) -> NamePart:
        token, *indices = node.children
        return NamePart(str(token), tuple(self.expr(i) for i in indices if i is not None))

    # expressions
    #
    # The lark tree of an expression is walked with an explicit stack, not by recursion, so that
    # no text can exhaust Python's stack here; the tree we build is at most MAX_NESTING deep, so
    # the later stages' recursive walks (and sympy's) are bounded.  A chain of more than
    # _BALANCE_ABOVE operands (`a + b + ... `) is built as a balanced tree of depth log2(n)
    # rather than as a left-leaning one of depth n; shorter chains keep the order as written.
    # Each builder takes the lark node and its sub-expressions, built, with their depths.

    def expr(self, node) -> Expr:
        if isinstance(node, lark.Token):  # should not happen with the grammar's aliases
            raise ModelError(f"unexpected {node!s}", self.src.of_token(node))
        self.level += 1
        try:
            if self.level > MAX_NESTING:
                raise ModelError(_TOO_DEEP, self.src.of_meta(node.meta))
            return self._walk(node)
        finally:
            self.level -= 1

    def _walk(self, node: lark.Tree) -> Expr:
        built: dict[int, tuple[Expr, int]] = {}  # id(lark subtree) -> (expression, its depth)
        stack = [(node, False)]
        while stack:
            tree, children_done = stack.pop()
            if tree.data in _WHOLE_BUILDERS:  # a name or a reduction: it builds its own parts
                expression = _WHOLE_BUILDERS[tree.data](self, tree)
                built[id(tree)] = self._checked_depth(expression, _depth_of(expression))
                continue
            builder = _EXPRESSION_BUILDERS.get(tree.data)
            if builder is None:
                raise ModelError(f"unsupported expression {tree.data}", self.src.of_meta(tree.meta))
            if children_done:
                subs = [built.pop(id(c)) for c in tree.children if isinstance(c, lark.Tree)]
                built[id(tree)] = self._checked_depth(*builder(self, tree, subs))
                continue
            stack.append((tree, True))
            stack.extend((c, False) for c in reversed(tree.children) if isinstance(c, lark.Tree))
        return built[id(node)][0]

    @staticmethod
    def _checked_depth(expression: Expr, depth: int) -> tuple[Expr, int]:
        if depth > MAX_NESTING:
            raise ModelError(_TOO_DEEP, expression.location)
        return expression, depth

    def number(self, node, subs) -> tuple[Expr, int]:
        token = node.children[0]
        location = self.src.of_token(token)
        try:
            finite = math.isfinite(float(token))
        except OverflowError:
            finite = False
        if not finite:
            raise ModelError(f"number {_abbreviated(token)} is out of the range of double precision", location)
        return Number(str(token), location), 1

    def qualified(self, node) -> Expr:
        parts = tuple(self.name_part(p) for p in node.children)
        loc = self.src.of_meta(node.meta)
        if not any(p.indices for p in parts):
            return Name(tuple(p.name for p in parts), loc)
        *head, last = parts
        literal = all(isinstance(i, Number) and i.text.isdigit() for i in last.indices)
        if not any(p.indices for p in head) and literal and "{" not in last.name:
            # `v[2]`: a vector's component, as before structure existed (elaborate.py decides
            # whether it is rather an element of an array).
            base = Name(tuple(p.name for p in parts), loc)
            return self.literal_index(base, last.indices)
        return SubscriptedName(parts, loc)

    def literal_index(self, base: Expr, indices) -> Expr:
        for i in indices:
            if int(i.text) < 1:
                raise ModelError("indices count from 1", i.location)
            if int(i.text) > MAX_VECTOR_ENTRIES:
                raise ModelError(f"index {_abbreviated(i.text)} is out of range: a vector or matrix has at most "
                                 f"{MAX_VECTOR_ENTRIES} entries", i.location)
        return Index(base, tuple(int(i.text) for i in indices), indices[0].location)

    def call(self, node, subs) -> tuple[Expr, int]:
        return Call(str(node.children[0]), tuple(e for e, _ in subs), self.src.of_token(node.children[0])), \
            _deeper(subs)

    def reduction(self, node) -> Expr:
        fname, body, *iterators = node.children
        if str(fname) not in REDUCTIONS:
            raise ModelError(f"'{fname}(... for ...)' is not a reduction; the reductions are "
                             f"{', '.join(REDUCTIONS)}", self.src.of_token(fname))
        return Reduction(str(fname), self.expr(body), tuple(self.iterator(i) for i in iterators),
                         self.src.of_token(fname))

    def matrix(self, node, subs) -> tuple[Expr, int]:
        items = [e for e, _ in subs]
        loc = self.src.of_meta(node.meta)
        if all(isinstance(i, Matrix) and all(len(r) == 1 for r in i.rows) for i in items):
            rows = tuple(tuple(r[0] for r in i.rows) for i in items)  # [[a, b], [c, d]]: rows
            if len({len(r) for r in rows}) > 1:
                raise ModelError("the rows of a matrix must have the same length", loc)
            return Matrix(rows, loc), _deeper(subs)
        if any(isinstance(i, Matrix) for i in items):
            raise ModelError("a matrix is written by rows, [[a, b], [c, d]]: every item a row, or none", loc)
        return Matrix(tuple((i,) for i in items), loc), _deeper(subs)

    def index(self, node, subs) -> tuple[Expr, int]:
        base, built = subs[0][0], [e for e, _ in subs[1:]]
        if all(isinstance(i, Number) and i.text.isdigit() for i in built):
            return self.literal_index(base, built), _deeper(subs)
        return Subscript(base, tuple(built), built[0].location), _deeper(subs)

    def unary(self, node, subs) -> tuple[Expr, int]:
        return Unary(str(node.children[0]), subs[0][0], self.src.of_token(node.children[0])), _deeper(subs)

    def not_(self, node, subs) -> tuple[Expr, int]:
        return Unary("not", subs[0][0], self.src.of_meta(node.meta)), _deeper(subs)

    def logical(self, node, subs) -> tuple[Expr, int]:
        op = "or" if node.data == "or_" else "and"
        return _chain(subs, [op] * (len(subs) - 1), [self.src.of_meta(node.meta)] * (len(subs) - 1))

    def binary(self, node, subs) -> tuple[Expr, int]:
        tokens = node.children[1::2]
        ops = ["^" if str(op) in ("^", "**") else str(op) for op in tokens]
        return _chain(subs, ops, [self.src.of_token(op) for op in tokens])


REDUCTIONS = ("sum", "product", "min", "max")

_EXPRESSION_BUILDERS = {
    "number": _Builder.number, "call": _Builder.call, "matrix": _Builder.matrix, "index": _Builder.index,
    "unary": _Builder.unary, "not_": _Builder.not_, "or_": _Builder.logical, "and_": _Builder.logical,
    "sum": _Builder.binary, "product": _Builder.binary, "power": _Builder.binary, "comparison": _Builder.binary,
}
_WHOLE_BUILDERS = {"qualified": _Builder.qualified, "reduction": _Builder.reduction}
_TOO_DEEP = f"expression nested too deeply: more than {MAX_NESTING} levels of operators and function calls"


def _deeper(subs) -> int:
    return max((d for _, d in subs), default=0) + 1


def _depth_of(node) -> int:
    """The depth of a built expression (a name with subscripts, a reduction), without recursion."""
    deepest, todo = 0, [(node, 1)]
    while todo:
        item, depth = todo.pop()
        if isinstance(item, tuple):
            todo += [(x, depth) for x in item]
        elif dataclasses.is_dataclass(item) and not isinstance(item, (type, Location)):
            deepest = max(deepest, depth)
            todo += [(getattr(item, f.name), depth + 1) for f in dataclasses.fields(item)]
    return deepest


_KIND_OF = {ParamDecl: "params", InputDecl: "inputs", ElementDecl: "elements", BondDecl: "bonds",
            OutputDecl: "outputs", SignalDecl: "signals", StateDecl: "states", DerDecl: "ders",
            OptionDecl: "options", InvariantDecl: "invariants"}


def _kind_of(statement) -> str:
    """Which field of a ModelFile or Definition a built statement goes to."""
    return _KIND_OF.get(type(statement), "structure")


MAX_UNIT_LENGTH = 40
# What a unit may hold: letters (also µ, Ω, Å), digits, white space and the signs of unit
# algebra; nothing that could mean something in the C, HTML or XML a unit may travel to.
_UNIT_SIGN = r"[^\W_]|[ _.*/^()%+\-·°']"
_UNIT_SIGNS = re.compile(f"(?:{_UNIT_SIGN})*")
_UNIT_TEXT = re.compile(_UNIT_SIGN)


def unit_fault(text: str) -> str | None:
    """What is wrong with the text of a unit (`N*m/rad`, `kg m^2`, `-`), or None."""
    if len(text) > MAX_UNIT_LENGTH:
        return f"is longer than {MAX_UNIT_LENGTH} characters"
    if not _UNIT_SIGNS.fullmatch(text):
        bad = next(c for c in text if not _UNIT_TEXT.fullmatch(c))
        return (f"holds {bad!r}: a unit is letters, digits, spaces and . * / ^ ( ) % + - · ° ' _ "
                "(e.g. [N*m/rad], [kg m^2])")
    if "/*" in text or "*/" in text:
        return "holds /* or */ (the delimiters of a C comment)"
    return None


def _text_of(ref: SubscriptedName) -> str:
    """A subscripted name as written (for messages, before it is elaborated)."""
    return ".".join(p.name + (f"[{', '.join('…' for _ in p.indices)}]" if p.indices else "") for p in ref.parts)



def _chain(subs: list[tuple[Expr, int]], ops: list[str], locs: list[Location]) -> tuple[Expr, int]:
    """`x0 op1 x1 op2 x2 ...` (one grammar level: all of + -, or * /, or one of and, or),
    evaluated from the left, as a tree with its depth; locs[k] is where ops[k] is written."""
    if len(subs) > _BALANCE_ABOVE and ops[0] in ("and", "or"):
        return _balanced(subs, ops[0], locs)
    if len(subs) > _BALANCE_ABOVE and ops[0] in ("+", "-"):
        signs = [1] + [1 if op == "+" else -1 for op in ops]
        return _balanced_sum(subs, signs, [locs[0]] + locs, 0, len(subs), 1)
    if len(subs) > _BALANCE_ABOVE and ops[0] in ("*", "/"):
        return _balanced_product(subs, ops, locs)
    result, depth = subs[0]
    for (rhs, rhs_depth), op, loc in zip(subs[1:], ops, locs):
        result, depth = Binary(op, result, rhs, loc), max(depth, rhs_depth) + 1
    return result, depth


def _balanced(subs, op: str, locs) -> tuple[Expr, int]:
    """x0 op x1 op ... for an associative op, as a balanced tree (the recursion is log2(n) deep);
    locs[k] is where the op before subs[k + 1] is written."""
    if len(subs) == 1:
        return subs[0]
    mid = len(subs) // 2
    left, left_depth = _balanced(subs[:mid], op, locs[:mid - 1])
    right, right_depth = _balanced(subs[mid:], op, locs[mid:])
    return Binary(op, left, right, locs[mid - 1]), max(left_depth, right_depth) + 1


def _balanced_sum(subs, signs, locs, lo: int, hi: int, flip: int) -> tuple[Expr, int]:
    """The sum of flip * signs[k] * subs[k] for k in lo..hi-1, whose first term's sign is +, as a
    balanced tree: a - b + c - d = (a - b) - (c - d), the signs of a right half taken relative to
    its own first term; locs[k] is where the sign of subs[k] is written."""
    if hi - lo == 1:
        return subs[lo]
    mid = (lo + hi) // 2
    left, left_depth = _balanced_sum(subs, signs, locs, lo, mid, flip)
    sign = signs[mid] * flip
    right, right_depth = _balanced_sum(subs, signs, locs, mid, hi, flip * sign)
    return Binary("+" if sign > 0 else "-", left, right, locs[mid]), max(left_depth, right_depth) + 1


def _balanced_product(subs, ops, locs) -> tuple[Expr, int]:
    """x0 * x1 / x2 * x3 ... as (x0 * x1 * x3 ...) / (x2 * ...), each product balanced, the
    factors kept in their order: division is by scalars (vectors.py checks it), and a scalar
    commutes with any product of matrices."""
    numerators = [subs[0]] + [s for s, op in zip(subs[1:], ops) if op == "*"]
    top = _balanced(numerators, "*", [loc for loc, op in zip(locs, ops) if op == "*"])
    divisors = [s for s, op in zip(subs[1:], ops) if op == "/"]
    if not divisors:
        return top
    over = [loc for loc, op in zip(locs, ops) if op == "/"]
    bottom = _balanced(divisors, "*", over[1:])
    return Binary("/", top[0], bottom[0], over[0]), max(top[1], bottom[1]) + 1


def _abbreviated(text: str) -> str:
    """A long literal shortened for a message: 1234...7890 (5000 digits)."""
    text = str(text)
    return text if len(text) <= 24 else f"{text[:10]}...{text[-10:]} ({len(text)} characters)"
