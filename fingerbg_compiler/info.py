"""What a loaded model library needs from the front end, small enough to cache next to it.

`ModelInfo` holds the names of the states, parameters and outputs, the parameter defaults, the
descriptions of the switching surfaces and Newton loops (for events and error messages), the
causality warnings and the Jacobian's sparsity pattern.  It is written as JSON when a model is
compiled, so that compiling it again loads the library without any symbolic work.

A default that is an expression of earlier parameters is stored as a small tree of our own and
evaluated with `math`: nothing in the cache is ever executed as Python.  The tree carries every
function of the language (`expressions.FUNCTIONS`) and every condition `if` can take:

    3.5                         a number            ["p", 3]            parameter 3
    ["+", a, ...]  ["*", a, ...]  ["^", a, b]       ["sin", a]  ["atan2", a, b]  ["Max", a, ...]
    ["piecewise", cond, value, cond, value, ...]    the first value whose condition holds
    ["<", a, b] (also <=, >, >=, ==, !=)  ["and", c, ...]  ["or", c, ...]  ["not", c]  true  false

A default outside that vocabulary (sympy rewrote it into something else) is not replaced by a
placeholder: the model is then not cached, and the default is evaluated from its expression.
"""
from __future__ import annotations

import json
import math
import operator
from dataclasses import MISSING, dataclass, fields

import sympy as sp

from .build import LibraryShape, is_cache_key
from .sequence import NewtonSolve


def _sign(x: float) -> float:
    return 0.0 if x == 0 else math.copysign(1.0, x)


# sympy class -> (name in the tree, how `math` evaluates it)
_FUNCTIONS = {
    sp.sin: ("sin", math.sin), sp.cos: ("cos", math.cos), sp.tan: ("tan", math.tan),
    sp.asin: ("asin", math.asin), sp.acos: ("acos", math.acos), sp.atan: ("atan", math.atan),
    sp.atan2: ("atan2", math.atan2), sp.sinh: ("sinh", math.sinh), sp.cosh: ("cosh", math.cosh),
    sp.tanh: ("tanh", math.tanh), sp.asinh: ("asinh", math.asinh), sp.acosh: ("acosh", math.acosh),
    sp.atanh: ("atanh", math.atanh), sp.exp: ("exp", math.exp), sp.log: ("log", math.log),
    sp.Abs: ("Abs", abs), sp.sign: ("sign", _sign), sp.Min: ("Min", min), sp.Max: ("Max", max),
}
_BY_NAME = {name: function for name, function in _FUNCTIONS.values()}
_RELATIONS = {sp.Lt: ("<", operator.lt), sp.Le: ("<=", operator.le), sp.Gt: (">", operator.gt),
              sp.Ge: (">=", operator.ge), sp.Eq: ("==", operator.eq), sp.Ne: ("!=", operator.ne)}
_COMPARE = {name: compare for name, compare in _RELATIONS.values()}
_LOGIC = {sp.And: "and", sp.Or: "or", sp.Not: "not"}


class Unsupported(Exception):
    pass


def encode(expr: sp.Basic, index: dict) -> object:
    """A parameter default (or a condition in one) as a JSON tree over the parameters' positions."""
    if expr is sp.true or expr is sp.false:
        return bool(expr)
    if isinstance(expr, sp.Piecewise):
        return ["piecewise", *[item for value, condition in expr.args
                               for item in (encode(condition, index), encode(value, index))]]
    if expr.func in _RELATIONS:
        return [_RELATIONS[expr.func][0], encode(expr.lhs, index), encode(expr.rhs, index)]
    if expr.func in _LOGIC:
        return [_LOGIC[expr.func], *[encode(a, index) for a in expr.args]]
    if not expr.free_symbols:
        try:
            value = float(expr)
        except TypeError:  # complex
            raise Unsupported(str(expr)) from None
        if not math.isfinite(value):
            raise Unsupported(str(expr))
        return value
    if expr.is_Symbol:
        if expr not in index:
            raise Unsupported(f"the default reads {expr}, which is not a parameter")
        return ["p", index[expr]]
    if isinstance(expr, sp.Add):
        return ["+", *[encode(a, index) for a in expr.args]]
    if isinstance(expr, sp.Mul):
        return ["*", *[encode(a, index) for a in expr.args]]
    if isinstance(expr, sp.Pow):
        return ["^", encode(expr.base, index), encode(expr.exp, index)]
    if expr.func in _FUNCTIONS:
        return [_FUNCTIONS[expr.func][0], *[encode(a, index) for a in expr.args]]
    raise Unsupported(type(expr).__name__)


def evaluate(tree, values):
    """The value of a tree (a float, or a bool for a condition); `values[i]` is parameter i.
    Only the branch of a piecewise that is taken is evaluated, as in C: if(a > 0, sqrt(a), 0)."""
    if isinstance(tree, bool):
        return tree
    if isinstance(tree, (int, float)):
        return float(tree)
    op, *args = tree
    if op == "p":
        return float(values[args[0]])
    if op == "piecewise":
        for condition, value in zip(args[::2], args[1::2]):
            if evaluate(condition, values):
                return evaluate(value, values)
        return math.nan  # no condition holds (sympy's Piecewise is undefined there, C gives NaN)
    if op == "and":
        return all(evaluate(a, values) for a in args)
    if op == "or":
        return any(evaluate(a, values) for a in args)
    if op == "not":
        return not evaluate(args[0], values)
    items = [evaluate(a, values) for a in args]
    for item in items:
        if isinstance(item, complex):  # (-2.0) ** 0.5: not a real number, which Simulator reports
            return item
    if op in _COMPARE:
        return _COMPARE[op](items[0], items[1])
    if op == "+":
        return math.fsum(items)
    if op == "*":
        return math.prod(items)
    if op == "^":
        return items[0] ** items[1]
    return float(_BY_NAME[op](*items))


# d f(a)/da for the functions of one argument, for `slope`
_SLOPES = {
    "sin": math.cos, "cos": lambda a: -math.sin(a), "tan": lambda a: 1 + math.tan(a) ** 2,
    "asin": lambda a: 1 / math.sqrt(1 - a * a), "acos": lambda a: -1 / math.sqrt(1 - a * a),
    "atan": lambda a: 1 / (1 + a * a), "sinh": math.cosh, "cosh": math.sinh, "tanh": lambda a: 1 - math.tanh(a) ** 2,
    "asinh": lambda a: 1 / math.sqrt(a * a + 1), "acosh": lambda a: 1 / math.sqrt(a * a - 1),
    "atanh": lambda a: 1 / (1 - a * a), "exp": math.exp, "log": lambda a: 1 / a, "Abs": _sign,
    "sign": lambda a: 0.0,
}


def slope(tree, values, tangent) -> tuple[float, float]:
    """The value of a default's tree and its derivative along `tangent` (`tangent[i]`: d parameter
    i / d theta, 0 where absent), by forward differentiation of the tree (exact, as the tree is).
    A piecewise takes its branch's slope; Min and Max the slope of the argument they pick."""
    if isinstance(tree, (int, float)) and not isinstance(tree, bool):
        return float(tree), 0.0
    op, *args = tree
    if op == "p":
        return float(values[args[0]]), float(tangent.get(args[0], 0.0))
    if op == "piecewise":
        for condition, value in zip(args[::2], args[1::2]):
            if evaluate(condition, values):
                return slope(value, values, tangent)
        return math.nan, math.nan
    items = [slope(a, values, tangent) for a in args]
    if op == "+":
        return math.fsum(v for v, _ in items), math.fsum(d for _, d in items)
    if op == "*":
        value, derivative = 1.0, 0.0
        for v, d in items:
            value, derivative = value * v, derivative * v + value * d
        return value, derivative
    if op == "^":
        (a, da), (b, db) = items
        value = a ** b
        return value, (b * a ** (b - 1) * da if da else 0.0) + (value * math.log(a) * db if db else 0.0)
    if op == "atan2":
        (y, dy), (x, dx) = items
        return math.atan2(y, x), (x * dy - y * dx) / (x * x + y * y)
    if op in ("Min", "Max"):
        pick = (min if op == "Min" else max)(items, key=lambda item: item[0])
        return pick
    (a, da), = items
    return float(_BY_NAME[op](a)), (_SLOPES[op](a) * da if da else 0.0)


_ARITY = {"+": (1, None), "*": (1, None), "^": (2, 2), "piecewise": (2, None), "and": (1, None),
          "or": (1, None), "not": (1, 1), "atan2": (2, 2), "Min": (1, None), "Max": (1, None),
          **{name: (2, 2) for name in _COMPARE},
          **{name: (1, 1) for name in _BY_NAME if name not in ("atan2", "Min", "Max")}}


def check_tree(tree, readable) -> None:
    """Raise ValueError unless `tree` is a well-formed default reading only the parameters in
    `readable` (a cached file could be damaged or foreign: it is then compiled again)."""
    if isinstance(tree, (bool, int, float)):
        return
    if not isinstance(tree, list) or not tree or not isinstance(tree[0], str):
        raise ValueError(f"malformed default {tree!r}")
    op, *args = tree
    if op == "p":
        if len(args) != 1 or type(args[0]) is not int or args[0] not in readable:
            raise ValueError(f"malformed parameter reference {tree!r}")
        return
    if op not in _ARITY:
        raise ValueError(f"unknown operation {op!r} in a default")
    low, high = _ARITY[op]
    if len(args) < low or (high is not None and len(args) > high) or (op == "piecewise" and len(args) % 2):
        raise ValueError(f"wrong number of arguments in {tree!r}")
    for a in args:
        check_tree(a, readable)


def _lambdified(expr: sp.Expr, symbols: list, used: list):
    """A default sympy rewrote outside the tree's vocabulary, as a function of the parameters it
    reads.  They are renamed first: a parameter called `sqrt` or `exp` would otherwise shadow the
    function of that name in the generated code."""
    args = [sp.Symbol(f"p_{j}", real=True) for j in used]
    return sp.lambdify(args, expr.xreplace(dict(zip((symbols[j] for j in used), args))), modules="math")


def encoded_defaults(equations) -> list:
    """Each parameter's default, then each input's (which reads parameters only): a number, [tree, [indices of the parameters it reads]], or, for
    a default outside the tree's vocabulary, (function, indices) evaluating its expression."""
    symbols = [p.symbol for p in equations.parameters]
    return [_encoded(p.default, symbols) if p.default.free_symbols else float(p.default)
            for p in equations.parameters + equations.inputs]


def encoded_widths(equations) -> list:
    """[description, entry] for each smoothing width that reads parameters, the entry encoded as a
    default is (see encoded_defaults)."""
    symbols = [p.symbol for p in equations.parameters]
    return [[what, _encoded(width, symbols)] for what, width in equations.widths]


def _encoded(expr: sp.Expr, symbols: list):
    """[tree, [indices of the parameters it reads]], or (function, indices) outside the tree's vocabulary."""
    index = {s: j for j, s in enumerate(symbols)}
    used = sorted(index[s] for s in expr.free_symbols if s in index)
    try:
        return [encode(expr, index), used]
    except Unsupported:
        return (_lambdified(expr, symbols, used), used)


def simulator_defaults(entries) -> list:
    """Entries of `encoded_defaults` in the form `Simulator` takes: numbers, or (function, indices)."""
    out = []
    for d in entries:
        if isinstance(d, (int, float)):
            out.append(float(d))
        elif isinstance(d, tuple):
            out.append(d)
        else:
            tree, used = d
            used = tuple(used)
            out.append((lambda *values, tree=tree, used=used: evaluate(tree, dict(zip(used, values))), list(used)))
    return out


def default_functions(equations) -> list:
    """The parameter defaults of `equations` in the form `Simulator` takes."""
    return simulator_defaults(encoded_defaults(equations))


def width_functions(entries) -> list:
    """Entries of `encoded_widths` in the form `Simulator` takes: (description, (function, indices))."""
    return [(what, f) for (what, _), f in zip(entries, simulator_defaults([e for _, e in entries]))]


@dataclass(frozen=True)
class ModelInfo:
    library_key: str
    state_names: tuple
    parameter_names: tuple
    output_names: tuple
    defaults: tuple  # a number, or [tree, [indices of the parameters it reads]] (see encoded_defaults)
    surfaces: tuple  # descriptions, by index
    newton_loops: tuple  # where each Newton loop is, by index
    warnings: tuple  # formatted causality warnings
    jacobian_rows: tuple
    jacobian_cols: tuple
    cacheable: bool = True
    # Checked at every output time: [name, "constant" | "condition", index of its value among the
    # outputs, index of its tolerance (constant) or -1, "file:line"].
    invariants: tuple = ()
    # Smoothing widths that read parameters: [description, [tree, [indices]]] (see encoded_widths).
    widths: tuple = ()
    # Top-level inputs, in the order of their slots after the parameters (their defaults follow the
    # parameters' in `defaults`).
    input_names: tuple = ()
    # The unit of each state, parameter and output as the model file gives it, "" for none (see
    # model_units: the energy variables of primitive elements have none).
    state_units: tuple = ()
    parameter_units: tuple = ()
    output_units: tuple = ()

    @classmethod
    def of(cls, front, library_key: str) -> "ModelInfo":
        eq = front.equations
        defaults, widths = encoded_defaults(eq), encoded_widths(eq)
        # a function cannot be written
        cacheable = not any(isinstance(d, tuple) for d in defaults + [e for _, e in widths])
        newton = [a.origin.split("; ")[0] for a in eq.assignments if isinstance(a, NewtonSolve)]
        return cls(library_key, eq.state_names, eq.parameter_names, eq.output_names, tuple(defaults),
                   tuple(s.describe() for s in eq.surfaces), tuple(newton),
                   tuple(d.format() for d in front.causal.warnings),
                   tuple(r for r, _, _ in eq.jacobian.entries), tuple(c for _, c, _ in eq.jacobian.entries),
                   cacheable, invariant_table(front.invariants, eq.output_names), tuple(widths), eq.input_names,
                   *model_units(front))

    def units(self) -> dict:
        """{name: unit} of the states, parameters and outputs that have one."""
        return {name: unit for names, units in ((self.state_names, self.state_units),
                                                (self.parameter_names, self.parameter_units),
                                                (self.output_names, self.output_units))
                for name, unit in zip(names, units) if unit}

    def default_functions(self) -> list:
        """The defaults in the form `Simulator` takes: numbers, or (function, indices)."""
        return simulator_defaults(self.defaults)

    def width_functions(self) -> list:
        return width_functions(self.widths)

    def to_json(self) -> str:
        if not self.cacheable:
            raise ValueError("a model with a default outside the tree's vocabulary is not cached")
        # (fields() and not asdict(): the fields are plain JSON data already, and asdict's deep copy
        # of the trees took 60 ms for the planar finger, paid by every pickle of a model)
        return json.dumps({f.name: getattr(self, f.name) for f in fields(self)})

    @classmethod
    def from_json(cls, text: str) -> "ModelInfo":
        data = json.loads(text)
        tuples = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        info = cls(**tuples)
        for d in info.defaults:
            if isinstance(d, bool) or not isinstance(d, (int, float, list)):
                raise ValueError(f"malformed default {d!r}")
            if isinstance(d, list):
                if len(d) != 2 or not isinstance(d[1], list) or any(type(j) is not int for j in d[1]):
                    raise ValueError(f"malformed default {d!r}")
                check_tree(d[0], set(d[1]))
        return info


# --------------------------------------------------------------------------- checking a cached ModelInfo
# A ModelInfo read back from the cache sizes the arrays handed to C and chooses the library to
# load, so a damaged or edited file must not reach `Model`: it is checked against the schema of
# what `ModelInfo.of` writes, then against the library's own descriptor.

MAX_INFO_BYTES = 64 << 20  # the 3-D finger's is well under 1 MB


class InvalidModelInfo(ValueError):
    """A cached ModelInfo that is not one `ModelInfo.of` writes; the message is the first fault."""


def validated_info(text: str) -> ModelInfo:
    """`ModelInfo.from_json` for a file read from the cache, raising InvalidModelInfo unless every
    field has its type, the lists their lengths, the defaults the tree format (reading only earlier
    parameters, through the operators of `_ARITY`) and `library_key` is a cache key.  Unlike
    `from_json` it walks the trees without recursion and names the fault for the warning."""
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
    data.setdefault("input_names", [])
    for name in ("state_names", "parameter_names", "output_names", "input_names"):
        _check_strings(data, name, unique=True)
    for name in ("surfaces", "newton_loops", "warnings"):
        _check_strings(data, name, unique=False)
    for kind in ("state", "parameter", "output"):
        _check_units(data, kind)
    if data.get("cacheable", True) is not True:
        raise InvalidModelInfo("it is marked as not cacheable")
    _check_jacobian_lists(data)
    _check_invariants(data.get("invariants", []), len(data["output_names"]))
    _check_defaults(data["defaults"], len(data["parameter_names"]) + len(data["input_names"]))
    _check_widths(data.get("widths", []), len(data["parameter_names"]))
    return ModelInfo(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})  # as from_json


def model_units(front) -> tuple[tuple, tuple, tuple]:
    """The units of the states, parameters and outputs ("" for none), as the model file gives them:
    a parameter's and an auxiliary state's `[unit]`, an output's own or that of the name it is
    (bondgraph.output_unit).  The q and p of a primitive element (C, I, ...) get none: an
    element's parameter units do not fix them, because the bond graph's efforts and flows carry
    no domain (k [N/m] makes q a length only if the effort is a force); `output x = spring.q [m]`
    gives the value a unit."""
    eq, graph = front.equations, front.causal.graph
    aux = {a.name: a.unit for a in graph.aux_states}
    outputs = {o.name: o.unit for o in graph.outputs}
    return (tuple((aux.get(s.element) or "") if s.kind == "aux" else "" for s in eq.states),
            tuple(p.unit or "" for p in eq.parameters),
            tuple(outputs.get(name) or "" for name in eq.output_names))


def invariant_table(invariants, output_names) -> tuple:
    """ModelInfo.invariants from the model's declarations (elaborate.py made their outputs)."""
    from .elaborate import invariant_kind

    index = {name: k for k, name in enumerate(output_names)}
    table = []
    for inv in invariants:
        kind = invariant_kind(inv.value)
        tol = index[inv.name + ".tol"] if kind == "constant" else -1
        table.append([inv.name, kind, index[inv.name], tol, f"{inv.location.file}:{inv.location.line}"])
    return tuple(table)


def _check_invariants(table, n_outputs: int) -> None:
    if not isinstance(table, list):
        raise InvalidModelInfo("invariants is not a list")
    for row in table:
        ok = (isinstance(row, list) and len(row) == 5 and isinstance(row[0], str) and row[1] in ("constant", "condition")
              and all(type(k) is int for k in row[2:4]) and 0 <= row[2] < n_outputs
              and (-1 if row[1] == "condition" else 0) <= row[3] < n_outputs and isinstance(row[4], str))
        if not ok:
            raise InvalidModelInfo(f"malformed invariant {str(row)[:80]}")


def check_against_library(info: ModelInfo, shape: LibraryShape) -> None:
    """Raise InvalidModelInfo unless `info` has the sizes and Jacobian pattern of its library."""
    for what, listed, built in (("states", len(info.state_names), shape.n_states),
                                ("parameters and inputs", len(info.parameter_names) + len(info.input_names),
                                 shape.n_params),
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


def _check_units(data: dict, kind: str) -> None:
    """One unit per name, each "" or the text a model file may give (syntax.unit_fault): a unit
    read from the cache goes into plots, HTML and netCDF attributes like one read from a model."""
    from .syntax import unit_fault

    if f"{kind}_units" not in data:  # (written before units were kept: none)
        return
    units, names = data[f"{kind}_units"], data[f"{kind}_names"]
    if not isinstance(units, list) or len(units) != len(names) or not {type(u) for u in units} <= {str}:
        raise InvalidModelInfo(f"{kind}_units is not a list of {len(names)} strings, one per {kind}")
    for name, unit in zip(names, units):
        fault = unit_fault(unit)
        if fault:
            raise InvalidModelInfo(f"the unit of {kind} {name[:60]!r} {fault}")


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
    for i, d in enumerate(defaults):
        if _is_number(d):
            continue
        if not (isinstance(d, list) and len(d) == 2 and _are_indices(d[1], i)
                and all(a < b for a, b in zip(d[1], d[1][1:]))):
            raise InvalidModelInfo(f"the default of parameter {i} is neither a number nor [tree, "
                                   "[earlier parameters it reads]]")
        fault = _tree_fault(d[0], set(d[1]))
        if fault:
            raise InvalidModelInfo(f"the default of parameter {i}: {fault}")


def _check_widths(widths, n_params: int) -> None:
    """Each width is [description, [tree, [parameters it reads]]]."""
    if not isinstance(widths, list):
        raise InvalidModelInfo("widths is not a list")
    for k, w in enumerate(widths):
        if not (isinstance(w, list) and len(w) == 2 and isinstance(w[0], str) and isinstance(w[1], list)
                and len(w[1]) == 2 and _are_indices(w[1][1], n_params)):
            raise InvalidModelInfo(f"smoothing width {k} is not [description, [tree, [parameters it reads]]]")
        fault = _tree_fault(w[1][0], set(w[1][1]))
        if fault:
            raise InvalidModelInfo(f"smoothing width {k}: {fault}")


def _tree_fault(tree, readable: set) -> str | None:
    """What is wrong with a default's tree, or None: the rules of `check_tree`, walked without
    recursion (a file can nest deeper than Python's stack)."""
    pending = [tree]
    while pending:
        node = pending.pop()
        if type(node) is list and node and type(node[0]) is str:
            op, n_args = node[0], len(node) - 1
            if op == "p":
                if n_args != 1 or type(node[1]) is not int or node[1] not in readable:
                    return f"{json.dumps(node)[:60]} reads a parameter it does not list"
                continue
            if op not in _ARITY:
                return f"{op[:40]!r} is not an operator of default trees"
            low, high = _ARITY[op]
            if n_args < low or (high is not None and n_args > high) or (op == "piecewise" and n_args % 2):
                return f"{op!r} has {n_args} operands"
            pending.extend(node[1:])
        elif not (_is_number(node) or type(node) is bool):  # true, false: conditions
            return f"{json.dumps(node)[:60]} is not a number or [operator, operands...]"
    return None
