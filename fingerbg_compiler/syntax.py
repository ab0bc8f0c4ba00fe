"""Stage 1: model text -> syntax tree.

`parse_model` reads a `.bg` file with the lark grammar in `grammar.lark` and
returns a `ModelFile`: plain frozen dataclasses that keep every name and
expression with its `Location`.  Nothing is resolved here; names are checked
by the next stage (`bondgraph.build_bond_graph`).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import lark

from .errors import Location, ModelError

LANGUAGE_VERSION = 1
_GRAMMAR = Path(__file__).with_name("grammar.lark")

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
    """`input x1 = 0 [m]` in a definition: a signal an instance may bind to an outside expression."""

    name: str
    default: Expr
    unit: str | None
    location: Location
    array: tuple = ()


@dataclass(frozen=True)
class OutputDecl:
    name: str
    value: Expr
    location: Location
    array: tuple = ()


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


@dataclass(frozen=True)
class PortGroup:
    """`(p{i}x, p{i}y for i in 0:n+1)` in a definition's ports: one port per name and iteration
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
    """Read a model file as UTF-8 text; binary or unreadable files are model errors."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise ModelError(f"no such model file: {p}") from None
    except IsADirectoryError:
        raise ModelError(f"{p} is a directory, not a model file") from None
    except OSError as exc:
        raise ModelError(f"cannot read {p}: {exc.strerror}") from None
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


def parse_model(text: str, path: str = "<string>") -> ModelFile:
    """Parse model text into a `ModelFile`; raises `ModelError` on bad input."""
    source = _Source(path, text)
    if not text.strip() or all(not l.strip() or l.lstrip().startswith("#") for l in source.lines):
        raise ModelError("empty model file: expected a version line 'fingerbg 1'", source.at(1, 1))
    first = next(i for i, l in enumerate(source.lines, 1) if l.strip() and not l.lstrip().startswith("#"))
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

    def model(self, tree: lark.Tree) -> ModelFile:
        version_token = tree.children[0].children[0]
        version = int(version_token)
        if version != LANGUAGE_VERSION:
            raise ModelError(
                f"unsupported language version {version}; this compiler reads version {LANGUAGE_VERSION}",
                self.src.of_token(version_token),
            )
        definitions, imports, includes, statements = [], [], [], []
        for st in tree.children[1:]:
            if st.data == "definition":
                definitions.append(self.definition(st))
            elif st.data == "import_":
                token = st.children[0]
                imports.append(ImportDecl(str(token)[1:-1], self.src.of_token(token)))
            elif st.data == "include":
                token, args = st.children
                includes.append(IncludeDecl(str(token)[1:-1], self.arguments(args), self.src.of_token(token)))
            else:
                statements.append(st)
        body = self.statements(statements)
        return ModelFile(self.src.path, version, body["params"], body["elements"], body["bonds"], body["outputs"],
                         tuple(definitions), tuple(imports), body["signals"], body["states"], body["ders"],
                         body["options"], body["structure"], tuple(includes), body["invariants"])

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
            if not self.in_definition:
                raise ModelError("an input belongs to a definition (model Name(...) ... end); at the top "
                                 "level write a signal", decl.location)
            return [InputDecl(decl.name, decl.default, decl.unit, decl.location, decl.array)]
        if kind in ("output", "signal", "option", "invariant"):
            return [self.named_value(st)]
        if kind == "der":
            return [self.der(st)]
        if kind == "state":
            declared, value, unit = st.children
            name, array, loc = self.declared(declared)
            return [StateDecl(name, self.expr(value), _unit(unit), loc, array)]
        if kind == "element":
            return [self.element(st)]
        if kind == "bonds":
            return self.bonds(st)
        return [self.structure(st)]

    def named_value(self, st: lark.Tree):
        target, value = st.children
        if st.data == "option":
            return OptionDecl(str(target), self.expr(value), self.src.of_token(target))
        name, array, loc = self.declared(target)
        kind = {"output": OutputDecl, "signal": SignalDecl, "invariant": InvariantDecl}[st.data]
        return kind(name, self.expr(value), loc, array=array)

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
        """A declared name: (text, array sizes or iterators, location)."""
        token, *ranges = node.children
        array = tuple(self.iterator(r) if isinstance(r, lark.Tree) and r.data == "iterator" else self.expr(r)
                      for r in ranges if r is not None)
        return str(token), array, self.src.of_token(token)

    def definition(self, st: lark.Tree) -> Definition:
        name, *rest = st.children
        ports = tuple(Port(str(c), self.src.of_token(c)) if isinstance(c, lark.Token) else self.port_group(c)
                      for c in rest if isinstance(c, lark.Token) or (c is not None and c.data == "port_group"))
        self.in_definition = True
        body = self.statements([c for c in rest if isinstance(c, lark.Tree) and c.data != "port_group"])
        self.in_definition = False
        return Definition(str(name), ports,
                          body["params"], body["elements"], body["bonds"], body["outputs"], self.src.of_token(name),
                          body["signals"], body["states"], body["ders"], body["options"], body["inputs"],
                          body["structure"], body["invariants"])

    def param(self, st: lark.Tree) -> ParamDecl:
        declared, value, unit = st.children
        name, array, loc = self.declared(declared)
        return ParamDecl(name, self.expr(value), _unit(unit), loc, array)

    def arguments(self, args) -> tuple[Argument, ...]:
        if args is None:
            return ()
        return tuple(self.argument_group(a) if a.data == "argument_group" else self.argument(a)
                     for a in args.children if a is not None)

    def argument(self, a: lark.Tree) -> Argument:
        return Argument(str(a.children[0]), self.expr(a.children[1]), self.src.of_token(a.children[0]))

    def argument_group(self, node: lark.Tree) -> ArgumentGroup:
        arguments = tuple(self.argument(c.children[0]) for c in node.children if c.data == "group_argument")
        iterators = tuple(self.iterator(c) for c in node.children if c.data == "iterator")
        return ArgumentGroup(arguments, iterators, arguments[0].location)

    def port_group(self, node: lark.Tree) -> PortGroup:
        names = [c for c in node.children if isinstance(c, lark.Token)]
        ports = tuple(Port(str(c), self.src.of_token(c)) for c in names)
        trees = [c for c in node.children if isinstance(c, lark.Tree)]
        if trees and trees[0].data != "iterator":
            return PortGroup(ports, (), ports[0].location, self.expr(trees[0]))
        return PortGroup(ports, tuple(self.iterator(c) for c in trees), ports[0].location)

    def element(self, st: lark.Tree) -> ElementDecl:
        kind, dimension, declared, args = st.children
        size = None
        if dimension is not None:
            size = self.expr(dimension.children[0])
            if isinstance(size, Number) and size.text.isdigit():
                if int(size.text) < 1:
                    raise ModelError("the dimension of a multibond element is a positive integer", size.location)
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
    def expr(self, node) -> Expr:
        if isinstance(node, lark.Token):  # should not happen with the grammar's aliases
            raise ModelError(f"unexpected {node!s}", self.src.of_token(node))
        handler = _EXPRESSION_BUILDERS.get(node.data)
        if handler is None:
            raise ModelError(f"unsupported expression {node.data}", self.src.of_meta(node.meta))
        return handler(self, node)

    def number(self, node) -> Expr:
        tok = node.children[0]
        return Number(str(tok), self.src.of_token(tok))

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
        return Index(base, tuple(int(i.text) for i in indices), indices[0].location)

    def call(self, node) -> Expr:
        fname, *args = node.children
        return Call(str(fname), tuple(self.expr(a) for a in args if a is not None), self.src.of_token(fname))

    def reduction(self, node) -> Expr:
        fname, body, *iterators = node.children
        if str(fname) not in REDUCTIONS:
            raise ModelError(f"'{fname}(... for ...)' is not a reduction; the reductions are "
                             f"{', '.join(REDUCTIONS)}", self.src.of_token(fname))
        return Reduction(str(fname), self.expr(body), tuple(self.iterator(i) for i in iterators),
                         self.src.of_token(fname))

    def matrix(self, node) -> Expr:
        items = [self.expr(c) for c in node.children]
        loc = self.src.of_meta(node.meta)
        if all(isinstance(i, Matrix) and all(len(r) == 1 for r in i.rows) for i in items):
            rows = tuple(tuple(r[0] for r in i.rows) for i in items)  # [[a, b], [c, d]]: rows
            if len({len(r) for r in rows}) > 1:
                raise ModelError("the rows of a matrix must have the same length", loc)
            return Matrix(rows, loc)
        if any(isinstance(i, Matrix) for i in items):
            raise ModelError("a matrix is written by rows, [[a, b], [c, d]]: every item a row, or none", loc)
        return Matrix(tuple((i,) for i in items), loc)

    def index(self, node) -> Expr:
        base, *indices = node.children
        built = [self.expr(i) for i in indices]
        if all(isinstance(i, Number) and i.text.isdigit() for i in built):
            return self.literal_index(self.expr(base), built)
        return Subscript(self.expr(base), tuple(built), built[0].location)

    def unary(self, node) -> Expr:
        op, operand = node.children
        return Unary(str(op), self.expr(operand), self.src.of_token(op))

    def not_(self, node) -> Expr:
        return Unary("not", self.expr(node.children[0]), self.src.of_meta(node.meta))

    def logical(self, node) -> Expr:
        op = "or" if node.data == "or_" else "and"
        items = [self.expr(c) for c in node.children]
        result = items[0]
        for item in items[1:]:
            result = Binary(op, result, item, self.src.of_meta(node.meta))
        return result

    def binary(self, node) -> Expr:
        children = node.children
        result = self.expr(children[0])
        for op, rhs in zip(children[1::2], children[2::2]):
            opname = "^" if str(op) in ("^", "**") else str(op)
            result = Binary(opname, result, self.expr(rhs), self.src.of_token(op))
        return result


REDUCTIONS = ("sum", "product", "min", "max")

_EXPRESSION_BUILDERS = {
    "number": _Builder.number, "qualified": _Builder.qualified, "call": _Builder.call,
    "reduction": _Builder.reduction, "matrix": _Builder.matrix, "index": _Builder.index,
    "unary": _Builder.unary, "not_": _Builder.not_, "or_": _Builder.logical, "and_": _Builder.logical,
    "sum": _Builder.binary, "product": _Builder.binary, "power": _Builder.binary, "comparison": _Builder.binary,
}

_KIND_OF = {ParamDecl: "params", InputDecl: "inputs", ElementDecl: "elements", BondDecl: "bonds",
            OutputDecl: "outputs", SignalDecl: "signals", StateDecl: "states", DerDecl: "ders",
            OptionDecl: "options", InvariantDecl: "invariants"}


def _kind_of(statement) -> str:
    """Which field of a ModelFile or Definition a built statement goes to."""
    return _KIND_OF.get(type(statement), "structure")


def _unit(unit) -> str | None:
    return str(unit.children[0])[1:-1].strip() if unit is not None else None


def _text_of(ref: SubscriptedName) -> str:
    """A subscripted name as written (for messages, before it is elaborated)."""
    return ".".join(p.name + (f"[{', '.join('…' for _ in p.indices)}]" if p.indices else "") for p in ref.parts)


def is_structured(node) -> bool:
    """Whether a statement still carries structure (arrays, subscripts) for elaborate.py."""
    return bool(getattr(node, "array", ()) or getattr(node, "target", None) or getattr(node, "source_ref", None)
                or getattr(node, "target_ref", None))
