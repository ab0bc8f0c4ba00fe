"""Elaboration (elaborate.py): structural parameters, arrays, loops, tables, conditionals,
reductions, name templates, includes and the library search path.

Each construct is checked through what the compiled model computes, against closed forms (RC
decays, series resistances, the matrix exponential of a linear chain), and through the exact
messages of the errors it can give."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

import fingerbg_compiler as fb
from fingerbg_compiler.cli import main as cli_main
from fingerbg_compiler.elaborate import elaborate
from fingerbg_compiler.errors import ModelError
from fingerbg_compiler.syntax import parse_model

EXAMPLES = Path(__file__).resolve().parent.parent / "models" / "examples"


def elaborated(text: str, define=None, path="m.bg"):
    return elaborate(parse_model(text, path), define)


def error_of(text: str, define=None, path="m.bg") -> str:
    with pytest.raises(ModelError) as info:
        fb.load_equations(text if path == "<string>" else _write(text, path), define)
    return str(info.value)


def _write(text, path):
    import tempfile

    folder = Path(tempfile.mkdtemp())
    (folder / path).write_text(text)
    return folder / path


# ---------------------------------------------------------------- the chain of masses


def chain_matrices(n, M=1.0, k=100.0, c=0.5):
    """The chain written by hand: M x'' = -K x - C x' with x[0] = 0 at the wall."""
    K = np.zeros((n, n))
    for i in range(n):  # spring i joins mass i-1 (the wall for i = 0) and mass i
        K[i, i] += k
        if i > 0:
            K[i - 1, i - 1] += k
            K[i - 1, i] -= k
            K[i, i - 1] -= k
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-K / M, -(c / k) * K / M]])
    return A, K


@pytest.mark.parametrize("n", [5, 40])
def test_mass_chain_against_the_matrix_exponential(n):
    model = fb.compile(EXAMPLES / "mass_chain.bg", define=None if n == 5 else {"N": n})
    assert len(model.state_names) == 2 * n
    times = np.linspace(0, 3, 31)
    result = model.simulate(t_eval=times, rtol=1e-10, atol=1e-12)
    A, K = chain_matrices(n)
    y0 = np.zeros(2 * n)
    y0[0] = 0.1
    for t, x1, energy in zip(times, result["x1"], result["E"]):
        y = scipy.linalg.expm(A * t) @ y0
        x, v = y[:n], y[n:]
        assert x1 == pytest.approx(x[0], abs=1e-8)
        assert energy == pytest.approx(v @ v / 2 + x @ K @ x / 2, rel=1e-7, abs=1e-10)


def test_a_define_is_a_structural_value_and_a_cache_key(tmp_path):
    small = fb.compile(EXAMPLES / "mass_chain.bg", cache_dir=tmp_path, define={"N": 2})
    large = fb.compile(EXAMPLES / "mass_chain.bg", cache_dir=tmp_path, define={"N": 3})
    assert len(small.state_names) == 4 and len(large.state_names) == 6
    again = fb.compile(EXAMPLES / "mass_chain.bg", cache_dir=tmp_path, define={"N": "3"})  # as from the CLI
    assert again.state_names == large.state_names and again.library.from_cache


# ---------------------------------------------------------------- arrays, loops, tables, conditionals

RC_TABLE = """fingerbg 1
# Parallel RC branches on one 0-junction each, from a table: each capacitor decays on its own.
table branch(name, R, C)
    a   1    0.5      # tau 0.5
    b   2    (0.25*2) # tau 1
    c   4    0.5      # tau 2
end
for r in branch
    C cap_{r.name}(capacitance = r.C, q0 = 1)
    R res_{r.name}(resistance = r.R)
    0 node_{r.name}
    cap_{r.name} -> node_{r.name} -> res_{r.name}
    output u_{r.name} = cap_{r.name}.q/r.C
end
output total = sum(branch[i].C*0 + 1 for i in 1:rows(branch))
"""


def test_table_rows_templates_and_reductions_over_rows():
    model = fb.compile(RC_TABLE)
    result = model.simulate(t_end=1.0, dt=0.5, rtol=1e-10, atol=1e-12)
    for name, tau in (("a", 0.5), ("b", 1.0), ("c", 2.0)):
        assert result[f"u_{name}"][-1] == pytest.approx(np.exp(-1.0 / tau) / 0.5, rel=1e-7)
    assert result["total"][-1] == 3


def test_nested_loops_and_two_iterators_give_every_combination():
    text = ("fingerbg 1\nstructural N = 2\nstructural M = 3\nSe s(e = 1)\n1 j\ns -> j\n"
            "R r[N*M](resistance = 1)\n"
            "for a in 1:N, b in 1:M\n    j -> r[(a-1)*M + b]\nend\n")
    nested = text.replace("for a in 1:N, b in 1:M\n    j -> r[(a-1)*M + b]\nend\n",
                          "for a in 1:N\n    for b in 1:M\n        j -> r[(a-1)*M + b]\n    end\nend\n")
    for source in (text, nested):
        model = elaborated(source)
        assert sorted(b.target for b in model.bonds if b.source == "j") == [f"r[{k}]" for k in range(1, 7)]


def test_array_arguments_use_the_index_and_auxiliary_state_arrays():
    text = ("fingerbg 1\nstructural N = 4\nSe s(e = 0)\nR r(resistance = 1)\ns -> r\nstate x[i in 1:N] = i\nfor i in 1:N\n    der(x[i]) = -i*x[i]\nend\n"
            "output last = x[N]\noutput total = sum(x[i] for i in 1:N)\n")
    result = fb.compile(text).simulate(t_end=0.5, dt=0.5, rtol=1e-10, atol=1e-12)
    exact = [i * np.exp(-i * 0.5) for i in range(1, 5)]
    assert result["last"][-1] == pytest.approx(exact[-1], rel=1e-7)
    assert result["total"][-1] == pytest.approx(sum(exact), rel=1e-7)


def test_conditionals_keep_the_true_branch():
    text = ("fingerbg 1\nstructural mode = 2\nSe s(e = 1)\n1 j\ns -> j\n"
            "if mode == 1\n    R r(resistance = 1)\nelif mode == 2\n    R r(resistance = 2)\n"
            "else\n    R r(resistance = 3)\nend\nj -> r\noutput i = r.f\n")
    for mode, current in ((1, 1.0), (2, 0.5), (3, 1 / 3)):
        result = fb.compile(text, define={"mode": mode}).simulate(t_end=0.1, dt=0.1)
        assert result["i"][-1] == pytest.approx(current)


def test_reductions_sum_product_min_max_in_signals():
    text = ("fingerbg 1\nstructural N = 4\nparam a = 2\nSe e0(e = 0)\nR r0(resistance = 1)\ne0 -> r0\n"
            "signal s = sum(a*i for i in 1:N)\nsignal p = product(i for i in 1:N)\n"
            "signal lo = min(a - i for i in 1:N)\nsignal hi = max(a - i for i in 1:N)\n"
            "state z = 0\nder(z) = 0\noutput S = s\noutput P = p\noutput L = lo\noutput H = hi\n")
    result = fb.compile(text).simulate(t_end=0.1, dt=0.1)
    assert (result["S"][-1], result["P"][-1], result["L"][-1], result["H"][-1]) == (20, 24, -2, 1)


def test_a_long_reduction_is_a_balanced_tree():
    model = elaborated("fingerbg 1\nstructural N = 4096\nparam x = 1\noutput s = sum(x for i in 1:N)\n")

    def depth(node):
        return 1 + max((depth(c) for c in (getattr(node, "left", None), getattr(node, "right", None)) if c), default=0)

    assert depth(model.outputs[0].value) == 13


# ---------------------------------------------------------------- definitions with structural values

LADDER = """fingerbg 1
# n resistors R in series inside a definition: the capacitor sees n R.
model Ladder(a, b)
    structural n = 1
    param R = 1
    R r[n](resistance = R)
    1 j
    a -> j
    j -> r[1]
    for i in 2:n
        j -> r[i]
    end
    j -> b
end
C cap(capacitance = 1, q0 = 1)
Ladder three(n = 3)
Ladder two(n = 2, R = 0.5)
0 node
Se ground(e = 0)
cap -> node -> three.a
three.b -> two.a
two.b -> ground
output u = cap.q
"""


def test_a_definition_is_specialised_per_structural_value():
    model = elaborated(LADDER)
    names = sorted(d.name for d in model.definitions)
    assert names == ["Ladder(n=2)", "Ladder(n=3)"]
    result = fb.compile(LADDER).simulate(t_end=2.0, dt=1.0, rtol=1e-10, atol=1e-12)
    assert result["u"][-1] == pytest.approx(np.exp(-2.0 / 4.0), rel=1e-7)  # tau = (3 + 2*0.5) * 1


# ---------------------------------------------------------------- includes and the library path


def test_include_brings_a_body_with_its_names_unprefixed(tmp_path):
    (tmp_path / "body.bg").write_text(
        "fingerbg 1\nstructural N = 1\nC cap(capacitance = 1, q0 = 1)\nR r[N](resistance = 1)\n1 j\n"
        "cap -> j\nfor i in 1:N\n    j -> r[i]\nend\noutput u = cap.q\n")
    (tmp_path / "entry.bg").write_text('fingerbg 1\ninclude "body.bg"(N = 2)\n')
    result = fb.compile(tmp_path / "entry.bg").simulate(t_end=1.0, dt=1.0, rtol=1e-10, atol=1e-12)
    assert result["u"][-1] == pytest.approx(np.exp(-1.0 / 2.0), rel=1e-7)
    overridden = fb.compile(tmp_path / "entry.bg", define={"N": 4}).simulate(t_end=1.0, dt=1.0, rtol=1e-10,
                                                                               atol=1e-12)
    assert overridden["u"][-1] == pytest.approx(np.exp(-1.0 / 4.0), rel=1e-7)


def test_imports_are_found_in_the_package_library_and_on_FINGERBG_PATH(tmp_path, monkeypatch):
    (tmp_path / "m.bg").write_text('fingerbg 1\nimport "planar/body.bg"\nimport "mine.bg"\n'
                                   "Se s(e = 1)\nOne x\ns -> x.a\n")
    elsewhere = tmp_path / "lib"
    elsewhere.mkdir()
    (elsewhere / "mine.bg").write_text("fingerbg 1\nmodel One(a)\n    R r(resistance = 1)\n    a -> r\nend\n")
    with pytest.raises(ModelError, match="cannot import 'mine.bg': no such model file"):
        fb.load_equations(tmp_path / "m.bg")
    monkeypatch.setenv("FINGERBG_PATH", str(elsewhere))
    assert fb.load_equations(tmp_path / "m.bg").state_names == ()


def test_an_imported_file_may_not_declare_signals_states_or_ders(tmp_path):
    (tmp_path / "lib.bg").write_text("fingerbg 1\nstate z = 0\nder(z) = 1\n")
    (tmp_path / "m.bg").write_text('fingerbg 1\nimport "lib.bg"\nSe s(e = 1)\nR r(resistance = 1)\ns -> r\n')
    with pytest.raises(ModelError) as info:
        fb.load_equations(tmp_path / "m.bg")
    assert "lib.bg:2:7: error: an imported file may contain only definitions and imports" in str(info.value)


# ---------------------------------------------------------------- errors


@pytest.mark.parametrize("text, define, expected", [
    ("fingerbg 1\nstructural N = 2\nR r[N](resistance = 1)\nSe s(e = 1)\ns -> r[3]\n", None,
     "m.bg:5:6: error: "),
    ("fingerbg 1\nparam k = 2\nR r[k](resistance = 1)\n", None,
     "m.bg:3:5: error: 'k' is not a structural value (structural parameters, table cells and loop indices are; "
     "a run-time parameter is not)"),
    ("fingerbg 1\nstructural N = 2\nSe s(e = 1)\n", {"M": 3},
     "error: define M: the model has no structural parameter of this name"),
    ("fingerbg 1\nstructural N = 2\nSe s(e = 1)\n", {"N": 2.5},
     "error: structural parameter N is an integer (its default is 2); it cannot be set to 2.5"),
    ("fingerbg 1\nstructural N = 2\nSe s(e = 1)\nfor i in 1:N\n    R r[i](resistance = 1)\nend\n", None,
     "'r[1]' is declared twice in the model (a subscript in a declaration is the array's size"),
    ("fingerbg 1\nstructural N = 2000000\nR r[N](resistance = 1)\n", None,
     "an array size must be in 0..1000000; this is 2000000"),
    ("fingerbg 1\ntable t(a)\n    1\nend\nparam p = t[2].a\n", None,
     "m.bg:5:11: error: row 2 of table t is out of range 1..1"),
    ("fingerbg 1\ntable t(a, b)\n    1\nend\n", None, "a row of table t has 1 cells; its columns are a, b (2)"),
    ("fingerbg 1\nstructural x = 0.5\nparam p_{x} = 1\n", None,
     "{x} in a name must be an integer or a name from a table; it is a real number"),
    ("fingerbg 1\nstructural N = 2\nfor i in 1:N\n    structural M = 3\nend\n", None,
     "structural parameters and tables are declared at the top of a model or definition"),
    ("fingerbg 1\nparam k = 1\nif k > 0\n    Se s(e = 1)\nend\n", None, "'k' is not a structural value"),
])
def test_structure_errors_name_the_line(text, define, expected):
    assert expected in error_of(text, define)


def test_an_index_out_of_range_names_the_element(tmp_path):
    message = error_of("fingerbg 1\nstructural N = 2\nR r[N](resistance = 1)\nSe s(e = 1)\n1 j\ns -> j\n"
                       "for i in 1:N+1\n    j -> r[i]\nend\n")
    assert "r[3]" in message


def test_cli_define(tmp_path, capsys):
    assert cli_main(["check", str(EXAMPLES / "mass_chain.bg"), "--define", "N=2"]) == 0
    out = capsys.readouterr().out
    assert "m[2]" in out and "m[3]" not in out
    assert cli_main(["simulate", str(EXAMPLES / "mass_chain.bg"), "--define", "N=3", "--t-end", "0.1",
                     "--dt", "0.1"]) == 0
    header = capsys.readouterr().out.splitlines()[0]
    assert "m[3].p" in header
    assert cli_main(["check", str(EXAMPLES / "mass_chain.bg"), "--define", "N"]) != 0
    assert "--define expects name=value" in capsys.readouterr().err


GROUPED = """fingerbg 1
model Ladder((a{i} for i in 1:n), (drive if driven))
    structural n = 2
    structural driven = false
    1 J[n]
    for i in 1:n
        param q{i} = 0
        a{i} -> J[i]
        C c{i}(stiffness = 1, q0 = q{i})
        J[i] -> c{i}
    end
    if driven
        drive -> J[1]
    end
end
Ladder l(n = 3, driven = true, (q{i} = 0.1*i for i in 1:2), q{1+2} = 0.5)
for i in 1:3
    Sf s{i}(f = 1)
    s{i} -> l.a{i}
end
Se e(e = 0)
e -> l.drive
"""


def test_port_and_argument_groups_follow_the_structural_values():
    model = elaborated(GROUPED)
    (ladder,) = model.definitions
    assert [p.name for p in ladder.ports] == ["a1", "a2", "a3", "drive"]
    (inst,) = [e for e in model.elements if e.name == "l"]
    assert {a.name: a.value.dotted if hasattr(a.value, "dotted") else None for a in inst.arguments}.keys() \
        == {"q1", "q2", "q3"}
    r = fb.compile(GROUPED).simulate(t_end=0.1, dt=0.1)   # q_i(t) = q_i(0) + t (the flow sources)
    np.testing.assert_allclose([r[f"l.c{i}.q"][-1] for i in (1, 2, 3)], [0.2, 0.3, 0.6], rtol=1e-9)
    # without the condition the port is not there, and connecting it is an error
    assert "drive" in error_of(GROUPED.replace("driven = true", "driven = false"))


def test_a_port_declared_twice_by_a_group_is_an_error():
    text = "fingerbg 1\nmodel M((a{i} for i in 1:2), a1)\n    1 j\nend\nM m\n"
    assert "port 'a1' is declared twice in definition M" in error_of(text)


def test_statements_keep_the_order_written_across_loops():
    text = ("fingerbg 1\nstructural N = 3\nfor i in 1:N\n    param k{i} = i\nend\nparam total = k1 + k2 + k3\n"
            "Se s(e = total)\nR r(resistance = 1)\ns -> r\noutput i = r.f\n")
    assert fb.compile(text).simulate(t_end=0.1, dt=0.1)["i"][-1] == pytest.approx(6.0)


def test_statements_keep_the_order_written():
    """A parameter may use one declared above it inside a loop or a conditional (the parser files
    statements by kind; the elaboration restores the order of the file)."""
    model = elaborated("fingerbg 1\nstructural N = 2\nfor i in 1:N\n    param L{i} = 0.1*i\nend\n"
                       "param total = L1 + L2\nif N > 1\n    param k = 3\nend\nparam twice = 2*k\n"
                       "C c(stiffness = twice)\nSe s(e = total)\ns -> c\n")
    assert [p.name for p in model.params] == ["L1", "L2", "total", "k", "twice"]
    equations = fb.load_equations(_write("fingerbg 1\nstructural N = 2\nfor i in 1:N\n    param L{i} = 0.1*i\n"
                                         "end\nparam total = L1 + L2\nC c(stiffness = total)\nR r(damping = 1)\n"
                                         "c -> r\n", "order.bg"))
    assert [p.name for p in equations.parameters][:3] == ["L1", "L2", "total"]


# ---------------------------------------------------------------- connectors (point ports)

POINTS = """fingerbg 1
connector Point[3](r[3])
model Mass(Point p)
    param m = 1
    param r0 = [0, 0, -1]
    I[3] mass(mass = m)
    Se[3] w(e = [0, 0, -9.81*m])
    1[3] v
    state x = r0
    der(x) = v.f
    signal p.r = x            # the mass gives its point's position
    p -> v
    w -> v -> mass
end
model Spring(Point a, Point b)
    param k = 100
    param L0 = 0.5
    signal d = b.r - a.r      # and the spring reads the positions of its ends
    signal u = d/norm(d)
    1[3] A
    1[3] B
    0 L
    TF ta(ratio = -transpose(u))
    TF tb(ratio = transpose(u))
    A -> ta -> L
    B -> tb -> L
    A -> a
    B -> b
    C s(e = k*(norm(d) - L0))
    L -> s
end
Mass body(m = 2)
Spring sp(a.r = [0, 0, 0])
Sf[3] fix(f = 0)
1[3] P
sp.a -> fix
sp.b -> P
P -> body.p
output z = body.x[3]
output y = body.x[2]
"""


def test_a_point_port_carries_its_position_with_its_multibond():
    """A mass hanging on a spring from a fixed point, the spring reading both end positions through
    its point ports (one bound explicitly, one through the 1-junction P from the mass): the
    vertical oscillation z(t) = z_eq + (z0 - z_eq) cos(w t), w = sqrt(k/m), z_eq = -(L0 + m g/k)."""
    model = fb.compile(_write(POINTS, "points.bg"))
    r = model.simulate(t_end=2, dt=0.01, rtol=1e-11, atol=1e-12)
    z_eq = -(0.5 + 2 * 9.81 / 100)
    assert np.allclose(r["z"], z_eq + (-1 - z_eq) * np.cos(np.sqrt(100 / 2) * r.t), rtol=0, atol=1e-8)
    assert np.all(r["y"] == 0)
    flat = {a.name: a for e in elaborated(POINTS).elements if e.name == "sp" for a in e.arguments}
    assert flat["b.r"].value.parts == ("body", "p", "r")  # the binding one would write by hand


@pytest.mark.parametrize("change, where, words", [
    (("sp.b -> P\n", "1 Q\nsp.b -> Q\n"), ":38:6:",
     "bond sp.b -> Q joins the Point port 'sp.b' (a bond of dimension 3) to 1 'Q' of dimension 1 (in the model)"),
    (("Spring sp(a.r = [0, 0, 0])", "Spring sp()"), ":36:6:",
     "the r of the port 'sp.a' is given by nothing it is connected to (no port that gives it shares its "
     "1-junctions, in the model); connect it to one, or set it: sp(a.r = ...)"),
    (("P -> body.p\n", "P -> body.p\nMass other()\nP -> other.p\n"), ":40:3:",
     "the r of the ports joined here is given twice, by 'body.p' and 'other.p'"),
    (("Spring sp(a.r = [0, 0, 0])", "Spring sp(a.r = [0, 0, 0], b.r = [1, 2, 3])"), ":37:6:",
     "the r of the port 'sp.b' is given twice: by 'body.p', which it is connected to, and by the argument b.r"),
    (("model Spring(Point a, Point b)", "model Spring(Pnt a, Point b)"), ":15:18:",
     "port 'a' of Spring: unknown connector 'Pnt' (connectors: Point)"),
    (("signal p.r = x ", "signal p.q = x "), ":11:12:",
     "signal 'p.q': a dotted signal declares a member of a typed port; connector Point has no member 'q'"),
    (("param r0 = [0, 0, -1]", "param r0.z = 1"), ":5:11:", "a dotted name is declared only by a signal"),
    (("Spring sp(a.r = [0, 0, 0])", "Spring sp(a.r = [0, 0])"), ":15:20:",
     "'sp.a.r' is a member of a Point port, a 3-vector; this is a 2x1 vector"),
    (("signal p.r = x ", "signal p.r = [x[1], x[2]] "), ":11:12:",
     "'body.p.r' is a member of a Point port, a 3-vector; this is a 2x1 vector"),
])
def test_point_port_errors_name_the_place_and_the_cause(change, where, words):
    text = POINTS.replace(*change)
    assert text != POINTS
    message = error_of(text)
    assert f"m.bg{where} error: {words}" in message, message


def test_a_point_port_joins_only_a_port_of_its_connector():
    text = POINTS.replace("P -> body.p\n", "P -> body.p\nPull pl()\nbody.p -> pl.q\n") \
        + "model Pull(q)\n    Se[3] f(e = 0)\n    q -> f\nend\n"
    message = error_of(text)
    assert "error: bond body.p -> pl.q joins the Point port 'body.p' (a bond of dimension 3) to 'pl.q', which is " \
           "not a Point port (in the model)" in message, message


def test_a_point_port_error_inside_a_definition_names_the_instance_chain():
    """A connector error found in a definition (not in the top model) names the instance through
    which the definition is used, innermost first, as flatten's errors do."""
    text = """fingerbg 1
connector Point[3](r[3])
model Seg(Point a)
    1 Q
    a -> Q
end
model Tendon(b)
    Seg hook()
    Se[3] z(e = 0)
    z -> hook.a
    Se s(e = 1)
    s -> b
end
model Finger()
    Tendon tendon[2]()
    for i in 1:2
        Sf f{i}(f = 0)
        tendon[i].b -> f{i}
    end
end
Finger finger()
"""
    message = error_of(text)
    assert "m.bg:5:7: error: bond a -> Q joins the Point port 'a' (a bond of dimension 3) to 1 'Q' of dimension 1 " \
           "(in definition Seg)" in message, message
    assert "m.bg:8:9: note: in instance 'finger.tendon[1].hook' of Seg" in message, message
    assert "m.bg:15:12: note: in instance 'finger.tendon[1]' of Tendon" in message, message
    assert "m.bg:21:8: note: in instance 'finger' of Finger" in message, message
    assert "m.bg:10:7: error: the r of the port 'hook.a' is given by nothing it is connected to" in message, message


# ---------------------------------------------------------------- specialisations


# An RC decay whose resistance is either a parameter or an input (the `inputs` choice of the library's
# copies/inputs definitions); the specialisations set defaults, read in the definition's own scope.
DECAY = """fingerbg 1
model Decay(a)
    structural given = false
    param r = 1
    param c = 2
    if given
        input rr = 5
    else
        param rr = r
    end
    C cap(capacitance = c, q0 = 1)
    R res(resistance = rr)
    0 j
    a -> j -> cap, res
    output u = cap.q
end
model Slow = Decay(c = 3*r)
model SlowGiven = Slow(given = true)
Slow s()
SlowGiven d(rr = 4)
Decay p(c = 3)
for i in 1:3
    Sf ground{i}(f = 0)    # each port held still
end
ground1 -> s.a
ground2 -> d.a
ground3 -> p.a
"""


def test_a_specialisation_sets_defaults_in_the_definitions_own_scope():
    model = elaborated(DECAY)
    definitions = {d.name: d for d in model.definitions}
    assert sorted(definitions) == ["Decay", "Slow", "SlowGiven"]
    assert [i.name for i in definitions["SlowGiven"].inputs] == ["rr"]
    assert [p.name for p in definitions["SlowGiven"].params] == ["r", "c"]
    result = fb.compile(DECAY).simulate(t_end=6.0, dt=6.0, rtol=1e-10, atol=1e-12)
    # tau = rr c: Slow's c = 3 r = 3 (the default of r, 1), so tau = 3, as Decay with c = 3 written out;
    # SlowGiven (given = true) reads its resistance from the instance's binding of the input, 4: tau = 12
    assert result["s.u"][-1] == pytest.approx(np.exp(-6.0 / 3.0), rel=1e-7)
    assert result["s.u"][-1] == result["p.u"][-1]
    assert result["d.u"][-1] == pytest.approx(np.exp(-6.0 / 12.0), rel=1e-7)
    # an instance still overrides what the specialisation set
    assert fb.load_equations(DECAY.replace("Slow s()", "Slow s(c = 5)")).parameters[1].default == 5


@pytest.mark.parametrize("written, where, words", [
    ("model Slow = Decay(R = 3*r)", "m.bg:17:20", "'Decay' has no parameter, input or structural parameter 'R'"),
    ("model Slow = Decay(c = 3*r, c = 1)", "m.bg:17:29", "'c' is set twice"),
    ("model Slow = Dekay(c = 3*r)", "m.bg:17:7", "cannot specialise 'Dekay': no definition of that name is imported"),
    ("model Slow = SlowGiven(c = 3*r)", "m.bg:17:7", "specialisation cycle: Slow -> SlowGiven -> Slow"),
    ("model Slow = Decay(a.r = 3*r)", "m.bg:17:20", "a specialisation sets parameters by name"),
    ("model Slow = Decay(r = 3*c)", "m.bg:17:26", "unknown name 's.c' in the default of parameter 's.r' (it may use "
                                               "earlier parameters only)"),
])
def test_specialisation_errors_name_the_place(written, where, words):
    message = error_of(DECAY.replace("model Slow = Decay(c = 3*r)", written))
    assert f"{where}: error: {words}" in message, message
