"""The band linear solver: bandwidths from the Jacobian's pattern, same answers as dense, the
automatic choice, profiling and errors."""
import numpy as np
import pytest

import fingerbg_compiler as fb
from fingerbg_compiler import sparselu
from fingerbg_compiler.simulation import ArgumentError


def mass_spring_chain(n: int, interleaved: bool = True) -> str:
    """n masses in a row joined by springs, the first tied to ground and driven.  The states are
    numbered in declaration order: masses and springs interleaved give a half-bandwidth of 1,
    all masses before all springs give a half-bandwidth of about n."""
    masses = [f"I m{i}(mass = 1 + 0.05*{i % 4})" for i in range(1, n + 1)]
    springs = [f"C k{i}(stiffness = 1e4*(1 + 0.1*{i % 3}))" for i in range(1, n)]
    if interleaved:
        elements = [e for pair in zip(masses, springs + [None]) for e in pair if e]
    else:
        elements = masses + springs
    lines = ["fingerbg 1", "Se drive(e = sin(3*t))", "C k0(stiffness = 1e4, q0 = 0.01)", *elements]
    lines += [f"1 v{i}\nR d{i}(resistance = 0.5)" for i in range(1, n + 1)]
    lines += [f"0 s{i}" for i in range(1, n)]
    lines += ["drive -> v1", "v1 -> k0"]
    lines += [f"v{i} -> m{i}, d{i}" for i in range(1, n + 1)]
    lines += [f"v{i} -> s{i}\ns{i} -> k{i}, v{i + 1}" for i in range(1, n)]
    lines += [f"output tip = v{n}.f"]
    return "\n".join(lines) + "\n"


SIM = {"t_end": 2.0, "dt": 0.05, "rtol": 1e-10, "atol": 1e-12}


@pytest.fixture(scope="module")
def banded():
    return fb.compile(mass_spring_chain(8))


@pytest.fixture(scope="module")
def wide():
    return fb.compile(mass_spring_chain(8, interleaved=False))


def test_bandwidths_from_the_pattern(banded, wide):
    jac = banded.equations.jacobian
    assert jac.bandwidths() == (1, 1)
    rows_cols = [(r, c) for r, c, _ in jac.entries]
    assert all(abs(r - c) <= 1 for r, c in rows_cols)
    upper, lower = wide.equations.jacobian.bandwidths()
    assert upper >= 7 and lower >= 7
    # the runtime derives the same numbers from the CSC arrays and reports them
    for model in (banded, wide):
        stats = model.simulate(t_end=0.1, linear_solver="band").stats
        assert (stats["band_upper"], stats["band_lower"]) == model.equations.jacobian.bandwidths()
    assert "within 1 diagonals above" in banded.source.code


@pytest.mark.parametrize("which", ["banded", "wide"])
def test_band_agrees_with_dense(which, request):
    model = request.getfixturevalue(which)
    runs = {ls: model.simulate(linear_solver=ls, **SIM) for ls in ("dense-fd", "dense", "band")}
    assert runs["band"].stats["linear_solver"] == "band"
    assert runs["band"].stats["lin_rhs_evals"] == 0  # the analytic Jacobian, no difference quotients
    assert runs["band"].stats["jac_evals"] > 0
    scale = np.maximum(np.max(np.abs(runs["dense"].states), axis=0), 1e-12)
    assert np.max(np.abs(runs["band"].states - runs["dense"].states) / scale) < 1e-7
    assert np.max(np.abs(runs["band"].states - runs["dense-fd"].states) / scale) < 1e-6
    assert np.allclose(runs["band"]["tip"], runs["dense"]["tip"], rtol=1e-7, atol=1e-9)


def test_band_on_a_full_pattern():
    # a nonlinear model whose Jacobian is full: full bandwidth, still the right answer
    model = fb.compile("""fingerbg 1
Se drive(e = sin(t))
I m(f = p/(1 + p^2/10))
C s(e = 3*q + q^3)
R fr(e = 0.7*tanh(f/0.2))
1 v
drive -> v -> m, s, fr
""")
    assert model.equations.jacobian.bandwidths() == (1, 1) and model.equations.jacobian.nnz == 4
    a = model.simulate(linear_solver="band", **SIM)
    b = model.simulate(linear_solver="dense", **SIM)
    assert np.allclose(a.states, b.states, rtol=1e-8, atol=1e-10)


def expected_auto(jac) -> str:
    """The rule of choose_linear_solver (csrc/fbg_runtime.c), restated."""
    n, nnz = jac.n, jac.nnz
    upper, lower = jac.bandwidths()
    plan = sparselu.plan(n, jac.row_indices(), [c for _, c, _ in jac.entries])
    sparse = "lu" if plan is not None else "klu"  # the generated LU where there is one
    if n < 12:
        return "dense"
    if n >= 25 and nnz <= 0.5 * n * n:
        return sparse
    if 2 * (upper + lower) <= n:
        return "band"
    return sparse if n >= 17 and nnz <= 0.5 * n * n else "dense"


def test_automatic_choice_follows_the_rule(banded, wide):
    cases = {"small": (fb.compile(mass_spring_chain(3)), "dense"), "banded": (banded, "band"),
             "wide": (wide, "dense"), "large": (fb.compile(mass_spring_chain(25)), "lu"),
             "wide, 20 states": (fb.compile(mass_spring_chain(10, interleaved=False)), "lu")}
    for name, (model, solver) in cases.items():
        assert expected_auto(model.equations.jacobian) == solver, name
        assert model.simulate(t_end=0.1).stats["linear_solver"] == solver, name


def test_user_override_and_profile(banded):
    assert banded.simulate(t_end=0.1, linear_solver="klu").stats["linear_solver"] == "klu"
    prof = banded.profile(t_end=1, dt=0.01, linear_solver="band", repeats=50)
    assert prof["linear_solver"] == "band"
    assert prof["jacobian_ns"] > 0 and prof["lin_setup_ns"] > 0 and prof["lin_solve_ns"] > 0
    shares = [prof[k] for k in ("share_rhs", "share_jacobian", "share_linear_solver", "share_cvode_rest")]
    assert all(0 <= v <= 1 for v in shares) and sum(shares) == pytest.approx(1, abs=0.2)


def test_unknown_solver_is_an_argument_error(banded):
    with pytest.raises(ArgumentError, match="band"):
        banded.simulate(t_end=0.1, linear_solver="banded")
