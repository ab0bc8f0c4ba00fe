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
from .bondgraph import KIND_ALIASES as _ALIASES
from .bondgraph import KINDS, LAW_VARIABLES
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


def _uses_vectors(model: ast.ModelFile) -> bool:
    if any(e.dimension for e in model.elements):
        return True
    exprs = ([p.default for p in model.params + model.inputs] + [a.value for e in model.elements for a in e.arguments]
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


# ---------------------------------------------------------------- the model's names and values


class _Model:
    """The flat model's declarations, elements and labelled bonds, with what is computed of them
    once: the values of declarations, the moduli of transformers, the junctions a matrix
    transformer expands to, and the signals of numerical solves."""

    def __init__(self, model: ast.ModelFile) -> None:
        self.model = model
        self.declarations = {}
        for kind, items in (("param", model.params), ("input", model.inputs), ("signal", model.signals),
                            ("state", model.states), ("output", model.outputs)):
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
        self.transformer_nodes: dict[str, dict] = {}  # matrix TF/GY -> the ends of its component bonds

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
            expr = decl.default if kind in ("param", "input") else decl.initial if kind == "state" else decl.value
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
        """The value a name stands for: a local (a multibond law's own q, e, ..), a declaration, or a
        port variable of a multibond element or bond (`h.p`, `b.f`); else the scalar name itself."""
        if len(name.parts) == 1 and name.parts[0] in local:
            return local[name.parts[0]]
        if name.dotted in self.declarations:
            return self._declared(name)
        if len(name.parts) >= 2:
            n = self._port_variable_dimension(name)
            if n > 1:
                return Value(n, 1, tuple(_component(name, f"[{k}]", len(name.parts) - 1) for k in range(1, n + 1)))
        return _scalar(name)

    def _declared(self, name: ast.Name) -> Value:
        """A declaration's value as the names of its entries (`rho[2]`); a structural zero of a matrix
        parameter stays the number 0."""
        value = self.declaration_value(name.dotted)
        if value.is_scalar:
            return _scalar(name)
        kind = self.declarations[name.dotted][0]
        items = []
        for suffix, entry in zip(_suffixes(value.rows, value.cols), value.items):
            structural_zero = kind == "param" and value.rows > 1 and value.cols > 1 and _is(entry, 0)
            items.append(_number("0", name.location) if structural_zero else _component(name, suffix))
        return Value(value.rows, value.cols, tuple(items))

    def _port_variable_dimension(self, name: ast.Name) -> int:
        """The dimension of `owner.var` when owner is a multibond element or labelled bond, else 1."""
        owner, var = ".".join(name.parts[:-1]), name.parts[-1]
        if owner in self.elements:
            e = self.elements[owner]
            kind = _ALIASES.get(e.kind, e.kind)
            if kind in ("TF", "GY") and (e.dimension or not self.modulus(e).is_scalar):
                raise ModelError(f"the port variables of the multibond {e.kind} '{owner}' are vectors of its "
                                 "bonds: label the bonds and read label.e, label.f", name.location)
            if (e.dimension or 1) > 1 and kind in KINDS and var in KINDS[kind].port_variables:
                return e.dimension
        if owner in self.labels:
            return self.bond_dimension(self.labels[owner])
        return 1

    def modulus(self, e: ast.ElementDecl) -> Value:
        """A TF's ratio or a GY's modulus (the identity times it for `TF[n]`)."""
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

    # -------- expressions

    def evaluate(self, node, local: dict | None = None) -> Value:
        """An expression's value; one without vectors is returned as it is (its scalar locals put in)."""
        local = local or {}
        if not _has_vectors(node, lambda n: self._vector_or_local(n, local)):
            if isinstance(node, ast.Name) and len(node.parts) == 1 and node.parts[0] in local:
                return local[node.parts[0]]
            if not local:
                return _scalar(node)
            return _scalar(_replace_names(node, {k: v.items[0] for k, v in local.items() if v.is_scalar}))
        return self.value(node, local)

    def _vector_or_local(self, name, local) -> bool:
        if len(name.parts) == 1 and name.parts[0] in local:
            return not local[name.parts[0]].is_scalar
        return self.is_vector_name(name)

    def value(self, node, local) -> Value:
        """The value of an expression that has vectors in it (one function per construct)."""
        if isinstance(node, ast.Number):
            return _scalar(node)
        if isinstance(node, ast.Name):
            return self.resolve(node, local)
        evaluate = _EVALUATE.get(type(node))
        if evaluate is None:
            raise ModelError("unsupported expression", getattr(node, "location", None))
        return evaluate(self, node, local)

    def solve(self, a: Value, b: Value, loc: Location, what: str) -> Value:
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


# ---------------------------------------------------------------- expressions, one function per construct


def _need_scalar(v: Value, src, what: str) -> None:
    if not v.is_scalar:
        raise ModelError(f"{what} takes a scalar here, not {v.shape}", getattr(src, "location", None))


def _evaluate_matrix(model: _Model, node: ast.Matrix, local) -> Value:
    rows = [[model.value(x, local) for x in row] for row in node.rows]
    for row, src_row in zip(rows, node.rows):
        for v, src in zip(row, src_row):
            if not v.is_scalar:
                raise ModelError(f"a matrix literal's entries are scalars; this one is {v.shape}",
                                 getattr(src, "location", node.location))
    return Value(len(rows), len(rows[0]), tuple(v.items[0] for row in rows for v in row))


def _evaluate_index(model: _Model, node: ast.Index, local) -> Value:
    base, idx, loc = model.value(node.base, local), node.indices, node.location
    if base.is_scalar:
        raise ModelError("indexing a scalar", loc)
    if 1 in (base.rows, base.cols):
        if len(idx) != 1:
            raise ModelError(f"a vector takes one index, got {len(idx)}", loc)
        if idx[0] > base.rows * base.cols:
            raise ModelError(f"index {idx[0]} is out of range: the vector has {base.rows * base.cols} entries", loc)
        return _scalar(base.items[idx[0] - 1])
    if len(idx) != 2:
        raise ModelError(f"a matrix takes two indices [row, column], got {len(idx)}", loc)
    if idx[0] > base.rows or idx[1] > base.cols:
        raise ModelError(f"index [{idx[0]}, {idx[1]}] is out of range: the matrix is {base.rows}x{base.cols}", loc)
    return _scalar(base.at(idx[0] - 1, idx[1] - 1))


def _evaluate_unary(model: _Model, node: ast.Unary, local) -> Value:
    v = model.value(node.operand, local)
    if node.op == "-":
        return Value(v.rows, v.cols, tuple(_neg(x, node.location) for x in v.items))
    if node.op == "+":
        return v
    _need_scalar(v, node.operand, "'not'")
    return _scalar(ast.Unary(node.op, v.items[0], node.location))


def _evaluate_binary(model: _Model, node: ast.Binary, local) -> Value:
    a, b = model.value(node.left, local), model.value(node.right, local)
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


def _evaluate_call(model: _Model, node: ast.Call, local) -> Value:
    """A scalar function (entrywise for if()), or one of VECTOR_FUNCTIONS."""
    if node.function in VECTOR_FUNCTIONS:
        return _vector_function(model, node, local)
    loc = node.location
    args = [model.value(a, local) for a in node.args]
    if node.function == "if" and len(args) == 3 and args[0].is_scalar:
        a, b = args[1], args[2]
        if (a.rows, a.cols) != (b.rows, b.cols):
            raise ModelError(f"the branches of if() differ: {a.shape} and {b.shape}", loc)
        return Value(a.rows, a.cols, tuple(ast.Call("if", (args[0].items[0], x, y), loc)
                                           for x, y in zip(a.items, b.items)))
    for v, src in zip(args, node.args):
        _need_scalar(v, src, f"{node.function}()")
    return _scalar(ast.Call(node.function, tuple(v.items[0] for v in args), loc))


_EVALUATE = {ast.Matrix: _evaluate_matrix, ast.Index: _evaluate_index, ast.Unary: _evaluate_unary,
             ast.Binary: _evaluate_binary, ast.Call: _evaluate_call}

# ---------------------------------------------------------------- vector functions

_ARGUMENT_COUNTS = {"transpose": (1,), "dot": (2,), "cross": (2,), "skew": (1,), "norm": (1,), "eye": (1,),
                    "zeros": (1, 2), "solve": (2,), "inv": (1,)}


def _vector_function(model: _Model, node: ast.Call, local) -> Value:
    name, loc = node.function, node.location
    if name in _ARGUMENT_COUNTS and len(node.args) not in _ARGUMENT_COUNTS[name]:
        counts = _ARGUMENT_COUNTS[name]
        raise ModelError(f"{name}() takes {' or '.join(map(str, counts))} argument{'s' if counts != (1,) else ''}, "
                         f"got {len(node.args)}", loc)
    if name in ("eye", "zeros"):
        return _eye_or_zeros(name, [_size(a) for a in node.args], loc)
    args = [model.value(a, local) for a in node.args]
    if name == "diag":
        return _diag(args, node)
    if name == "transpose":
        return args[0].transpose()
    if name == "norm" and not args[0].is_scalar:  # Euclidean; of a matrix, the Frobenius norm
        return _scalar(ast.Call("sqrt", (_sum([_mul(x, x, loc) for x in args[0].items], loc),), loc))
    if name in ("dot", "norm", "cross", "skew"):
        return _vector_product(name, args, node)
    return _solve_or_inverse(model, name, args, loc)


def _size(node) -> int:
    if isinstance(node, ast.Number) and node.text.isdigit() and int(node.text) >= 1:
        if int(node.text) > ast.MAX_VECTOR_ENTRIES:
            raise ModelError(f"size {node.text} is more than the limit of {ast.MAX_VECTOR_ENTRIES} entries",
                             node.location)
        return int(node.text)
    raise ModelError("a size is a positive integer literal", getattr(node, "location", None))


def _eye_or_zeros(name: str, sizes: list[int], loc) -> Value:
    rows = sizes[0]
    cols = sizes[0] if name == "eye" else (sizes[1] if len(sizes) == 2 else 1)
    _checked_size(rows, cols, loc)
    one, zero = _number("1", loc), _number("0", loc)
    return Value(rows, cols, tuple(one if name == "eye" and i == j else zero for i in range(rows) for j in range(cols)))


def _diag(args: list[Value], node: ast.Call) -> Value:
    loc = node.location
    if len(args) == 1 and not args[0].is_scalar:
        if 1 not in (args[0].rows, args[0].cols):
            raise ModelError("diag() takes a vector or its entries", loc)
        entries = args[0].items
    else:
        for v, src in zip(args, node.args):
            _need_scalar(v, src, "diag()")
        entries = tuple(v.items[0] for v in args)
    n = len(entries)
    return Value(n, n, tuple(entries[i] if i == j else _number("0", loc) for i in range(n) for j in range(n)))


def _vector_product(name: str, args: list[Value], node: ast.Call) -> Value:
    """dot, cross and skew (and norm of a scalar, refused)."""
    loc = node.location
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


def _solve_or_inverse(model: _Model, name: str, args: list[Value], loc) -> Value:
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
    return model.solve(matrix, rhs, loc, name)


# ---------------------------------------------------------------- declarations


def _expand_declaration(model: _Model, decl, kind: str, field: str) -> list:
    """A declaration, or one per entry of its vector or matrix value (`rho[1]`, `K[1,2]`)."""
    value = model.declaration_value(decl.name)
    if value.is_scalar:
        expr = value.items[0]
        return [dataclasses.replace(decl, **{field: expr})] if expr is not None else [decl]
    out = []
    for suffix, entry in zip(_suffixes(value.rows, value.cols), value.items):
        if kind == "param" and value.rows > 1 and value.cols > 1 and _is(entry, 0):
            continue  # a structural zero of a matrix parameter
        out.append(dataclasses.replace(decl, name=decl.name + suffix, **{field: entry}))
    return out


def _scalar_input(model: _Model, decl: ast.InputDecl) -> list:
    """A top-level input is one scalar signal of time (its default may not be a vector)."""
    value = model.declaration_value(decl.name)
    if not value.is_scalar:
        raise ModelError(f"input '{decl.name}' is {value.shape}; a top-level input is a scalar (declare one "
                         "input per component)", decl.location)
    return _expand_declaration(model, decl, "input", "default")


def _check_member(model: _Model, decl: ast.SignalDecl) -> list:
    """A typed port's member (connectors.py) has the size its connector declares."""
    value, (connector, size) = model.declaration_value(decl.name), decl.member
    if value.rows * value.cols != size or min(value.rows, value.cols) != 1:
        want = "a scalar" if size == 1 else f"a {size}-vector"
        raise ModelError(f"'{decl.name}' is a member of a {connector} port, {want}; this is {value.shape}",
                         decl.location)
    return []


def _expand_ders(model: _Model) -> list:
    """der(x) = value, one per component of a vector state (checked against the state's shape)."""
    out = []
    for d in model.model.ders:
        is_state = model.declarations.get(d.name, ("",))[0] == "state"
        state = model.declaration_value(d.name) if is_state else None
        value = model.evaluate(d.value)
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


# ---------------------------------------------------------------- elements


def _expand_element(model: _Model, e: ast.ElementDecl) -> list[ast.ElementDecl]:
    """A multibond one-port or junction as its components (`k[1]`, `k[2]`, ..., each with its row of
    the law); a scalar one with its vector expressions made scalar."""
    kind = _ALIASES.get(e.kind, e.kind)
    if kind in ("TF", "GY"):
        return _expand_transformer(model, e, kind)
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
        value = _element_argument(model, e, kind, arg, local, n)
        if value is None:  # not ours to check: copied to the first component
            per_component[0].append(arg)
            continue
        law_name, entries = value
        for k, entry in enumerate(entries):
            own = {f"{names[k]}.{v}": ast.Name((v,), e.location) for v in _LOCALS[kind]}
            per_component[k].append(dataclasses.replace(arg, name=law_name, value=_replace_names(entry, own)))
    return [dataclasses.replace(e, name=nm, arguments=tuple(args), dimension=None)
            for nm, args in zip(names, per_component)]


def _element_argument(model: _Model, e, kind, arg, local, n):
    """(argument name, one scalar tree per component) of a multibond element's argument."""
    spec = KINDS[kind]
    if arg.name == "smooth":
        return arg.name, [arg.value] * n
    if arg.name not in spec.laws and arg.name != spec.initial:
        return None
    value = model.evaluate(arg.value, local)
    shorthand = _shorthand(kind, arg.name) if arg.name in spec.laws else None
    if shorthand is not None:
        if value.is_scalar:
            return arg.name, [value.items[0]] * n
        if (value.rows, value.cols) != (n, n):
            raise ModelError(f"{kind} '{e.name}' has dimension {n}; its {arg.name} must be a scalar or "
                             f"{n}x{n}, not {value.shape}", arg.location)
        law, var, inverse = shorthand
        x = local[var]
        value = model.solve(value, x, arg.location, arg.name) if inverse else _product(value, x, arg.location)
        return law, list(value.items)
    if value.is_scalar:
        return arg.name, [value.items[0]] * n
    if (value.rows, value.cols) != (n, 1):
        what = "initial value" if arg.name == spec.initial else "law"
        raise ModelError(f"{kind} '{e.name}' has dimension {n}; its {what} '{arg.name} = ...' is {value.shape}",
                         arg.location)
    return arg.name, list(value.items)


def _expand_transformer(model: _Model, e: ast.ElementDecl, kind: str) -> list[ast.ElementDecl]:
    """A TF or GY: a scalar one with its modulus made scalar (`ratio = -u[1]` of a vector u), a matrix
    one as a scalar TF/GY per non-zero entry joined by junctions (see the module's docstring)."""
    m = model.modulus(e)
    law = "ratio" if kind == "TF" else "modulus"
    if m.is_scalar:
        if m.items[0] is None:
            return [e]  # no modulus: reported by the next stage
        return [dataclasses.replace(e, arguments=tuple(dataclasses.replace(a, value=m.items[0])
                                                       if a.name in ("ratio", "modulus") else a
                                                       for a in e.arguments))]
    other = tuple(a for a in e.arguments if a.name not in ("ratio", "modulus"))
    diagonal = m.rows == m.cols and all(_is(m.at(i, j), 0) for i in range(m.rows) for j in range(m.cols) if i != j)
    out, entries = [], []
    for i in range(m.rows):
        for j in range(m.cols):
            if not _is(m.at(i, j), 0):
                name = f"{e.name}[{i + 1}]" if diagonal else f"{e.name}[{i + 1},{j + 1}]"
                out.append(ast.ElementDecl(e.kind, name, (ast.Argument(law, m.at(i, j), e.location),) + other,
                                           e.location, e.kind_location))
                entries.append((i, j, name))
    return out + _transformer_junctions(model, e, kind, m, entries)


def _transformer_junctions(model: _Model, e: ast.ElementDecl, kind: str, m: Value, entries) -> list:
    """The junctions and zero sources that join a matrix transformer's entries to its ports.
    Port 1: a 1-junction where several entries share an input component (e1 = M^T e2 sums there);
    port 2: a 0-junction (TF, f2 = M f1 sums) or a 1-junction (GY, e2 = M f1 sums).  A component no
    entry reaches has zero effort (port 1) or zero flow/effort (port 2)."""
    loc, zero = e.location, _number("0", e.location)
    nodes = model.transformer_nodes[e.name] = {"in": {}, "out": {}, "internal": []}
    out = []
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


# ---------------------------------------------------------------- bonds


def _expand_bond(model: _Model, b: ast.BondDecl) -> list[ast.BondDecl]:
    """A bond, or one per component between n-dimensional ports (to a matrix transformer's junctions)."""
    n_source = model.port_dimensions(b.source)[1]
    n_target = model.port_dimensions(b.target)[0]
    if n_source != n_target:
        raise ModelError(f"bond {b.source} -> {b.target} joins a port of dimension {n_source} ('{b.source}') "
                         f"to one of dimension {n_target} ('{b.target}')", b.location)
    nodes = model.transformer_nodes

    def end(name: str, k: int, side: str) -> str:
        if name in nodes:
            return nodes[name]["out" if side == "source" else "in"][k]
        return f"{name}[{k + 1}]" if model.element_dimension(name) > 1 else name

    if n_source == 1 and b.source not in nodes and b.target not in nodes:
        return [b]
    return [dataclasses.replace(b, source=end(b.source, k, "source"), target=end(b.target, k, "target"),
                                label=f"{b.label}[{k + 1}]" if b.label and n_source > 1 else b.label)
            for k in range(n_source)]


# ---------------------------------------------------------------- the stage


def expand_vectors(model: ast.ModelFile) -> ast.ModelFile:
    """The flat model with every vector declaration, multibond and matrix TF/GY made scalar."""
    if not _uses_vectors(model):
        return model
    names = _Model(model)
    errors = ErrorCollector()

    def each(expand, items, *args) -> list:
        out = []
        for item in items:
            try:
                out += expand(names, item, *args)
            except ModelError as exc:
                errors.diagnostics.extend(exc.diagnostics)
        return out

    each(_check_member, [s for s in model.signals if s.member is not None])  # (first: the cause of later errors)
    params = each(_expand_declaration, model.params, "param", "default")
    inputs = each(_scalar_input, model.inputs)
    elements = each(_expand_element, model.elements)
    bonds = each(_expand_bond, model.bonds)
    for nodes in names.transformer_nodes.values():
        for (source, target), loc in nodes["internal"]:
            bonds.append(ast.BondDecl(None, source, target, None, loc, loc, loc))
    outputs = each(_expand_declaration, model.outputs, "output", "value")
    signals = each(_expand_declaration, model.signals, "signal", "value")
    states = each(_expand_declaration, model.states, "state", "initial")
    ders = each(lambda m, _: _expand_ders(m), [None])
    errors.raise_if_any()
    return ast.ModelFile(model.path, model.version, tuple(params), tuple(elements), tuple(bonds),
                         tuple(outputs), signals=tuple(signals + names.extra_signals),
                         states=tuple(states), ders=tuple(ders), options=model.options, inputs=tuple(inputs))
