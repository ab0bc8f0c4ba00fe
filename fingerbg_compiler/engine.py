"""SymEngine for the heavy symbolic step, differentiation, with a faithful way back to sympy.

The analytic Jacobian differentiates every assignment of the state equations by each symbol it
reads and sums the products along the program (jacobian.forward_gradients); in sympy that was
most of the front end's time on the 3-D finger.  SymEngine does the same 100 times faster, but
its own conversions are not faithful: symbols lose their assumptions (`real=True`), a plain
symbol cannot be the condition of a piecewise expression, and sympy's own functions
(`Min`, `Heaviside`, `jacobian._Power`, ...) have no counterpart.  So the conversion here is
our own and knows exactly which nodes it can carry both ways: sympy's Symbols are mapped back
by identity (not by name), and any expression with a node outside the list is differentiated by
sympy as before (`Bridge.to_engine` returns None for it).
"""
from __future__ import annotations

import sympy as sp

try:
    import symengine as se
except ImportError:  # pragma: no cover - a dependency; without it everything stays in sympy
    se = None

# One-argument functions whose derivative both libraries know (same meaning, same branch cuts).
_FUNCTIONS = ("exp", "log", "sin", "cos", "tan", "asin", "acos", "atan", "sinh", "cosh", "tanh")
_RELATIONS = {sp.StrictLessThan: "Lt", sp.LessThan: "Le", sp.StrictGreaterThan: "Gt",
              sp.GreaterThan: "Ge", sp.Equality: "Eq", sp.Unequality: "Ne"}


class Unsupported(Exception):
    """A node the bridge does not carry (the expression is then left to sympy)."""


class Bridge:
    """Converts sympy expressions to SymEngine and back, remembering every symbol it has seen."""

    def __init__(self) -> None:
        if se is None:
            raise Unsupported("symengine is not installed")
        self._to: dict = {}  # sympy node -> SymEngine node (memo; also the symbols)
        self._back: dict = {}  # SymEngine node -> sympy node (the symbols and the conditions)
        self._back_memo: dict = {}
        self._conditions: dict = {}  # sympy condition -> SymEngine Boolean (a symbol may be both)
        self._names = 0
        self._floats: dict[float, sp.Float] = {}  # double -> the sympy Float it came from
        self._precision = 53  # of the sympy Floats seen (a new number comes back with as many bits)
        self._functions_to = {getattr(sp, name): getattr(se, name) for name in _FUNCTIONS}
        self._functions_back = {getattr(se, name): getattr(sp, name) for name in _FUNCTIONS if name != "exp"}
        self._relations_back = {getattr(se, "StrictLessThan"): sp.StrictLessThan, getattr(se, "LessThan"): sp.LessThan,
                                getattr(se, "Equality"): sp.Equality, getattr(se, "Unequality"): sp.Unequality}

    # ------------------------------------------------------------------ sympy -> SymEngine

    def to_engine(self, expr: sp.Basic):
        """The SymEngine form of `expr`, or None if it has a node the bridge does not carry."""
        try:
            return self._to_engine(expr)
        except Unsupported:
            return None

    def symbol(self, symbol: sp.Symbol):
        """The SymEngine symbol standing for this sympy symbol (a fresh name for each distinct
        sympy symbol: two symbols of one name but other assumptions stay apart)."""
        found = self._to.get(symbol)
        if found is None:
            self._names += 1
            found = se.Symbol(f"s{self._names}")
            self._to[symbol] = found
            self._back[found] = symbol
        return found

    def _to_engine(self, expr):
        found = self._to.get(expr)
        if found is not None:
            return found
        if expr.is_Symbol:
            return self.symbol(expr)
        if expr.is_Integer:
            result = se.Integer(int(expr))
        elif expr.is_Rational:
            result = se.Rational(int(expr.p), int(expr.q))
        elif expr.is_Float:
            value = float(expr)
            if sp.Float(value)._mpf_ == expr._mpf_:  # a double: SymEngine computes with it
                result = se.RealDouble(value)
                self._floats.setdefault(value, expr)
                self._precision = max(self._precision, expr._prec)
            else:  # more bits than a double (numbers are read to 17 digits): kept as a constant
                self._names += 1
                result = se.Symbol(f"f{self._names}")
                self._back[result] = expr
        elif expr.is_Add:
            result = se.Add(*[self._to_engine(a) for a in expr.args])
        elif expr.is_Mul:
            result = se.Mul(*[self._to_engine(a) for a in expr.args])
        elif expr.is_Pow:
            if not expr.exp.is_Number:  # a symbolic exponent: jacobian._Power's rule, in sympy
                raise Unsupported(expr)
            result = se.Pow(self._to_engine(expr.base), self._to_engine(expr.exp))
        elif expr is sp.E:
            result = se.E
        elif expr is sp.pi:
            result = se.pi
        elif type(expr) in self._functions_to and len(expr.args) == 1:
            result = self._functions_to[type(expr)](self._to_engine(expr.args[0]))
        elif isinstance(expr, sp.Piecewise):
            result = se.Piecewise(*[(self._to_engine(e), self._condition(c)) for e, c in expr.args])
        else:
            raise Unsupported(expr)
        self._to[expr] = result
        return result

    def _condition(self, cond):
        found = self._conditions.get(cond)
        if found is not None:
            return found
        if cond is sp.true:
            return se.true
        if cond is sp.false:
            return se.false
        if cond.is_Symbol:
            # A mode symbol (switching.mode_symbol) is the condition itself: SymEngine wants a
            # Boolean, so it stands as the equation `marker == 1`, mapped back to the symbol.
            self._names += 1
            result = se.Eq(se.Symbol(f"c{self._names}"), se.Integer(1))
            self._back[result] = cond
        elif type(cond) in _RELATIONS:
            lhs, rhs = (self._to_engine(a) for a in cond.args)
            result = getattr(se, _RELATIONS[type(cond)])(lhs, rhs)
        elif isinstance(cond, (sp.And, sp.Or)):
            result = (se.And if isinstance(cond, sp.And) else se.Or)(*[self._condition(a) for a in cond.args])
        elif isinstance(cond, sp.Not):
            result = se.Not(self._condition(cond.args[0]))
        else:
            raise Unsupported(cond)
        self._conditions[cond] = result
        return result

    # ------------------------------------------------------------------ SymEngine -> sympy

    def to_sympy(self, expr) -> sp.Basic:
        """The sympy form of a SymEngine expression built from converted ones (raises
        Unsupported for a node it cannot carry back, e.g. an unevaluated derivative)."""
        found = self._back.get(expr)
        if found is not None:
            return found
        found = self._back_memo.get(expr)
        if found is not None:
            return found
        result = self._to_sympy(expr)
        self._back_memo[expr] = result
        return result

    def _to_sympy(self, expr):
        kind = type(expr)
        if expr.is_Number:  # (Zero, One, Half, ... are classes of their own)
            if expr.is_Integer:
                return sp.Integer(int(expr))
            if expr.is_Rational:
                return sp.Rational(int(expr.p), int(expr.q))
            if kind is se.RealDouble:
                value = float(expr)
                found = self._floats.get(value)
                return found if found is not None else sp.Float(value, precision=self._precision)
            raise Unsupported(expr)
        if kind is se.Add:
            return sp.Add(*[self.to_sympy(a) for a in expr.args])
        if kind is se.Mul:
            return sp.Mul(*[self.to_sympy(a) for a in expr.args])
        if kind is se.Pow:
            base, exponent = expr.args
            if base == se.E:
                return sp.exp(self.to_sympy(exponent))
            return sp.Pow(self.to_sympy(base), self.to_sympy(exponent))
        if kind in self._functions_back:
            return self._functions_back[kind](self.to_sympy(expr.args[0]))
        if kind is se.Piecewise:
            args = expr.args
            return sp.Piecewise(*[(self.to_sympy(args[i]), self._condition_back(args[i + 1]))
                                  for i in range(0, len(args), 2)])
        if expr == se.E:
            return sp.E
        if expr == se.pi:
            return sp.pi
        raise Unsupported(expr)

    def _condition_back(self, cond):
        found = self._back.get(cond)
        if found is not None:
            return found
        if cond == se.true:
            return sp.true
        if cond == se.false:
            return sp.false
        kind = type(cond)
        if kind in self._relations_back:
            lhs, rhs = (self.to_sympy(a) for a in cond.args)
            return self._relations_back[kind](lhs, rhs)
        if kind is se.And or kind is se.Or:
            return (sp.And if kind is se.And else sp.Or)(*[self._condition_back(a) for a in cond.args])
        if kind is se.Not:
            return sp.Not(self._condition_back(cond.args[0]))
        raise Unsupported(cond)
