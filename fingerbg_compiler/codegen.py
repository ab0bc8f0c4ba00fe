"""Stage 5: state equations -> C source.

The C text comes from the Jinja2 templates in `templates/`; this module only
decides C names and prints sympy expressions.  Every C identifier is
generated (x[i], p[i], v<n>); names from the model appear only inside
comments, and comments are sanitised so no text can end them early.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache
from itertools import groupby

import jinja2
import sympy as sp
from sympy.printing.c import C99CodePrinter
from sympy.printing.precedence import precedence

from . import __version__, sparselu
from .bondgraph import Parameter
from .equations import StateEquations
from .errors import BuildError
from .resources import resource_dir
from .sensitivity import SensitivityMatrices, derive_sensitivity_matrices, parameter_slots
from .sequence import LinearSolve, NewtonSolve, as_expr, reads
from .switching import mode_symbol
from .timescales import surface_timescales


@dataclass(frozen=True)
class CSource:
    """The generated translation unit of one model, its cffi declarations and its C API header."""

    code: str
    cdef: str
    n_states: int
    n_params: int  # the parameters and the inputs after them (the vector the generated functions read)
    n_outputs: int
    header: str = ""  # the model's header for programs using its C API (templates/model.h.j2)


_ATOM, _FUNC, _POW, _MUL, _ADD = 1000, 70, 60, 50, 40  # sympy's PRECEDENCE values (sympy.printing.precedence)
_UNARY_MINUS = 0.5 * (_POW + _MUL)  # what CodePrinter._print_Mul parenthesizes a negated single factor at


class _Printer(C99CodePrinter):
    """C99 printer whose symbols are looked up in a table of generated C names.

    Symbols, numbers, sums, products and powers -- nearly every node of the generated programs --
    are printed by methods of its own that give exactly the text of sympy's C99CodePrinter but skip
    its generic machinery, which was most of the C generation time (chain N = 8: 30 s of 42 s
    under cProfile): the method lookup along each node's class hierarchy, `precedence` (again
    along the class hierarchy, and for a product `could_extract_minus_sign`, which builds the
    negated product), and the rebuilt products and powers `_print_Mul` prints its factors from.
    Any other node, and any case these methods do not mirror, goes to sympy's own method."""

    def __init__(self, names: dict[sp.Symbol, str]) -> None:
        # order="none": terms in sympy's own (deterministic) argument order; sorting them for
        # display took half of the C generation time on the finger models.
        super().__init__({"order": "none"})
        self.names = names
        self._floats: dict = {}  # (mpf, precision) -> its C text: sympy's evalf and str per Float are slow

    def doprint(self, expr, assign_to=None):
        """CodePrinter.doprint without what these expressions never need and every call paid for
        (a third of the C generation time): sympify, and a rebuild of the tree for
        UnevaluatedExpr, which the compiler never makes.  Anything else goes the long way, and so
        does an expression the printer marks as not translatable or needing a declared constant."""
        if assign_to is not None or not isinstance(expr, sp.Basic):
            return super().doprint(expr, assign_to)
        self._not_supported = set()
        self._number_symbols = set()
        text = self._print(expr)
        if self._not_supported or self._number_symbols:
            return super().doprint(expr, assign_to)
        if "\n" not in text:  # what indent_code makes of one line
            return text.lstrip(" \t")
        return "\n".join(self._format_code(text.splitlines()))

    def _print(self, expr, **kwargs):
        method = _FAST_PRINT.get(type(expr))
        if method is None or kwargs:
            return super()._print(expr, **kwargs)
        return method(self, expr)

    def parenthesize(self, item, level, strict=False):
        p = _precedence(item)
        if p < level or (not strict and p <= level):
            return "(" + self._print(item) + ")"
        return self._print(item)

    def _print_Add(self, expr, order=None):
        """A sum of plain terms (a junction's efforts or flows, +-b12.e) in the order the bonds were
        made, not in sympy's, which compares names as text (b1044 before b516): so a model that adds
        or removes bonds elsewhere (a point port's junction) sums each junction in the same order
        and gets the same rounding.  Other sums keep sympy's argument order.  The text is that of
        StrPrinter._print_Add."""
        if order is not None:
            return super()._print_Add(expr, order)
        terms = expr.args
        keys = [_plain_term_key(term) for term in terms]
        if None not in keys:
            terms = [term for _, term in sorted(zip(keys, terms), key=lambda pair: pair[0])]
        parts = []
        for term in terms:
            text = self._print(term)
            if text.startswith("-") and not term.is_Add:
                sign, text = "-", text[1:]
            else:
                sign = "+"
            parts += [sign, "(" + text + ")" if term.is_Add or _precedence(term) < _ADD else text]
        return ("" if parts[0] == "+" else parts[0]) + " ".join(parts[1:])

    def _print_Symbol(self, expr):
        try:
            return self.names[expr]
        except KeyError:
            raise BuildError(f"internal error: no C name for symbol {expr.name!r}") from None

    def _print_Float(self, expr):
        key = (expr._mpf_, expr._prec)
        text = self._floats.get(key)
        if text is None:
            text = self._floats[key] = super()._print_Float(expr)
        return text

    def _print_Pow(self, expr):
        base, exp = expr.args
        if expr in self.math_macros:
            return super()._print_Pow(expr)
        return self._power(base, exp) or super()._print_Pow(expr)

    def _power(self, base, exp) -> str | None:
        """base**exp for an integer exponent 2..4 or -4..-2 (products: exact and cheaper than
        pow()), and for -1 as C99CodePrinter writes it; None for other exponents."""
        if not exp.is_Integer:
            return None
        k = int(exp)
        if 2 <= k <= 4:
            b = self.parenthesize(base, 100)
            return "(" + "*".join([b] * k) + ")"
        if -4 <= k <= -2:
            b = self.parenthesize(base, 100)
            return "(1.0/(" + "*".join([b] * -k) + "))"
        if k == -1:
            return "1.0/" + self.parenthesize(base, _POW)
        return None

    def _print_Mul(self, expr, **kwargs):
        """CodePrinter._print_Mul's text: a numerator, then a denominator of the factors with
        negative rational exponents, a leading minus sign for a negative coefficient."""
        split = _product_factors(expr)
        if kwargs or split is None or expr in self.math_macros:
            return super()._print_Mul(expr, **kwargs)
        sign, factors = split
        prec = _precedence(expr)
        numerator, denominator = [], []  # the denominator: (factor, its text, parenthesized again?)
        for item in factors:
            if item.is_Pow:
                if type(item) is not sp.Pow:
                    return super()._print_Mul(expr)
                base, exp = item.args
                if item.is_commutative and exp.is_Rational and exp.p < 0:
                    if exp.p == -1 and exp.q == 1:
                        denominator.append((base, self.parenthesize(base, prec), isinstance(base, sp.Mul)))
                    elif type(base) is sp.Symbol:  # needs no Pow built: it prints as sympy's would
                        denominator.append((None, self._power(base, -exp) or self._print(
                            sp.Pow(base, -exp, evaluate=False)), False))
                    else:
                        power = sp.Pow(base, -exp, evaluate=False)
                        denominator.append((power, self.parenthesize(power, prec), False))
                    continue
            numerator.append(item)
        return sign + self._quotient(sign, numerator, denominator, prec)

    def _quotient(self, sign, numerator, denominator, prec) -> str:
        """The rest of CodePrinter._print_Mul: a product base of exponent -1 is parenthesized once
        more (sympy issue 14160) where it is first found among the denominator's factors."""
        numerator = numerator or [sp.S.One]
        if len(numerator) == 1 and sign == "-":
            top = [self.parenthesize(numerator[0], _UNARY_MINUS)]
        else:
            top = [self.parenthesize(x, prec) for x in numerator]
        if not denominator:
            return "*".join(top)
        factors = [factor for factor, _, _ in denominator]
        bottom = [text for _, text, _ in denominator]
        for factor, _, again in denominator:
            if again and factor in factors:
                i = factors.index(factor)
                bottom[i] = "(" + bottom[i] + ")"
        if len(bottom) == 1:
            return "*".join(top) + "/" + bottom[0]
        return "*".join(top) + "/(" + "*".join(bottom) + ")"


def _negative_number(c) -> bool | None:
    """Whether the sympy number `c` is below zero; None for one that is not a finite real
    (sympy's printer then decides)."""
    if c.is_Rational:
        return c.p < 0
    if type(c) is sp.Float:
        sign, mantissa, _, _ = c._mpf_
        if mantissa:
            return bool(sign)
        return False if not c._mpf_[2] and not c._mpf_[3] else None  # zero; inf and nan: not decided here
    return None


def _product_factors(expr) -> tuple[str, tuple] | None:
    """The sign and the factors CodePrinter._print_Mul prints of a product (what its
    as_coeff_Mul and _keep_coeff make of a negative coefficient), without building the negated
    product; None where that is not mirrored here (sympy's method then prints it)."""
    args = expr.args
    c = args[0]
    if not c.is_Number:
        return "", args
    negative = _negative_number(c)
    if negative is None:
        return None
    if not negative:
        return "", args
    rest = args[1:]
    if c is sp.S.NegativeOne:
        return "-", (sp.Mul.make_args(rest[0]) if len(rest) == 1 else rest)
    coefficient = -c
    if len(rest) > 1 or rest[0].is_Mul:
        factors = rest if len(rest) > 1 else rest[0].args
        return None if factors[0].is_Number else ("-", (coefficient,) + factors)
    factor = rest[0]
    if factor.is_Add or type(factor) is sp.Symbol:
        return "-", (coefficient, factor)
    product = coefficient * factor
    if product.is_Number and not factor.is_Number:
        return "-", (coefficient, factor)
    return "-", sp.Mul.make_args(product)


def _precedence(item) -> float:
    """sympy.printing.precedence.precedence for the nodes the printer prints itself."""
    kind = type(item)
    fixed = _FIXED_PRECEDENCE.get(kind)
    if fixed is not None:
        return fixed
    if kind in _INTEGERS:
        return _ADD if item.p < 0 else _ATOM
    if kind in _RATIONALS:
        return _ADD if item.p < 0 else _MUL
    if kind is sp.Float:
        negative = _negative_number(item)
        if negative is not None:
            return _ADD if negative else _ATOM
    elif kind is sp.Mul and not any(map(_has_precedence, map(type, item.args))):
        c = item.args[0]
        if not c.is_Number:
            return _MUL
        negative = _negative_number(c)
        if negative is not None:
            return _ADD if negative else _MUL
    return precedence(item)


@lru_cache(maxsize=None)
def _has_precedence(kind: type) -> bool:
    """Whether a node class sets its own precedence (precedence_Mul then looks at it)."""
    return hasattr(kind, "precedence")


_FIXED_PRECEDENCE = {sp.Symbol: _ATOM, sp.Add: _ADD, sp.Pow: _POW}
_INTEGERS = frozenset({sp.Integer, type(sp.S.One), type(sp.S.NegativeOne), type(sp.S.Zero)})
_RATIONALS = frozenset({sp.Rational, type(sp.S.Half)})
_FAST_PRINT = {sp.Symbol: _Printer._print_Symbol, sp.Float: _Printer._print_Float, sp.Add: _Printer._print_Add,
               sp.Mul: _Printer._print_Mul, sp.Pow: _Printer._print_Pow,
               **{kind: C99CodePrinter._print_Integer for kind in _INTEGERS},
               **{kind: C99CodePrinter._print_Rational for kind in _RATIONALS}}


def _plain_term_key(term) -> tuple | None:
    """The name of a term's one symbol with its numbers compared as numbers (b516 before b1044), for
    a term that is a symbol or a number times a symbol; None for any other term."""
    if isinstance(term, sp.Mul) and len(term.args) == 2 and term.args[0].is_Number:
        term = term.args[1]
    if not isinstance(term, sp.Symbol):
        return None
    return _name_key(term.name)


@lru_cache(maxsize=1 << 16)
def _name_key(name: str) -> tuple:
    return tuple(int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name))


def c_comment(text: object) -> str:
    """Text safe inside /* ... */: no comment terminator, printable ASCII only."""
    # a Symbol's str is its name; sympy's printer took 7 % of the C generation to say so
    s = re.sub(r"[^\x20-\x7e]", "?", text.name if type(text) is sp.Symbol else str(text))
    return s.replace("*/", "* /").replace("/*", "/ *")


def c_string(text: object) -> str:
    """A C string literal of `text` (a model's name, for the C API): printable ASCII as it is, except
    the quote, the backslash and the question mark (no trigraph under -std=c99); anything else as
    octal escapes of its UTF-8 bytes."""
    out = []
    for byte in str(text).encode("utf-8"):
        char = chr(byte)
        out.append("\\" + char if char in '"\\?' else char if 0x20 <= byte < 0x7f else f"\\{byte:03o}")
    return '"' + "".join(out) + '"'


def _default_code(default, printer) -> str:
    """A parameter default as C; NAN (a run then reports the parameter as not finite) for one the
    printer cannot write (it reads something that is not a parameter)."""
    try:
        if not default.free_symbols:
            return repr(float(default))  # exactly the double Python's default is
        # pi and the like as the doubles they are in Python (the printer's M_PI is not C99)
        return printer.doprint(default.xreplace({c: sp.Float(float(c)) for c in default.atoms(sp.NumberSymbol)}))
    except (BuildError, TypeError, ValueError):
        return "NAN"


@lru_cache(maxsize=1)
def _environment() -> jinja2.Environment:
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(resource_dir("templates"))),
        undefined=jinja2.StrictUndefined,
        keep_trailing_newline=True,
        trim_blocks=False,
        autoescape=False,
    )
    env.filters["c_comment"] = c_comment
    env.filters["c_string"] = c_string
    return env


def _blocks(assignments, names, printer):
    """Group consecutive steps of the same origin under one comment."""
    blocks = []
    for origin, group in groupby(assignments, key=lambda a: a.origin):
        lines = []
        for a in group:
            if isinstance(a, LinearSolve):
                lines += _solve_lines(a, names, printer)
            elif isinstance(a, NewtonSolve):
                lines += _newton_lines(a, names, printer)
            else:
                lines.append(f"{_define(names[a.target], printer.doprint(a.expr))}  /* {c_comment(a.target)} */")
        blocks.append({"origin": origin, "lines": lines})
    return blocks


def _define(name: str, value: str) -> str:
    """A local constant, or an element of the values array of a split function."""
    return f"{name} = {value};" if "[" in name else f"const double {name} = {value};"


def _tag(name: str) -> str:
    """An identifier fragment for the scratch arrays of a solve step."""
    return re.sub(r"\W", "", name)


PART_SIZE = 300  # steps per C function when a program is split (large models)


def _body(steps, base: dict, results=()):
    """How a program is emitted: inline constants for small ones; for large ones, part functions
    filling an array of values, so that no C function grows huge (gcc's time is superlinear).
    In the parts, a value read only in its own part (neither by a later part nor by `results`,
    the expressions the caller prints) is a local constant there, not an element of the array:
    on the 3-D finger that is 40 % of the values, and gcc takes a third less time over the parts."""
    if len(steps) <= PART_SIZE:
        names = _local_names(steps, base, "v")
        printer = _Printer(names)
        return {"parts": [], "blocks": _blocks(steps, names, printer), "n_values": 0}, printer
    chunks = [steps[i:i + PART_SIZE] for i in range(0, len(steps), PART_SIZE)]
    part_of = {t: i for i, chunk in enumerate(chunks) for a in chunk for t in a.targets}
    shared = set().union(*(as_expr(r).free_symbols for r in results)) if results else set()
    for i, chunk in enumerate(chunks):
        for a in chunk:
            shared.update(s for s in reads(a) if part_of.get(s, i) != i)
    names = dict(base)
    slots = 0
    for k, target in enumerate(t for a in steps for t in a.targets):
        if target in shared:
            names[target] = f"v[{slots}]"
            slots += 1
        else:
            names[target] = f"s{k}"
    printer = _Printer(names)
    parts = [_blocks(chunk, names, printer) for chunk in chunks]
    return {"parts": parts, "blocks": [], "n_values": max(slots, 1)}, printer


def _solve_lines(step: LinearSolve, names, printer) -> list[str]:
    """An algebraic loop: fill A and b, solve numerically, read the unknowns out."""
    n, tag = len(step.targets), _tag(names[step.targets[0]])
    entries = ", ".join(printer.doprint(e) for e in step.matrix)
    rhs = ", ".join(printer.doprint(e) for e in step.rhs)
    lines = [f"double A_{tag}[{n * n}] = {{ {entries} }};",
             f"double u_{tag}[{n}] = {{ {rhs} }};",
             f"if (fbg_linear_solve({n}, A_{tag}, u_{tag}) != 0) return 1;  /* singular: let CVODE retry */"]
    lines += [f"{_define(names[u], f'u_{tag}[{i}]')}  /* {c_comment(u)} */" for i, u in enumerate(step.targets)]
    return lines


NEWTON_FAILURE = 100  # RHS return code 100 + k: Newton's method did not converge in loop k
NEWTON_TOLERANCE = 1e-12  # relative size of the last Newton correction
NEWTON_MAX_ITERATIONS = 50
# A badly scaled loop can stall just above the tolerance: after the last iteration it is accepted
# if its steps are below NEWTON_STALL or its residual fell by NEWTON_RESIDUAL.
NEWTON_STALL = 1e-8
NEWTON_RESIDUAL = 1e-12


def _newton_lines(step: NewtonSolve, names, printer) -> list[str]:
    """A nonlinear algebraic loop: damped Newton's method (the step is halved until the residual
    does not grow), each iteration a numerical linear solve."""
    n, tag = len(step.targets), _tag(names[step.targets[0]])
    at = lambda array: _Printer({**printer.names, **{u: f"{array}[{i}]" for i, u in enumerate(step.targets)}})  # noqa: E731
    residuals = lambda array: ", ".join(at(array).doprint(r) for r in step.residuals)  # noqa: E731
    fail = f"return {NEWTON_FAILURE + step.index};  /* no convergence: CVODE retries, then reports it */"
    lines = [f"double u_{tag}[{n}] = {{ {', '.join(printer.doprint(g) for g in step.guess)} }};",
             f"double first_{tag} = -1.0;",
             f"for (int it_{tag} = 0; ; it_{tag}++) {{",
             f"    double r_{tag}[{n}] = {{ {residuals(f'u_{tag}')} }};",
             f"    double J_{tag}[{n * n}] = {{ {', '.join(at(f'u_{tag}').doprint(j) for j in step.jacobian)} }};",
             f"    double d_{tag}[{n}], w_{tag}[{n}], norm = 0.0, lambda = 1.0, change = 0.0;",
             f"    for (int i = 0; i < {n}; i++) {{ d_{tag}[i] = r_{tag}[i]; norm = fmax(norm, fabs(r_{tag}[i])); }}",
             f"    if (first_{tag} < 0.0) first_{tag} = norm;",
             f"    if (!(norm == norm) || fbg_linear_solve({n}, J_{tag}, d_{tag}) != 0) {fail}",
             "    for (int halving = 0; ; halving++) {",
             "        double trial = 0.0;",
             "        change = 0.0;",
             f"        for (int i = 0; i < {n}; i++) {{",
             f"            w_{tag}[i] = u_{tag}[i] - lambda * d_{tag}[i];",
             f"            change = fmax(change, fabs(lambda * d_{tag}[i]) / (1.0 + fabs(w_{tag}[i])));",
             "        }",
             f"        {{ double rt[{n}] = {{ {residuals(f'w_{tag}')} }};",
             f"          for (int i = 0; i < {n}; i++) trial = fmax(trial, fabs(rt[i])); }}",
             f"        if ((trial == trial && trial <= norm) || change <= {NEWTON_TOLERANCE!r}) break;",
             f"        if (halving >= 40) {fail}",
             "        lambda *= 0.5;",
             "    }",
             f"    for (int i = 0; i < {n}; i++) u_{tag}[i] = w_{tag}[i];",
             f"    if (change <= {NEWTON_TOLERANCE!r}) break;",
             f"    if (it_{tag} >= {NEWTON_MAX_ITERATIONS}) {{",
             f"        if (change <= {NEWTON_STALL!r} || norm <= {NEWTON_RESIDUAL!r} * first_{tag}) break;"
             "  /* stalled at round-off: accept */",
             f"        {fail}",
             "    }",
             "}"]
    lines += [f"{_define(names[u], f'u_{tag}[{i}]')}  /* {c_comment(u)} */" for i, u in enumerate(step.targets)]
    return lines


def _local_names(assignments, base: dict, prefix: str) -> dict:
    names = dict(base)
    for target in (t for a in assignments for t in a.targets):
        names[target] = f"{prefix}{len(names) - len(base)}"
    return names


_VALUE = re.compile(r"v\[(\d+)\]")


def _jacobian_entries(jacobian, body: dict, printer) -> dict:
    """The Jacobian's entries as C: each `jx[k] = value;` on a line of its own, except, in a split
    program, the entries that are plain elements of the values array, which are copied in one loop
    over a table of indices: thousands of single copies after the part calls cost gcc more time
    (its alias walks) than all the rest of the function (the 3-D finger: 4.2 s of 4.9 s)."""
    entries = [{"index": k, "row": r, "col": c, "code": printer.doprint(e)}
               for k, (r, c, e) in enumerate(jacobian.entries)]
    copies = []
    if body["parts"]:
        kept = []
        for entry in entries:
            m = _VALUE.fullmatch(entry["code"])
            if m:
                copies.append((entry, int(m.group(1))))
            else:
                kept.append(entry)
        entries = kept
    return {"jac_entries": entries, "jac_n": jacobian.nnz,
            "jac_copies": [{"index": entry["index"], "value": value, "row": entry["row"], "col": entry["col"]}
                           for entry, value in copies]}


def _sensitivity_context(equations: StateEquations, base: dict, matrices: SensitivityMatrices | None) -> dict:
    """The derivatives forward sensitivities need (sensitivity.py), as the template's `sens`: for
    each matrix its body, its entries (named by row and column in the comments) and its pattern."""
    matrices = matrices or derive_sensitivity_matrices(equations)
    states = [s.name for s in equations.states]
    params = [name for _, name in parameter_slots(equations)]
    rows = {"parameters": [f"d/dt {n}" for n in states], "initial": [f"{n}(t0)" for n in states],
            "outputs": [o.name for o in equations.outputs], "roots": [f"g[{k}]" for k in range(len(equations.roots))]}
    cols = {"parameters": params, "initial": params, "outputs": states + params, "roots": states + params + ["t"]}
    context = {}
    for key, matrix in (("parameters", matrices.parameters), ("initial", matrices.initial),
                        ("outputs", matrices.outputs), ("roots", matrices.roots)):
        body, printer = _body(matrix.assignments, base, [e for _, _, e in matrix.entries])
        entries = _jacobian_entries(matrix, body, printer)
        for group in ("jac_entries", "jac_copies"):
            for e in entries[group]:
                e["what"] = f"d({rows[key][e['row']]})/d({cols[key][e['col']]})"
        context[key] = {"body": body, "entries": entries["jac_entries"], "copies": entries["jac_copies"],
                        "nnz": matrix.nnz, "colptr": matrix.column_pointers(), "rowind": matrix.row_indices(),
                        "shape": (matrix.n_rows, matrix.n_cols)}
    return context


def _sparse_lu_context(equations: StateEquations) -> dict | None:
    """The generated sparse LU of I - gamma J (sparselu.py) as the template's `lu`; None for a
    model without states or whose factorisation would be too large."""
    jacobian = equations.jacobian
    n = len(equations.states)
    if n == 0:
        return None
    lu = sparselu.plan(n, jacobian.row_indices(), [c for _, c, _ in jacobian.entries])
    return sparselu.template_context(lu, [s.name for s in equations.states])


def generate_c(equations: StateEquations, sensitivities: bool = False,
               matrices: SensitivityMatrices | None = None) -> CSource:
    """The model's C; with `sensitivities`, also the derivatives forward sensitivities need (df/dp,
    dx0/dp, the outputs' and the switching surfaces' derivatives: sensitivity.py), which cost as
    much again to generate and compile on a large model, so they go into a library of their own,
    built when a simulation first asks for sensitivities.  `matrices`: those derivatives, if the
    caller has derived them already (fmu.py reads their patterns too)."""
    base = {equations.time: "t"}
    base.update({s.symbol: f"x[{i}]" for i, s in enumerate(equations.states)})
    # The generated functions read the parameters, then the inputs (their trailing slots, which the
    # runtime writes from the input tables before each evaluation), then the modes.
    parameters = equations.parameters + tuple(Parameter(u.name, u.default, u.unit, u.location)
                                              for u in equations.inputs)
    base.update({p.symbol: f"p[{i}]" for i, p in enumerate(equations.parameters)})
    base.update({u.symbol: f"p[{len(equations.parameters) + j}]" for j, u in enumerate(equations.inputs)})
    n_params = len(parameters)
    base.update({mode_symbol(k): f"(p[{n_params + k}] != 0.0)" for k in range(len(equations.surfaces))})

    rhs, rhs_printer = _body(equations.assignments, base, equations.derivatives)
    outputs_body, out_printer = _body(equations.output_assignments, base, [o.expr for o in equations.outputs])
    init_printer = _Printer({p.symbol: f"p[{i}]" for i, p in enumerate(equations.parameters)})
    jacobian = equations.jacobian
    jac, jac_printer = _body(jacobian.assignments, base, [e for _, _, e in jacobian.entries])
    roots_body, root_printer = _body(equations.root_assignments, base, equations.roots)
    modes_body, mode_printer = _body(equations.mode_assignments, base, equations.mode_values)
    timescales = surface_timescales(equations)
    timed_printer = _Printer(base)

    context = {
        "compiler_version": __version__,
        "source": equations.source.rsplit("/", 1)[-1],
        "states": equations.states,
        "parameters": parameters,
        "n_inputs": len(equations.inputs),
        "outputs": equations.outputs,
        "rhs": rhs,
        "derivatives": [
            {"name": s.name, "code": rhs_printer.doprint(d)} for s, d in zip(equations.states, equations.derivatives)
        ],
        "outputs_body": outputs_body,
        "output_values": [{"name": o.name, "code": out_printer.doprint(o.expr)} for o in equations.outputs],
        "initial": [{"name": s.name, "code": init_printer.doprint(s.initial)} for s in equations.states],
        "defaults": [{"name": p.name, "code": _default_code(p.default, init_printer)} for p in parameters],
        "jac": jac,
        **_jacobian_entries(jacobian, jac, jac_printer),
        "surfaces": equations.surfaces,
        "roots_body": roots_body,
        "roots": [root_printer.doprint(g) for g in equations.roots],
        "modes_body": modes_body,
        "mode_values": [mode_printer.doprint(m) for m in equations.mode_values],
        "surface_kinds": timescales.kinds,
        "timed": [{"surface": k, "codes": [timed_printer.doprint(d) for d in ds]}
                  for k, ds in zip(timescales.timed, timescales.derivatives)],
        "jac_colptr": jacobian.column_pointers(),
        "jac_rowind": jacobian.row_indices(),
        "jac_bandwidths": jacobian.bandwidths(),
        "sens": _sensitivity_context(equations, base, matrices) if sensitivities else None,
        "lu": _sparse_lu_context(equations),
    }
    env = _environment()
    code = env.get_template("model.c.j2").render(context)
    sizes = {"n_states": len(equations.states), "n_params": n_params,
             "n_outputs": len(equations.outputs)}
    cdef = env.get_template("cdef.h.j2").render(sizes)
    header = env.get_template("model.h.j2").render(context)
    return CSource(code, cdef, **sizes, header=header)
