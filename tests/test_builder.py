"""ModelBuilder (fingerbg_compiler/builder.py): models built by calls give the syntax tree of a file.

Built models are checked against closed forms and the matrix exponential; `to_text` is checked by
the round trip text -> tree -> text -> tree on every example, the library and the finger (the same
tree, a fixed point of the text) and, on the examples, by the equations of both texts.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import expm

import fingerbg_compiler as fb
from fingerbg_compiler import syntax
from fingerbg_compiler.builder import ModelBuilder, to_text
from fingerbg_compiler.errors import Location, ModelError

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = sorted((ROOT / "models" / "examples").rglob("*.bg"))
ALL_MODELS = sorted((ROOT / "models").rglob("*.bg"))
TIGHT = {"rtol": 1e-10, "atol": 1e-12}


def rlc(R=2.0, L=0.5, C=0.02, V0=1.0) -> ModelBuilder:
    """A series RLC circuit switched onto V0 at t = 0."""
    g = ModelBuilder("rlc")
    for name, value in {"V0": V0, "R": R, "L": L, "C": C}.items():
        g.param(name, value)
    g.add("Se", "source", e="V0")
    g.add("R", "res", resistance="R")
    g.add("I", "coil", inductance="L")
    g.add("C", "cap", capacitance="C")
    g.add("1", "loop")
    g.connect("source", "loop")
    g.connect("loop", "res", "coil", "cap")
    g.output("i", "loop.f")
    return g


def mass_chain(n: int, M=1.0, k=100.0, c=0.5) -> ModelBuilder:
    """n masses joined to a wall and to each other by springs and dampers, built in a loop."""
    g = ModelBuilder(f"chain{n}")
    for name, value in {"M": M, "k": k, "c": c}.items():
        g.param(name, value)
    g.add("Sf", "wall", f=0)
    for i in range(1, n + 1):
        for kind, name in (("0", "f"), ("1", "v"), ("1", "rel")):
            g.add(kind, f"{name}{i}")
        g.add("I", f"m{i}", mass="M"), g.add("C", f"s{i}", stiffness="k"), g.add("R", f"d{i}", resistance="c")
        g.connect(f"v{i - 1}" if i > 1 else "wall", f"f{i}")
        g.connect(f"f{i}", f"v{i}", f"rel{i}")
        g.connect(f"v{i}", f"m{i}")
        g.connect(f"rel{i}", f"s{i}", f"d{i}")
    return g


def test_rlc_step_response_matches_the_closed_form():
    R, L, C, V0 = 2.0, 0.5, 0.02, 1.0
    model = rlc(R, L, C, V0).compile()
    result = model.simulate(t_end=2.0, dt=0.01, **TIGHT)
    s1, s2 = np.roots([L, R, 1 / C])  # underdamped: a complex pair
    t = result.t
    q = C * V0 * (1 + (s2 * np.exp(s1 * t) - s1 * np.exp(s2 * t)) / (s1 - s2))
    i = C * V0 * s1 * s2 * (np.exp(s1 * t) - np.exp(s2 * t)) / (s1 - s2)
    np.testing.assert_allclose(result["cap.q"], q.real, atol=1e-9)
    np.testing.assert_allclose(result["i"], i.real, atol=1e-8)
    np.testing.assert_allclose(result["coil.p"], L * i.real, atol=1e-8)


@pytest.mark.parametrize("n", [1, 4])
def test_mass_chain_matches_the_matrix_exponential(n):
    M, k, c, v0 = 2.0, 50.0, 0.3, 0.7
    model = mass_chain(n, M, k, c).compile()
    initial = {"m1.p": M * v0}
    result = model.simulate(t_end=3.0, dt=0.05, initial=initial, **TIGHT)
    # x = (s1.q .. sn.q, m1.p .. mn.p); coupling i carries F_i = k q_i + c (v_{i-1} - v_i) with
    # q_i = x_{i-1} - x_i (the wall: x_0 = v_0 = 0), and dp_i/dt = F_i - F_{i+1} (F_{n+1} = 0).
    D = np.eye(n) - np.eye(n, k=-1)  # (D v)_i = v_i - v_{i-1}
    Q, P = slice(0, n), slice(n, 2 * n)
    A = np.zeros((2 * n, 2 * n))
    A[Q, P] = -D / M
    A[P, Q] = D.T @ (k * np.eye(n))
    A[P, P] = -D.T @ (c * D) / M
    x0 = np.zeros(2 * n)
    x0[n] = M * v0
    expected = np.array([expm(A * t) @ x0 for t in result.t])
    names = [f"s{i}.q" for i in range(1, n + 1)] + [f"m{i}.p" for i in range(1, n + 1)]
    got = np.column_stack([result[name] for name in names])
    np.testing.assert_allclose(got, expected, atol=1e-8)


def test_the_builder_gives_the_tree_of_its_text():
    tree = mass_chain(3).model_file()
    assert _without_locations(syntax.parse_model(to_text(tree))) == _without_locations(tree)
    assert len(tree.elements) == 1 + 6 * 3 and len(tree.bonds) == 3 * 6


def test_a_library_body_falls_as_a_projectile():
    """Submodels from the shipped library: a planar Body with nothing attached (Free on its ports)."""
    g = ModelBuilder("throw")
    g.use("planar/body.bg")
    g.add("Body", "b", m=0.3, x0=1.0, y0=2.0, vx0=1.5, vy0=4.0, g=9.81)
    for port in ("vx", "vy", "w"):
        g.add("Free", f"free_{port}")
        g.connect(f"free_{port}.a", f"b.{port}")
    result = g.compile().simulate(t_end=1.0, dt=0.1, **TIGHT)
    np.testing.assert_allclose(result["b.r_x"], 1.0 + 1.5 * result.t, atol=1e-9)
    np.testing.assert_allclose(result["b.r_y"], 2.0 + 4.0 * result.t - 9.81 * result.t**2 / 2, atol=1e-9)


def test_a_definition_of_ones_own_and_its_instances():
    """Two instances of a written definition: undamped oscillators x'' = -(k/m) x, x(0) = x0."""
    g = ModelBuilder("two")
    osc = g.definition("Oscillator", ports=["a"])
    osc.param("k", 1.0), osc.param("m", 1.0), osc.param("x0", 0.0)
    osc.add("C", "spring", stiffness="k", q0="x0")
    osc.add("I", "mass", mass="m")
    osc.add("1", "v")
    osc.connect("a", "v")
    osc.connect("v", "spring", "mass")
    osc.output("x", "spring.q")
    for name, k in (("o1", 4.0), ("o2", 9.0)):
        g.add("Oscillator", name, k=k, x0=0.1)
        g.add("Se", f"{name}_free", e=0)
        g.connect(f"{name}_free", f"{name}.a")
    result = g.compile().simulate(t_end=2.0, dt=0.1, **TIGHT)
    for name, omega in (("o1", 2.0), ("o2", 3.0)):
        np.testing.assert_allclose(result[f"{name}.x"], 0.1 * np.cos(omega * result.t), atol=1e-8)


def test_states_signals_and_options():
    """An auxiliary state integrating a signal: theta' = w, w = 2 cos(2 t) -> theta = sin(2 t)."""
    g = ModelBuilder("aux")
    g.param("a", 2.0, "rad/s")
    g.signal("w", "a*cos(a*t)")
    g.state("theta", 0, "rad", der="w")
    g.add("Se", "s", e="theta")  # (a model has at least one bond)
    g.add("R", "r", resistance=1)
    g.connect("s", "r")
    g.output("P", "s.e*s.f")
    result = g.compile().simulate(t_end=1.0, dt=0.1, **TIGHT)
    np.testing.assert_allclose(result["theta"], np.sin(2 * result.t), atol=1e-8)
    np.testing.assert_allclose(result["P"], np.sin(2 * result.t) ** 2, atol=1e-7)
    assert "state theta = 0 [rad]\nder(theta) = w" in g.to_text()


@pytest.mark.parametrize("call, message", [
    (lambda g: g.add("I", "m2", mass="M +"), "argument mass 'M +': syntax error: unexpected end of file"),
    (lambda g: g.add("I", "m2", mass="__import__('os')"), "syntax error: unexpected character"),  # never eval
    (lambda g: g.add("Cx", "q"), "unknown element kind 'Cx'"),
    (lambda g: g.add("I", "m1", mass="M"), "'m1' is declared twice"),
    (lambda g: g.connect("v1", "nowhere"), "no element or port 'nowhere' here"),
    (lambda g: g.connect("m1.a", "v1"), "'m1' is an element of kind I, which has no ports"),
    (lambda g: g.param("end", 1.0), "parameter 'end' is not a name"),
    (lambda g: g.param("k2", float("nan")), "is nan: a model's numbers are finite"),
    (lambda g: g.param("k2", [1, 2]), "must be a number or an expression (a str), not list"),
    (lambda g: g.use("no_such_library.bg"), "cannot import 'no_such_library.bg': no such model file"),
])
def test_a_bad_call_is_reported_at_that_call(call, message):
    g = mass_chain(1)
    with pytest.raises(ModelError) as raised:
        call(g)
    diagnostic = raised.value.diagnostics[0]
    assert message in diagnostic.message
    assert diagnostic.location.file == "<ModelBuilder 'chain1'>"
    assert diagnostic.location.source_line.startswith("ModelBuilder('chain1').")  # the call, in the excerpt
    assert any(note.startswith(f"called at {__file__}:") for note, _ in diagnostic.notes)


def test_a_library_definitions_parameters_are_checked():
    g = ModelBuilder("twitch")
    g.use("muscle.bg")
    with pytest.raises(ModelError, match="MTU has no parameter or input 'Fmaxx'"):
        g.add("MTU", "muscle", Fmaxx=1420)
    with pytest.raises(ModelError, match="MTU has no port 'c'; its ports are a, b"):
        g.add("MTU", "muscle", Fmax=1420)
        g.add("Sf", "hold", f=0)
        g.connect("muscle.c", "hold")


def test_an_error_found_by_the_compiler_names_the_builder_call():
    g = ModelBuilder("typo")
    g.add("Se", "s", e=1.0)
    g.add("I", "m", mass="mm")  # no parameter mm
    g.connect("s", "m")
    with pytest.raises(ModelError) as raised:
        g.equations()
    diagnostic = raised.value.diagnostics[0]
    assert "unknown name 'mm'" in diagnostic.message
    assert (diagnostic.location.file, diagnostic.location.line) == ("<ModelBuilder 'typo'>", 2)
    assert diagnostic.location.source_line == "ModelBuilder('typo').add('I', 'm', mass='mm')"
    assert "I m(mass = mm)" in str(raised.value)  # the statement as the compiler read it


# ---------------------------------------------------------------- round trip


def _without_locations(node):
    """A syntax tree with every Location (and the file's path) dropped, for comparison."""
    if isinstance(node, Location):
        return None
    if isinstance(node, tuple):
        return tuple(_without_locations(x) for x in node)
    if dataclasses.is_dataclass(node) and not isinstance(node, type):
        return (type(node).__name__,) + tuple(
            _without_locations(getattr(node, f.name)) for f in dataclasses.fields(node) if f.name != "path")
    return node


@pytest.mark.parametrize("path", ALL_MODELS, ids=lambda p: str(p.relative_to(ROOT / "models")))
def test_text_tree_text_tree_is_the_same_tree(path):
    tree = syntax.parse_model(path.read_text(), str(path))
    text = to_text(tree)
    again = syntax.parse_model(text, str(path))
    assert _without_locations(again) == _without_locations(tree)
    assert to_text(again) == text  # the text is a fixed point


def _equations_key(equations):
    """What the equations say, without where they come from (origins name the file and line)."""
    def pairs(assignments):
        return tuple((str(a.targets), str(a.exprs)) for a in assignments)

    return (equations.state_names, equations.parameter_names, equations.output_names,
            tuple(str(s.initial) for s in equations.states), tuple(str(p.default) for p in equations.parameters),
            pairs(equations.assignments), tuple(map(str, equations.derivatives)),
            pairs(equations.output_assignments), tuple(str(o.expr) for o in equations.outputs),
            tuple(map(str, equations.roots)), tuple(map(str, equations.mode_values)))


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: str(p.relative_to(ROOT / "models" / "examples")))
def test_rendered_examples_give_the_same_equations(path, tmp_path):
    # The rendered file sits where the original's relative imports (../lib/muscle.bg) still resolve.
    (tmp_path / "lib").symlink_to(ROOT / "models" / "lib")
    copy = tmp_path / path.relative_to(ROOT / "models")
    copy.parent.mkdir(parents=True, exist_ok=True)
    copy.write_text(to_text(syntax.parse_model(path.read_text(), str(path))))
    assert _equations_key(fb.load_equations(copy)) == _equations_key(fb.load_equations(path))
