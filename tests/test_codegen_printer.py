"""codegen._Printer prints sums, products, powers and numbers with methods of its own (for speed);
its text must be exactly what sympy's C99CodePrinter makes of the same expressions with the
compiler's three rules (C names for symbols, junction sums in bond order, small integer powers as
products).  The reference here is sympy's printer with only those rules, going through sympy's
own dispatch, precedence and _print_Mul, on random expression trees built to hit the cases
_print_Mul mirrors: negative coefficients (-1, integers, rationals, floats), denominators of
symbols, sums and products, fractional and large exponents, functions and conditionals."""
from __future__ import annotations

import random

import pytest
import sympy as sp
from sympy.printing.c import C99CodePrinter

from fingerbg_compiler import codegen


class ReferencePrinter(C99CodePrinter):
    """sympy's C99 printer with the compiler's rules, printed the way sympy dispatches."""

    def __init__(self, names):
        super().__init__({"order": "none"})
        self.names = names

    def _print_Symbol(self, expr):
        return self.names[expr]

    def _print_Add(self, expr, order=None):
        keys = [codegen._plain_term_key(term) for term in expr.args]
        if None in keys:
            return super()._print_Add(expr, order)
        ordered = [term for _, term in sorted(zip(keys, expr.args), key=lambda pair: pair[0])]
        return super()._print_Add(sp.Add(*ordered, evaluate=False), order)

    def _print_Pow(self, expr):
        base, exp = expr.args
        if exp.is_Integer and 2 <= int(exp) <= 4:
            b = self.parenthesize(base, 100)
            return "(" + "*".join([b] * int(exp)) + ")"
        if exp.is_Integer and -4 <= int(exp) <= -2:
            b = self.parenthesize(base, 100)
            return "(1.0/(" + "*".join([b] * -int(exp)) + "))"
        return super()._print_Pow(expr)


SYMBOLS = sp.symbols("b2 b10 b516 b1044 x y z", real=True)
NAMES = {s: f"v[{i}]" for i, s in enumerate(SYMBOLS)}
COEFFICIENTS = [sp.Integer(-1), sp.Integer(-3), sp.Integer(2), sp.Rational(-1, 2), sp.Rational(3, 7),
                sp.Float(-0.25), sp.Float(1.5e-7), sp.Float(-2.0), sp.pi, -sp.pi / 2]
EXPONENTS = [-1, -2, -3, -5, 2, 3, 5, sp.Rational(1, 2), sp.Rational(-1, 2), sp.Rational(-3, 2),
             sp.Rational(1, 3), sp.Float(-1.0), sp.Float(2.5)]


def random_expr(rng: random.Random, depth: int):
    if depth == 0 or rng.random() < 0.2:
        return rng.choice(SYMBOLS) if rng.random() < 0.8 else rng.choice(COEFFICIENTS)
    kind = rng.randrange(7)
    sub = lambda: random_expr(rng, depth - 1)  # noqa: E731
    if kind == 0:
        return sp.Add(*[sub() for _ in range(rng.randint(2, 4))])
    if kind == 1:
        return sp.Mul(*[sub() for _ in range(rng.randint(2, 3))])
    if kind == 2:
        return rng.choice(COEFFICIENTS) * sub()
    if kind == 3:
        return sp.Pow(sub(), rng.choice(EXPONENTS))
    if kind == 4:
        return sub() / sub()
    if kind == 5:
        return rng.choice([sp.sin, sp.exp, sp.sqrt, sp.Abs, sp.tanh])(sub())
    return sp.Piecewise((sub(), sp.Gt(rng.choice(SYMBOLS), 0)), (sub(), True))


@pytest.mark.parametrize("seed", range(8))
def test_printer_matches_sympy_dispatch(seed):
    rng = random.Random(seed)
    fast, reference = codegen._Printer(NAMES), ReferencePrinter(NAMES)
    checked = 0
    for _ in range(300):
        expr = random_expr(rng, 4)
        if expr.has(sp.zoo, sp.nan, sp.oo):
            continue
        assert fast.doprint(expr) == reference.doprint(expr), expr
        checked += 1
    assert checked > 250


@pytest.mark.parametrize("expr", [
    sp.Mul(-SYMBOLS[4], sp.Pow(SYMBOLS[5] * SYMBOLS[6], -1, evaluate=False), evaluate=False),  # sympy issue 14160
    -SYMBOLS[4] / (SYMBOLS[5] * SYMBOLS[6] ** 2),
    sp.Mul(-2, SYMBOLS[4] + SYMBOLS[5], evaluate=False),  # a negative number times a sum
    -sp.Float(3.0) * SYMBOLS[4] ** sp.Rational(-1, 2),
    SYMBOLS[0] - SYMBOLS[3] + 2 * SYMBOLS[2] - SYMBOLS[1],  # a junction sum: bond order
    2 / sp.pi * SYMBOLS[4],  # math macros
    sp.sqrt(2) / 2,
])
def test_printer_special_cases(expr):
    assert codegen._Printer(NAMES).doprint(expr) == ReferencePrinter(NAMES).doprint(expr)


def test_junction_sum_in_bond_order():
    b2, b10, b516, b1044 = SYMBOLS[:4]
    text = codegen._Printer(NAMES).doprint(b1044 - b516 + b10 + b2)
    assert text == "v[0] + v[1] - v[2] + v[3]"
