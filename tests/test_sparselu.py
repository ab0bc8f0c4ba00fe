"""The generated sparse LU (fingerbg_compiler/sparselu.py, templates/sparse_lu.c.j2, FBG_LINSOL_LU).

Checked against independent answers: numpy's dense solve of the same matrix (the generated factor
and solve compiled on their own), KLU's trajectories (the same model run with linear_solver="klu"),
a closed form, and the fallback to KLU on matrices whose static pivot fails.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cffi
import numpy as np
import pytest

import fingerbg_compiler as fb
from fingerbg_compiler import codegen, sparselu

REPO = Path(__file__).resolve().parent.parent
EXAMPLES = sorted((REPO / "models" / "examples").glob("*.bg"))
SUNDIALS_7 = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "fingerbg-sundials" / "sundials-7.1.1-release"

_FFI = cffi.FFI()
_FFI.cdef("int h_factor(const double *m, double *lu, double tol); void h_solve(const double *lu, double *b);")


def compiled_lu(tmp_path, n, rows, cols, tag, ordering="amd"):
    """The generated factor and solve of a pattern, compiled alone into a shared library."""
    plan = sparselu.plan(n, rows, cols, ordering)
    text = codegen._environment().get_template("sparse_lu.c.j2").render(
        lu=sparselu.template_context(plan, [f"s{i}" for i in range(n)]))
    source = tmp_path / f"{tag}.c"
    source.write_text("#include <math.h>\n" + text + "\nint h_factor(const double *m, double *lu, double tol) "
                      "{ return model_lu_factor(m, lu, tol); }\nvoid h_solve(const double *lu, double *b) "
                      "{ model_lu_solve(lu, b); }\n")
    library = tmp_path / f"{tag}.so"
    subprocess.run(["gcc", "-O1", "-std=c99", "-fPIC", "-shared", "-Wall", "-Werror", "-Wno-unused-const-variable", "-o", str(library),
                    str(source)], check=True)
    return plan, _FFI.dlopen(str(library))


def m_values(plan, matrix):
    """M's nonzeros in the plan's CSC order."""
    return np.array([matrix[plan.m_rowind[k], j] for j in range(plan.n)
                     for k in range(plan.m_colptr[j], plan.m_colptr[j + 1])])


def factor_and_solve(plan, lib, matrix, b, tol=1e-3):
    lu = np.zeros(plan.n_values)
    failed = lib.h_factor(_FFI.from_buffer("double[]", m_values(plan, matrix)), _FFI.from_buffer("double[]", lu), tol)
    x = b.copy()
    if failed < 0:
        lib.h_solve(_FFI.from_buffer("double[]", lu), _FFI.from_buffer("double[]", x))
    return failed, x


def random_pattern(rng, n, density, diagonal):
    mask = rng.random((n, n)) < density
    np.fill_diagonal(mask, diagonal)
    mask[np.arange(1, n), np.arange(n - 1)] = True  # connected
    rows, cols = np.nonzero(mask.T)  # column by column
    return [int(r) for r in cols], [int(c) for c in rows]


@pytest.mark.parametrize("form", ["straight-line", "column kernel"])
@pytest.mark.parametrize("ordering", ["amd", "minimum-degree"])
def test_factor_and_solve_match_numpy(tmp_path, monkeypatch, form, ordering):
    monkeypatch.setattr(sparselu, "STRAIGHT_LINE_MAX_OPS", 10**9 if form == "straight-line" else -1)
    rng = np.random.default_rng(7)
    for trial, (n, density, diagonal) in enumerate([(1, 1.0, True), (7, 0.3, False), (40, 0.1, True),
                                                    (60, 0.05, False)]):
        rows, cols = random_pattern(rng, n, density, diagonal)
        plan, lib = compiled_lu(tmp_path, n, rows, cols, f"t{trial}", ordering)
        assert plan.straight_line == (form == "straight-line")
        jac = np.zeros((n, n))
        jac[rows, cols] = rng.standard_normal(len(rows))
        matrix = np.eye(n) - 0.1 * jac
        b = rng.standard_normal(n)
        failed, x = factor_and_solve(plan, lib, matrix, b)
        assert failed == -1
        np.testing.assert_allclose(x, np.linalg.solve(matrix, b), rtol=1e-10, atol=1e-12)


def test_fill_in_is_that_of_the_dense_elimination(tmp_path):
    """The symbolic fill (and so the positions the C writes) cover every nonzero of the dense LU of
    the permuted matrix: a plan missing one would give wrong factors, which the solve checks above
    would catch only for some values."""
    rng = np.random.default_rng(3)
    n = 30
    rows, cols = random_pattern(rng, n, 0.08, True)
    plan = sparselu.plan(n, rows, cols)
    a = np.zeros((n, n))
    a[rows, cols] = rng.standard_normal(len(rows))
    a += 10 * np.eye(n)
    p = list(plan.perm)
    a = a[np.ix_(p, p)]
    for k in range(n):  # dense elimination without pivoting
        a[k + 1:, k] /= a[k, k]
        a[k + 1:, k + 1:] -= np.outer(a[k + 1:, k], a[k, k + 1:])
    assert np.count_nonzero(a) <= plan.lu_nnz
    assert plan.ordering == "AMD"


def kernel_factors(plan, lu):
    """L (unit diagonal) and U, dense in pivot order, from the column kernel's buffer
    (sparselu._column_context's layout: L's columns, U's columns, the inverse pivots)."""
    context = sparselu.template_context(plan, [f"s{i}" for i in range(plan.n)])
    step = {state: k for k, state in enumerate(plan.perm)}
    n, lower, upper = plan.n, np.eye(plan.n), np.zeros((plan.n, plan.n))
    for j in range(n):
        for p in range(context["l_start"][j], context["l_start"][j + 1]):
            lower[step[context["l_row"][p]], j] = lu[p]
        for t in range(context["u_start"][j], context["u_start"][j + 1]):
            upper[step[context["u_row"][t]], j] = lu[context["l_nnz"] + t]
        upper[j, j] = 1.0 / lu[context["l_nnz"] + context["u_nnz"] + j]
    return lower, upper


def test_column_kernel_factors_are_the_dense_elimination(tmp_path, monkeypatch):
    """The column kernel's L and U, read from its buffer, multiply back to the permuted matrix
    and equal numpy's elimination without pivoting of it (so the layout and every entry are
    right, not only the solves); the work vector is left at zero for the next factorisation."""
    monkeypatch.setattr(sparselu, "STRAIGHT_LINE_MAX_OPS", -1)
    rng = np.random.default_rng(11)
    n = 50
    rows, cols = random_pattern(rng, n, 0.08, True)
    plan, lib = compiled_lu(tmp_path, n, rows, cols, "kernel")
    matrix = np.eye(n)
    matrix[rows, cols] += 0.3 * rng.standard_normal(len(rows))
    lu = np.full(plan.n_values, np.nan)  # the kernel must not read what it has not written
    assert lib.h_factor(_FFI.from_buffer("double[]", m_values(plan, matrix)), _FFI.from_buffer("double[]", lu), 1e-8) == -1
    assert not np.isnan(lu[:plan.n_values - n]).any()
    np.testing.assert_array_equal(lu[plan.n_values - n:], 0.0)
    lower, upper = kernel_factors(plan, lu)
    p = list(plan.perm)
    a = matrix[np.ix_(p, p)]
    np.testing.assert_allclose(lower @ upper, a, atol=1e-13)
    for k in range(n):  # numpy's own elimination, no pivoting
        a[k + 1:, k] /= a[k, k]
        a[k + 1:, k + 1:] -= np.outer(a[k + 1:, k], a[k, k + 1:])
    np.testing.assert_allclose(np.tril(a, -1) + np.eye(n), lower, atol=1e-13)
    np.testing.assert_allclose(np.triu(a), upper, rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("form", ["straight-line", "column kernel"])
def test_zero_and_small_pivots_are_refused(tmp_path, monkeypatch, form):
    """A zero pivot, and one below tol times its column, stop the factorisation at it."""
    monkeypatch.setattr(sparselu, "STRAIGHT_LINE_MAX_OPS", 10**9 if form == "straight-line" else -1)
    plan, lib = compiled_lu(tmp_path, 2, [0, 1, 0, 1], [0, 0, 1, 1], "two")
    assert plan.perm == (0, 1)
    b = np.array([1.0, 2.0])
    assert factor_and_solve(plan, lib, np.array([[0.0, 1.0], [1.0, 0.0]]), b)[0] == 0
    assert factor_and_solve(plan, lib, np.array([[1e-4, 1.0], [1.0, 1.0]]), b)[0] == 0
    assert factor_and_solve(plan, lib, np.array([[1.0, 1.0], [1.0, 1.0]]), b)[0] == 1  # singular: u_11 = 0
    assert factor_and_solve(plan, lib, np.array([[1e-9, 1.0], [1.0, 1.0]]), b, tol=1e-8)[0] == 0
    assert factor_and_solve(plan, lib, np.array([[1e-4, 1.0], [1.0, 1.0]]), b, tol=1e-8)[0] == -1
    failed, x = factor_and_solve(plan, lib, np.array([[2e-3, 1.0], [1.0, 1.0]]), b)  # just above the test
    assert failed == -1
    np.testing.assert_allclose(x, np.linalg.solve([[2e-3, 1.0], [1.0, 1.0]], b), rtol=1e-12)


@pytest.fixture(scope="module")
def examples(fingerbg_cache):
    return {path.stem: fb.compile(path) for path in EXAMPLES}


def agree(model, t_end, dt, rel, **options):
    """The run with the generated LU against the run with KLU: within `rel` of the states' amplitude."""
    klu = model.simulate(t_end=t_end, dt=dt, linear_solver="klu", **options)
    lu = model.simulate(t_end=t_end, dt=dt, linear_solver="lu", **options)
    assert lu.stats["linear_solver"] == "lu"
    scale = np.maximum(np.abs(klu.states).max(axis=0), 1e-300)
    error = (np.abs(lu.states - klu.states) / scale).max()
    assert error <= rel, f"{model!r}: generated LU against KLU {error:.2e} > {rel:.0e}"
    return lu, klu


def newton_matrix(model, gamma):
    """I - gamma J with the model's analytic Jacobian at its initial state (dense)."""
    n = len(model.state_names)
    params = model.parameter_vector(None)
    x = np.ascontiguousarray(model.initial_state(params), dtype=float)
    p = model._with_modes(0.0, x, params)
    jx = np.zeros(len(model.info.jacobian_rows))
    ffi = model._ffi
    assert model._lib.fbgm_jacobian(0.0, ffi.from_buffer("double[]", x), ffi.from_buffer("double[]", p),
                                    ffi.from_buffer("double[]", jx)) == 0
    jac = np.zeros((n, n))
    jac[list(model.info.jacobian_rows), list(model.info.jacobian_cols)] = jx
    return np.eye(n) - gamma * jac


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.stem)
def test_examples_solve_to_rounding_and_agree_with_klu(examples, path, tmp_path):
    """The generated solve of each example's Newton matrix equals numpy's to rounding (relative to
    the condition number) wherever its pivots pass; whole runs follow KLU's within the integration
    error (both at rtol 1e-10: they differ by the Newton iterates, which stop at the tolerance)."""
    model = examples[path.stem]
    n = len(model.state_names)
    plan, lib = compiled_lu(tmp_path, n, model.info.jacobian_rows, model.info.jacobian_cols, path.stem)
    rng = np.random.default_rng(0)
    for gamma in (1e-3, 1e-1):
        matrix = newton_matrix(model, gamma)
        b = rng.standard_normal(n)
        failed, x = factor_and_solve(plan, lib, matrix, b)
        if failed < 0:
            exact = np.linalg.solve(matrix, b)
            bound = 1e-13 * np.linalg.cond(matrix) * np.abs(exact).max()
            assert np.abs(x - exact).max() <= bound
    lu, klu = agree(model, 2.0, 0.01, 2e-6, rtol=1e-10, atol=1e-12, max_steps=10**6)
    assert lu.stats["steps"] == pytest.approx(klu.stats["steps"], rel=0.15, abs=3)


def test_auto_takes_the_straight_line_lu_where_klu_was(examples):
    """choose_linear_solver: KLU's place goes to the generated LU (here straight-line; the
    fingers' column kernel: test_fingers_agree_with_klu); dense stays dense."""
    tendon = examples["tendon_over_hooks"]
    plan = sparselu.plan(len(tendon.state_names), tendon.info.jacobian_rows, tendon.info.jacobian_cols)
    assert plan.straight_line
    assert tendon.simulate(t_end=0.1, dt=0.01).stats["linear_solver"] == "lu"
    assert examples["mass_spring_damper"].simulate(t_end=0.1, dt=0.01).stats["linear_solver"] == "dense"


FALLBACK_MODEL = """fingerbg 1
# An undamped mass and spring: x(t) = x0 cos(w t), w = sqrt(k/m).
param m = 1.0
param k = 1.0
param x0 = 0.1
I mass(mass = m)
C spring(stiffness = k, q0 = x0)
1 v
v -> mass, spring
output x = spring.q
"""


def test_fallback_to_klu_on_a_failing_pivot(fingerbg_cache):
    """M = [[1, -g/m], [g k, 1]] for (q, p): the first pivot (1) fails the runtime's test (1e-8)
    next to g/m or g k above 1e8.
    The parameters make the column of the first pivot the large one: the run falls back to KLU on
    those setups, and still follows the closed form and KLU's run."""
    model = fb.compile(FALLBACK_MODEL)
    n = len(model.state_names)
    plan = sparselu.plan(n, model.info.jacobian_rows, model.info.jacobian_cols)
    first = model.state_names[plan.perm[0]]
    # the first pivot's column holds -g/m (p first) or g k (q first): make that one large
    params = {"m": 1e-12, "k": 1e-12} if first.endswith(".p") else {"m": 1e12, "k": 1e12}
    t = np.linspace(0, 20, 201)
    lu, klu = agree(model, 20.0, 0.1, 1e-6, params=params, rtol=1e-10, atol=1e-14, max_steps=10**6)
    assert lu.stats["lu_fallbacks"] > 0
    assert lu.stats["lu_fallbacks"] < lu.stats["lin_setups"]  # not all: the small steps at the start pass
    np.testing.assert_allclose(lu["x"], 0.1 * np.cos(t), atol=1e-7)
    assert klu.stats["lu_fallbacks"] == 0


def test_lu_refused_without_a_generated_factorisation(fingerbg_cache, monkeypatch):
    monkeypatch.setattr(sparselu, "MAX_OPS", -1)
    model = fb.compile(FALLBACK_MODEL.replace("param x0 = 0.1", "param x0 = 0.2"))
    with pytest.raises(fb.SimulationError, match="FBG_LINSOL_LU needs the model's generated sparse LU"):
        model.simulate(t_end=1.0, dt=0.1, linear_solver="lu")
    assert model.simulate(t_end=1.0, dt=0.1).stats["linear_solver"] != "lu"


@pytest.mark.finger
@pytest.mark.parametrize("variant", ["index_finger_planar.bg", "index_finger.bg"])
def test_fingers_agree_with_klu(fingerbg_cache, variant):
    """Scenario 1 (EDC 4 N, EIP 3 N ramped over 0.2 s), 0.3 s, at a tight tolerance."""
    model = fb.compile(REPO / "models" / "finger" / variant)
    assert model.simulate(t_end=1e-3, dt=1e-3).stats["linear_solver"] == "lu"  # the column kernel, where KLU was
    agree(model, 0.3, 1e-3, 1e-5, params={"F_EDC": 4.0, "F_EIP": 3.0, "t_ramp": 0.2}, rtol=1e-9, atol=1e-12,
          max_steps=10**7)


_SUNDIALS_7_RUN = """
import sys, numpy as np, fingerbg_compiler as fb
from fingerbg_compiler import build
assert build.sundials_version().startswith("7."), build.sundials_version()
model = fb.compile(sys.argv[1])
params = {"m": 1e-12, "k": 1e-12} if sys.argv[2] == "p" else {"m": 1e12, "k": 1e12}
klu = model.simulate(t_end=20.0, dt=0.1, linear_solver="klu", params=params, rtol=1e-10, atol=1e-14)
lu = model.simulate(t_end=20.0, dt=0.1, linear_solver="lu", params=params, rtol=1e-10, atol=1e-14)
assert lu.stats["linear_solver"] == "lu" and lu.stats["lu_fallbacks"] > 0
assert np.abs(lu.states - klu.states).max() < 1e-6 * np.abs(klu.states).max()
print("ok", lu.stats["lu_fallbacks"], lu.stats["lin_setups"])
"""


@pytest.mark.slow
@pytest.mark.skipif(not (SUNDIALS_7 / "include" / "sundials").is_dir(),
                    reason="SUNDIALS 7.1.1 not built (scripts/build_sundials.sh 7.1.1)")
def test_sundials_7_runs_the_generated_lu(tmp_path):
    """The generated LU's SUNLinearSolver and its KLU fallback against SUNDIALS 7 (a fresh process:
    one process links one SUNDIALS)."""
    source = tmp_path / "oscillator.bg"
    source.write_text(FALLBACK_MODEL)
    plan = sparselu.plan(2, [0, 1], [1, 0])  # the oscillator's pattern: q' = p/m, p' = -k q
    model_states = fb.load_equations(source).states
    first = "p" if model_states[plan.perm[0]].name.endswith(".p") else "q"
    env = dict(os.environ, SUNDIALS_DIR=str(SUNDIALS_7), FINGERBG_CACHE=str(tmp_path / "cache"),
               PYTHONPATH=str(REPO))
    done = subprocess.run([sys.executable, "-c", _SUNDIALS_7_RUN, str(source), first], env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.startswith("ok")
