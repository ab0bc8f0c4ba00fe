"""What a loaded model library needs from the front end, small enough to cache next to it.

`ModelInfo` holds the names of the states, parameters and outputs, the parameter defaults, the
descriptions of the switching surfaces and Newton loops (for events and error messages), the
causality warnings and the Jacobian's sparsity pattern.  It is written as JSON when a model is
compiled, so that compiling it again loads the library without any symbolic work.

A default that is an expression of earlier parameters is stored as a small tree of our own
(`["+", a, b]`, `["p", 3]` for parameter 3, numbers, a few functions) and evaluated with `math`:
nothing in the cache is ever executed as Python.  A default outside that vocabulary makes the
model uncacheable (it is then compiled as usual).
"""
from __future__ import annotations

import json
import math
from dataclasses import MISSING, asdict, dataclass

import sympy as sp

from .build import LibraryShape, is_cache_key
from .sequence import NewtonSolve

_FUNCTIONS = {sp.sin: math.sin, sp.cos: math.cos, sp.tan: math.tan, sp.asin: math.asin, sp.acos: math.acos,
              sp.atan: math.atan, sp.atan2: math.atan2, sp.sinh: math.sinh, sp.cosh: math.cosh,
              sp.tanh: math.tanh, sp.exp: math.exp, sp.log: math.log, sp.Abs: abs, sp.Min: min, sp.Max: max}
_BY_NAME = {f.__name__: g for f, g in _FUNCTIONS.items()}


class Unsupported(Exception):
    pass


def encode(expr: sp.Expr, index: dict) -> object:
    """A parameter default as a JSON tree over the parameters' positions."""
    if not expr.free_symbols:
        value = float(expr)
        if not math.isfinite(value):
            raise Unsupported(str(expr))
        return value
    if expr.is_Symbol:
        return ["p", index[expr]]
    if isinstance(expr, sp.Add):
        return ["+", *[encode(a, index) for a in expr.args]]
    if isinstance(expr, sp.Mul):
        return ["*", *[encode(a, index) for a in expr.args]]
    if isinstance(expr, sp.Pow):
        return ["^", encode(expr.base, index), encode(expr.exp, index)]
    if expr.func in _FUNCTIONS:
        return [expr.func.__name__, *[encode(a, index) for a in expr.args]]
    raise Unsupported(type(expr).__name__)


def evaluate(tree, values) -> float:
    if isinstance(tree, (int, float)):
        return float(tree)
    op, *args = tree
    if op == "p":
        return float(values[args[0]])
    items = [evaluate(a, values) for a in args]
    if op == "+":
        return math.fsum(items)
    if op == "*":
        return math.prod(items)
    if op == "^":
        return items[0] ** items[1]
    return float(_BY_NAME[op](*items))


@dataclass(frozen=True)
class ModelInfo:
    library_key: str
    state_names: tuple
    parameter_names: tuple
    output_names: tuple
    defaults: tuple  # a number, or [tree, [indices of the parameters it reads]]
    surfaces: tuple  # descriptions, by index
    newton_loops: tuple  # where each Newton loop is, by index
    warnings: tuple  # formatted causality warnings
    jacobian_rows: tuple
    jacobian_cols: tuple
    cacheable: bool = True

    @classmethod
    def of(cls, front, library_key: str) -> "ModelInfo":
        eq = front.equations
        index = {p.symbol: i for i, p in enumerate(eq.parameters)}
        defaults, cacheable = [], True
        for p in eq.parameters:
            try:
                tree = encode(p.default, index)
            except Unsupported:
                tree, cacheable = 0.0, False
            used = sorted({index[s] for s in p.default.free_symbols if s in index})
            defaults.append(tree if isinstance(tree, float) else [tree, used])
        newton = [a.origin.split("; ")[0] for a in eq.assignments if isinstance(a, NewtonSolve)]
        return cls(library_key, eq.state_names, eq.parameter_names, eq.output_names, tuple(defaults),
                   tuple(s.describe() for s in eq.surfaces), tuple(newton),
                   tuple(d.format() for d in front.causal.warnings),
                   tuple(r for r, _, _ in eq.jacobian.entries), tuple(c for _, c, _ in eq.jacobian.entries),
                   cacheable)

    def default_functions(self) -> list:
        """The defaults in the form `Simulator` takes: numbers, or (function, indices)."""
        out = []
        for d in self.defaults:
            if isinstance(d, (int, float)):
                out.append(float(d))
            else:
                tree, used = d
                out.append((lambda *values, tree=tree, used=tuple(used):
                            evaluate(tree, dict(zip(used, values))), list(used)))
        return out

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> "ModelInfo":
        data = json.loads(text)
        tuples = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**tuples)


# --------------------------------------------------------------------------- checking a cached ModelInfo
# A ModelInfo read back from the cache sizes the arrays handed to C and chooses the library to
# load, so a damaged or edited file must not reach `Model`: it is checked against the schema of
# what `ModelInfo.of` writes, then against the library's own descriptor.

MAX_INFO_BYTES = 64 << 20  # the 3-D finger's is well under 1 MB
# Operand counts of the tree's operators where they are fixed; any other operator the evaluator
# knows (`_BY_NAME`, read at check time) takes one or more.
_OPERANDS = {"p": (1, 1), "^": (2, 2), "atan2": (2, 2),
             **{name: (1, 1) for name in ("sin", "cos", "tan", "asin", "acos", "atan", "sinh", "cosh", "tanh",
                                          "exp", "log", "Abs")}}
_N_ARY = {"+", "*"}


class InvalidModelInfo(ValueError):
    """A cached ModelInfo that is not one `ModelInfo.of` writes; the message is the first fault."""


def validated_info(text: str) -> ModelInfo:
    """`ModelInfo.from_json` for a file read from the cache, raising InvalidModelInfo unless every
    field has its type, the lists their lengths, the defaults the tree format (reading only earlier
    parameters, through operators the evaluator knows) and `library_key` is a cache key."""
    try:
        data = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise InvalidModelInfo(f"it is not JSON ({str(exc)[:80]})") from None
    if not isinstance(data, dict):
        raise InvalidModelInfo("it is not a JSON object")
    fields = ModelInfo.__dataclass_fields__
    unknown = sorted(set(data) - set(fields))
    missing = [name for name, f in fields.items()
               if name not in data and f.default is MISSING and f.default_factory is MISSING]
    if unknown or missing:
        raise InvalidModelInfo(f"unknown fields {unknown}" if unknown else f"missing fields {missing}")
    if not is_cache_key(data["library_key"]):
        raise InvalidModelInfo(f"library_key {str(data['library_key'])[:80]!r} is not 64 lowercase hex digits")
    for name in ("state_names", "parameter_names", "output_names"):
        _check_strings(data, name, unique=True)
    for name in ("surfaces", "newton_loops", "warnings"):
        _check_strings(data, name, unique=False)
    if data.get("cacheable", True) is not True:
        raise InvalidModelInfo("it is marked as not cacheable")
    _check_jacobian_lists(data)
    _check_defaults(data["defaults"], len(data["parameter_names"]))
    return ModelInfo(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})  # as from_json


def check_against_library(info: ModelInfo, shape: LibraryShape) -> None:
    """Raise InvalidModelInfo unless `info` has the sizes and Jacobian pattern of its library."""
    for what, listed, built in (("states", len(info.state_names), shape.n_states),
                                ("parameters", len(info.parameter_names), shape.n_params),
                                ("outputs", len(info.output_names), shape.n_outputs),
                                ("switching surfaces", len(info.surfaces), shape.n_modes),
                                ("Jacobian entries", len(info.jacobian_rows), len(shape.jacobian_rows))):
        if listed != built:
            raise InvalidModelInfo(f"it lists {listed} {what}, its library has {built}")
    if (tuple(info.jacobian_rows), tuple(info.jacobian_cols)) != (shape.jacobian_rows, shape.jacobian_cols):
        raise InvalidModelInfo("its Jacobian pattern differs from its library's")


def _is_number(value) -> bool:
    return (type(value) is float or type(value) is int) and math.isfinite(value)


def _are_indices(items, end: int) -> bool:
    """Whether `items` is a list of ints in 0..end-1 (bool is no int here)."""
    return isinstance(items, list) and (not items or ({type(i) for i in items} == {int}
                                                      and min(items) >= 0 and max(items) < end))


def _check_strings(data: dict, name: str, unique: bool) -> None:
    items = data[name]
    if not isinstance(items, list) or not {type(s) for s in items} <= {str}:
        raise InvalidModelInfo(f"{name} is not a list of strings")
    if unique and len(set(items)) != len(items):
        raise InvalidModelInfo(f"{name} has a name twice")


def _check_jacobian_lists(data: dict) -> None:
    rows, cols, n = data["jacobian_rows"], data["jacobian_cols"], len(data["state_names"])
    for name, items in (("jacobian_rows", rows), ("jacobian_cols", cols)):
        if not _are_indices(items, n):
            raise InvalidModelInfo(f"{name} is not a list of state indices (0..{n - 1})")
    if len(rows) != len(cols):
        raise InvalidModelInfo(f"jacobian_rows has {len(rows)} entries, jacobian_cols {len(cols)}")


def _check_defaults(defaults, n_params: int) -> None:
    """Each default is a finite number or [tree, [indices it reads]], the indices ascending and
    below its own (a default reads only earlier parameters); the tree reads only those."""
    if not isinstance(defaults, list) or len(defaults) != n_params:
        raise InvalidModelInfo(f"defaults is not a list of {n_params} entries, one per parameter")
    operators = _N_ARY | set(_OPERANDS) | set(_BY_NAME)
    for i, d in enumerate(defaults):
        if _is_number(d):
            continue
        if not (isinstance(d, list) and len(d) == 2 and _are_indices(d[1], i)
                and all(a < b for a, b in zip(d[1], d[1][1:]))):
            raise InvalidModelInfo(f"the default of parameter {i} is neither a number nor [tree, "
                                   "[earlier parameters it reads]]")
        fault = _tree_fault(d[0], set(d[1]), operators)
        if fault:
            raise InvalidModelInfo(f"the default of parameter {i}: {fault}")


def _tree_fault(tree, readable: set, operators: set) -> str | None:
    """What is wrong with a default's tree (walked without recursion), or None."""
    pending = [tree]
    while pending:
        node = pending.pop()
        if type(node) is list and node and type(node[0]) is str:
            op = node[0]
            if op not in operators:
                return f"{op[:40]!r} is not an operator of default trees"
            low, high = _OPERANDS.get(op, (1, None))
            if not low <= len(node) - 1 <= (high or len(node)):
                return f"{op!r} has {len(node) - 1} operands"
            if op == "p":
                if type(node[1]) is not int or node[1] not in readable:
                    return f"{json.dumps(node)[:60]} reads a parameter it does not list"
            else:
                pending.extend(node[1:])
        elif not _is_number(node):
            return f"{json.dumps(node)[:60]} is not a number or [operator, operands...]"
    return None
