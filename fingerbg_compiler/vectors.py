"""Stage 1b: multibonds and vector expressions -> scalar bonds.

`expand_vectors` takes the flat syntax tree (after `flatten`) and returns one in which
everything is scalar, so that the later stages know nothing of vectors:

* a vector or matrix declaration (`param rho = [a, b, c]`, `signal u = d/norm(d)`,
  `state r = [0, 0, 0]`, `output h = body.h`) becomes one scalar declaration per entry,
  named `rho[1]`, `R[2,3]`;
* a multibond element `C[3] k(stiffness = K)` becomes the elements `k[1]`, `k[2]`, `k[3]`,
  each with its row of the law (the other components are read as modulation: `k[2].q`),
  a junction `1[3] v` becomes `v[1]` .. `v[3]`, and a bond between 3-dimensional ports
  becomes three bonds;
* a TF or GY with an m x n matrix modulus M (port 1 of dimension n, port 2 of dimension m;
  TF: f2 = M f1, e1 = M^T e2; GY: e2 = M f1, e1 = M^T f2) becomes one scalar TF/GY per
  non-zero entry, with a 1-junction per input component and a 0-junction (TF) or 1-junction
  (GY) per output component where several entries meet; a component that no entry reaches
  gets a zero source.  This is exactly the scalar junction structure one would draw by hand;
* `solve(A, b)` and `inv(A)` become signals defined implicitly by A x = b, one system per
  column of b; the equation stage solves each system numerically (Gaussian elimination in the
  generated C), never symbolically.

Entries that are the literal 0 stay 0 (`diag`, `skew`, `eye` keep their sparsity), so the
scalar equations are those of the same model written with scalar bonds.  An expression with no
vectors in it is returned unchanged.
"""
from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass

import sympy as sp

from . import syntax as ast
from .bondgraph import LAW_VARIABLES, KIND_ALIASES as _ALIASES, KINDS
from .errors import ErrorCollector, Location, ModelError

# The one-port elements a multibond may be made of, and the variables their laws may use (from
# the element table of bondgraph.py, so that the two stages cannot disagree).
_LOCALS = {k: tuple(sorted({v for _, names, _ in KINDS[k].laws.values() for v in names}))
           for k in ("Se", "Sf", "C", "I", "R")}


def _shorthand(kind: str, argument: str):
    """For a law given by a coefficient (`stiffness = k`, `mass = m`): (the variable it defines,
    the variable it multiplies, whether it divides instead), read off the element table."""
    law_variable, names, build = KINDS[kind].laws[argument]
    coefficient = sp.Symbol("coefficient")
    law = build(coefficient)
    placeholders = law.free_symbols - {coefficient}
    if names or not placeholders:
        return None  # a law written out (e = k*q), or a source's value (Se e = ...)
    (placeholder,) = placeholders
    by_placeholder = {v: k for k, v in LAW_VARIABLES.items()}
    return law_variable, by_placeholder[placeholder], coefficient in sp.denom(law).free_symbols


VECTOR_FUNCTIONS = {"transpose", "dot", "cross", "skew", "norm", "eye", "zeros", "diag", "solve", "inv"}


@dataclass(frozen=True)
class Value:
    """A matrix of scalar syntax trees, row-major; a scalar is 1 x 1, a vector n x 1."""

    rows: int
    cols: int
    items: tuple

    @property
    def is_scalar(self) -> bool:
        return self.rows == self.cols == 1

    @property
    def shape(self) -> str:
        return "a scalar" if self.is_scalar else f"a {self.rows}x{self.cols} {'vector' if 1 in (self.rows, self.cols) else 'matrix'}"

    def at(self, i: int, j: int):
        return self.items[i * self.cols + j]

    def transpose(self) -> "Value":
        return Value(self.cols, self.rows, tuple(self.at(i, j) for j in range(self.cols) for i in range(self.rows)))


def _scalar(expr) -> Value:
    return Value(1, 1, (expr,))


def _suffixes(rows: int, cols: int) -> list[str]:
    if 1 in (rows, cols):
        return [f"[{k}]" for k in range(1, rows * cols + 1)]
    return [f"[{i},{j}]" for i in range(1, rows + 1) for j in range(1, cols + 1)]


# ---------------------------------------------------------------- scalar trees, with 0 and 1 folded

def _number(text: str, loc: Location) -> ast.Number:
    return ast.Number(text, loc)


def _value_of(e) -> float | None:
    if isinstance(e, ast.Number):
        return float(e.text)
    return None


def _is(e, number: float) -> bool:
    return _value_of(e) == number


def _add(a, b, loc):
    if _is(a, 0):
        return b
    if _is(b, 0):
        return a
    return ast.Binary("+", a, b, loc)


def _sub(a, b, loc):
    if _is(b, 0):
        return a
    if _is(a, 0):
        return _neg(b, loc)
    return ast.Binary("-", a, b, loc)


def _neg(a, loc):
    if _is(a, 0):
        return a
    return ast.Unary("-", a, loc)


def _mul(a, b, loc):
    if _is(a, 0) or _is(b, 0):
        return _number("0", loc)
    if _is(a, 1):
        return b
    if _is(b, 1):
        return a
    return ast.Binary("*", a, b, loc)


def _div(a, b, loc):
    if _is(a, 0):
        return a
    if _is(b, 1):
        return a
    return ast.Binary("/", a, b, loc)


def _sum(terms, loc):
    """The sum of `terms` without its zeros, from the left, or, of more than 16 terms, as a
    balanced tree: a dot product of long vectors stays log2(n) deep, so that the recursive walks
    of later stages are not exhausted (as syntax.py builds a long sum written out)."""
    terms = [t for t in terms if not _is(t, 0)]
    if not terms:
        return _number("0", loc)
    if len(terms) <= 16:
        total = terms[0]
        for t in terms[1:]:
            total = ast.Binary("+", total, t, loc)
        return total
    while len(terms) > 1:
        pairs = [ast.Binary("+", a, b, loc) for a, b in zip(terms[0::2], terms[1::2])]
        terms = pairs + ([terms[-1]] if len(terms) % 2 else [])
    return terms[0]


def _checked_size(rows: int, cols: int, loc) -> None:
    """A vector or matrix is refused before it is built when it has too many entries."""
    if rows * cols > ast.MAX_VECTOR_ENTRIES:
        raise ModelError(f"a {rows}x{cols} matrix has {rows * cols} entries, more than the limit of "
                         f"{ast.MAX_VECTOR_ENTRIES}", loc)


def _has_vectors(node, vector_names) -> bool:
    if isinstance(node, (ast.Matrix, ast.Index)):
        return True
    if isinstance(node, ast.Name):
        return vector_names(node)
    if isinstance(node, ast.Call):
        return node.function in VECTOR_FUNCTIONS or any(_has_vectors(a, vector_names) for a in node.args)
    if isinstance(node, ast.Unary):
        return _has_vectors(node.operand, vector_names)
    if isinstance(node, ast.Binary):
        return _has_vectors(node.left, vector_names) or _has_vectors(node.right, vector_names)
    return False


def _replace_names(node, table: dict):
    """Copy a scalar tree with the names in `table` (by dotted text) replaced."""
    if isinstance(node, ast.Name):
        return dataclasses.replace(table[node.dotted], location=node.location) if node.dotted in table else node
    if isinstance(node, ast.Call):
        return dataclasses.replace(node, args=tuple(_replace_names(a, table) for a in node.args))
    if isinstance(node, ast.Unary):
        return dataclasses.replace(node, operand=_replace_names(node.operand, table))
    if isinstance(node, ast.Binary):
        return dataclasses.replace(node, left=_replace_names(node.left, table), right=_replace_names(node.right, table))
    return node


def _component(name: ast.Name, suffix: str, owner_parts: int | None = None) -> ast.Name:
    """`rho` -> `rho[2]`; with owner_parts, the suffix goes on the owner: `h.p` -> `h[2].p`."""
    parts = list(name.parts)
    k = (owner_parts or len(parts)) - 1
    parts[k] = parts[k] + suffix
    return ast.Name(tuple(parts), name.location)


# ---------------------------------------------------------------- the stage

def expand_vectors(model: ast.ModelFile) -> ast.ModelFile:
    """The flat model with every vector declaration, multibond and matrix TF/GY made scalar."""
    if not _uses_vectors(model):
        return model
    return _Expander(model).run()


def _uses_vectors(model: ast.ModelFile) -> bool:
    if any(e.dimension for e in model.elements):
        return True
    exprs = ([p.default for p in model.params] + [a.value for e in model.elements for a in e.arguments]
             + [o.value for o in model.outputs] + [x.value for x in model.signals]
             + [x.initial for x in model.states] + [x.value for x in model.ders])
    return any(_has_vectors(e, lambda n: False) for e in exprs)


def _product(a: Value, b: Value, loc) -> Value:
    """a*b: a scalar times anything, or a matrix product."""
    if a.is_scalar:
        return Value(b.rows, b.cols, tuple(_mul(a.items[0], x, loc) for x in b.items))
    if b.is_scalar:
        return Value(a.rows, a.cols, tuple(_mul(x, b.items[0], loc) for x in a.items))
    if a.cols != b.rows:
        raise ModelError(f"matrix product of {a.shape} and {b.shape}: the inner dimensions differ", loc)
    _checked_size(a.rows, b.cols, loc)
    items = tuple(_sum([_mul(a.at(i, k), b.at(k, j), loc) for k in range(a.cols)], loc)
                  for i in range(a.rows) for j in range(b.cols))
    return Value(a.rows, b.cols, items)


class _Expander:
    def __init__(self, model: ast.ModelFile) -> None:
        self.model = model
        self.errors = ErrorCollector()
        self.declarations = {}
        for kind, items in (("param", model.params), ("signal", model.signals), ("state", model.states),
                            ("output", model.outputs)):
            for d in items:
                self.declarations.setdefault(d.name, (kind, d))
        self.elements = {e.name: e for e in model.elements}
        for e in model.elements:  # (a structural dimension, C[N], is known only now)
            if (e.dimension or 1) > ast.MAX_VECTOR_ENTRIES:
                raise ModelError(f"dimension {e.dimension} is too large: a multibond has at most "
                                 f"{ast.MAX_VECTOR_ENTRIES} bonds", e.kind_location)
        self.labels = {b.label: b for b in model.bonds if b.label}
        self.values: dict[str, Value] = {}  # declaration name -> its value (entries in scalar trees)
        self.computing: set[str] = set()
        self.assumed_scalar: set[str] = set()
        self.systems = itertools.count(1)
        self.extra_signals: list[ast.SignalDecl] = []
        self.moduli: dict[str, Value] = {}

    # -------- names

    def declaration_value(self, name: str) -> Value:
        """The value of a declaration (computed once); inside its own computation, a scalar."""
        if name in self.values:
            return self.values[name]
        if name in self.computing:
            self.assumed_scalar.add(name)
            return _scalar(None)
        kind, decl = self.declarations[name]
        self.computing.add(name)
        try:
            expr = decl.default if kind == "param" else decl.initial if kind == "state" else decl.value
            value = self.evaluate(expr)
        finally:
            self.computing.discard(name)
        if name in self.assumed_scalar and not value.is_scalar:
            raise ModelError(f"{kind} '{name}' is {value.shape} that depends on itself; its dimension cannot be "
                             "inferred", decl.location)
        self.values[name] = value
        return value

    def element_dimension(self, name: str) -> int:
        e = self.elements.get(name)
        return e.dimension or 1 if e is not None else 1

    def is_vector_name(self, name: ast.Name) -> bool:
        return not self.resolve(name, {}).is_scalar

    def resolve(self, name: ast.Name, local: dict) -> Value:
        dotted = name.dotted
        if len(name.parts) == 1 and name.parts[0] in local:
            return local[name.parts[0]]
        if dotted in self.declarations:
            value = self.declaration_value(dotted)
            if value.is_scalar:
                return _scalar(name)
            kind = self.declarations[dotted][0]
            items = []
            for suffix, entry in zip(_suffixes(value.rows, value.cols), value.items):
                structural_zero = kind == "param" and value.rows > 1 and value.cols > 1 and _is(entry, 0)
                items.append(_number("0", name.location) if structural_zero else _component(name, suffix))
            return Value(value.rows, value.cols, tuple(items))
        if len(name.parts) >= 2:
            owner = ".".join(name.parts[:-1])
            var = name.parts[-1]
            if owner in self.elements:
                e = self.elements[owner]
                kind = _ALIASES.get(e.kind, e.kind)
                if kind in ("TF", "GY") and (e.dimension or not self.modulus(e).is_scalar):
                    raise ModelError(f"the port variables of the multibond {e.kind} '{owner}' are vectors of its "
                                     "bonds: label the bonds and read label.e, label.f", name.location)
                n = e.dimension or 1
                if n > 1 and kind in KINDS and var in KINDS[kind].port_variables:
                    return Value(n, 1, tuple(_component(name, f"[{k}]", len(name.parts) - 1)
                                             for k in range(1, n + 1)))
            if owner in self.labels:
                n = self.bond_dimension(self.labels[owner])
                if n > 1:
                    return Value(n, 1, tuple(_component(name, f"[{k}]", len(name.parts) - 1)
                                             for k in range(1, n + 1)))
        return _scalar(name)

    # -------- expressions

    def evaluate(self, node, local: dict | None = None) -> Value:
        local = local or {}
        if not _has_vectors(node, lambda n: self._vector_or_local(n, local)):
            if isinstance(node, ast.Name) and len(node.parts) == 1 and node.parts[0] in local:
                return local[node.parts[0]]
            return _scalar(node) if not local else _scalar(self._scalar_locals(node, local))
        return self._value(node, local)

    def _vector_or_local(self, name, local) -> bool:
        if len(name.parts) == 1 and name.parts[0] in local:
            return not local[name.parts[0]].is_scalar
        return self.is_vector_name(name)

    def _scalar_locals(self, node, local):
        table = {k: v.items[0] for k, v in local.items() if v.is_scalar}
        return _replace_names(node, table)

    def _value(self, node, local) -> Value:
        loc = getattr(node, "location", None)
        if isinstance(node, ast.Number):
            return _scalar(node)
        if isinstance(node, ast.Name):
            return self.resolve(node, local)
        if isinstance(node, ast.Matrix):
            rows = [[self._value(x, local) for x in row] for row in node.rows]
            for row, src_row in zip(rows, node.rows):
                for v, src in zip(row, src_row):
                    if not v.is_scalar:
                        raise ModelError(f"a matrix literal's entries are scalars; this one is {v.shape}",
                                         getattr(src, "location", loc))
            return Value(len(rows), len(rows[0]), tuple(v.items[0] for row in rows for v in row))
        if isinstance(node, ast.Index):
            base = self._value(node.base, local)
            idx = node.indices
            if base.is_scalar:
                raise ModelError("indexing a scalar", loc)
            if 1 in (base.rows, base.cols):
                if len(idx) != 1:
                    raise ModelError(f"a vector takes one index, got {len(idx)}", loc)
                if idx[0] > base.rows * base.cols:
                    raise ModelError(f"index {idx[0]} is out of range: the vector has {base.rows * base.cols} "
                                     "entries", loc)
                return _scalar(base.items[idx[0] - 1])
            if len(idx) != 2:
                raise ModelError(f"a matrix takes two indices [row, column], got {len(idx)}", loc)
            if idx[0] > base.rows or idx[1] > base.cols:
                raise ModelError(f"index [{idx[0]}, {idx[1]}] is out of range: the matrix is "
                                 f"{base.rows}x{base.cols}", loc)
            return _scalar(base.at(idx[0] - 1, idx[1] - 1))
        if isinstance(node, ast.Unary):
            v = self._value(node.operand, local)
            if node.op == "-":
                return Value(v.rows, v.cols, tuple(_neg(x, loc) for x in v.items))
            if node.op == "+":
                return v
            self._need_scalar(v, node.operand, "'not'")
            return _scalar(ast.Unary(node.op, v.items[0], loc))
        if isinstance(node, ast.Binary):
            return self._binary(node, self._value(node.left, local), self._value(node.right, local))
        if isinstance(node, ast.Call):
            if node.function in VECTOR_FUNCTIONS:
                return self._vector_function(node, local)
            args = [self._value(a, local) for a in node.args]
            if node.function == "if" and len(args) == 3 and args[0].is_scalar:
                a, b = args[1], args[2]
                if (a.rows, a.cols) != (b.rows, b.cols):
                    raise ModelError(f"the branches of if() differ: {a.shape} and {b.shape}", loc)
                return Value(a.rows, a.cols, tuple(ast.Call("if", (args[0].items[0], x, y), loc)
                                                   for x, y in zip(a.items, b.items)))
            for v, src in zip(args, node.args):
                self._need_scalar(v, src, f"{node.function}()")
            return _scalar(ast.Call(node.function, tuple(v.items[0] for v in args), loc))
        raise ModelError("unsupported expression", loc)

    @staticmethod
    def _need_scalar(v: Value, src, what: str) -> None:
        if not v.is_scalar:
            raise ModelError(f"{what} takes a scalar here, not {v.shape}", getattr(src, "location", None))

    def _binary(self, node: ast.Binary, a: Value, b: Value) -> Value:
        loc, op = node.location, node.op
        if op in ("+", "-"):
            if (a.rows, a.cols) != (b.rows, b.cols):
                raise ModelError(f"'{op}' of {a.shape} and {b.shape}", loc)
            combine = _add if op == "+" else _sub
            return Value(a.rows, a.cols, tuple(combine(x, y, loc) for x, y in zip(a.items, b.items)))
        if op == "*":
            return _product(a, b, loc)
        if op == "/":
            if not b.is_scalar:
                raise ModelError(f"division by {b.shape}; use solve(A, b) or inv(A)", loc)
            return Value(a.rows, a.cols, tuple(_div(x, b.items[0], loc) for x in a.items))
        if not (a.is_scalar and b.is_scalar):
            raise ModelError(f"'{op}' takes scalars, not {a.shape if not a.is_scalar else b.shape}", loc)
        return _scalar(ast.Binary(op, a.items[0], b.items[0], loc))

    def _vector_function(self, node: ast.Call, local) -> Value:
        name, loc = node.function, node.location
        counts = {"transpose": (1,), "dot": (2,), "cross": (2,), "skew": (1,), "norm": (1,), "eye": (1,),
                  "zeros": (1, 2), "solve": (2,), "inv": (1,)}
        if name in counts and len(node.args) not in counts[name]:
            want = " or ".join(map(str, counts[name]))
            raise ModelError(f"{name}() takes {want} argument{'s' if counts[name] != (1,) else ''}, "
                             f"got {len(node.args)}", loc)
        if name in ("eye", "zeros"):
            sizes = [self._size(a) for a in node.args]
            rows, cols = sizes[0], sizes[-1] if name == "zeros" and len(sizes) == 2 else (sizes[0] if name == "eye" else 1)
            _checked_size(rows, cols, loc)
            one, zero = _number("1", loc), _number("0", loc)
            return Value(rows, cols, tuple(one if name == "eye" and i == j else zero
                                           for i in range(rows) for j in range(cols)))
        args = [self._value(a, local) for a in node.args]
        if name == "diag":
            if len(args) == 1 and not args[0].is_scalar:
                if 1 not in (args[0].rows, args[0].cols):
                    raise ModelError("diag() takes a vector or its entries", loc)
                entries = args[0].items
            else:
                for v, src in zip(args, node.args):
                    self._need_scalar(v, src, "diag()")
                entries = tuple(v.items[0] for v in args)
            n = len(entries)
            return Value(n, n, tuple(entries[i] if i == j else _number("0", loc) for i in range(n) for j in range(n)))
        if name == "transpose":
            return args[0].transpose()
        if name == "norm" and not args[0].is_scalar:  # of a matrix: the Frobenius norm
            return _scalar(ast.Call("sqrt", (_sum([_mul(x, x, loc) for x in args[0].items], loc),), loc))
        if name in ("dot", "norm", "cross", "skew"):
            for v, src in zip(args, node.args):
                if 1 not in (v.rows, v.cols) or v.is_scalar:
                    raise ModelError(f"{name}() takes vectors, not {v.shape}", getattr(src, "location", loc))
            if name in ("cross", "skew") and any(len(v.items) != 3 for v in args):
                raise ModelError(f"{name}() takes 3-vectors", loc)
            if name == "dot":
                if len(args[0].items) != len(args[1].items):
                    raise ModelError(f"dot() of vectors of lengths {len(args[0].items)} and {len(args[1].items)}", loc)
                return _scalar(_sum([_mul(x, y, loc) for x, y in zip(args[0].items, args[1].items)], loc))
            if name == "skew":
                x, y, z = args[0].items
                zero = _number("0", loc)
                return Value(3, 3, (zero, _neg(z, loc), y, z, zero, _neg(x, loc), _neg(y, loc), x, zero))
            (a1, a2, a3), (b1, b2, b3) = args[0].items, args[1].items
            return Value(3, 1, (_sub(_mul(a2, b3, loc), _mul(a3, b2, loc), loc),
                                _sub(_mul(a3, b1, loc), _mul(a1, b3, loc), loc),
                                _sub(_mul(a1, b2, loc), _mul(a2, b1, loc), loc)))
        matrix = args[0]
        if matrix.rows != matrix.cols:
            raise ModelError(f"{name}() needs a square matrix, not {matrix.shape}", loc)
        n = matrix.rows
        if name == "inv":
            rhs = Value(n, n, tuple(_number("1" if i == j else "0", loc) for i in range(n) for j in range(n)))
        else:
            rhs = args[1]
            if rhs.rows != n:
                raise ModelError(f"solve(A, b): A is {n}x{n} but b has {rhs.rows} rows", loc)
        return self._solve(matrix, rhs, loc, name)

    def _size(self, node) -> int:
        if isinstance(node, ast.Number) and node.text.isdigit() and int(node.text) >= 1:
            if int(node.text) > ast.MAX_VECTOR_ENTRIES:
                raise ModelError(f"size {node.text} is more than the limit of {ast.MAX_VECTOR_ENTRIES} entries",
                                 node.location)
            return int(node.text)
        raise ModelError("a size is a positive integer literal", getattr(node, "location", None))

    def _solve(self, a: Value, b: Value, loc: Location, what: str) -> Value:
        """One implicitly defined signal per unknown: x_i = x_i - (A x - b)_i, for each column of b."""
        n = a.rows
        if n == 1 and b.cols == 1:
            return _scalar(_div(b.items[0], a.items[0], loc))
        columns = []
        for c in range(b.cols):
            k = next(self.systems)
            names = [ast.Name((f"$solve{k}[{i}]",), loc) for i in range(1, n + 1)]
            where = f"{what}() at {loc.file.rsplit('/', 1)[-1]}:{loc.line}"
            for i in range(n):
                residual = _sub(_sum([_mul(a.at(i, j), names[j], loc) for j in range(n)], loc), b.at(i, c), loc)
                self.extra_signals.append(ast.SignalDecl(names[i].parts[0], _sub(names[i], residual, loc), loc,
                                                         system=where))
            columns.append(names)
        return Value(n, b.cols, tuple(columns[c][i] for i in range(n) for c in range(b.cols)))

    # -------- declarations

    def expand_declaration(self, decl, kind: str, field: str) -> list:
        value = self.declaration_value(decl.name)
        if value.is_scalar:
            expr = value.items[0]
            return [dataclasses.replace(decl, **{field: expr})] if expr is not None else [decl]
        out = []
        for suffix, entry in zip(_suffixes(value.rows, value.cols), value.items):
            if kind == "param" and value.rows > 1 and value.cols > 1 and _is(entry, 0):
                continue  # a structural zero of a matrix parameter
            out.append(dataclasses.replace(decl, name=decl.name + suffix, **{field: entry}))
        return out

    def expand_ders(self) -> list:
        out = []
        for d in self.model.ders:
            is_state = self.declarations.get(d.name, ("",))[0] == "state"
            state = self.declaration_value(d.name) if is_state else None
            value = self.evaluate(d.value)
            if state is None or state.is_scalar:
                if not value.is_scalar:
                    raise ModelError(f"der({d.name}) is {value.shape} but the state is a scalar", d.location)
                out.append(dataclasses.replace(d, value=value.items[0]))
                continue
            if (value.rows, value.cols) != (state.rows, state.cols):
                raise ModelError(f"der({d.name}) is {value.shape} but the state is {state.shape}", d.location)
            out += [dataclasses.replace(d, name=d.name + s, value=x)
                    for s, x in zip(_suffixes(value.rows, value.cols), value.items)]
        return out

    # -------- elements

    def modulus(self, e: ast.ElementDecl) -> Value:
        if e.name not in self.moduli:
            arg = next((a for a in e.arguments if a.name in ("ratio", "modulus")), None)
            value = self.evaluate(arg.value) if arg is not None else _scalar(None)
            if value.is_scalar and e.dimension:
                n = e.dimension
                zero = _number("0", e.location)
                value = Value(n, n, tuple(value.items[0] if i == j else zero for i in range(n) for j in range(n)))
            elif e.dimension and (value.rows, value.cols) != (e.dimension, e.dimension):
                raise ModelError(f"{e.kind} '{e.name}' is declared with dimension {e.dimension} but its modulus is "
                                 f"{value.shape}; drop the [n] (a matrix modulus gives the dimensions)", e.location)
            self.moduli[e.name] = value
        return self.moduli[e.name]

    def port_dimensions(self, name: str) -> tuple[int, int]:
        """(dimension of port 1 / the bonds into it, dimension of port 2 / the bonds out of it)."""
        e = self.elements.get(name)
        if e is None:
            return 1, 1
        if _ALIASES.get(e.kind, e.kind) in ("TF", "GY"):
            m = self.modulus(e)
            return m.cols, m.rows
        return e.dimension or 1, e.dimension or 1

    def bond_dimension(self, b: ast.BondDecl) -> int:
        return self.port_dimensions(b.source)[1]

    def expand_element(self, e: ast.ElementDecl) -> list[ast.ElementDecl]:
        kind = _ALIASES.get(e.kind, e.kind)
        if kind in ("TF", "GY"):
            return self._expand_transformer(e, kind)
        n = e.dimension or 1
        if kind in ("0", "1"):
            return [dataclasses.replace(e, name=e.name + f"[{k}]", dimension=None) for k in range(1, n + 1)] \
                if n > 1 else [e]
        if kind not in _LOCALS:
            return [e]  # an unknown kind: reported by the next stage
        names = [e.name + f"[{k}]" for k in range(1, n + 1)] if n > 1 else [e.name]
        local = {v: Value(n, 1, tuple(ast.Name(tuple(nm.split(".")[:-1]) + (nm.split(".")[-1], v), e.location)
                                      for nm in names))
                 for v in _LOCALS[kind]}
        per_component: list[list[ast.Argument]] = [[] for _ in names]
        for arg in e.arguments:
            value = self._element_argument(e, kind, arg, local, n)
            if value is None:  # not ours to check: copied to the first component
                per_component[0].append(arg)
                continue
            law_name, entries = value
            for k, entry in enumerate(entries):
                own = {f"{names[k]}.{v}": ast.Name((v,), e.location) for v in _LOCALS[kind]}
                per_component[k].append(dataclasses.replace(arg, name=law_name, value=_replace_names(entry, own)))
        return [dataclasses.replace(e, name=nm, arguments=tuple(args), dimension=None)
                for nm, args in zip(names, per_component)]

    def _element_argument(self, e, kind, arg, local, n):
        """(argument name, one scalar tree per component) of a multibond element's argument."""
        spec = KINDS[kind]
        if arg.name == "smooth":
            return arg.name, [arg.value] * n
        if arg.name not in spec.laws and arg.name != spec.initial:
            return None
        value = self.evaluate(arg.value, local)
        shorthand = _shorthand(kind, arg.name) if arg.name in spec.laws else None
        if shorthand is not None:
            if value.is_scalar:
                return arg.name, [value.items[0]] * n
            if (value.rows, value.cols) != (n, n):
                raise ModelError(f"{kind} '{e.name}' has dimension {n}; its {arg.name} must be a scalar or "
                                 f"{n}x{n}, not {value.shape}", arg.location)
            law, var, inverse = shorthand
            x = local[var]
            value = self._solve(value, x, arg.location, arg.name) if inverse else _product(value, x, arg.location)
            return law, list(value.items)
        if value.is_scalar:
            return arg.name, [value.items[0]] * n
        if (value.rows, value.cols) != (n, 1):
            what = "initial value" if arg.name == spec.initial else "law"
            raise ModelError(f"{kind} '{e.name}' has dimension {n}; its {what} '{arg.name} = ...' is {value.shape}",
                             arg.location)
        return arg.name, list(value.items)

    def _expand_transformer(self, e: ast.ElementDecl, kind: str) -> list[ast.ElementDecl]:
        m = self.modulus(e)
        if m.is_scalar:
            return [e]
        law = "ratio" if kind == "TF" else "modulus"
        other = tuple(a for a in e.arguments if a.name not in ("ratio", "modulus"))
        loc, zero = e.location, _number("0", e.location)
        diagonal = m.rows == m.cols and all(_is(m.at(i, j), 0) for i in range(m.rows) for j in range(m.cols) if i != j)
        out, entries = [], []
        for i in range(m.rows):
            for j in range(m.cols):
                if not _is(m.at(i, j), 0):
                    name = f"{e.name}[{i + 1}]" if diagonal else f"{e.name}[{i + 1},{j + 1}]"
                    out.append(ast.ElementDecl(e.kind, name, (ast.Argument(law, m.at(i, j), loc),) + other, loc,
                                               e.kind_location))
                    entries.append((i, j, name))
        nodes = self.transformer_nodes[e.name] = {"in": {}, "out": {}, "internal": []}
        # Port 1: a 1-junction where several entries share an input component (e1 = M^T e2 sums
        # there); port 2: a 0-junction (TF, f2 = M f1 sums) or a 1-junction (GY, e2 = M f1 sums).
        # A component no entry reaches has zero effort (port 1) or zero flow/effort (port 2).
        for side, count, junction, empty in (("in", m.cols, "1", ("Se", "e")),
                                             ("out", m.rows, "0" if kind == "TF" else "1",
                                              ("Sf", "f") if kind == "TF" else ("Se", "e"))):
            for k in range(count):
                mine = [name for (i, j, name) in entries if (j if side == "in" else i) == k]
                node = f"{e.name}.{side}[{k + 1}]"
                if len(mine) == 1:
                    nodes[side][k] = mine[0]
                    continue
                nodes[side][k] = node
                if not mine:
                    out.append(ast.ElementDecl(empty[0], node, (ast.Argument(empty[1], zero, loc),), loc, loc))
                else:
                    out.append(ast.ElementDecl(junction, node, (), loc, loc))
                    nodes["internal"] += [((node, name) if side == "in" else (name, node), loc) for name in mine]
        return out

    # -------- bonds

    def expand_bond(self, b: ast.BondDecl) -> list[ast.BondDecl]:
        n_source = self.port_dimensions(b.source)[1]
        n_target = self.port_dimensions(b.target)[0]
        if n_source != n_target:
            raise ModelError(f"bond {b.source} -> {b.target} joins a port of dimension {n_source} ('{b.source}') "
                             f"to one of dimension {n_target} ('{b.target}')", b.location)
        def end(name: str, k: int, side: str) -> str:
            if name in self.transformer_nodes:
                return self.transformer_nodes[name]["out" if side == "source" else "in"][k]
            return f"{name}[{k + 1}]" if self.element_dimension(name) > 1 else name
        if n_source == 1 and b.source not in self.transformer_nodes and b.target not in self.transformer_nodes:
            return [b]
        return [dataclasses.replace(b, source=end(b.source, k, "source"), target=end(b.target, k, "target"),
                                    label=f"{b.label}[{k + 1}]" if b.label and n_source > 1 else b.label)
                for k in range(n_source)]

    def run(self) -> ast.ModelFile:
        self.transformer_nodes: dict[str, dict] = {}
        m = self.model
        out = {k: [] for k in ("params", "elements", "bonds", "outputs", "signals", "states")}

        def attempt(action, *args):
            try:
                return action(*args)
            except ModelError as exc:
                self.errors.diagnostics.extend(exc.diagnostics)
                return []

        for p in m.params:
            out["params"] += attempt(self.expand_declaration, p, "param", "default")
        for e in m.elements:
            out["elements"] += attempt(self.expand_element, e)
        for b in m.bonds:
            out["bonds"] += attempt(self.expand_bond, b)
        for nodes in self.transformer_nodes.values():
            for (source, target), loc in nodes["internal"]:
                out["bonds"].append(ast.BondDecl(None, source, target, None, loc, loc, loc))
        for o in m.outputs:
            out["outputs"] += attempt(self.expand_declaration, o, "output", "value")
        for x in m.signals:
            out["signals"] += attempt(self.expand_declaration, x, "signal", "value")
        for x in m.states:
            out["states"] += attempt(self.expand_declaration, x, "state", "initial")
        ders = attempt(self.expand_ders)
        self.errors.raise_if_any()
        return ast.ModelFile(m.path, m.version, tuple(out["params"]), tuple(out["elements"]), tuple(out["bonds"]),
                             tuple(out["outputs"]), signals=tuple(out["signals"] + self.extra_signals),
                             states=tuple(out["states"]), ders=tuple(ders), options=m.options)
