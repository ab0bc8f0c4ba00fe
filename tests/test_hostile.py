"""Hostile and unusual input (issue 13): every bad input gives a clear error naming the place,
never a traceback, a hang or an exhausted memory; big but valid input works.

Inputs that hung or exhausted the memory before the fix run in a subprocess with a time-out.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
from fractions import Fraction

import numpy as np
import pytest
import sympy as sp

import fingerbg_compiler as fb
from fingerbg_compiler.expressions import to_sympy
from fingerbg_compiler.model import analyse
from fingerbg_compiler.simulation import ArgumentError
from fingerbg_compiler.syntax import MAX_MODEL_BYTES, parse_model

# A storage so that the model is complete; the expression under test is der(x).
HEAD = "fingerbg 1\nSe s(e = 1)\nI m(mass = 1)\ns -> m\nstate x = 0\n"
DER_LINE = 6


def error_of(text: str) -> str:
    with pytest.raises(fb.ModelError) as info:
        analyse(text)
    return str(info.value)


def check_in_subprocess(tmp_path, text: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """`fingerbg check` on `text`, bounded in time: for inputs that used to hang."""
    (tmp_path / "m.bg").write_text(text)
    return subprocess.run([sys.executable, "-m", "fingerbg_compiler.cli", "check", "m.bg"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=timeout, env=dict(os.environ))


def assert_model_error(proc: subprocess.CompletedProcess, expected: str) -> None:
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stderr.startswith(expected), proc.stderr


# --------------------------------------------------------------------------- nesting and long chains

TOO_DEEP = "error: expression nested too deeply: more than 100 levels of operators and function calls"


# Depth counts from the leaves (a name is 1), so the error is at the operator 100 levels up from
# the innermost name: in a chain of 300 written from the left, the one at index 200.
@pytest.mark.parametrize("expression, column", [
    ("sin(" * 300 + "t" + ")" * 300, 10 + 4 * 200),
    ("-" * 300 + "t", 10 + 200),
    ("(1+" * 300 + "1" + ")" * 300, 10 + 3 * 200 + 2),
    ("2^" * 300 + "t", 10 + 2 * 200 + 1),
], ids=["calls", "unary minus", "bracketed sums", "powers"])
def test_nesting_beyond_the_limit_is_a_located_error(expression, column):
    text = error_of(HEAD + f"der(x) = {expression}\n")
    assert text.startswith(f"<string>:{DER_LINE}:{column}: {TOO_DEEP}"), text[:200]


def test_nesting_at_the_limit_and_deep_brackets_are_accepted():
    analyse(HEAD + "der(x) = " + "sin(" * 99 + "t" + ")" * 99 + "\n")  # 100 levels
    analyse(HEAD + "der(x) = " + "(" * 10_000 + "t" + ")" * 10_000 + "\n")  # brackets alone are free


def test_long_chains_are_balanced_and_keep_their_value():
    """a - b + c ... and a * b / c ... of any length become trees of depth log2(n), with the value
    of the chain read from the left (checked exactly, with t = 1/2)."""
    ops = ["-" if k % 3 else "+" for k in range(1, 1000)]
    written = "t" + "".join(f" {op} t^{k}" for op, k in zip(ops, range(2, 1001)))
    factors = "".join(f" {'/' if k % 4 == 0 else '*'} {k}" for k in range(2, 101))
    exact_sum = Fraction(1, 2) + sum((1 if op == "+" else -1) * Fraction(1, 2 ** k) for op, k in zip(ops, range(2, 1001)))
    exact_product = Fraction(1)
    for k in range(2, 101):
        exact_product = exact_product / k if k % 4 == 0 else exact_product * k
    model = parse_model(HEAD + f"der(x) = {written}\noutput y = 1{factors}\n")
    half = lambda name: sp.Rational(1, 2)  # noqa: E731  (the only name is t)
    for tree, exact in ((model.ders[0].value, exact_sum), (model.outputs[0].value, exact_product)):
        depth, todo = 0, [(tree, 1)]
        while todo:
            node, d = todo.pop()
            depth = max(depth, d)
            todo += [(c, d + 1) for c in (getattr(node, "left", None), getattr(node, "right", None)) if c]
        assert depth <= 13  # log2(1000) + 3
        assert to_sympy(tree, half) == sp.Rational(exact.numerator, exact.denominator)


THOUSAND_TERMS = "".join(f" {'+-'[k % 2]} t^{k}/{k}" for k in range(1, 1001))  # 1 + sum (-1)^k t^k / k


@pytest.mark.slow
def test_a_sum_of_1000_terms_compiles_and_simulates_exactly():
    """Through a definition (flatten), the vector stage (a vector parameter), sympy, the C code and
    the reference: x(T) = c T + sum_k (-1)^k T^(k+1) / (k (k+1))."""
    model = fb.compile(f"""fingerbg 1
model Push(a)
    Se s(e = 1{THOUSAND_TERMS})
    s -> a
end
Push p
I m(mass = 1)
p.a -> m
param v = [1, 2]
param w = [{", ".join(str(k) for k in range(1, 41))}]
state x = 0
der(x) = v[2]*(1{THOUSAND_TERMS})
output square = dot(w, w)
""")

    def exact(T, c):
        return c * T + sum((-1) ** k * T ** (k + 1) / (k * (k + 1)) for k in range(1, 1001))

    for sim in (model, model.reference()):
        r = sim.simulate(t_end=1, dt=0.5, rtol=1e-10, atol=1e-12)
        assert r["m.p"][-1] == pytest.approx(exact(1, 1), abs=1e-7)
        assert r["x"][-1] == pytest.approx(2 * exact(1, 1), abs=1e-7)
        assert r["m.p"][1] == pytest.approx(exact(0.5, 1), abs=1e-7)
        assert r["square"][-1] == sum(k * k for k in range(1, 41))


# --------------------------------------------------------------------------- numbers and sizes

def test_long_integer_literal_is_a_located_error():
    text = error_of(HEAD + "der(x) = " + "1" * 5000 + "\n")
    assert text.startswith(f"<string>:{DER_LINE}:10: error: number 1111111111...1111111111 (5000 characters) is "
                           "out of the range of double precision")


@pytest.mark.parametrize("text, expected", [
    (HEAD + "der(x) = 1e400\n", f"<string>:{DER_LINE}:10: error: number 1e400 is out of the range of double"),
    (HEAD + "param v = [1, 2]\nder(x) = v[" + "9" * 5000 + "]\n",
     "<string>:7:12: error: number 9999999999...9999999999 (5000 characters) is out of the range of double"),
    (HEAD + "param v = [1, 2]\nder(x) = v[99999999999]\n",
     "<string>:7:12: error: index 99999999999 is out of range: a vector or matrix has at most 10000 entries"),
    ("fingerbg " + "1" * 5000 + "\nSe s(e = 1)\n",
     "<string>:1:10: error: unsupported language version 1111111111...1111111111 (5000 characters)"),
    ("fingerbg 1\nSe s(e = 1)\nC[" + "3" * 5000 + "] k(stiffness = 1)\ns -> k\n",
     "<string>:3:3: error: number 3333333333...3333333333 (5000 characters) is out of the range of double"),
], ids=["float literal", "long index", "large index", "long version", "long dimension"])
def test_huge_integers_elsewhere_are_located_errors(text, expected):
    assert error_of(text).startswith(expected)


@pytest.mark.slow
@pytest.mark.parametrize("line, expected", [
    ("der(x) = 10^10^10", "6:12: error: 10^10000000000 is out of the range of double precision (about 10^1.0e+10)"),
    ("der(x) = 10^(10^10/3)", "6:12: error: 10^(10000000000/3) is out of the range of double precision"),
    ("der(x) = 1.5^1e9", "6:13: error: 1.5^1.0e+9 is out of the range of double precision"),
    ("der(x) = (-2)^3001", "6:14: error: (-2)^3001 is out of the range of double precision"),
    ("param A = eye(100000)\nder(x) = A[1, 1]",
     "6:15: error: size 100000 is more than the limit of 10000 entries"),
    ("param A = zeros(1000, 1000)\nder(x) = A[1, 1]",
     "6:11: error: a 1000x1000 matrix has 1000000 entries, more than the limit of 10000"),
    ("param u = zeros(10000)\nparam A = u*transpose(u)\nder(x) = A[1, 1]",
     "7:12: error: a 10000x10000 matrix has 100000000 entries, more than the limit of 10000"),
])
def test_eager_evaluation_is_checked_first(tmp_path, line, expected):
    assert_model_error(check_in_subprocess(tmp_path, HEAD + line + "\n"), f"m.bg:{expected}")


def test_a_huge_multibond_is_refused_before_it_is_built(tmp_path):
    proc = check_in_subprocess(tmp_path, "fingerbg 1\nSe[2] s(e = 1)\nC[1000000000] k(stiffness = 1)\ns -> k\n")
    assert_model_error(proc, "m.bg:3:3: error: dimension 1000000000 is too large: a multibond has at most 10000 bonds")


def test_exact_powers_that_stay_in_range_still_work():
    tree = parse_model(HEAD + "der(x) = 2^(1/2) + 10^308/10^307 + (1000000001/1000000000)^1000000000\n").ders[0].value
    value = to_sympy(tree, lambda name: None)
    assert value.has(sp.sqrt(2))  # exact where it is cheap, in floating point where it is not
    assert float(value) == pytest.approx(math.sqrt(2) + 10 + math.e, rel=1e-8)


# --------------------------------------------------------------------------- imports

IMPORTING = 'fingerbg 1\nimport "{}"\nSe s(e = 1)\nI m(mass = 1)\ns -> m\n'


def _fifo(folder):
    os.mkfifo(folder / "fifo")
    return str(folder / "fifo")


def _huge_file(folder):
    path = folder / "huge.bg"
    with open(path, "wb") as fh:
        fh.truncate(MAX_MODEL_BYTES + 1)  # (sparse: no disk space used)
    return str(path)


@pytest.mark.parametrize("make, cause", [
    (lambda d: "/dev/zero", "/dev/zero is not a regular file (a device, FIFO or socket); a model is read from a file"),
    (_fifo, "is not a regular file (a device, FIFO or socket)"),
    (_huge_file, f"has {MAX_MODEL_BYTES + 1} bytes, more than the limit of {MAX_MODEL_BYTES} (16 MiB) for a model file"),
    (lambda d: str(d), "is a directory, not a model file"),
])
def test_imports_of_anything_but_a_regular_file_are_errors_at_the_import_line(tmp_path, make, cause):
    target = make(tmp_path)
    proc = check_in_subprocess(tmp_path, IMPORTING.format(target))
    assert_model_error(proc, f"m.bg:2:8: error: cannot import '{target}': ")
    assert cause in proc.stderr.splitlines()[0]


def test_a_model_path_that_is_a_device_is_an_error(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "fingerbg_compiler.cli", "check", "/dev/zero"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)
    assert_model_error(proc, "error: /dev/zero is not a regular file")


# --------------------------------------------------------------------------- simulate() arguments

ARGUMENTS_MODEL = """fingerbg 1
param k = 2
param rho = [1, 2, 3]
Se s(e = k + rho[2])
I m(mass = 1)
s -> m
state r = [0, 0]
der(r) = [1, 2]
output y = m.p
"""


@pytest.fixture(scope="module")
def small_model():
    return fb.compile(ARGUMENTS_MODEL)


@pytest.mark.parametrize("arguments, message", [
    (dict(t_end="abc"), "t_end must be a number, got 'abc'"),
    (dict(t_end=1, rtol=None), "rtol must be a number, got None"),
    (dict(t_end=1, params={1: 2}), "params: parameter names are strings, got 1"),
    (dict(t_end=1, params=[1]), "params must be a dict of parameter names to values, got [1]"),
    (dict(t_end=1, initial=5), "initial must be a dict of state names to values, got 5"),
    (dict(t_end=1, max_steps=1e30), "max_steps must be an integer from 1 to 9223372036854775807, got 1e+30"),
    (dict(t_end=1, max_steps=0), "max_steps must be positive, got 0"),
    (dict(t_end=1, max_order=2.5), "max_order must be an integer from 0 to 5, got 2.5"),
    (dict(t_end=1, h_max=-1), "h_max must be 0 (the solver's choice) or positive, got -1.0"),
    (dict(t_end=1, atol=[[1], [2, 3]]), "atol must be a number or one number per state, got [[1], [2, 3]]"),
    (dict(t_end=1, linear_solver=["x"]), "linear_solver must be one of auto, dense-fd, dense, klu, band, lu, got ['x']"),
    (dict(t_eval=[[0, 1], [2]]), "t_eval must be a one-dimensional sequence of numbers (the output times)"),
    (dict(t_eval=[[0, 1], [2, 3]]), "t_eval must be one-dimensional, got an array of shape (2, 2)"),
    (dict(t_end=1, dt=1e-320), "dt = 9.99989e-321 gives too many output times from 0 to 1, more than 10000000"),
    (dict(t_end=1, t0=float("nan")), "t0 must be a finite number, got nan"),
    (dict(t_end=1, params={"rho": 1.0}),
     "parameter 'rho' is a vector of 3 entries; give an array of shape (3,), not the single number 1.0"),
    (dict(t_end=1, params={"rho": "abc"}), "parameter 'rho' is a vector of 3 entries; give an array of numbers"),
    (dict(t_end=1, params={"k": 10 ** 400}), "parameter 'k' must be a number, got 1000000000000000000000000000..."),
    (dict(t_end=1, initial={"r": [1, 2]}), "state 'r' is a vector of 2 entries; set its entries one by one: r[1], r[2]"),
    (dict(t_end=1, dt=1e-3, max_result_bytes=1000),
     "the results would take 3.73e-05 GiB (1001 output times x (t, 3 states, 1 outputs) x 8 bytes), more than "
     "max_result_bytes = 1000"),
])
def test_bad_arguments_raise_argument_errors_naming_them(small_model, arguments, message):
    with pytest.raises(ArgumentError) as info:
        small_model.simulate(**arguments)
    assert str(info.value).startswith(message), str(info.value)


def test_good_arguments_of_unusual_types_still_work(small_model):
    r = small_model.simulate(t_eval=np.float64(0.5), max_steps=2000.0, params={"rho": np.array([1, 3, 5])},
                             initial={"r[2]": 1})
    assert r.t.tolist() == [0.5] and r["r[2]"][-1] == pytest.approx(2.0) and r["m.p"][-1] == pytest.approx(2.5)


def test_output_size_is_checked_in_bytes_before_allocating():
    """60 outputs x 10^7 rows would be 4.6 GiB: refused at once, before numpy allocates it."""
    outputs = "".join(f"output o{k} = {k}*m.p\n" for k in range(60))
    model = fb.compile("fingerbg 1\nSe s(e = 1)\nI m(mass = 1)\ns -> m\n" + outputs)
    with pytest.raises(ArgumentError) as info:
        model.simulate(t_end=9.999999, dt=1e-6)
    assert str(info.value).startswith("the results would take 4.62 GiB (10000000 output times x (t, 1 states, "
                                      "60 outputs) x 8 bytes), more than max_result_bytes = 2.147e+09 (2 GiB)")
    assert len(model.simulate(t_end=1, dt=1e-3, max_result_bytes=1e6).t) == 1001  # 0.5 MB: allowed


def test_nesting_at_the_limit_compiles_through_every_stage():
    """100 levels in a definition inside a definition, and in a state's derivative (so in the
    Jacobian): the C code, the reference and an independent quadrature agree."""
    from scipy.integrate import quad

    model = fb.compile(f"""fingerbg 1
model Inner(a)
    param g = 1
    Se s(e = {"sin(" * 98 + "g*t" + ")" * 98})
    s -> a
end
model Outer(a)
    Inner i
    i.a -> a
end
Outer o
I m(mass = 1)
o.a -> m
state x = 0.5
der(x) = -{"sin(" * 98 + "x" + ")" * 98}
""")

    def nested_sine(t):
        for _ in range(98):
            t = math.sin(t)
        return t

    c, ref = (sim.simulate(t_end=1, rtol=1e-10, atol=1e-12) for sim in (model, model.reference()))
    assert c["m.p"][-1] == pytest.approx(quad(nested_sine, 0, 1, epsabs=1e-13)[0], abs=1e-8)
    assert c["x"][-1] == pytest.approx(ref["x"][-1], abs=1e-8)


def test_a_huge_structural_dimension_is_refused_before_it_is_built(tmp_path):
    proc = check_in_subprocess(tmp_path, "fingerbg 1\nstructural N = 1000000000\nSe[2] s(e = 1)\n"
                                         "C[N] k(stiffness = 1)\ns -> k\n")
    assert_model_error(proc, "m.bg:4:1: error: dimension 1000000000 is too large: a multibond has at most 10000 bonds")
