"""The SymEngine bridge of the Jacobian (engine.py): what it carries comes back as it went, what it
does not carry is left to sympy, and the gradients agree with sympy's."""
import random

import pytest
import sympy as sp

from fingerbg_compiler import engine, jacobian
from fingerbg_compiler.sequence import Assignment

pytestmark = pytest.mark.skipif(engine.se is None, reason="symengine not installed")

x, y, z = sp.symbols("x y z", real=True)
mode = sp.Symbol("mode[0]")  # a switching mode: a plain symbol, the condition of a piecewise


def test_round_trip_keeps_symbols_floats_and_conditions():
    bridge = engine.Bridge()
    exprs = [x**2 * sp.Piecewise((0, mode), (y, True)) + sp.exp(sp.Float("2.5", 17) * x) * sp.sin(y),
             sp.Rational(1, 3) * x / (y + 1) + sp.Piecewise((x, x >= y), (y, sp.And(x < 1, y > 0))),
             sp.Float("1e-6", 17) * sp.cos(z) ** sp.Float("1.5", 17) - sp.log(x) + sp.pi * sp.atan(y)]
    for e in exprs:
        back = bridge.to_sympy(bridge.to_engine(e))
        assert back == e
        assert back.free_symbols == e.free_symbols  # the same objects: real=True kept
    one_e_minus_6 = bridge.to_sympy(bridge.to_engine(sp.Float("1e-6", 17)))
    assert one_e_minus_6._mpf_ == sp.Float("1e-6", 17)._mpf_  # all 60 bits, not a double's 53


def test_nodes_it_does_not_carry_are_left_to_sympy():
    bridge = engine.Bridge()
    for e in (sp.Abs(x), sp.Max(x, y), sp.Heaviside(x), x**y, sp.sign(x) * y, jacobian._Power(x, 2)):
        assert bridge.to_engine(e) is None
    assert bridge.to_engine(x + y) is not None


def test_two_symbols_of_one_name_stay_apart():
    bridge = engine.Bridge()
    plain = sp.Symbol("x")
    back = bridge.to_sympy(bridge.to_engine(x * plain + plain))
    assert back == x * plain + plain and {s.is_real for s in back.free_symbols} == {True, None}


def _gradients(assignments, seeds, use_engine, monkeypatch):
    if not use_engine:
        monkeypatch.setattr(jacobian, "se", None)
    else:
        monkeypatch.setattr(jacobian, "se", engine.se)
    program, gradient = jacobian.forward_gradients(seeds, [s.name for s in seeds], assignments)
    return program, gradient


def test_forward_gradients_agree_with_sympy(monkeypatch):
    a, b, c = sp.symbols("a b c", real=True)
    assignments = [
        Assignment(a, x * y + sp.exp(sp.Float("0.1", 17) * x) * sp.Piecewise((0, mode), (y**2, True)), "a"),
        Assignment(b, a**sp.Float("2.5", 17) + sp.sin(a * z) + sp.Abs(x - y), "b"),  # Abs: by sympy
        Assignment(c, a * b / (1 + z**2) + sp.Piecewise((b, x >= 1), (a, True)), "c"),
    ]
    seeds = [x, y, z]
    point = {s: random.Random(1).uniform(0.5, 2.0) for s in seeds}
    results = []
    for use_engine in (True, False):
        program, gradient = _gradients(assignments, seeds, use_engine, monkeypatch)
        values = dict(point)
        values[mode] = False
        for step in assignments + program:
            values[step.target] = step.expr.subs(values)
        g = gradient(c.subs({}) * x + c)
        results.append({j: float(e.subs(values).subs(mode, False)) for j, e in g.items()})
    assert results[0].keys() == results[1].keys() == {0, 1, 2}
    for j in results[0]:
        assert results[0][j] == pytest.approx(results[1][j], rel=1e-13)
