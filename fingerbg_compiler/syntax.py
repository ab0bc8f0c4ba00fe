"""Stage 1: model text -> syntax tree.

`parse_model` reads a `.bg` file with the lark grammar in `grammar.lark` and
returns a `ModelFile`: plain frozen dataclasses that keep every name and
expression with its `Location`.  Nothing is resolved here; names are checked
by the next stage (`bondgraph.build_bond_graph`).
"""
from __future__ import annotations

import math
import os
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


Expr = Number | Name | Call | Unary | Binary | Matrix | Index

# ---------------------------------------------------------------- statements


@dataclass(frozen=True)
class Argument:
    name: str
    value: Expr
    location: Location


@dataclass(frozen=True)
class ParamDecl:
    name: str
    default: Expr
    unit: str | None
    location: Location


@dataclass(frozen=True)
class InputDecl:
    """`input x1 = 0 [m]` in a definition: a signal an instance may bind to an outside expression."""

    name: str
    default: Expr
    unit: str | None
    location: Location


@dataclass(frozen=True)
class OutputDecl:
    name: str
    value: Expr
    location: Location


@dataclass(frozen=True)
class SignalDecl:
    name: str
    value: Expr
    location: Location
    # Set on the unknowns of a numerical solve() (written by vectors.py, never by the parser):
    # the signals of one system are solved together, and that is not reported as a loop.
    system: str | None = None


@dataclass(frozen=True)
class StateDecl:
    """An auxiliary state (not an energy variable): `state theta = 0 [rad]`."""

    name: str
    initial: Expr
    unit: str | None
    location: Location


@dataclass(frozen=True)
class DerDecl:
    """The differential equation of an auxiliary state: `der(theta) = omega.f`."""

    name: str
    value: Expr
    location: Location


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
    dimension: int | None = None  # a multibond element `I[3] h`: None for a scalar one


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


@dataclass(frozen=True)
class Port:
    name: str
    location: Location


@dataclass(frozen=True)
class Definition:
    """A word bond graph object: `model Name(port, ...) ... end`."""

    name: str
    ports: tuple[Port, ...]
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


@dataclass(frozen=True)
class ImportDecl:
    path: str  # as written, relative to the importing file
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
    if not text.strip() or all(not l.strip() or l.lstrip().startswith("#") for l in source.lines):
        raise ModelError("empty model file: expected a version line 'fingerbg 1'", source.at(1, 1))
    first = next(i for i, l in enumerate(source.lines, 1) if l.strip() and not l.lstrip().startswith("#"))
    if not source.line(first).lstrip().startswith("fingerbg"):
        column = len(source.line(first)) - len(source.line(first).lstrip()) + 1
        raise ModelError(f"missing version line: a model file starts with 'fingerbg {LANGUAGE_VERSION}'",
                         source.at(first, column))
    try:
        tree = _parser().parse(text)
    except lark.exceptions.UnexpectedInput as exc:
        raise _syntax_error(source, exc) from None
    return _Builder(source).model(tree)


class _Builder:
    """Turns the lark tree into our dataclasses, attaching locations."""

    def __init__(self, source: _Source) -> None:
        self.src = source
        self.in_definition = False

    def model(self, tree: lark.Tree) -> ModelFile:
        version_tree = tree.children[0]
        version_token = version_tree.children[0]
        if str(version_token).lstrip("0") != str(LANGUAGE_VERSION):
            raise ModelError(
                f"unsupported language version {_abbreviated(version_token)}; this compiler reads version "
                f"{LANGUAGE_VERSION}",
                self.src.of_token(version_token),
            )
        definitions, imports, statements = [], [], []
        for st in tree.children[1:]:
            if st.data == "definition":
                definitions.append(self.definition(st))
            elif st.data == "import_":
                token = st.children[0]
                imports.append(ImportDecl(str(token)[1:-1], self.src.of_token(token)))
            else:
                statements.append(st)
        body = self.statements(statements)
        return ModelFile(self.src.path, LANGUAGE_VERSION, body["params"], body["elements"], body["bonds"], body["outputs"],
                         tuple(definitions), tuple(imports), body["signals"], body["states"], body["ders"],
                         body["options"])

    def statements(self, statements) -> dict[str, tuple]:
        out = {k: [] for k in ("params", "elements", "bonds", "outputs", "signals", "states", "ders", "options",
                               "inputs")}
        for st in statements:
            if st.data == "param":
                out["params"].append(self.param(st))
            elif st.data == "input":
                decl = self.param(st)
                if self.src is not None and not self.in_definition:
                    raise ModelError("an input belongs to a definition (model Name(...) ... end); at the top "
                                     "level write a signal", decl.location)
                out["inputs"].append(InputDecl(decl.name, decl.default, decl.unit, decl.location))
            elif st.data in ("output", "signal", "der", "option"):
                name, value = st.children
                kind = {"output": OutputDecl, "signal": SignalDecl, "der": DerDecl, "option": OptionDecl}[st.data]
                out[st.data + "s"].append(kind(str(name), self.expr(value), self.src.of_token(name)))
            elif st.data == "state":
                name, value, unit = st.children
                unit_text = str(unit.children[0])[1:-1].strip() if unit is not None else None
                out["states"].append(StateDecl(str(name), self.expr(value), unit_text, self.src.of_token(name)))
            elif st.data == "element":
                out["elements"].append(self.element(st))
            elif st.data == "bonds":
                out["bonds"].extend(self.bonds(st))
        return {k: tuple(v) for k, v in out.items()}

    def definition(self, st: lark.Tree) -> Definition:
        name, *rest = st.children
        ports = [c for c in rest if isinstance(c, lark.Token)]
        self.in_definition = True
        body = self.statements([c for c in rest if isinstance(c, lark.Tree)])
        self.in_definition = False
        return Definition(str(name), tuple(Port(str(p), self.src.of_token(p)) for p in ports),
                          body["params"], body["elements"], body["bonds"], body["outputs"], self.src.of_token(name),
                          body["signals"], body["states"], body["ders"], body["options"], body["inputs"])

    def param(self, st: lark.Tree) -> ParamDecl:
        name, value, unit = st.children
        unit_text = str(unit.children[0])[1:-1].strip() if unit is not None else None
        return ParamDecl(str(name), self.expr(value), unit_text, self.src.of_token(name))

    def element(self, st: lark.Tree) -> ElementDecl:
        kind, dimension, name, args = st.children
        size = None
        if dimension is not None:
            token = dimension.children[0]
            digits = str(token).lstrip("0")
            if not digits:
                raise ModelError("the dimension of a multibond element is a positive integer", self.src.of_token(token))
            if len(digits) > 9 or int(digits) > MAX_VECTOR_ENTRIES:
                raise ModelError(f"dimension {_abbreviated(token)} is too large: a multibond has at most "
                                 f"{MAX_VECTOR_ENTRIES} bonds", self.src.of_token(token))
            size = int(digits)
        arguments = ()
        if args is not None:
            arguments = tuple(
                Argument(str(a.children[0]), self.expr(a.children[1]), self.src.of_token(a.children[0]))
                for a in args.children
                if a is not None
            )
        return ElementDecl(str(kind), str(name), arguments, self.src.of_token(name), self.src.of_token(kind),
                           size if size != 1 else None)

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
                    "a fan-out 'a -> b, c' must be the last link of a bond chain", self.src.of_token(targets[1])
                )
            if label is not None and (len(links) > 1 or len(targets) > 1):
                raise ModelError("a bond label names a single bond, not a chain", self.src.of_token(label))
            stroke = {"->|": "target", "|->": "source", "->": None}[str(arrow)]
            for target in targets:
                out.append(
                    BondDecl(
                        str(label) if label is not None else None,
                        str(current),
                        str(target),
                        stroke,
                        # In a fan-out the target names tell the bonds apart.
                        self.src.of_token(arrow if len(targets) == 1 else target),
                        self.src.of_token(current),
                        self.src.of_token(target),
                        self.src.of_token(label) if label is not None else None,
                    )
                )
            current = targets[0]
        return out

    @staticmethod
    def endpoint(tree: lark.Tree) -> lark.Token:
        """A bond end `name` or `instance.port`, as one token carrying the first part's position."""
        first = tree.children[0]
        text = ".".join(str(t) for t in tree.children)
        last = tree.children[-1]
        return lark.Token("NAME", text, first.start_pos, first.line, first.column, last.end_line,
                          last.end_column, last.end_pos)

    # expressions
    #
    # The lark tree of an expression is walked with an explicit stack, not by recursion, so that
    # no text can exhaust Python's stack here; the tree we build is at most MAX_NESTING deep, so
    # the later stages' recursive walks (and sympy's) are bounded.  A chain of more than
    # _BALANCE_ABOVE operands (`a + b + ... `) is built as a balanced tree of depth log2(n)
    # rather than as a left-leaning one of depth n; shorter chains keep the order as written.

    def expr(self, node) -> Expr:
        if isinstance(node, lark.Token):  # should not happen with the grammar's aliases
            raise ModelError(f"unexpected {node!s}", self.src.of_token(node))
        built: dict[int, tuple[Expr, int]] = {}  # id(lark subtree) -> (expression, its depth)
        stack = [(node, False)]
        while stack:
            tree, children_done = stack.pop()
            if children_done:
                subs = [built.pop(id(c)) for c in tree.children if isinstance(c, lark.Tree)]
                built[id(tree)] = self._checked_depth(*self._expression(tree, subs))
                continue
            stack.append((tree, True))
            stack.extend((c, False) for c in reversed(tree.children) if isinstance(c, lark.Tree))
        return built[id(node)][0]

    def _checked_depth(self, expression: Expr, depth: int) -> tuple[Expr, int]:
        if depth > MAX_NESTING:
            raise ModelError(f"expression nested too deeply: more than {MAX_NESTING} levels of operators and "
                             "function calls", expression.location)
        return expression, depth

    def _expression(self, node: lark.Tree, subs: list[tuple[Expr, int]]) -> tuple[Expr, int]:
        """One lark node -> (expression, depth), given its sub-expressions (in order) already built."""
        src, kind = self.src, node.data
        deepest = max((d for _, d in subs), default=0) + 1
        if kind == "number":
            return self._number(node.children[0]), 1
        if kind == "qualified":
            return Name(tuple(str(t) for t in node.children), src.of_meta(node.meta)), 1
        if kind == "call":
            fname = node.children[0]
            return Call(str(fname), tuple(e for e, _ in subs), src.of_token(fname)), deepest
        if kind == "matrix":
            return self._matrix([e for e, _ in subs], src.of_meta(node.meta)), deepest
        if kind == "index":
            indices = node.children[1:]
            for tok in indices:
                digits = str(tok).lstrip("0")
                if not digits:
                    raise ModelError("indices count from 1", src.of_token(tok))
                if len(digits) > 9 or int(digits) > MAX_VECTOR_ENTRIES:
                    raise ModelError(f"index {_abbreviated(tok)} is out of range: a vector or matrix has at most "
                                     f"{MAX_VECTOR_ENTRIES} entries", src.of_token(tok))
            return Index(subs[0][0], tuple(int(t) for t in indices), src.of_token(indices[0])), deepest
        if kind == "unary":
            op = node.children[0]
            return Unary(str(op), subs[0][0], src.of_token(op)), deepest
        if kind == "not_":
            return Unary("not", subs[0][0], src.of_meta(node.meta)), deepest
        if kind in ("or_", "and_"):
            op = "or" if kind == "or_" else "and"
            loc = src.of_meta(node.meta)
            return self._chain(subs, [op] * (len(subs) - 1), [loc] * (len(subs) - 1))
        if kind in ("sum", "product", "power", "comparison"):
            tokens = node.children[1::2]
            ops = ["^" if str(op) in ("^", "**") else str(op) for op in tokens]
            return self._chain(subs, ops, [src.of_token(op) for op in tokens])
        raise ModelError(f"unsupported expression {kind}", src.of_meta(node.meta))

    def _number(self, token: lark.Token) -> Number:
        location = self.src.of_token(token)
        try:
            finite = math.isfinite(float(token))
        except OverflowError:
            finite = False
        if not finite:
            raise ModelError(f"number {_abbreviated(token)} is out of the range of double precision", location)
        return Number(str(token), location)

    @staticmethod
    def _matrix(items: list[Expr], loc: Location) -> Matrix:
        if all(isinstance(i, Matrix) and all(len(r) == 1 for r in i.rows) for i in items):
            rows = tuple(tuple(r[0] for r in i.rows) for i in items)  # [[a, b], [c, d]]: rows
            if len({len(r) for r in rows}) > 1:
                raise ModelError("the rows of a matrix must have the same length", loc)
            return Matrix(rows, loc)
        if any(isinstance(i, Matrix) for i in items):
            raise ModelError("a matrix is written by rows, [[a, b], [c, d]]: every item a row, or none", loc)
        return Matrix(tuple((i,) for i in items), loc)

    @staticmethod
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
