"""Forward sensitivities (simulate(sensitivities=...), result.sensitivity; fingerbg_compiler/sensitivity.py and
the CVODES part of csrc/fbg_runtime.c), checked against

* closed forms: the mass-spring-damper's x(t; k) differentiated symbolically (sympy), and the series RLC's
  identities d q/d t_on = -i, d p_coil/d t_on = -v_L (the solution depends on t - t_on only), which hold
  only if the sensitivities take the right jump at the switch of the source;
* central finite differences of `simulate` (each side at rtol 1e-12) on three models: the
  mass-spring-damper, the series RLC (a switching event whose time depends on t_on) and the node
  sliding in a ring (switching contact and friction laws, an initial state that depends on the
  parameters);
* the total derivative: a default that reads the parameter follows it, unless it is given itself.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import sympy as sp

import fingerbg_compiler as fb
from fingerbg_compiler.simulation import ArgumentError

EXAMPLES = Path(__file__).resolve().parent.parent / "models" / "examples"
TIGHT = dict(rtol=1e-12, atol=1e-14)  # the finite differences' simulations

# A default that reads k (kk), and an initial state through a chain of defaults (x0 reads a and k).
CHAINED = """fingerbg 1
param k = 40.0
param m = 1.0
param kk = 2*k + 1
param a = 0.1
param x0 = a/2 + sqrt(k)/100
I mass(mass = m)
C spring(stiffness = kk, q0 = x0)
R damper(resistance = 0.5)
1 v
v -> mass, spring, damper
output x = spring.q
output E = mass.p^2/(2*m) + kk*spring.q^2/2
"""


@pytest.fixture(scope="module")
def msd():
    return fb.compile(EXAMPLES / "mass_spring_damper.bg")


@pytest.fixture(scope="module")
def rlc():
    return fb.compile(EXAMPLES / "rlc_series.bg")


def central_difference(model, name, times, params=None, relative_step=1e-4, **kwargs):
    """d(every state and output)/d(name) by central differences of simulate, step relative_step |value|."""
    params = dict(params or {})
    value = model.simulate(t_end=1e-3, params=params).parameters[name]
    h = relative_step * abs(value)
    up = model.simulate(t_eval=times, params={**params, name: value + h}, **TIGHT, **kwargs)
    down = model.simulate(t_eval=times, params={**params, name: value - h}, **TIGHT, **kwargs)
    return {n: (up[n] - down[n]) / (2 * h) for n in up.names}


def assert_agrees(result, differences, name, rel):
    """Every series within rel of the largest finite difference of that series (at least 1e-12 absolute)."""
    for series, fd in differences.items():
        scale = max(np.max(np.abs(fd)), 1e-12)
        error = np.max(np.abs(result.sensitivity(series, name) - fd))
        assert error <= rel * scale, f"d {series}/d {name}: off by {error:.3g} (scale {scale:.3g})"


def test_mass_spring_damper_closed_form(msd):
    """m x'' + b x' + k x = F0 sin(w t), x(0) = x0, x'(0) = 0: the underdamped solution, differentiated by k."""
    k, m, b, F0, w, x0, t = sp.symbols("k m b F0 omega x0 t", positive=True)
    D = (k - m * w**2) ** 2 + (b * w) ** 2
    A, B = F0 * (k - m * w**2) / D, -F0 * b * w / D  # particular: A sin + B cos
    alpha, wd = b / (2 * m), sp.sqrt(k / m - (b / (2 * m)) ** 2)
    C1 = x0 - B
    C2 = (alpha * C1 - A * w) / wd
    x = sp.exp(-alpha * t) * (C1 * sp.cos(wd * t) + C2 * sp.sin(wd * t)) + A * sp.sin(w * t) + B * sp.cos(w * t)
    values = {k: 40.0, m: 1.0, b: 0.8, F0: 2.0, w: 3.0, x0: 0.05}
    x_of, dxdk_of = (sp.lambdify(t, e.subs(values)) for e in (x, sp.diff(x, k)))
    dvdk_of = sp.lambdify(t, sp.diff(x, k, t).subs(values))
    run = msd.simulate(t_end=5.0, dt=0.05, sensitivities=["k"], rtol=1e-10, atol=1e-12)
    assert np.max(np.abs(run["x"] - x_of(run.t))) < 1e-8  # (the closed form is the right one)
    dxdk = dxdk_of(run.t)
    assert np.max(np.abs(run.sensitivity("x", "k") - dxdk)) < 1e-7 * np.max(np.abs(dxdk))
    assert np.max(np.abs(run.sensitivity("spring.q", "k") - dxdk)) < 1e-7 * np.max(np.abs(dxdk))
    dvdk = dvdk_of(run.t)
    assert np.max(np.abs(run.sensitivity("vel", "k") - dvdk)) < 1e-7 * np.max(np.abs(dvdk))
    assert run.sensitivity("x", "k")[0] == 0.0  # x(0) = x0 does not read k


@pytest.mark.parametrize("name", ["k", "b", "m", "x0", "F0", "omega"])
def test_mass_spring_damper_finite_differences(msd, name):
    times = np.linspace(0.0, 4.0, 81)
    run = msd.simulate(t_eval=times, sensitivities=[name], rtol=1e-10, atol=1e-12)
    assert_agrees(run, central_difference(msd, name, times), name, 2e-6)


def test_staggered_and_simultaneous_agree(msd):
    times = np.linspace(0.0, 4.0, 41)
    one, other = (msd.simulate(t_eval=times, sensitivities=["k", "b"], rtol=1e-10, atol=1e-12, sensitivity_method=m)
                  for m in ("staggered", "simultaneous"))
    for name in ("k", "b"):
        scale = np.max(np.abs(one.sensitivity("x", name)))
        assert np.max(np.abs(one.sensitivity("x", name) - other.sensitivity("x", name))) < 1e-7 * scale


def test_rlc_switch_time_closed_form(rlc):
    """The source switches on at t_on, so q(t; t_on) = Q(t - t_on): d q/d t_on = -dq/dt = -i and
    d p/d t_on = -v_L.  Before the switch both are 0; the jump at the switch makes them so after."""
    run = rlc.simulate(t_eval=np.linspace(0.0, 1.0, 101) + 0.0025, sensitivities=["t_on"], rtol=1e-10, atol=1e-12)
    assert run.stats["sens_jumps"] == 1 and run.warnings == []
    after = run.t > 0.1
    assert np.all(run.sensitivity("cap.q", "t_on")[~after] == 0)
    for state, rate in (("cap.q", "i"), ("coil.p", "v_L")):
        scale = np.max(np.abs(run[rate]))
        assert np.max(np.abs(run.sensitivity(state, "t_on")[after] + run[rate][after])) < 1e-8 * scale
    # the outputs' sensitivities through dy/dx: i = p/L
    assert np.allclose(run.sensitivity("i", "t_on"), run.sensitivity("coil.p", "t_on") / 0.5, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", ["t_on", "R", "L", "C", "V0"])
def test_rlc_finite_differences(rlc, name):
    """(The output times avoid t_on itself, where d/d t_on is discontinuous.)"""
    times = np.linspace(0.0, 1.0, 51) + 0.003
    run = rlc.simulate(t_eval=times, sensitivities=[name], rtol=1e-10, atol=1e-12)
    assert_agrees(run, central_difference(rlc, name, times), name, 1e-6)


@pytest.mark.parametrize("name, step", [("mu", 1e-3), ("R", 1e-3), ("t_turn", 3e-4), ("beta0", 1e-3), ("F0", 1e-3)])
def test_sliding_node_finite_differences(name, step):
    """Contact and friction switch (exact switching, 3 surfaces) and the initial state reads R, F0, k and
    beta0.  The model is stiff (contact stiffness 1e5 N/m, friction bristles) and the finite differences carry
    its solver noise divided by the step: their disagreement with the sensitivities falls as the step grows,
    from 4e-3 of the largest value at relative steps of 1e-6 to 6e-6 at 1e-3 (noise, not truncation, and not
    the sensitivities), so the step is 1e-3 (3e-4 for t_turn, where 1e-3 starts to show truncation; at 1e-4
    the disagreement was 2.3e-5 and at 3e-4 1.4e-5, the same with the sensitivities at rtol 1e-10 or 1e-12).  Turning
    the whole problem (beta0) leaves N and psi unchanged: their sensitivities are round-off, not compared."""
    model = fb.compile(EXAMPLES / "sliding_on_surface.bg")
    times = np.linspace(0.0, 0.6, 31) + 0.001
    run = model.simulate(t_eval=times, sensitivities=[name], rtol=1e-10, atol=1e-12)
    differences = central_difference(model, name, times, relative_step=step)
    compared = ("node.r_x", "node.r_y", "node.mx.p", "phi") + (("N",) if name != "beta0" else ())
    assert_agrees(run, {n: differences[n] for n in compared}, name, 2e-5)
    if name in ("R", "beta0", "F0"):  # the initial position reads them
        assert run.sensitivity("node.r_x", name)[0] != 0


def test_total_derivative_follows_defaults():
    model = fb.compile(CHAINED)
    times = np.linspace(0.0, 2.0, 41)
    run = model.simulate(t_eval=times, sensitivities=["k", "a"], rtol=1e-10, atol=1e-12)
    # kk = 2 k + 1 and x0 = a/2 + sqrt(k)/100 follow k: the initial sensitivity is d x0/d k
    assert run.sensitivity("x", "k")[0] == pytest.approx(0.5 / np.sqrt(40.0) / 100, rel=1e-14)
    assert run.sensitivity("x", "a")[0] == pytest.approx(0.5, rel=1e-14)
    for name in ("k", "a"):
        assert_agrees(run, central_difference(model, name, times), name, 2e-6)
    # kk given: it no longer follows k (the partial derivative holding kk)
    held = model.simulate(t_eval=times, params={"kk": 81.0}, sensitivities=["k"], rtol=1e-10, atol=1e-12)
    assert_agrees(held, central_difference(model, "k", times, params={"kk": 81.0}), "k", 2e-6)
    assert np.max(np.abs(held.sensitivity("x", "k") - run.sensitivity("x", "k"))) > 1e-3
    # an initial state given: its sensitivity starts at 0
    given = model.simulate(t_eval=times, initial={"spring.q": 0.1}, sensitivities=["k"], rtol=1e-10, atol=1e-12)
    assert given.sensitivity("spring.q", "k")[0] == 0.0


def test_arguments_and_messages(msd):
    with pytest.raises(ArgumentError, match="unknown parameter 'kk'; the model's parameters are: m, k"):
        msd.simulate(t_end=1.0, sensitivities=["kk"])
    with pytest.raises(ArgumentError, match="parameter names are strings, got 1.5"):
        msd.simulate(t_end=1.0, sensitivities=["k", 1.5])
    with pytest.raises(ArgumentError, match="must be a list of parameter names, got 3.0"):
        msd.simulate(t_end=1.0, sensitivities=3.0)
    with pytest.raises(ArgumentError, match="is empty"):
        msd.simulate(t_end=1.0, sensitivities=[])
    with pytest.raises(ArgumentError, match="'k' is named twice"):
        msd.simulate(t_end=1.0, sensitivities=["k", "k"])
    with pytest.raises(ArgumentError, match="sensitivity_method must be one of staggered, simultaneous"):
        msd.simulate(t_end=1.0, sensitivities=["k"], sensitivity_method="fast")
    with pytest.raises(ArgumentError, match="the pure-Python reference does not compute them"):
        msd.reference().simulate(t_end=1.0, sensitivities=["k"])
    run = msd.simulate(t_end=1.0, sensitivities="k")  # one name
    assert run.sensitivity_parameters == ("k",) and run.state_sensitivities.shape == (101, 1, 2)
    with pytest.raises(KeyError, match="no sensitivities with respect to 'b'; this result has them for: k"):
        run.sensitivity("x", "b")
    with pytest.raises(KeyError, match="no state or output named 'y'"):
        run.sensitivity("y", "k")
    with pytest.raises(KeyError, match=r"none \(simulate"):
        msd.simulate(t_end=1.0).sensitivity("x", "k")


def test_vector_parameter_is_named_by_entries():
    model = fb.compile(EXAMPLES / "tumbling_body_multibond.bg")
    vectors = [n for n in model.parameter_names if n.endswith("[1]")]
    if not vectors:
        pytest.skip("no vector parameter in this model")
    with pytest.raises(ArgumentError, match=r"name its entries: .*\[1\]"):
        model.simulate(t_end=0.1, sensitivities=[vectors[0][:-3]])


def test_a_cached_model_finds_its_sensitivity_library(tmp_path, monkeypatch):
    """The second library's key is kept beside the model's cache entry: a model loaded from the cache (no
    equations in the process) runs with sensitivities without deriving its equations again."""
    from fingerbg_compiler import model as model_module

    first = fb.compile(CHAINED, cache_dir=tmp_path)
    expected = first.simulate(t_end=1.0, sensitivities=["k"])
    monkeypatch.setattr(model_module, "_FRONTENDS", type(model_module._FRONTENDS)())
    again = fb.compile(CHAINED, cache_dir=tmp_path)
    assert again._front is None
    run = again.simulate(t_end=1.0, sensitivities=["k"])
    assert again._front is None  # (no equations were derived)
    np.testing.assert_array_equal(run.state_sensitivities, expected.state_sensitivities)


def test_sensitivities_of_a_model_driven_by_an_input_table():
    """A model with a top-level input: its slot in p sits between the parameters and the modes, so the
    derivative library's columns must cover it. dv_C/dR of the RC filter under a ramp input, against
    the closed form v_C = a (t - tau (1 - exp(-t/tau))), tau = R C, differentiated by R."""
    model = fb.compile(EXAMPLES / "rc_driven.bg")
    times = np.linspace(0.0, 1.0, 11)
    ramp = (np.array([0.0, 1.0]), np.array([0.0, 3.0]))  # u = a t, a = 3 V/s
    result = model.simulate(t_eval=times, inputs={"u": ramp}, sensitivities=["R"], rtol=1e-10, atol=1e-12)
    R, C, a = 2.0, 0.25, 3.0
    tau, t = R * C, times
    dv_dtau = -a * (1 - np.exp(-t / tau)) + a * (t / tau) * np.exp(-t / tau)
    np.testing.assert_allclose(result.sensitivity("v_C", "R"), dv_dtau * C, atol=1e-8)
