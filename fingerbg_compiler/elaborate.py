"""Stage 1b: structured syntax tree -> today's syntax tree (elaboration).

`elaborate(model, define)` takes the `ModelFile` of `syntax.parse_model` and returns a
`ModelFile` with no structure left in it, the input `flatten` has always taken:

* imports and includes are read (from the model's folder, then the library shipped with the
  package, then the folders of `FINGERBG_PATH`) and every definition they hold comes in;
* structural parameters (`structural N = 5`) are evaluated, with `define` and instance
  arguments overriding them, and replaced by their values wherever they are used;
* arrays (`I m[N]`, `Segment seg[i in 1:N](L = L0*i)`) become one declaration per element,
  named `m[1]`, `seg[2]` as the user wrote them;
* loops over ranges and table rows are unrolled, conditionals keep their true branch;
* subscripts are resolved: `seg[i].T` names an element of an array, `v[k]` a vector's
  component; `{expr}` in a name is replaced by its value (`T_{t.name}` -> `T_ES`);
* reductions (`sum(m[i].p^2/2 for i in 1:N)`) become balanced trees of sums, products, min
  or max (balanced, so a sum of 10,000 terms is 14 levels deep, not 10,000);
* a definition instantiated with different structural values is specialised once per set of
  values (`String(n=3)`), so that flatten sees plain definitions only.

Every loop costs its number of iterations times its body: nothing here is quadratic in the
size of an array.  Errors name the line written, and the index or row that failed.
"""
from __future__ import annotations

import collections
import contextlib
import dataclasses
import itertools
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

from . import connectors as points
from . import syntax as ast
from .errors import ErrorCollector, Location, ModelError
from .resources import library_dir

MAX_ITERATIONS = 1_000_000  # elements a loop, an array or a reduction may expand to
MAX_STRUCTURAL_INT = 10**12


# ---------------------------------------------------------------- structural values


@dataclass(frozen=True)
class Symbol:
    """A name held in a table cell: spliced into names (`h.bone.theta` -> `P1.theta`)."""

    name: str


@dataclass(frozen=True)
class Table:
    decl: ast.TableDecl
    env: dict = field(compare=False, repr=False)  # the scope its cells are evaluated in


@dataclass(frozen=True)
class Row:
    table: Table
    index: int  # from 1

    def cell(self, column: str, location: Location):
        decl = self.table.decl
        if column not in decl.columns:
            raise ModelError(f"table {decl.name} has no column '{column}' (its columns are "
                             f"{', '.join(decl.columns)})", location)
        return decl.rows[self.index - 1][decl.columns.index(column)]


def _describe(value) -> str:
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int):
        return "an integer"
    if isinstance(value, float):
        return "a real number"
    if isinstance(value, Symbol):
        return f"the name {value.name}"
    if isinstance(value, Row):
        return f"row {value.index} of table {value.table.decl.name}"
    return f"table {value.decl.name}"


_FUNCTIONS = {"abs": abs, "min": min, "max": max, "floor": math.floor, "ceil": math.ceil, "round": round,
              "sqrt": math.sqrt, "exp": math.exp, "log": math.log, "sin": math.sin, "cos": math.cos,
              "tan": math.tan, "atan": math.atan, "atan2": math.atan2, "div": lambda a, b: a // b,
              "mod": lambda a, b: a % b}
_CONSTANTS = {"true": True, "false": False, "pi": math.pi}


class Evaluator:
    """Structural values of expressions in an environment of structural names."""

    def value(self, expr, env: dict):
        handler = getattr(self, "_" + type(expr).__name__, None)
        if handler is None:
            raise ModelError("this expression has no structural value (structural parameters, table "
                             "cells, loop indices and numbers have)", expr.location)
        return handler(expr, env)

    def number(self, expr, env, what: str) -> int:
        """An integer (an array size, a loop bound, an index)."""
        value = self.value(expr, env)
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ModelError(f"{what} must be an integer; this is {_describe(value)}", expr.location)
        return value

    def _Number(self, expr: ast.Number, env):
        text = expr.text
        if text.isdigit():
            if len(text) > 15:
                raise ModelError(f"the integer {text[:20]}... is too large for a structural value", expr.location)
            return int(text)
        return float(text)

    def _Name(self, expr: ast.Name, env):
        first, *rest = expr.parts
        if first in env:
            value = env[first]
        elif first in _CONSTANTS and not rest:
            return _CONSTANTS[first]
        else:
            raise ModelError(f"'{expr.dotted}' is not a structural value (structural parameters, table cells "
                             "and loop indices are; a run-time parameter is not)", expr.location)
        return self.select(value, tuple(rest), expr.location)

    def select(self, value, columns: tuple, location: Location):
        """`row.column`: a table cell's value."""
        for column in columns:
            if not isinstance(value, Row):
                raise ModelError(f"'.{column}' needs a table row; this is {_describe(value)}", location)
            cell = value.cell(column, location)
            value = Symbol(cell) if isinstance(cell, str) else self.value(cell, value.table.env)
        return value

    def _SubscriptedName(self, expr: ast.SubscriptedName, env):
        first = expr.parts[0]
        value = self._Name(ast.Name((first.name,), expr.location), env)
        if first.indices:
            value = self.row(value, first.indices, env, expr.location)
        for part in expr.parts[1:]:
            value = self.select(value, (part.name,), expr.location)
            if part.indices:
                value = self.row(value, part.indices, env, expr.location)
        return value

    def _Index(self, expr: ast.Index, env):
        base = self.value(expr.base, env)
        return self.row(base, tuple(ast.Number(str(i), expr.location) for i in expr.indices), env, expr.location)

    def row(self, table, indices, env, location) -> Row:
        if not isinstance(table, Table) or len(indices) != 1:
            raise ModelError("only a table is indexed in a structural expression (hooks[i].s)", location)
        k = self.number(indices[0], env, "a row index")
        if not 1 <= k <= len(table.decl.rows):
            raise ModelError(f"row {k} of table {table.decl.name} is out of range 1..{len(table.decl.rows)}",
                             location)
        return Row(table, k)

    def _Unary(self, expr: ast.Unary, env):
        operand = self.value(expr.operand, env)
        if expr.op == "not":
            return not self.truth(operand, expr.location)
        self.arithmetic(operand, expr.location)
        return -operand if expr.op == "-" else operand

    def _Binary(self, expr: ast.Binary, env):
        if expr.op in ("and", "or"):
            left = self.truth(self.value(expr.left, env), expr.location)
            if (expr.op == "and") != left:
                return left
            return self.truth(self.value(expr.right, env), expr.location)
        if expr.op in ("==", "!="):
            same = self.comparable(expr.left, env) == self.comparable(expr.right, env)
            return same if expr.op == "==" else not same
        a, b = (self.arithmetic(self.value(x, env), expr.location) for x in (expr.left, expr.right))
        return self.arithmetic(_apply(expr.op, a, b, expr.location), expr.location)

    def comparable(self, expr, env):
        """A value for == and !=: a bare name that is not structural compares as a name (h.bone == P1)."""
        if isinstance(expr, ast.Name) and len(expr.parts) == 1 and expr.parts[0] not in env \
                and expr.parts[0] not in _CONSTANTS:
            return Symbol(expr.parts[0])
        return self.value(expr, env)

    def _Call(self, expr: ast.Call, env):
        if expr.function == "rows" and len(expr.args) == 1:
            table = self.value(expr.args[0], env)
            if isinstance(table, Table):
                return len(table.decl.rows)
        if expr.function not in _FUNCTIONS:
            raise ModelError(f"'{expr.function}' has no structural value (the structural functions are "
                             f"{', '.join(sorted(_FUNCTIONS))} and rows(table))", expr.location)
        args = [self.arithmetic(self.value(a, env), expr.location) for a in expr.args]
        try:
            return _FUNCTIONS[expr.function](*args)
        except (TypeError, ValueError, ZeroDivisionError, OverflowError) as exc:
            raise ModelError(f"{expr.function}(): {exc}", expr.location) from None

    def _Reduction(self, expr: ast.Reduction, env):
        values = [self.arithmetic(self.value(expr.body, inner), expr.location)
                  for inner in bindings(expr.iterators, env, self)]
        if expr.function == "sum":
            return sum(values)
        if expr.function == "product":
            return math.prod(values)
        if not values:
            raise ModelError(f"{expr.function}() over no values", expr.location)
        return min(values) if expr.function == "min" else max(values)

    @staticmethod
    def truth(value, location) -> bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, int):
            return value != 0
        raise ModelError(f"a condition must be a boolean or an integer; this is {_describe(value)}", location)

    @staticmethod
    def arithmetic(value, location):
        if isinstance(value, bool):
            return int(value)
        if isinstance(value, int) and abs(value) > MAX_STRUCTURAL_INT:
            raise ModelError(f"the structural value {value} is out of range (at most {MAX_STRUCTURAL_INT:.0e})",
                             location)
        if not isinstance(value, (int, float)):
            raise ModelError(f"a number is needed here; this is {_describe(value)}", location)
        return value


def _apply(op: str, a, b, location):
    try:
        if op == "+":
            return a + b
        if op == "-":
            return a - b
        if op == "*":
            return a * b
        if op == "/":
            return a / b
        if op == "^":
            if isinstance(a, int) and isinstance(b, int) and b >= 0 and b * math.log2(abs(a) + 1) > 40:
                raise OverflowError("result too large")
            return a ** b
        return {"<": a < b, "<=": a <= b, ">": a > b, ">=": a >= b}[op]
    except (ZeroDivisionError, OverflowError) as exc:
        raise ModelError(f"structural arithmetic: {exc}", location) from None


def bindings(iterators: tuple, env: dict, evaluator: Evaluator):
    """The environments of a loop's iterations: every combination, the last iterator fastest."""
    ranges = [_iteration_values(it, env, evaluator) for it in iterators]
    total = math.prod(len(r) for r in ranges)
    if total > MAX_ITERATIONS:
        raise ModelError(f"this loop has {total} iterations; at most {MAX_ITERATIONS} are allowed",
                         iterators[0].location)
    names = [it.name for it in iterators]
    for combination in itertools.product(*ranges):
        inner = dict(env)
        inner.update(zip(names, combination))
        yield inner


def _iteration_values(it: ast.Iterator, env: dict, evaluator: Evaluator) -> list:
    if isinstance(it.over, ast.Range):
        start = evaluator.number(it.over.start, env, "a loop bound")
        stop = evaluator.number(it.over.stop, env, "a loop bound")
        if stop - start + 1 > MAX_ITERATIONS:
            raise ModelError(f"the range {start}:{stop} has more than {MAX_ITERATIONS} values", it.over.location)
        return list(range(start, stop + 1))
    table = evaluator.value(it.over, env)
    if not isinstance(table, Table):
        raise ModelError(f"'for {it.name} in {it.over.dotted}': a loop runs over a range (1:N) or a table; "
                         f"this is {_describe(table)}", it.over.location)
    return [Row(table, k) for k in range(1, len(table.decl.rows) + 1)]


# ---------------------------------------------------------------- files


def library_path(base: Path) -> list[Path]:
    """Where `import "x.bg"` is looked up: the importing file's folder, the model library shipped
    with the package, then each folder of FINGERBG_PATH."""
    extra = [Path(p) for p in os.environ.get("FINGERBG_PATH", "").split(os.pathsep) if p]
    return [base, library_dir(), *extra]


def find_import(written: str, base: Path) -> Path | None:
    for folder in library_path(base):
        candidate = (folder / written).resolve()
        if candidate.is_file():
            return candidate
    return None


def _base_of(path: str) -> Path:
    return Path(path).resolve().parent if path != "<string>" else Path.cwd()


class Library:
    """The model files a model reads, each parsed once, and the definitions they hold."""

    def __init__(self, errors: ErrorCollector) -> None:
        self.errors = errors
        self.files: dict[Path, ast.ModelFile] = {}
        self.definitions: dict[str, tuple[ast.Definition, str]] = {}
        self.connectors: dict[str, ast.ConnectorDecl] = {}
        self.unresolved: list[ast.Specialisation] = []  # `model B = A(...)` whose A is not known yet

    def load(self, written: str, base: Path, location: Location, what: str) -> ast.ModelFile | None:
        target = find_import(written, base)
        if target is None and not (base / written).exists():
            looked = ", ".join(str(p) for p in library_path(base))
            self.errors.error(f"cannot {what} '{written}': no such model file (looked in {looked})", location)
            return None
        target = target or (base / written)  # a directory, a device, a FIFO: the reader says which
        if target not in self.files:
            try:
                self.files[target] = ast.parse_model(ast.read_model_text(target), str(target))
            except ModelError as exc:
                # A cause without a place of its own (not a regular file, too large) is told at
                # the import line; a syntax error in the file, after it.
                causes = "; ".join(d.message for d in exc.diagnostics if d.location is None)
                self.errors.error(f"cannot {what} '{written}'" + (f": {causes}" if causes else ""), location)
                self.errors.diagnostics.extend(d for d in exc.diagnostics if d.location is not None)
                return None
        return self.files[target]

    def add_file(self, file: ast.ModelFile, chain: tuple) -> None:
        """The definitions of a file and, transitively, of its imports."""
        for d in file.definitions:
            self.add_definition(d, file.path)
        for c in file.connectors:
            first = self.connectors.setdefault(c.name, c)
            if first.location != c.location:
                self.errors.error(f"duplicate connector '{c.name}'", c.location,
                                  notes=[("first declared here", first.location)])
        self.unresolved += file.specialisations
        for imp in file.imports:
            target = find_import(imp.path, _base_of(file.path))
            if target is not None and target in chain:
                cycle = " -> ".join(p.name for p in chain[chain.index(target):] + (target,))
                self.errors.error(f"import cycle: {cycle}", imp.location)
                continue
            seen = target in self.files
            imported = self.load(imp.path, _base_of(file.path), imp.location, "import")
            if imported is None or seen:
                continue
            statements = (imported.params + imported.elements + imported.bonds + imported.outputs
                          + imported.signals + imported.states + imported.ders + imported.options
                          + imported.structure + imported.includes)
            if statements:
                first = min(statements, key=lambda s: (s.location.line, s.location.column))
                self.errors.error("an imported file may contain only definitions and imports (use include "
                                  "for a model body)", first.location, notes=[("imported here", imp.location)])
                continue
            self.add_file(imported, chain + (target,))
        self.resolve(file.path)

    def resolve(self, path: str) -> None:
        """Each specialisation whose base definition is known becomes a definition (its base may be
        another specialisation, or come from a file imported later)."""
        progress = True
        while progress:
            progress = False
            for sp in list(self.unresolved):
                if sp.base in self.definitions:
                    self.unresolved.remove(sp)
                    self.add_definition(specialised(sp, self.definitions[sp.base][0], self.errors), path)
                    progress = True

    def check_resolved(self) -> None:
        """The specialisations of no known definition (an unknown base, or a cycle), each at its line."""
        names = {sp.name: sp for sp in self.unresolved}
        for sp in self.unresolved:
            chain, last = [sp.name], sp
            while last.base in names and last.base not in chain:
                chain.append(last.base)
                last = names[last.base]
            if last.base in chain:
                self.errors.error(f"specialisation cycle: {' -> '.join(chain + [last.base])}", sp.location)
            else:
                through = f" (through {' -> '.join(chain)})" if len(chain) > 1 else ""
                self.errors.error(f"cannot specialise '{last.base}': no definition of that name is imported"
                                  + through, sp.location)
        self.unresolved.clear()

    def add_definition(self, d: ast.Definition, path: str) -> None:
        from .flatten import PRIMITIVE_KINDS

        if d.name in PRIMITIVE_KINDS:
            self.errors.error(f"'{d.name}' is a built-in element kind and cannot name a definition", d.location)
        elif d.name in self.definitions and self.definitions[d.name][0].location != d.location:
            self.errors.error(f"duplicate definition '{d.name}'", d.location,
                              notes=[("first defined here", self.definitions[d.name][0].location)])
        else:
            self.definitions[d.name] = (d, path)


def specialised(sp: ast.Specialisation, base: ast.Definition, errors: ErrorCollector) -> ast.Definition:
    """`model B = A(x = v, ...)`: A named B, with the defaults of its parameters, inputs or structural
    parameters x replaced by v (read in A's own scope, like the default it replaces)."""
    given: dict[str, ast.Argument] = {}
    for a in sp.arguments:
        if a.name in given:
            errors.error(f"'{a.name}' is set twice", a.location, notes=[("first set here", given[a.name].location)])
        given.setdefault(a.name, a)
    found = set()

    def replaced(st):
        if isinstance(st, ast.ForBlock):
            return dataclasses.replace(st, body=tuple(map(replaced, st.body)))
        if isinstance(st, ast.IfBlock):
            return dataclasses.replace(st, branches=tuple((c, tuple(map(replaced, b))) for c, b in st.branches))
        a = given.get(getattr(st, "name", None))
        if a is None or getattr(st, "array", ()):
            return st
        if isinstance(st, ast.StructuralDecl):
            found.add(a.name)
            return dataclasses.replace(st, value=a.value)
        if isinstance(st, (ast.ParamDecl, ast.InputDecl)):
            found.add(a.name)
            return dataclasses.replace(st, default=a.value)
        return st

    fields = {kind: tuple(map(replaced, getattr(base, kind))) for kind in ("params", "inputs", "structure")}
    for name, a in given.items():
        if name not in found:
            errors.error(f"'{base.name}' has no parameter, input or structural parameter '{name}' (a "
                         "specialisation sets the defaults of those)", a.location,
                         notes=[(f"'{base.name}' is defined here", base.location)])
    return dataclasses.replace(base, name=sp.name, location=sp.location, **fields)


def source_files(text: str, name: str) -> list[tuple[str, str]] | None:
    """The model text and every file it imports or includes, found as `elaborate` finds them
    (for the cache key, without parsing); None when one cannot be read."""
    import re

    pattern = re.compile(r'^[ \t]*(?:import|include)[ \t]+"([^"\n]*)"', re.MULTILINE)
    out, seen, todo = [(name, text)], set(), [(text, name)]
    while todo:
        body, path = todo.pop()
        for match in pattern.finditer(body):
            target = find_import(match.group(1), _base_of(path))
            if target is None:
                return None
            if target in seen:
                continue
            seen.add(target)
            try:  # (the reader the pipeline uses: regular files of a bounded size only)
                imported = ast.read_model_text(target)
            except ModelError:
                return None
            out.append((str(target), imported))
            todo.append((imported, str(target)))
    return out


# ---------------------------------------------------------------- expressions


class Substitution(Evaluator):
    """Ordinary expressions with the structure taken out: structural names become numbers,
    subscripts become element names or vector components, reductions become sums."""

    def __init__(self, arrays: frozenset, templates) -> None:
        self.arrays = arrays  # names declared as arrays in this scope
        self.templates = templates

    def expr(self, node, env: dict):
        handler = getattr(self, "sub_" + type(node).__name__, None)
        return handler(node, env) if handler else node

    def sub_Name(self, node: ast.Name, env):
        parts = tuple(self.templates(p, env, node.location) if "{" in p else p for p in node.parts)
        first = parts[0]
        if first not in env:
            return dataclasses.replace(node, parts=parts) if parts != node.parts else node
        return self.splice(env[first], parts[1:], node.location, env)

    def splice(self, value, rest: tuple, location: Location, env):
        """A structural value in an ordinary expression: a number, or a name from a table."""
        while rest and isinstance(value, Row):
            cell = value.cell(rest[0], location)
            rest = rest[1:]
            if isinstance(cell, str):
                return ast.Name((cell,) + rest, location)
            if rest:
                raise ModelError(f"'.{rest[0]}' follows a number", location)
            return self.expr(cell, value.table.env)
        if isinstance(value, Symbol):
            return ast.Name((value.name,) + rest, location)
        if rest or isinstance(value, (Row, Table)):
            raise ModelError(f"this is {_describe(value)}, not a value", location)
        return _literal(value, location)

    def sub_SubscriptedName(self, node: ast.SubscriptedName, env):
        first = node.parts[0]
        if first.name in env and isinstance(env[first.name], (Table, Row)):
            value = self._SubscriptedName(ast.SubscriptedName((node.parts[0],), node.location), env) \
                if first.indices else env[first.name]
            return self.splice_parts(value, node.parts[1:], node.location, env)
        names: list[str] = []
        for k, part in enumerate(node.parts):
            name = self.templates(part.name, env, node.location) if "{" in part.name else part.name
            if not part.indices:
                names.append(name)
                continue
            indices = tuple(self.number(i, env, "an index") for i in part.indices)
            last = k == len(node.parts) - 1
            if last and not (k == 0 and name in self.arrays):
                return self.vector_index(ast.Name(tuple(names) + (name,), node.location), indices, node.location)
            names.append(element_name(name, indices))
        return ast.Name(tuple(names), node.location)

    def splice_parts(self, value, parts, location, env):
        rest = []
        for part in parts:
            if part.indices:
                raise ModelError("a table cell is not indexed", location)
            rest.append(part.name)
        return self.splice(value, tuple(rest), location, env)

    @staticmethod
    def vector_index(base: ast.Name, indices, location) -> ast.Index:
        if any(i < 1 for i in indices):
            raise ModelError(f"index {list(indices)} of {base.dotted}: indices count from 1", location)
        return ast.Index(base, indices, location)

    def sub_Index(self, node: ast.Index, env):
        base = node.base
        if isinstance(base, ast.Name) and len(base.parts) == 1 and base.parts[0] in self.arrays:
            return ast.Name((element_name(base.parts[0], node.indices),), node.location)
        if isinstance(base, ast.Name) and base.parts[0] in env and isinstance(env[base.parts[0]], Table):
            raise ModelError("a table row is not a value; select a column (hooks[1].s)", node.location)
        return dataclasses.replace(node, base=self.expr(base, env))

    def sub_Subscript(self, node: ast.Subscript, env):
        indices = tuple(self.number(i, env, "an index") for i in node.indices)
        return self.vector_index(self.expr(node.base, env), indices, node.location)

    def sub_Reduction(self, node: ast.Reduction, env):
        terms = [self.expr(node.body, inner) for inner in bindings(node.iterators, env, self)]
        if not terms:
            if node.function in ("min", "max"):
                raise ModelError(f"{node.function}() over no values", node.location)
            return ast.Number("0" if node.function == "sum" else "1", node.location)
        return _balanced(node.function, terms, node.location)

    def sub_Call(self, node: ast.Call, env):
        return dataclasses.replace(node, args=tuple(self.expr(a, env) for a in node.args))

    def sub_Unary(self, node: ast.Unary, env):
        return dataclasses.replace(node, operand=self.expr(node.operand, env))

    def sub_Binary(self, node: ast.Binary, env):
        return dataclasses.replace(node, left=self.expr(node.left, env), right=self.expr(node.right, env))

    def sub_Matrix(self, node: ast.Matrix, env):
        return dataclasses.replace(node, rows=tuple(tuple(self.expr(x, env) for x in r) for r in node.rows))


def _dotted_parts(text: str) -> tuple[str, ...]:
    """`a_{r.name}.p` -> ("a_{r.name}", "p"): the dots inside a template are not separators."""
    parts, depth, current = [], 0, ""
    for ch in text:
        depth += (ch == "{") - (ch == "}")
        if ch == "." and depth == 0:
            parts.append(current)
            current = ""
        else:
            current += ch
    return tuple(parts + [current])


_COMPARISONS = {">=": False, ">": False, "<=": True, "<": True}  # whether the residual is b - a


def invariant_kind(value: ast.Expr) -> str:
    return "constant" if isinstance(value, ast.Call) else "condition"


def invariant_outputs(name: str, value: ast.Expr, location: Location) -> list[tuple[str, ast.Expr]]:
    """The outputs an invariant is checked on: `constant(v, tol)` gives `name` = v (which must stay
    within tol of its first value) and `name.tol` = tol; `a >= b` gives `name` = a - b (>= 0)."""
    if isinstance(value, ast.Call) and value.function == "constant" and len(value.args) == 2:
        return [(name, value.args[0]), (name + ".tol", value.args[1])]
    if isinstance(value, ast.Binary) and value.op in _COMPARISONS:
        a, b = (value.right, value.left) if _COMPARISONS[value.op] else (value.left, value.right)
        return [(name, ast.Binary("-", a, b, value.location))]
    raise ModelError("an invariant is constant(value, tolerance) or a comparison (a >= b, a <= b)", location)


def element_name(name: str, indices) -> str:
    return f"{name}[{','.join(str(i) for i in indices)}]"


def _literal(value, location: Location) -> ast.Expr:
    if isinstance(value, bool):
        value = int(value)
    if isinstance(value, float) and not math.isfinite(value):
        raise ModelError(f"the structural value {value} is not finite", location)
    number = ast.Number(repr(abs(value)), location)
    return ast.Unary("-", number, location) if value < 0 else number


def _balanced(function: str, terms: list, location: Location) -> ast.Expr:
    """A reduction as a balanced tree, so that its depth grows as log2 of its length."""
    while len(terms) > 1:
        paired = []
        for a, b in zip(terms[0::2], terms[1::2]):
            if function in ("sum", "product"):
                paired.append(ast.Binary("+" if function == "sum" else "*", a, b, location))
            else:
                paired.append(ast.Call(function, (a, b), location))
        if len(terms) % 2:
            paired.append(terms[-1])
        terms = paired
    return terms[0]


# ---------------------------------------------------------------- statements


_PLAIN = ("params", "inputs", "elements", "bonds", "outputs", "signals", "states", "ders", "options", "invariants")


@dataclass
class _Body:
    """The plain statements a scope expands to, by kind, and the names it has declared."""

    params: list = field(default_factory=list)
    inputs: list = field(default_factory=list)
    elements: list = field(default_factory=list)
    bonds: list = field(default_factory=list)
    outputs: list = field(default_factory=list)
    signals: list = field(default_factory=list)
    states: list = field(default_factory=list)
    ders: list = field(default_factory=list)
    options: list = field(default_factory=list)
    invariants: list = field(default_factory=list)
    declared: dict = field(default_factory=dict)  # (kind group, name) -> location, for duplicates


def _statements_of(scope) -> list:
    """A ModelFile's or Definition's statements in the order written (a parameter's default may use
    the parameters written before it, whether in a loop or not)."""
    statements = [s for kind in _PLAIN for s in getattr(scope, kind, ())] + list(scope.structure)
    return sorted(statements, key=lambda s: (s.location.line, s.location.column))


def _array_names(statements) -> frozenset:
    """The names this scope declares as arrays (`I m[N]`), looked through loops and conditionals."""
    names = set()
    for st in statements:
        if isinstance(st, ast.ForBlock):
            names |= _array_names(st.body)
        elif isinstance(st, ast.IfBlock):
            for _, body in st.branches:
                names |= _array_names(body)
        elif getattr(st, "array", ()):
            names.add(st.name)
    return frozenset(names)


class _Scope:
    """Expands the statements of one model body or definition in its structural environment."""

    def __init__(self, elaboration: "_Elaboration", statements: list, env: dict, where: str) -> None:
        self.elaboration = elaboration
        self.errors = elaboration.errors
        self.sub = Substitution(_array_names(statements), self.template)
        self.env = env
        self.where = where  # "the model" or "definition Name", for messages
        self.out = _Body()
        self.statements = statements

    # names
    def template(self, text: str, env: dict, location: Location) -> str:
        """`T_{t.name}` with the value of each {...} spliced in."""
        out, rest = [], text
        while "{" in rest:
            head, _, tail = rest.partition("{")
            inner, _, rest = tail.partition("}")
            value = self.sub.value(ast.parse_expression(inner, location), env)
            if isinstance(value, bool) or not isinstance(value, (int, Symbol)):
                raise ModelError(f"{{{inner}}} in a name must be an integer or a name from a table; it is "
                                 f"{_describe(value)}", location)
            out += [head, value.name if isinstance(value, Symbol) else str(value)]
        return "".join(out) + rest

    def names(self, decl, env: dict):
        """(name, environment) for each element a declaration declares (one, or an array's)."""
        name = self.template(decl.name, env, decl.location) if "{" in decl.name else decl.name
        if not decl.array:
            yield name, env
            return
        dims = []
        for dim in decl.array:
            if isinstance(dim, ast.Iterator):
                values = _iteration_values(dim, env, self.sub)
                dims.append([(v.index if isinstance(v, Row) else v, (dim.name, v)) for v in values])
            else:
                size = self.sub.number(dim, env, "an array size")
                if size < 0 or size > MAX_ITERATIONS:
                    raise ModelError(f"an array size must be in 0..{MAX_ITERATIONS}; this is {size}", dim.location)
                dims.append([(k, None) for k in range(1, size + 1)])
        for combination in itertools.product(*dims):
            inner = dict(env)
            inner.update(b for _, b in combination if b is not None)
            yield element_name(name, [k for k, _ in combination]), inner

    def declare(self, group: str, name: str, location: Location) -> None:
        first = self.out.declared.get((group, name))
        self.out.declared.setdefault((group, name), location)
        if first is not None:
            hint = (" (a subscript in a declaration is the array's size: declare an array once, outside "
                    "the loop, and connect its elements in the loop)") if "[" in name else ""
            self.errors.error(f"'{name}' is declared twice in {self.where}{hint}", location,
                              notes=[("first declared here", first)])

    # statements
    def expand(self) -> _Body:
        for st in self.statements:
            self.statement(st, self.env)
        return self.out

    def statement(self, st, env: dict) -> None:
        try:
            getattr(self, "st_" + type(st).__name__)(st, env)
        except ModelError as exc:
            self.errors.diagnostics.extend(exc.diagnostics)

    def body(self, statements, env: dict) -> None:
        for st in statements:
            if isinstance(st, (ast.StructuralDecl, ast.TableDecl)):
                self.errors.error("structural parameters and tables are declared at the top of a model or "
                                  "definition, not inside a loop or conditional", st.location)
            else:
                self.statement(st, env)

    def st_StructuralDecl(self, st, env) -> None:
        pass  # evaluated before the body (see _Elaboration.environment)

    st_TableDecl = st_StructuralDecl

    def st_ForBlock(self, st: ast.ForBlock, env) -> None:
        for inner in bindings(st.iterators, env, self.sub):
            self.body(st.body, inner)

    def st_IfBlock(self, st: ast.IfBlock, env) -> None:
        for condition, statements in st.branches:
            if condition is None or self.sub.truth(self.sub.value(condition, env), condition.location):
                self.body(statements, env)
                return

    def st_ParamDecl(self, st, env) -> None:
        for name, inner in self.names(st, env):
            self.declare("value", name, st.location)
            self.out.params.append(dataclasses.replace(st, name=name, array=(),
                                                       default=self.sub.expr(st.default, inner)))

    def st_InputDecl(self, st, env) -> None:
        for name, inner in self.names(st, env):
            self.declare("value", name, st.location)
            self.out.inputs.append(dataclasses.replace(st, name=name, array=(),
                                                       default=self.sub.expr(st.default, inner)))

    def st_OutputDecl(self, st, env) -> None:
        for name, inner in self.names(st, env):
            self.declare("output", name, st.location)
            self.out.outputs.append(dataclasses.replace(st, name=name, array=(), value=self.sub.expr(st.value, inner)))

    def st_InvariantDecl(self, st, env) -> None:
        """An invariant becomes outputs (its value, and for constant() its tolerance `name.tol`),
        which the runtime checks at every output time; the declaration stays as their description."""
        for name, inner in self.names(st, env):
            self.declare("output", name, st.location)
            value = self.sub.expr(st.value, inner)
            for output_name, expr in invariant_outputs(name, value, st.location):
                self.out.outputs.append(ast.OutputDecl(output_name, expr, st.location))
            self.out.invariants.append(dataclasses.replace(st, name=name, array=(), value=value))

    def st_SignalDecl(self, st, env) -> None:
        for name, inner in self.names(st, env):
            self.declare("value", name, st.location)
            self.out.signals.append(dataclasses.replace(st, name=name, array=(), value=self.sub.expr(st.value, inner)))

    def st_StateDecl(self, st, env) -> None:
        for name, inner in self.names(st, env):
            self.declare("value", name, st.location)
            self.out.states.append(dataclasses.replace(st, name=name, array=(),
                                                       initial=self.sub.expr(st.initial, inner)))

    def st_DerDecl(self, st: ast.DerDecl, env) -> None:
        if st.target is not None:
            target = self.sub.expr(st.target, env)
            if isinstance(target, ast.Index):  # der(x[2]) of a vector state x
                target = ast.Name((element_name(target.base.dotted, target.indices),), st.location)
            name = target.dotted
        else:
            name = self.template(st.name, env, st.location) if "{" in st.name else st.name
        self.out.ders.append(dataclasses.replace(st, name=name, target=None, value=self.sub.expr(st.value, env)))

    def st_OptionDecl(self, st, env) -> None:
        self.out.options.append(dataclasses.replace(st, value=self.sub.expr(st.value, env)))

    def st_ElementDecl(self, st: ast.ElementDecl, env) -> None:
        for name, inner in self.names(st, env):
            self.declare("element", name, st.location)
            dimension = st.dimension
            if dimension is not None and not isinstance(dimension, int):
                dimension = self.sub.number(dimension, inner, "the dimension of a multibond")
                if dimension < 1:
                    raise ModelError("the dimension of a multibond element is a positive integer", st.location)
                dimension = dimension if dimension != 1 else None
            kind, arguments = self.elaboration.instance_kind(st, inner, self)
            self.out.elements.append(dataclasses.replace(st, name=name, array=(), dimension=dimension, kind=kind,
                                                         arguments=arguments))

    def arguments(self, arguments, env) -> tuple:
        return tuple(dataclasses.replace(a, value=self.sub.expr(a.value, inner))
                     for a, inner in self.argument_bindings(arguments, env))

    def argument_bindings(self, arguments, env):
        """(argument, environment of its value) with groups `(x{i} = ... for i in 1:N)` expanded."""
        for a in arguments:
            if not isinstance(a, ast.ArgumentGroup):
                yield (dataclasses.replace(a, name=self.template(a.name, env, a.location)) if "{" in a.name else a), env
                continue
            for inner in bindings(a.iterators, env, self.sub):
                for b in a.arguments:
                    yield dataclasses.replace(b, name=self.template(b.name, inner, b.location)), inner

    def ports(self, ports) -> tuple:
        """A definition's ports with groups `(p{i}x for i in 0:n+1)` expanded, each once."""
        out, seen = [], {}
        for p in ports:
            if isinstance(p, ast.Port):
                group = [(p, self.env)]
            elif p.condition is not None:
                group = [(q, self.env) for q in p.ports] \
                    if self.sub.truth(self.sub.value(p.condition, self.env), p.condition.location) else []
            else:
                group = [(q, inner) for inner in bindings(p.iterators, self.env, self.sub) for q in p.ports]
            for q, inner in group:
                name = self.template(q.name, inner, q.location) if "{" in q.name else q.name
                if name in seen:
                    self.errors.error(f"port '{name}' is declared twice in {self.where}", q.location,
                                      notes=[("first declared here", seen[name])])
                seen.setdefault(name, q.location)
                out.append(dataclasses.replace(q, name=name))
        return tuple(out)

    def st_BondDecl(self, st: ast.BondDecl, env) -> None:
        ends = [self.end(text, ref, loc, env) for text, ref, loc in
                ((st.source, st.source_ref, st.source_location), (st.target, st.target_ref, st.target_location))]
        label = st.label
        if label and "{" in label:
            label = self.template(label, env, st.label_location or st.location)
        self.out.bonds.append(dataclasses.replace(st, source=ends[0], target=ends[1], label=label,
                                                  source_ref=None, target_ref=None))

    def end(self, text: str, ref, location: Location, env) -> str:
        if ref is None and "{" not in text:
            return text
        name = self.sub.expr(ref if ref is not None else ast.Name(_dotted_parts(text), location), env)
        if isinstance(name, ast.Index) and isinstance(name.base, ast.Name) and len(name.indices) == 1:
            # `V[2]`: a scalar bond to component 2 of the multibond junction (or element) V, which
            # vectors.py names V[2] when it expands V
            return element_name(name.base.dotted, name.indices)
        if not isinstance(name, ast.Name):
            raise ModelError("a bond end is an element, a port (seg[i].a) or a component of a multibond (V[2]), "
                             "not a matrix entry", location)
        return name.dotted


# ---------------------------------------------------------------- the stage


class _Elaboration:
    def __init__(self, errors: ErrorCollector) -> None:
        self.errors = errors
        self.library = Library(errors)
        self.evaluator = Evaluator()
        self.specialised: dict[tuple, str] = {}  # (definition, its structural values) -> its name
        self.output: dict[str, ast.Definition] = {}
        self.pending: list[tuple[str, ast.Definition, dict, tuple]] = []

    def environment(self, decls, overrides: dict, base: dict | None = None) -> dict:
        """The structural values of a scope: its declarations in order, overridden from outside."""
        env: dict = dict(base or {})
        for st in decls:
            try:
                if isinstance(st, ast.TableDecl):
                    env[st.name] = Table(st, env)
                elif isinstance(st, ast.StructuralDecl):
                    env[st.name] = self.structural(st, overrides, env)
            except ModelError as exc:
                self.errors.diagnostics.extend(exc.diagnostics)
        return env

    def structural(self, st: ast.StructuralDecl, overrides: dict, env: dict):
        default = self.evaluator.value(st.value, env)
        if st.name not in overrides:
            return default
        value, location = overrides[st.name]
        if isinstance(default, bool) != isinstance(value, bool) or (
                isinstance(default, int) and not isinstance(value, int)):
            if not (isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool)):
                raise ModelError(f"structural parameter {st.name} is {_describe(default)} (its default is "
                                 f"{default!r}); it cannot be set to {value!r}", location or st.location)
        return float(value) if isinstance(default, float) else value

    def instance_kind(self, st: ast.ElementDecl, env: dict, scope: _Scope) -> tuple[str, tuple]:
        """An element's kind and arguments; an instance of a definition with structural parameters
        names its specialisation, and its structural arguments are taken out."""
        if st.kind not in self.library.definitions:
            return st.kind, scope.arguments(st.arguments, env)
        definition, path = self.library.definitions[st.kind]
        structural = {d.name for d in definition.structure if isinstance(d, ast.StructuralDecl)}
        overrides, rest = {}, []
        for a, inner in scope.argument_bindings(st.arguments, env):
            if a.name in structural:
                overrides[a.name] = (scope.sub.value(a.value, inner), a.location)
            else:
                rest.append(dataclasses.replace(a, value=scope.sub.expr(a.value, inner)))
        return self.specialise(definition, overrides), tuple(rest)

    def specialise(self, definition: ast.Definition, overrides: dict) -> str:
        decls = [d for d in definition.structure if isinstance(d, (ast.StructuralDecl, ast.TableDecl))]
        env = self.environment(decls, overrides)
        values = tuple((d.name, env.get(d.name)) for d in decls if isinstance(d, ast.StructuralDecl))
        key = (definition.name, values)
        if key not in self.specialised:
            defaults = self.environment(decls, {})
            plain = all(defaults.get(n) == v for n, v in values)
            name = definition.name if plain else (
                f"{definition.name}({', '.join(f'{n}={_show(v)}' for n, v in values)})")
            if len(self.pending) + len(self.output) > 10_000:
                raise ModelError("more than 10,000 specialisations of definitions (a recursive definition "
                                 "whose structural values do not settle?)", definition.location)
            self.specialised[key] = name
            self.pending.append((name, definition, env))
        return self.specialised[key]

    def definitions(self) -> None:
        """Elaborate each specialisation asked for, and those they ask for in turn."""
        while self.pending:
            name, definition, env = self.pending.pop()
            scope = _Scope(self, _statements_of(definition), env, f"definition {definition.name}")
            body = scope.expand()
            try:
                ports = scope.ports(definition.ports)
            except ModelError as exc:
                self.errors.diagnostics.extend(exc.diagnostics)
                ports = ()
            self.output[name] = ast.Definition(
                name, ports, tuple(body.params), tuple(body.elements), tuple(body.bonds),
                tuple(body.outputs), definition.location, tuple(body.signals), tuple(body.states),
                tuple(body.ders), tuple(body.options), tuple(body.inputs), invariants=tuple(body.invariants))


def _show(value) -> str:
    if isinstance(value, Symbol):
        return value.name
    if isinstance(value, (Row, Table)):
        return _describe(value)
    return repr(value).lower() if isinstance(value, bool) else repr(value)


def normalise_define(define) -> dict:
    """`define={"N": 16}` or the CLI's "N=16" strings: structural values by name (so that both
    give one cache key)."""
    return {name: value for name, (value, _) in _parse_define(define).items()}


def _parse_define(define) -> dict:
    out = {}
    for name, value in (define or {}).items():
        if isinstance(value, str):
            text = value.strip().lower()
            if text in ("true", "false"):
                value = text == "true"
            else:
                try:
                    value = int(text)
                except ValueError:
                    try:
                        value = float(text)
                    except ValueError:
                        raise ModelError(f"--define {name}={value}: a structural value is an integer, a real "
                                         "number, true or false") from None
        if not isinstance(value, (bool, int, float)) or (isinstance(value, float) and not math.isfinite(value)):
            raise ModelError(f"define {name}={value!r}: a structural value is an integer, a finite real number "
                             "or a boolean")
        out[str(name)] = (value, None)
    return out


def elaborate(model: ast.ModelFile, define: dict | None = None) -> ast.ModelFile:
    """A parsed model with its structure expanded (see the module's docstring)."""
    errors = ErrorCollector()
    work = _Elaboration(errors)
    start = Path(model.path).resolve() if model.path != "<string>" else Path("<string>")
    work.library.add_file(model, (start,))
    bodies = _included(model, work)
    work.library.check_resolved()
    errors.raise_if_any()
    overrides = _parse_define(define)
    statements, env = [], {}
    for body, args in bodies:
        decls = [d for d in body.structure if isinstance(d, (ast.StructuralDecl, ast.TableDecl))]
        given = {**args, **{k: v for k, v in overrides.items() if any(getattr(d, "name", None) == k for d in decls)}}
        env = work.environment(decls, given, env)
        statements += _statements_of(body)
    unknown = sorted(set(overrides) - {d.name for body, _ in bodies for d in body.structure
                                        if isinstance(d, ast.StructuralDecl)})
    if unknown:
        errors.error(f"define {', '.join(unknown)}: the model has no structural parameter of this name"
                     + ("" if len(unknown) == 1 else "s"), Location(model.path, 1, 1))
    errors.raise_if_any()
    top = _Scope(work, statements, env, "the model").expand()
    work.definitions()
    errors.raise_if_any()
    definitions, elements = _connected(work, top)
    errors.raise_if_any()
    return ast.ModelFile(model.path, model.version, tuple(top.params), elements, tuple(top.bonds),
                         tuple(top.outputs), definitions, (), tuple(top.signals),
                         tuple(top.states), tuple(top.ders), tuple(top.options), invariants=tuple(top.invariants),
                         inputs=tuple(top.inputs))


def _connected(work: _Elaboration, top: _Body) -> tuple[tuple, tuple]:
    """The definitions and the top-level elements with their typed ports bound (connectors.py)."""
    connectors, errors = work.library.connectors, work.errors
    chains = _first_instances(top.elements, work.output)
    types = {}
    for name, d in work.output.items():
        with _in_instance(errors, chains.get(name)):
            types[name] = points.port_types(d, connectors, errors)
    definitions = []
    for name, d in work.output.items():
        untyped = frozenset(p.name for p in d.ports if p.connector is None)
        with _in_instance(errors, chains.get(name)):
            elements = points.bind_points(d.elements, d.bonds, types, types[name], untyped, f"definition {name}",
                                          errors)
        definitions.append(dataclasses.replace(points.with_inputs(d, types[name]), elements=elements))
    points.dotted_signals_at_top(top.signals, errors)
    elements = points.bind_points(top.elements, top.bonds, types, {}, frozenset(), "the model", errors)
    return tuple(definitions), elements


def _first_instances(elements, definitions: dict) -> dict[str, tuple]:
    """For each definition used, the chain of instances through which it is first instantiated
    (innermost first, as flatten gives Location.instances: (path, definition, location)), so
    that an error found in the definition itself names an instance of it, `tendon[2].hook`."""
    chains: dict[str, tuple] = {}
    pending = collections.deque((e, "", ()) for e in elements)
    while pending:
        e, prefix, outer = pending.popleft()
        if e.kind not in definitions or e.kind in chains:
            continue
        location = dataclasses.replace(e.location, instances=outer)
        chain = ((prefix + e.name, e.kind, location),) + outer
        chains[e.kind] = chain
        pending.extend((inner, prefix + e.name + ".", chain) for inner in definitions[e.kind].elements)
    return chains


@contextlib.contextmanager
def _in_instance(errors: ErrorCollector, chain: tuple | None):
    """The diagnostics reported inside the block, placed in the instance chain `chain`."""
    start = len(errors.diagnostics)
    try:
        yield
    finally:
        if chain:
            for k in range(start, len(errors.diagnostics)):
                d = errors.diagnostics[k]
                if d.location is not None and not d.location.instances:
                    errors.diagnostics[k] = dataclasses.replace(
                        d, location=dataclasses.replace(d.location, instances=chain))


def _included(model: ast.ModelFile, work: _Elaboration) -> list[tuple[ast.ModelFile, dict]]:
    """The model's own body and the bodies it includes (before it), with the arguments given."""
    bodies = []
    for inc in model.includes:
        body = work.library.load(inc.path, _base_of(model.path), inc.location, "include")
        if body is None:
            continue
        target = Path(body.path)
        work.library.add_file(body, (target,))
        args = {}
        for a in inc.arguments:
            try:
                args[a.name] = (work.evaluator.value(a.value, {}), a.location)
            except ModelError as exc:
                work.errors.diagnostics.extend(exc.diagnostics)
        declared = {d.name for d in body.structure if isinstance(d, ast.StructuralDecl)}
        for a in inc.arguments:
            if a.name not in declared:
                work.errors.error(f"'{inc.path}' has no structural parameter '{a.name}'", a.location)
        bodies += [(b, {**a, **args} if b is body else a) for b, a in _included(body, work)]
    return bodies + [(model, {})]
