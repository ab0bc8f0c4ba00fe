"""Parameter defaults: every function of the language survives the trip through `ModelInfo`'s JSON
tree (a fresh compile and a compile loaded from the cache give the value `math` gives), a default
the tree cannot carry is evaluated from its expression, and parameters named like functions
(`param sqrt = 4`) do not shadow them."""
import json
import math
from collections import OrderedDict
from unittest import mock

import numpy as np
import pytest
import sympy as sp

import fingerbg_compiler as fb
from fingerbg_compiler import info as info_module
from fingerbg_compiler import model as model_module
from fingerbg_compiler.expressions import FUNCTIONS

ASINH_DRIVE = """fingerbg 1
param a = 2
param b = asinh(a)
Se drive(e = b)
I mass(mass = 1)
drive -> mass
"""


def test_issue_example_asinh_default_drives_the_mass():
    """Constant force b = asinh(a) on a unit mass from rest: p(t) = asinh(a) t."""
    model = fb.compile(ASINH_DRIVE)
    for params, a in ((None, 2.0), ({"a": 3.0}, 3.0)):
        c = model.simulate(t_end=1, dt=0.5, params=params, rtol=1e-10, atol=1e-12)
        ref = model.reference().simulate(t_end=1, dt=0.5, params=params, rtol=1e-10, atol=1e-12)
        assert c["mass.p"][-1] == pytest.approx(math.asinh(a), rel=1e-9)
        assert ref["mass.p"][-1] == pytest.approx(math.asinh(a), rel=1e-9)
    assert math.asinh(2) == pytest.approx(1.4436354751788103)


A, C = 0.7, -1.3  # the parameters the defaults below read
# function -> (default written in the model, its value by math as a function of a and c)
CASES = {
    "sin": ("sin(a)", lambda a, c: math.sin(a)),
    "cos": ("cos(a)", lambda a, c: math.cos(a)),
    "tan": ("tan(a)", lambda a, c: math.tan(a)),
    "asin": ("asin(a)", lambda a, c: math.asin(a)),
    "acos": ("acos(a)", lambda a, c: math.acos(a)),
    "atan": ("atan(a)", lambda a, c: math.atan(a)),
    "atan2": ("atan2(a, c)", lambda a, c: math.atan2(a, c)),
    "sinh": ("sinh(a)", lambda a, c: math.sinh(a)),
    "cosh": ("cosh(a)", lambda a, c: math.cosh(a)),
    "tanh": ("tanh(a)", lambda a, c: math.tanh(a)),
    "asinh": ("asinh(a)", lambda a, c: math.asinh(a)),
    "acosh": ("acosh(1 + a)", lambda a, c: math.acosh(1 + a)),
    "atanh": ("atanh(a)", lambda a, c: math.atanh(a)),
    "exp": ("exp(a)", lambda a, c: math.exp(a)),
    "log": ("log(a)", lambda a, c: math.log(a)),
    "sqrt": ("sqrt(a)", lambda a, c: math.sqrt(a)),
    "abs": ("abs(c)", lambda a, c: abs(c)),
    "sign": ("sign(c) + 10*sign(a) + 100*sign(a - a*1)", lambda a, c: math.copysign(1, c) + 10 * math.copysign(1, a)),
    "min": ("min(a, c, 0.5)", lambda a, c: min(a, c, 0.5)),
    "max": ("max(a, c)", lambda a, c: max(a, c)),
    "if": ("if(a > c and not c > 0, a, c) + if(a == 0.7, 1, 2)",
           lambda a, c: (a if a > c and not c > 0 else c) + (1 if a == 0.7 else 2)),
    "step": ("step(c) + 10*step(a)", lambda a, c: float(c >= 0) + 10 * float(a >= 0)),
    "ramp": ("ramp(c) + 10*ramp(a)", lambda a, c: max(c, 0) + 10 * max(a, 0)),
}

DEFAULTS_MODEL = "\n".join(
    ["fingerbg 1", f"param a = {A}", f"param c = {C}"]
    + [f"param f_{name} = {text}" for name, (text, _) in CASES.items()]
    + ["Se drive(e = f_sin)", "I mass(mass = 1)", "drive -> mass", ""])


def test_every_function_of_the_language_has_a_case():
    assert set(CASES) == set(FUNCTIONS)


@pytest.fixture(scope="module")
def fresh_and_cached(tmp_path_factory):
    """The defaults model compiled in full, then loaded from the cache (the JSON tree only)."""
    cache = tmp_path_factory.mktemp("defaults_cache")
    with mock.patch.object(model_module, "_FRONTENDS", OrderedDict()):
        fresh = fb.compile(DEFAULTS_MODEL, cache_dir=cache)
        model_module._FRONTENDS.clear()  # as in a new process: only the cache is left
        cached = fb.compile(DEFAULTS_MODEL, cache_dir=cache)
    assert fresh._front is not None and cached._front is None and fresh.info.cacheable
    return fresh, cached


@pytest.mark.parametrize("name", sorted(CASES))
def test_default_round_trips_through_the_cache(fresh_and_cached, name):
    _, expected = CASES[name]
    for model in fresh_and_cached:
        for a, c in ((A, C), (0.2, 0.4), (0.45, -2.5)):  # (a in (0, 1): asin, atanh and log take it)
            params = {"a": a, "c": c} if (a, c) != (A, C) else None
            got = model.parameter_vector(params)[model.parameter_names.index(f"f_{name}")]
            assert got == pytest.approx(expected(a, c), rel=1e-14, abs=1e-15), (model._front is None, a, c)


def test_the_cached_defaults_drive_the_compiled_model(fresh_and_cached):
    for model in fresh_and_cached:
        r = model.simulate(t_end=1, dt=1, params={"a": 0.25}, rtol=1e-10, atol=1e-12)
        assert r["mass.p"][-1] == pytest.approx(math.sin(0.25), rel=1e-9)


def test_a_default_outside_the_tree_is_evaluated_not_replaced(tmp_path):
    """A default the JSON tree cannot carry (here: asinh taken out of its vocabulary) is evaluated
    from its expression, and the model is not written to the cache."""
    functions = {f: g for f, g in info_module._FUNCTIONS.items() if f is not sp.asinh}
    with mock.patch.object(info_module, "_FUNCTIONS", functions), \
            mock.patch.object(model_module, "_FRONTENDS", OrderedDict()), \
            mock.patch.object(model_module, "_INFOS", {}):
        model = fb.compile(ASINH_DRIVE, cache_dir=tmp_path)
        assert not model.info.cacheable
        assert not list((tmp_path / "models").rglob("*.json"))
        assert model.defaults["b"] == pytest.approx(math.asinh(2), rel=1e-15)
        assert model.parameter_vector({"a": 5})[1] == pytest.approx(math.asinh(5), rel=1e-15)
        assert model.simulate(t_end=1, dt=1)["mass.p"][-1] == pytest.approx(math.asinh(2), rel=1e-6)


@pytest.mark.parametrize("damage", [["system", 1], ["p", 7], ["sin"], ["+", "1"], {"p": 0}, True])
def test_a_damaged_tree_in_the_cache_is_compiled_again(tmp_path, damage):
    with mock.patch.object(model_module, "_FRONTENDS", OrderedDict()), mock.patch.object(model_module, "_INFOS", {}):
        fb.compile(ASINH_DRIVE, cache_dir=tmp_path)
        (path,) = (tmp_path / "models").rglob("*.json")
        data = json.loads(path.read_text())
        data["defaults"][1] = [damage, [0]] if damage is not True else True
        path.write_text(json.dumps(data))
        with pytest.raises(ValueError):
            info_module.ModelInfo.from_json(path.read_text())
        model_module._FRONTENDS.clear()
        model = fb.compile(ASINH_DRIVE, cache_dir=tmp_path)
        assert model._front is not None  # not loaded from the damaged entry
        assert model.defaults["b"] == pytest.approx(math.asinh(2), rel=1e-15)


def test_piecewise_defaults_evaluate_only_the_branch_taken():
    model = fb.compile("fingerbg 1\nparam a = -1\nparam b = if(a > 0, sqrt(a), log(-a) + 3)\n"
                       "Se s(e = b)\nI m(mass = 1)\ns -> m\n")
    assert model.defaults["b"] == 3.0
    assert model.parameter_vector({"a": 4})[1] == 2.0
    with pytest.raises(fb.ArgumentError if hasattr(fb, "ArgumentError") else Exception, match="'b'"):
        model.parameter_vector({"a": 0})  # log(0)


@pytest.mark.parametrize("name, function", [("sqrt", math.sqrt), ("exp", math.exp), ("sin", math.sin),
                                            ("log", math.log), ("abs", abs)])
def test_a_parameter_named_like_a_function(name, function):
    """`param sqrt = 4` used as a value and sqrt() used as a function, in a default, a law and an
    initial value: with p0 = v, a constant force b + f(v) with b = f(v) + v, p(1) = v + 2 f(v) + v."""
    model = fb.compile(f"fingerbg 1\nparam {name} = 4\nparam b = {name}({name}) + {name}\n"
                       f"Se s(e = b + {name}({name}))\nI m(mass = 1, p0 = {name})\ns -> m\n"
                       f"output o = {name}*m.p\n")
    expected = 4 + 2 * function(4) + 4
    c = model.simulate(t_end=1, dt=0.5, rtol=1e-10, atol=1e-12)
    ref = model.reference().simulate(t_end=1, dt=0.5, rtol=1e-10, atol=1e-12)
    assert model.defaults["b"] == pytest.approx(function(4) + 4, rel=1e-15)
    for r in (c, ref):
        assert r["m.p"][-1] == pytest.approx(expected, rel=1e-9)
        assert np.allclose(r["o"], 4 * r["m.p"], rtol=1e-12)


def test_slope_of_a_default_is_its_derivative():
    """info.slope (the total derivative of a default for the sensitivities) against sympy's derivative of the
    same expression, for every function the tree carries, a piecewise and Min/Max."""
    a, b = sp.symbols("a b", real=True)
    index = {a: 0, b: 1}
    values = {0: 0.3, 1: 1.7}
    tangent = {0: 1.0, 1: -0.5}  # d a/d theta, d b/d theta
    expressions = [a * b + 3, a ** b, b ** 2 / a, sp.sin(a) * sp.cos(b), sp.tan(a), sp.asin(a), sp.acos(a),
                   sp.atan(b), sp.atan2(a, b), sp.sinh(a), sp.cosh(b), sp.tanh(a), sp.asinh(b), sp.acosh(b),
                   sp.atanh(a), sp.exp(a) * sp.log(b), sp.Abs(a - b), sp.Min(a, b), sp.Max(a, b, 1),
                   sp.Piecewise((a ** 2, a > 1), (b * a, True)), sp.sqrt(a * b)]
    theta = sp.Symbol("theta", real=True)
    path = {a: values[0] + tangent[0] * theta, b: values[1] + tangent[1] * theta}
    for expr in expressions:
        value, derivative = info_module.slope(info_module.encode(expr, index), values, tangent)
        assert value == pytest.approx(float(expr.subs({a: values[0], b: values[1]})), rel=1e-13)
        exact = float(sp.diff(expr.subs(path), theta).subs(theta, 0))
        assert derivative == pytest.approx(exact, rel=1e-12, abs=1e-15), expr
