"""Submodels (word bond graph objects): expansion, hierarchical names, imports, and their errors."""
import subprocess
import sys

import numpy as np
import pytest

import fingerbg_compiler as fb
from fingerbg_compiler.elaborate import elaborate
from fingerbg_compiler.errors import ModelError
from fingerbg_compiler.flatten import flatten
from fingerbg_compiler.syntax import parse_model

SPRING_DAMPER = """\
model SpringDamper(a)
    param k = 100 [N/m]
    param c = 1
    C spring(stiffness = k, q0 = x0)
    R damper(resistance = c)
    param x0 = 0
    1 v
    a -> v -> spring, damper
    output stretch = spring.q
end
"""

# Two levels of nesting; the same mechanics written flat below.
NESTED = "fingerbg 1\n" + SPRING_DAMPER + """\
model Oscillator(drive)
    param m = 1
    I mass(mass = m)
    1 v
    SpringDamper sd(k = 4*m, c = 0.1, x0 = 0.2)
    drive -> v -> mass
    v -> sd.a
end
param F = 1
Se push(e = F*sin(t))
Oscillator osc(m = 2)
push -> osc.drive
output x = osc.sd.stretch
"""

FLAT = """\
fingerbg 1
param F = 1
param m = 2
Se push(e = F*sin(t))
I mass(mass = m)
C spring(stiffness = 4*m, q0 = 0.2)
R damper(resistance = 0.1)
1 v
1 w
push -> v -> mass
v -> w -> spring, damper
output x = spring.q
"""


def errors_of(text, path="m.bg"):
    with pytest.raises(ModelError) as info:
        fb.load_equations(text) if path == "<string>" else _load(text, path)
    return info.value


def _load(text, path):
    from fingerbg_compiler.bondgraph import build_bond_graph
    from fingerbg_compiler.causality import assign_causality

    return assign_causality(build_bond_graph(flatten(elaborate(parse_model(text, path)))))


def test_hierarchical_names_and_overrides():
    flat = flatten(elaborate(parse_model(NESTED, "m.bg")))
    assert [p.name for p in flat.params] == ["F", "osc.m", "osc.sd.k", "osc.sd.c", "osc.sd.x0"]
    assert {e.name for e in flat.elements} == {"push", "osc.mass", "osc.v", "osc.sd.spring", "osc.sd.damper",
                                               "osc.sd.v"}
    assert [o.name for o in flat.outputs] == ["osc.sd.stretch", "x"]
    # ports are gone: each pair of bonds through a port became one bond
    ends = {(b.source, b.target) for b in flat.bonds}
    assert ("push", "osc.v") in ends and ("osc.v", "osc.sd.v") in ends
    assert not any("drive" in s or ".a" in t for s, t in ends)


def test_submodel_model_equals_the_flat_model():
    nested, flat = fb.compile(NESTED), fb.compile(FLAT)
    assert nested.state_names == ("osc.mass.p", "osc.sd.spring.q")
    a = nested.simulate(t_end=5, dt=0.1, rtol=1e-10, atol=1e-12)
    b = flat.simulate(t_end=5, dt=0.1, rtol=1e-10, atol=1e-12)
    assert np.allclose(a.states, b.states, rtol=0, atol=1e-12)
    assert np.allclose(a["x"], b["x"], atol=1e-12)
    # an overridden default follows the parameters it was written in (k = 4*m)
    a2 = nested.simulate(t_end=5, dt=0.1, params={"osc.m": 3.0}, rtol=1e-10, atol=1e-12)
    b2 = flat.simulate(t_end=5, dt=0.1, params={"m": 3.0}, rtol=1e-10, atol=1e-12)
    assert np.allclose(a2.states, b2.states, atol=1e-12)


def test_hierarchical_parameter_from_the_command_line(tmp_path, monkeypatch):
    (tmp_path / "m.bg").write_text(NESTED)
    proc = subprocess.run([sys.executable, "-m", "fingerbg_compiler.cli", "simulate", "m.bg", "--t-end", "1",
                           "--dt", "0.5", "--set", "osc.sd.k=10"], cwd=tmp_path, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[0] == "t,osc.mass.p,osc.sd.spring.q,osc.sd.stretch,x"


def test_generated_c_names_the_hierarchical_element():
    model = fb.compile(NESTED)
    assert "C osc.sd.spring (m.bg" in model.source.code or "C osc.sd.spring (<string>" in model.source.code


def test_import_relative_to_the_importing_file(tmp_path):
    (tmp_path / "lib").mkdir()
    (tmp_path / "lib" / "springs.bg").write_text("fingerbg 1\nimport \"more.bg\"\n" + SPRING_DAMPER)
    (tmp_path / "lib" / "more.bg").write_text("fingerbg 1\nmodel Mass(a)\n    I m(mass = 1)\n    a -> m\nend\n")
    (tmp_path / "top.bg").write_text(
        'fingerbg 1\nimport "lib/springs.bg"\nSe s(e = 1)\n0 n\nSpringDamper sd\nMass body\n'
        "s -> n -> sd.a, body.a\n")
    model = fb.compile(tmp_path / "top.bg")
    assert set(model.state_names) == {"sd.spring.q", "body.m.p"}


def test_import_cycle_is_an_error(tmp_path):
    (tmp_path / "a.bg").write_text('fingerbg 1\nimport "b.bg"\nSe s(e = 1)\nR r(resistance = 1)\ns -> r\n')
    (tmp_path / "b.bg").write_text('fingerbg 1\nimport "a.bg"\n')
    with pytest.raises(ModelError) as info:
        fb.load_equations(tmp_path / "a.bg")
    assert "import cycle" in str(info.value)


def test_missing_import(tmp_path):
    (tmp_path / "a.bg").write_text('fingerbg 1\nimport "nope.bg"\nSe s(e = 1)\nR r(resistance = 1)\ns -> r\n')
    with pytest.raises(ModelError) as info:
        fb.load_equations(tmp_path / "a.bg")
    text = str(info.value)
    assert "a.bg:2:8: error: cannot import 'nope.bg'" in text and "no such model file" in text


def test_imported_file_with_statements(tmp_path):
    (tmp_path / "lib.bg").write_text("fingerbg 1\nSe s(e = 1)\n")
    (tmp_path / "a.bg").write_text('fingerbg 1\nimport "lib.bg"\nSe s(e = 1)\nR r(resistance = 1)\ns -> r\n')
    with pytest.raises(ModelError) as info:
        fb.load_equations(tmp_path / "a.bg")
    assert "may contain only definitions and imports" in str(info.value)


def test_error_inside_an_instance_names_both_lines():
    text = "fingerbg 1\nmodel Bad(a)\n    C c(stiffness = kk)\n    a -> c\nend\nSe s(e = 1)\nBad x\ns -> x.a\n"
    message = str(errors_of(text))
    assert "m.bg:3:21: error: unknown name 'kk'" in message
    assert "m.bg:7:5: note: in instance 'x' of Bad" in message


@pytest.mark.parametrize("text, expected", [
    ("fingerbg 1\nmodel A(a)\n    R r(resistance = 1)\n    a -> r\nend\nSe s(e = 1)\nA x(zz = 3)\ns -> x.a\n",
     "m.bg:7:5: error: A has no parameter or input 'zz'"),
    ("fingerbg 1\nmodel A(a)\n    R r(resistance = 1)\n    a -> r\nend\nSe s(e = 1)\nR q(resistance = 1)\n"
     "A x\ns -> q\n", "port 'a' of instance 'x' needs exactly one bond outside, found 0 (it is not connected)"),
    ("fingerbg 1\nmodel A(a)\n    R r(resistance = 1)\n    r -> a\nend\nSe s(e = 1)\nA x\ns -> x.a\n",
     "the power direction through port 'a' of instance 'x' disagrees"),
    ("fingerbg 1\nmodel A(a)\n    A inner\n    R r(resistance = 1)\n    a -> r\nend\nSe s(e = 1)\nA x\ns -> x.a\n",
     "definition A contains itself"),
    ("fingerbg 1\nparam g = 9.81\nmodel A(a)\n    Se w(e = g)\n    w -> a\nend\nR r(resistance = 1)\nA x\n"
     "x.a -> r\n", "unknown name 'g' in definition A"),
    ("fingerbg 1\nmodel A(a)\n    R r(resistance = 1)\n    a -> r\nend\nmodel A(b)\n    R r(resistance = 1)\n"
     "    b -> r\nend\nSe s(e = 1)\nA x\ns -> x.a\n", "duplicate definition 'A'"),
    ("fingerbg 1\nmodel C(a)\n    R r(resistance = 1)\n    a -> r\nend\n", "'C' is a built-in element kind"),
])
def test_submodel_errors(text, expected):
    assert expected in str(errors_of(text))


def test_cli_reports_submodel_errors_without_traceback(tmp_path):
    (tmp_path / "m.bg").write_text("fingerbg 1\nmodel A(a)\n    R r(resistance = 1)\n    a -> r\nend\nSe s(e = 1)\n"
                                   "A x(zz = 3)\ns -> x.a\n")
    proc = subprocess.run([sys.executable, "-m", "fingerbg_compiler.cli", "check", "m.bg"], cwd=tmp_path,
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.startswith("m.bg:7:5: error: A has no parameter or input 'zz'")


INPUTS = """fingerbg 1
# A spring whose rest length follows an outside signal: the definition cannot see the outside,
# its input is bound by the instance.
model MovingSpring(a)
    param k = 10
    input rest = 0 [m]
    C s(e = k*(q - rest))
    a -> s
    output stretch = s.q - rest
end
Se push(e = 1)
I m(mass = 2)
1 v
push -> v -> m
MovingSpring ms(k = 5, rest = 0.1*sin(t) + m.p/20)
v -> ms.a
output x = ms.stretch
"""

INPUTS_FLAT = """fingerbg 1
Se push(e = 1)
I m(mass = 2)
1 v
push -> v -> m
C s(e = 5*(q - (0.1*sin(t) + m.p/20)))
v -> s
output x = s.q - (0.1*sin(t) + m.p/20)
"""


def test_an_input_is_bound_to_an_outside_expression():
    a = fb.compile(INPUTS).simulate(t_end=2, dt=0.1, rtol=1e-10, atol=1e-12)
    b = fb.compile(INPUTS_FLAT).simulate(t_end=2, dt=0.1, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(a["x"], b["x"], rtol=1e-9, atol=1e-12)
    # unbound, the default is used
    c = fb.compile(INPUTS.replace(", rest = 0.1*sin(t) + m.p/20", "")).simulate(t_end=1, dt=0.5)
    np.testing.assert_allclose(c["x"], c["ms.s.q"])


def test_a_top_level_input_stays_an_input_that_instances_may_read():
    """At the top level `input` declares an input of the model: flatten keeps it (no signal, no
    parameter), and an instance's input may be bound to it."""
    text = INPUTS.replace("Se push(e = 1)", "input w = 0 [m]\nSe push(e = 1)").replace(
        "rest = 0.1*sin(t) + m.p/20", "rest = w")
    flat = flatten(elaborate(parse_model(text, "m.bg")))
    assert [(u.name, u.unit) for u in flat.inputs] == [("w", "m")]
    assert "w" not in {p.name for p in flat.params} | {x.name for x in flat.signals}
    model = fb.compile(text)
    t = np.linspace(0, 2, 21)
    fine = np.linspace(0, 2, 2001)  # linear between samples: within h^2/8 * 0.1 = 1.3e-8 of 0.1 sin(t)
    a = model.simulate(t_eval=t, inputs={"w": (fine, 0.1 * np.sin(fine))}, rtol=1e-10, atol=1e-12)
    b = fb.compile(INPUTS.replace(" + m.p/20", "")).simulate(t_eval=t, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(a["x"], b["x"], rtol=0, atol=1e-7)
