"""The analytic Jacobian (symbolic, through the assignment sequence) against finite differences."""
from pathlib import Path

import numpy as np
import pytest

import fingerbg_compiler as fb

EXAMPLES = sorted((Path(__file__).resolve().parent.parent / "models" / "examples").glob("*.bg"))

NONLINEAR = """fingerbg 1
param k = 3
param c = 0.7
param v0 = 0.2
Se drive(e = sin(t))
I m(f = p/(1 + p^2/10))
C s(e = k*q + q^3 + max(q, 0.1)^2)
R fr(e = c*tanh(f/v0) + abs(f)*f)
1 v
drive -> v -> m, s, fr
"""


def central_differences(model, t, x, h=1e-6):
    n = len(x)
    jac = np.zeros((n, n))
    for j in range(n):
        step = h * max(1.0, abs(x[j]))
        up, down = x.copy(), x.copy()
        up[j] += step
        down[j] -= step
        jac[:, j] = (model.rhs(t, up) - model.rhs(t, down)) / (2 * step)
    return jac


@pytest.mark.parametrize("source", EXAMPLES + [NONLINEAR], ids=lambda s: getattr(s, "name", "nonlinear"))
def test_analytic_jacobian_matches_finite_differences(source):
    model = fb.compile(source)
    rng = np.random.default_rng(7)
    for _ in range(5):
        x = rng.normal(size=len(model.state_names))
        t = float(rng.uniform(0, 3))
        analytic = model.jacobian(t, x)
        numeric = central_differences(model, t, x)
        scale = max(1.0, np.max(np.abs(numeric)))
        assert np.max(np.abs(analytic - numeric)) < 1e-6 * scale


def test_sparsity_pattern_is_structural():
    # Two decoupled oscillators: no entry may couple them.
    model = fb.compile("""fingerbg 1
Se f1(e = 1)
I m1(mass = 1)
C k1(stiffness = 4)
1 a
f1 -> a -> m1, k1
Se f2(e = 2)
I m2(mass = 2)
C k2(stiffness = 9)
1 b
f2 -> b -> m2, k2
""")
    jac = model.equations.jacobian
    pattern = {(r, c) for r, c, _ in jac.entries}
    names = model.state_names
    first, second = {names.index("m1.p"), names.index("k1.q")}, {names.index("m2.p"), names.index("k2.q")}
    assert not any((r in first) != (c in first) for r, c in pattern)
    assert not any((r in second) != (c in second) for r, c in pattern)
    assert all((j, j) in pattern for j in range(len(names)))  # diagonal always stored
    assert jac.column_pointers()[-1] == jac.nnz == len(pattern)


@pytest.mark.parametrize("source", EXAMPLES, ids=lambda p: p.name)
def test_linear_solvers_agree(source):
    model = fb.compile(source)
    runs = {ls: model.simulate(t_end=2.0, dt=0.05, rtol=1e-10, atol=1e-12, linear_solver=ls)
            for ls in ("dense-fd", "dense", "klu")}
    scale = np.maximum(np.max(np.abs(runs["dense-fd"].states), axis=0), 1e-12)
    for ls in ("dense", "klu"):
        assert runs[ls].stats["linear_solver"] == ls
        assert runs[ls].stats["lin_rhs_evals"] == 0  # no difference quotients: the analytic Jacobian is used
        assert np.max(np.abs(runs[ls].states - runs["dense-fd"].states) / scale) < 1e-6


def test_reference_jacobian_equals_compiled():
    model = fb.compile(NONLINEAR)
    reference = model.reference("scipy")
    x = np.array([0.3, -0.4])
    assert np.allclose(reference.jacobian(0.5, x), model.jacobian(0.5, x), rtol=1e-13, atol=1e-13)


def test_profile_reports_costs_and_shares():
    model = fb.compile(EXAMPLES[0])
    for solver in ("dense", "klu"):
        prof = model.profile(t_end=2, dt=0.01, linear_solver=solver, repeats=200)
        assert prof["linear_solver"] == solver
        assert prof["rhs_ns"] > 0 and prof["jacobian_ns"] > 0 and prof["lin_setup_ns"] > 0 and prof["lin_solve_ns"] > 0
        shares = [prof[k] for k in ("share_rhs", "share_jacobian", "share_linear_solver", "share_cvode_rest")]
        assert all(0 <= v <= 1 for v in shares) and sum(shares) == pytest.approx(1, abs=0.2)
        assert prof["simulation_s"] > 0 and prof["steps"] > 0
