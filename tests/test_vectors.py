"""Multibonds and vector expressions (vectors.py): syntax, expansion to scalar bonds, numerical
solve(), the equivalence with the same model written with scalar bonds, and the errors."""
import re
from pathlib import Path

import numpy as np
import pytest
import sympy as sp

import fingerbg_compiler as fb
from fingerbg_compiler.errors import ModelError
from fingerbg_compiler.model import analyse
from fingerbg_compiler.syntax import Index, Matrix, parse_model

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "models" / "examples"


def compile_text(tmp_path, text, name="m.bg"):
    path = tmp_path / name
    path.write_text(text)
    return fb.compile(path)


def error_of(tmp_path, text) -> str:
    with pytest.raises(ModelError) as info:
        compile_text(tmp_path, text)
    return str(info.value)


# ---------------------------------------------------------------- syntax

def test_matrix_literals_indexing_and_units_are_told_apart():
    m = parse_model("fingerbg 1\nparam r = [1, 2,\n   3] [m]\nparam A = [[1, 2], [3, 4]]\nparam a = r[2]\n"
                    "param b = A[2, 1] [kg]\nparam c = a [s]\nI[3] h(mass = 1)\n1[3] w\n")
    r, A, a, b, c = m.params
    assert isinstance(r.default, Matrix) and len(r.default.rows) == 3 and r.unit == "m"
    assert [len(row) for row in A.default.rows] == [2, 2] and A.unit is None
    assert isinstance(a.default, Index) and a.default.indices == (2,) and a.unit is None
    assert b.default.indices == (2, 1) and b.unit == "kg"
    assert c.unit == "s"  # a bracket after white space at the end of the line is a unit
    assert [(e.kind, e.dimension) for e in m.elements] == [("I", 3), ("1", 3)]


def test_ragged_matrix_is_a_syntax_error():
    with pytest.raises(ModelError, match=r"m.bg:2:11: error: the rows of a matrix must have the same length"):
        parse_model("fingerbg 1\nparam A = [[1, 2], [3]]\n", "m.bg")


# ---------------------------------------------------------------- expansion

MASS_3D = """fingerbg 1
param m = 2 [kg]
param K = [[100, 10, 0], [10, 200, 0], [0, 0, 300]]
param B = diag(1, 2, 3)
Se[3] weight(e = [0, 0, -9.81*m])
I[3] mass(mass = m, p0 = [0.1, 0, 0])
C[3] spring(stiffness = K, q0 = [0.01, 0.02, 0])
R[3] damper(damping = B)
1[3] v
weight -> v -> mass, spring, damper
output x = spring.q
output E = dot(mass.p, mass.p)/(2*m) + transpose(spring.q)*K*spring.q/2
"""


def test_multibond_elements_expand_to_named_components(tmp_path):
    model = compile_text(tmp_path, MASS_3D + "state W = 0\nder(W) = transpose(damper.f)*B*damper.f\n")
    assert model.state_names == ("mass[1].p", "mass[2].p", "mass[3].p",
                                 "spring[1].q", "spring[2].q", "spring[3].q", "W")
    names = model.equations.parameter_names
    # diag() keeps its zeros as structural zeros; every other entry is a settable parameter
    assert "B[1,1]" in names and "B[1,2]" not in names and "K[1,2]" in names and "K[1,3]" not in names
    r = model.simulate(t_end=2, dt=0.01, rtol=1e-10, atol=1e-12)
    assert r.names[-4:] == ("x[1]", "x[2]", "x[3]", "E")
    # energy balance: E(t) - E(0) = work of gravity - dissipated work
    x3 = r["x[3]"]
    work_gravity = -9.81 * 2 * (x3 - x3[0])
    balance = r["E"] - r["E"][0] - work_gravity + r["W"]
    assert np.max(np.abs(balance)) < 1e-8 * np.max(r["E"])
    assert r["W"][-1] > 0.01


# The same mechanics written twice: with multibonds, and by hand with scalar bonds as a user
# of a scalar tool would draw them (junctions merged where that is natural).
MULTIBOND = MASS_3D + """param rho = [0.1, 0.2, 0.3]
param k2 = 50
TF arm(ratio = skew(rho))
0[3] tip
C[3] tipspring(stiffness = k2)
v -> arm -> tip -> tipspring
TF pick(ratio = [[1, 0, 1]])
C probe(stiffness = k2)
v -> pick -> probe
Se[2] drive(e = [1, sin(t)])
I[2] rotor(inertia = 0.5)
1[2] wa
GY coupling(modulus = [[2, 1], [0, 3]])
1[2] wb
I[2] load(f = [[0.5, 0.1], [0.1, 0.4]]*p)
drive -> wa -> rotor
wa -> coupling -> wb -> load
"""

SCALAR = """fingerbg 1
param m = 2
param K_11 = 100
param K_12 = 10
param K_21 = 10
param K_22 = 200
param K_33 = 300
param B_11 = 1
param B_22 = 2
param B_33 = 3
param rho_1 = 0.1
param rho_2 = 0.2
param rho_3 = 0.3
param k2 = 50
Se weight_1(e = 0)
Se weight_2(e = 0)
Se weight_3(e = -9.81*m)
I mass_1(mass = m, p0 = 0.1)
I mass_2(mass = m)
I mass_3(mass = m)
C spring_1(e = K_11*q + K_12*spring_2.q, q0 = 0.01)
C spring_2(e = K_21*spring_1.q + K_22*q, q0 = 0.02)
C spring_3(e = K_33*q)
R damper_1(damping = B_11)
R damper_2(damping = B_22)
R damper_3(damping = B_33)
1 v_1
1 v_2
1 v_3
weight_1 -> v_1 -> mass_1, spring_1, damper_1
weight_2 -> v_2 -> mass_2, spring_2, damper_2
weight_3 -> v_3 -> mass_3, spring_3, damper_3
# arm: f_tip = [rho x] f_v, by entries
TF arm_21(ratio = rho_3)
TF arm_31(ratio = -rho_2)
TF arm_12(ratio = -rho_3)
TF arm_32(ratio = rho_1)
TF arm_13(ratio = rho_2)
TF arm_23(ratio = -rho_1)
0 tip_1
0 tip_2
0 tip_3
C tipspring_1(stiffness = k2)
C tipspring_2(stiffness = k2)
C tipspring_3(stiffness = k2)
v_1 -> arm_21 -> tip_2
v_1 -> arm_31 -> tip_3
v_2 -> arm_12 -> tip_1
v_2 -> arm_32 -> tip_3
v_3 -> arm_13 -> tip_1
v_3 -> arm_23 -> tip_2
tip_1 -> tipspring_1
tip_2 -> tipspring_2
tip_3 -> tipspring_3
# pick: probe rate = v_1 + v_3
TF pick_1(ratio = 1)
TF pick_3(ratio = 1)
0 pj
C probe(stiffness = k2)
v_1 -> pick_1 -> pj
v_3 -> pick_3 -> pj
pj -> probe
Se drive_1(e = 1)
Se drive_2(e = sin(t))
I rotor_1(inertia = 0.5)
I rotor_2(inertia = 0.5)
1 wa_1
1 wa_2
GY coupling_11(modulus = 2)
GY coupling_12(modulus = 1)
GY coupling_22(modulus = 3)
1 wb_1
1 wb_2
I load_1(f = 0.5*p + 0.1*load_2.p)
I load_2(f = 0.1*load_1.p + 0.4*p)
drive_1 -> wa_1 -> rotor_1
drive_2 -> wa_2 -> rotor_2
wa_1 -> coupling_11 -> wb_1
wa_2 -> coupling_12 -> wb_1
wa_2 -> coupling_22 -> wb_2
wb_1 -> load_1
wb_2 -> load_2
"""


def _closed_form(equations):
    """dx/dt with every assignment substituted (small models only)."""
    values = {}
    for a in equations.assignments:
        values[a.target] = a.expr.xreplace(values)
    return [sp.expand(d.xreplace(values)) for d in equations.derivatives]


def _scalar_name(name: str) -> str:
    return re.sub(r"\[(\d+)(?:,(\d+))?\]", lambda m: "_" + m.group(1) + (m.group(2) or ""), name)


def test_multibond_model_has_exactly_the_equations_of_the_scalar_model(tmp_path):
    vector = compile_text(tmp_path, MULTIBOND, "vector.bg")
    scalar = compile_text(tmp_path, SCALAR, "scalar.bg")
    assert [_scalar_name(n) for n in vector.state_names] == list(scalar.state_names)
    v_eq, s_eq = vector.equations, scalar.equations
    rename = {s.symbol: sp.Symbol(_scalar_name(s.symbol.name), real=True) for s in v_eq.states}
    rename.update({p.symbol: sp.Symbol(_scalar_name(p.name), real=True) for p in v_eq.parameters})
    s_states = {s.symbol.name: s.symbol for s in s_eq.states}
    s_params = {p.name: p.symbol for p in s_eq.parameters}
    back = {sp.Symbol(k, real=True): v for k, v in {**s_states, **s_params}.items()}
    for dv, ds, st in zip(_closed_form(v_eq), _closed_form(s_eq), s_eq.states):
        dv = sp.expand(dv.xreplace(rename).xreplace(back))
        assert sp.simplify(dv - ds) == 0, (st.name, dv, ds)
    # and numerically, through the compiled code
    x = np.random.default_rng(1).normal(size=len(vector.state_names))
    np.testing.assert_allclose(vector.rhs(0.3, x), scalar.rhs(0.3, x), rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(vector.jacobian(0.3, x), scalar.jacobian(0.3, x), rtol=1e-13, atol=1e-13)


def test_solve_and_inv_are_numerical_and_agree_with_numpy(tmp_path):
    model = compile_text(tmp_path, """fingerbg 1
param M = [[4, 1, 0.5], [1, 3, 0.2], [0.5, 0.2, 2]]
param b = [1, 2, 3]
I[3] body(f = solve(M, p), p0 = b)
Se[3] push(e = [sin(t), 0, 1])
push -> body
output v = body.f
output Minv = inv(M)
""")
    text = (tmp_path / "m.bg").read_text()
    assert "solve" in text
    eqs = model.equations
    # no symbolic inverse: the program holds a numerical linear solve with the matrix entries
    from fingerbg_compiler.sequence import LinearSolve
    solves = [a for a in eqs.output_assignments if isinstance(a, LinearSolve)]
    assert sorted(len(a.targets) for a in solves) == [3, 3, 3, 3]  # body.f, and inv(M) by columns
    M = np.array([[4, 1, 0.5], [1, 3, 0.2], [0.5, 0.2, 2]])
    r = model.simulate(t_end=1, dt=0.5, rtol=1e-10, atol=1e-12)
    p_end = np.array([1 + (1 - np.cos(1.0)), 2, 3 + 1.0])  # dp/dt = push
    np.testing.assert_allclose([r[f"v[{i}]"][-1] for i in (1, 2, 3)], np.linalg.solve(M, p_end), rtol=1e-8, atol=1e-8)
    inv = np.array([[r[f"Minv[{i},{j}]"][0] for j in (1, 2, 3)] for i in (1, 2, 3)])
    np.testing.assert_allclose(inv, np.linalg.inv(M), rtol=1e-13)
    # a solve() is not reported as an algebraic loop
    assert analyse(tmp_path / "m.bg").causal.loops == ()
    ref = model.reference().simulate(t_end=1, dt=0.5, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(ref["v[1]"], r["v[1]"], rtol=1e-7)


def test_multibond_tumbling_body_moves_like_the_scalar_library_body():
    vector = fb.compile(EXAMPLES / "tumbling_body_multibond.bg")
    scalar = fb.compile(EXAMPLES / "tumbling_body.bg")
    kw = dict(t_end=10, dt=0.01, rtol=1e-10, atol=1e-12)
    rv, rs = vector.simulate(**kw), scalar.simulate(**kw)
    for i in (1, 2, 3):
        np.testing.assert_allclose(rv[f"omega[{i}]"], rs[f"omega{i}"], atol=1e-6)
    assert np.ptp(rv["energy"]) < 1e-8 and np.ptp(rv["angular_momentum"]) < 1e-8
    assert rv["orthogonality_error"].max() < 1e-12
    assert rv["omega[2]"].min() < -1.9  # the intermediate-axis flip
    ref = vector.reference().simulate(t_end=2, dt=0.1, rtol=1e-8, atol=1e-10)
    c = vector.simulate(t_end=2, dt=0.1, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(ref["omega[2]"], c["omega[2]"], atol=1e-5)


def test_string_over_a_moving_point_with_a_row_modulus(tmp_path):
    """A 3-D pendulum on an elastic string: TF with modulus u^T (1x3) maps the velocity to the
    string-length rate; the string force is T u on the mass.  Energy is conserved."""
    model = compile_text(tmp_path, """fingerbg 1
param m = 0.1
param k = 1000
param L0 = 0.2
param g = 9.81
state r = [0.1, 0.05, -0.2]
signal u = r/norm(r)
I[3] mass(mass = m, p0 = [0, 0.05, 0])
Se[3] weight(e = [0, 0, -m*g])
1[3] v
TF lrate(ratio = transpose(u))
C spring(e = k*(norm(r) - L0))
weight -> v -> mass
v -> lrate -> spring
der(r) = v.f
output E = dot(mass.p, mass.p)/(2*m) + m*g*r[3] + k*(norm(r) - L0)^2/2
""")
    r = model.simulate(t_end=1, dt=0.01, rtol=1e-10, atol=1e-12)
    assert np.ptp(r["E"]) < 1e-6 * np.abs(r["E"]).max()


def test_a_scalar_ratio_may_read_a_vector_component(tmp_path):
    """`MTF lever(ratio = -u[1])` of a vector signal u: once refused deep in the bond-graph stage.
    A force F through the lever into a mass: dp/dt = F/ratio = -F/cos(t), so that
    p(t) = -F atanh(sin t), and the mass's effort is the force over the ratio."""
    model = compile_text(tmp_path, """fingerbg 1
param F = 3
signal u = [cos(t), sin(t), 0]
Se force(e = F)
MTF lever(ratio = -u[1])
I mass(mass = 2)
force -> lever -> mass
output p = mass.p
output e2 = mass.e
""")
    r = model.simulate(t_end=1, dt=0.01, rtol=1e-11, atol=1e-12)
    assert np.allclose(r["p"], -3 * np.arctanh(np.sin(r.t)), rtol=1e-8, atol=1e-10)
    assert np.allclose(r["e2"], -3 / np.cos(r.t), rtol=1e-12)


# ---------------------------------------------------------------- errors, each at its place

@pytest.mark.parametrize("body, where, words", [
    ("param a = [1, 2] + [1, 2, 3]\n", "m.bg:2:18", "'+' of a 2x1 vector and a 3x1 vector"),
    ("param A = [[1, 2], [3, 4]]\nparam b = A*[1, 2, 3]\n", "m.bg:3:12", "inner dimensions differ"),
    ("param a = [1, 2]\nparam b = a[3]\n", "m.bg:3:13", "index 3 is out of range"),
    ("param a = [1, 2]\nparam b = sin(a)\n", "m.bg:3:15", "sin() takes a scalar here, not a 2x1 vector"),
    ("param a = [1, 2]\nparam b = 1/a\n", "m.bg:3:12", "division by a 2x1 vector; use solve"),
    ("param b = solve([[1, 2]], [1])\n", "m.bg:2:11", "solve() needs a square matrix"),
    ("param b = cross([1, 2], [1, 2])\n", "m.bg:2:11", "cross() takes 3-vectors"),
    ("I[3] h(mass = [[1, 2], [3, 4]])\nSe[3] s(e = 0)\ns -> h\n", "m.bg:2:8", "its mass must be a scalar or 3x3"),
    ("I[3] h(mass = 1)\nSe s(e = 0)\ns -> h\n", "m.bg:4:3", "joins a port of dimension 1 ('s') to one of dimension 3"),
    ("I[3] h(mass = 1, p0 = [1, 2])\nSe[3] s(e = 0)\ns -> h\n", "m.bg:2:18", "initial value 'p0 = ...' is a 2x1 vector"),
    ("state r = [1, 2]\nder(r) = [1, 2, 3]\nSe s(e = 0)\nC c(stiffness = 1)\ns -> c\n", "m.bg:3:5",
     "der(r) is a 3x1 vector but the state is a 2x1 vector"),
    ("TF[2] t(ratio = [[1, 2, 3]])\n", "m.bg:2:7", "declared with dimension 2 but its modulus is a 1x3 vector"),
])
def test_vector_errors_name_the_place_and_the_cause(tmp_path, body, where, words):
    text = error_of(tmp_path, "fingerbg 1\n" + body)
    first = text.splitlines()[0]
    assert first.startswith(f"{tmp_path / 'm.bg'}".replace("m.bg", "") + where) or where in first, text
    assert words in first, text


def test_reading_the_ports_of_a_matrix_transformer_asks_for_labels(tmp_path):
    text = error_of(tmp_path, "fingerbg 1\nSe[3] s(e = 0)\nTF t(ratio = [[1, 0, 0]])\nC c(stiffness = 1)\n"
                              "s -> t -> c\noutput y = t.f2\n")
    assert "label the bonds" in text and ":6:12:" in text


def test_vectors_from_python_parameters_and_results(tmp_path):
    model = compile_text(tmp_path, MASS_3D)
    r = model.simulate(t_end=1, dt=0.5, params={"K": [[100, 10, 0], [10, 200, 0], [0, 0, 50]], "m": 1})
    assert r["x"].shape == (3, 3) and "x" in r and "mass.p" not in r
    np.testing.assert_array_equal(r["x"][:, 2], r["x[3]"])
    assert r.parameters["K[3,3]"] == 50 and r.parameters["m"] == 1
    with pytest.raises(fb.FingerbgError, match=r"K\[1,3\] is a structural zero"):
        model.simulate(t_end=1, params={"K": [[100, 10, 1], [10, 200, 0], [0, 0, 50]]})
    with pytest.raises(fb.FingerbgError, match=r"parameter 'K' has shape \(3, 3\)"):
        model.simulate(t_end=1, params={"K": [1, 2, 3]})


def test_a_scalar_bond_may_end_at_a_component_of_a_multibond(tmp_path):
    """`push -> v[2]`: a scalar bond to component 2 of the 3-D junction v (the scalar and the vector
    parts of a model meet there).  A push F on component 2, a damper r on component 1:
    p2 = F t, p1 = p1(0) exp(-r t/m)."""
    model = compile_text(tmp_path, """fingerbg 1
I[3] mass(mass = 2, p0 = [0.5, 0, 0])
1[3] v
v -> mass
Se push(e = 3)
R drag(damping = 4)
Se zero(e = 0)
push -> v[2]
v[1] -> drag
zero -> v[3]
output p1 = mass[1].p
output p2 = mass[2].p
""")
    r = model.simulate(t_end=1, dt=0.1, rtol=1e-11, atol=1e-13)
    assert np.allclose(r["p1"], 0.5 * np.exp(-2 * r.t), rtol=1e-8, atol=0)
    assert np.allclose(r["p2"], 3 * r.t, rtol=1e-12, atol=1e-14)


def test_a_vector_input_is_refused():
    text = "fingerbg 1\ninput u = [0, 0]\nSe push(e = u[1])\nI mass(mass = 1)\npush -> mass\n"
    with pytest.raises(ModelError, match=r"<string>:2:7: error: input 'u' is a 2x1 vector; a top-level input is a "
                                         r"scalar \(declare one input per component\)"):
        analyse(text)
