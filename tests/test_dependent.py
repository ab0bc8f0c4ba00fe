"""Derivative causality: dependent storages eliminated, M(x) dx/dt = f(x) solved numerically."""
from pathlib import Path

import numpy as np
import pytest

import fingerbg_compiler as fb

CAUSALITY = Path(__file__).resolve().parent.parent / "models" / "examples" / "causality"
TIGHT = dict(rtol=1e-10, atol=1e-12)


def run_all(name, **grid):
    model = fb.compile(CAUSALITY / name)
    results = [model.simulate(**grid, **TIGHT)]
    results += [model.reference(m).simulate(**grid, **TIGHT) for m in ("cvode", "scipy")]
    return model, results


def test_inductors_in_series_equal_one_inductor():
    model, results = run_all("inductors_series.bg", t_end=2, dt=0.02)
    assert model.state_names == ("l1.p",)  # l2 is dependent
    assert [d.element for d in model.causal.dependent] == ["l2"]
    p = model.defaults
    for r in results:
        expected = p["V"] / p["R"] * (1 - np.exp(-p["R"] * r.t / (p["L1"] + p["L2"])))
        assert np.allclose(r["i"], expected, atol=1e-8)
        assert np.allclose(r["flux2"], p["L2"] * r["i"], atol=1e-12)  # the eliminated state


def test_capacitors_in_parallel_equal_one_capacitor():
    model, results = run_all("capacitors_parallel.bg", t_end=5, dt=0.05)
    assert len(model.state_names) == 1
    p = model.defaults
    for r in results:
        expected = p["V"] * (1 - np.exp(-r.t / (p["R"] * (p["C1"] + p["C2"]))))
        assert np.allclose(r["v"], expected, atol=1e-8)
        assert np.allclose(r["charge2"], p["C2"] * r["v"], atol=1e-12)


@pytest.mark.parametrize("params", [{}, {"n": 3.0, "J2": 0.001}])
def test_gear_pair_equals_one_inertia(params):
    model = fb.compile(CAUSALITY / "gear_pair.bg")
    p = {**model.defaults, **params}
    j_eq, b_eq = p["J1"] + p["n"] ** 2 * p["J2"], p["n"] ** 2 * p["b"]
    for sim in (model, model.reference(), model.reference("scipy")):
        r = sim.simulate(t_end=2, dt=0.02, params=params, **TIGHT)
        expected = p["T"] / b_eq * (1 - np.exp(-b_eq * r.t / j_eq))
        assert np.allclose(r["w1"], expected, rtol=1e-7, atol=1e-10)
        assert np.allclose(r["w2"], p["n"] * r["w1"], rtol=1e-12, atol=1e-14)


def test_jacobian_through_the_elimination():
    model = fb.compile(CAUSALITY / "gear_pair.bg")
    x = np.array([0.3])
    h = 1e-6
    numeric = (model.rhs(0, x + h) - model.rhs(0, x - h)) / (2 * h)
    assert model.jacobian(0, x)[0, 0] == pytest.approx(numeric[0], rel=1e-7)
    p = model.defaults
    assert model.jacobian(0, x)[0, 0] == pytest.approx(-p["n"] ** 2 * p["b"] / (p["J1"] + p["n"] ** 2 * p["J2"]),
                                                       rel=1e-12)


def test_check_reports_the_dependent_storage(tmp_path):
    import subprocess
    import sys
    proc = subprocess.run([sys.executable, "-m", "fingerbg_compiler.cli", "check", str(CAUSALITY / "gear_pair.bg")],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "1 in derivative causality (dependent, eliminated)" in proc.stdout
    assert "note: derivative causality: I 'j2' has its flow imposed through bond" in proc.stdout


def test_rigid_pin_pendulum_is_the_limit_of_the_compliant_one():
    rigid = fb.compile(CAUSALITY / "pendulum_rigid.bg")
    assert {d.element for d in rigid.causal.dependent} == {"link.p_y", "link.h_z"}
    compliant = fb.compile(CAUSALITY.parent / "pendulum_compliant.bg")
    grid = dict(t_end=2, dt=0.01, max_steps=10**6, **TIGHT)
    r = rigid.simulate(**grid)
    # the rigid pendulum: exact period and conserved energy
    from scipy.special import ellipk
    long = rigid.simulate(t_end=6, dt=0.01, **TIGHT)
    a, t = long["angle"], long.t
    i = np.where((a[:-1] < 0) & (a[1:] >= 0))[0]
    crossings = t[i] - a[i] * (t[i + 1] - t[i]) / (a[i + 1] - a[i])
    exact = 4 * np.sqrt((1 / 3) / (9.81 * 0.5)) * ellipk(np.sin(0.25) ** 2)
    assert np.diff(crossings).mean() == pytest.approx(exact, rel=1e-6)
    assert np.ptp(long["E"]) < 1e-7
    # the compliant one converges to it, the difference falling like 1/k
    errors = [np.max(np.abs(compliant.simulate(params={"k": k}, **grid)["angle"] - r["angle"]))
              for k in (1e4, 1e5, 1e6)]
    assert errors[0] > 5 * errors[1] > 25 * errors[2]
    assert errors[2] < 1e-4


@pytest.mark.parametrize("method", ["cvode", "scipy"])
def test_rigid_pin_pendulum_reference_agrees(method):
    model = fb.compile(CAUSALITY / "pendulum_rigid.bg")
    grid = dict(t_end=2, dt=0.02, **TIGHT)
    c, ref = model.simulate(**grid), model.reference(method).simulate(**grid)
    assert np.max(np.abs(c["angle"] - ref["angle"])) < 1e-7
    x = c.states[37]
    assert np.allclose(model.jacobian(0.7, x), model.reference().jacobian(0.7, x), rtol=1e-10, atol=1e-12)


def test_a_signal_reads_the_momentum_of_a_storage_in_derivative_causality():
    """The rigid pendulum's translational inertias have no state: their momentum is m v, from the
    flow imposed on them.  A signal that reads it compiles (it failed with an internal error in code
    generation, while an output of the same thing compiled) and equals m v_y (each run's own v_y)."""
    text = (CAUSALITY / "pendulum_rigid.bg").read_text().replace('import "../../lib/', 'import "')
    text += "signal ke_y = link.p_y.p^2/(2*m)\noutput ke_y_out = ke_y\noutput vy = link.v_y\n"
    model = fb.compile(text)
    r = model.simulate(t_end=1.0, dt=0.05, rtol=1e-10, atol=1e-12)
    m = r.parameters["m"]
    assert np.max(np.abs(r["vy"])) > 0.1  # (it swings)
    np.testing.assert_allclose(r["ke_y_out"], m * r["vy"] ** 2 / 2, rtol=1e-12, atol=1e-15)
