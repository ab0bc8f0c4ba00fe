"""Stage 1 (syntax.py, expressions.py): model text -> ModelFile, expressions -> sympy.

Valid files are checked against the exact structure they must parse into;
invalid ones against the exact position and the key words of the message,
formatted as ``file:line:col: error: message`` + source line + caret.
"""
from __future__ import annotations

import math

import pytest
import sympy as sp

from fingerbg_compiler import syntax as ast
from fingerbg_compiler.errors import ModelError
from fingerbg_compiler.expressions import to_sympy
from fingerbg_compiler.syntax import parse_model, read_model_text

# --------------------------------------------------------------------------- helpers


def parse_error(text: str, path: str = "m.bg") -> ModelError:
    with pytest.raises(ModelError) as info:
        parse_model(text, path)
    return info.value


def assert_diagnostic(exc: ModelError, where: str, *words: str, caret_line: str | None = None) -> str:
    """The first diagnostic starts with `where: error:`, contains `words`, and shows the caret."""
    text = str(exc)
    first = text.splitlines()[0]
    assert first.startswith(f"{where}: error: "), text
    for w in words:
        assert w in first, f"{w!r} not in {first!r}"
    if caret_line is not None:
        lines = text.splitlines()
        assert lines[1] == "    " + caret_line, text
        col = int(where.rsplit(":", 1)[1])
        assert lines[2].startswith("    " + " " * (col - 1) + "^"), text
    return text


def expr_of(source: str) -> ast.Expr:
    """Parse one expression with the real grammar (as a parameter default)."""
    model = parse_model(f"fingerbg 1\nparam y = {source}\n", "e.bg")
    return model.params[0].default


X = sp.Symbol("x", real=True)
T = sp.Symbol("t", real=True)


def scope(name: ast.Name):
    return {"x": X, "t": T}[name.dotted]


def sym(source: str):
    return to_sympy(expr_of(source), scope)


def value(source: str, **at) -> float:
    subs = {X: at.get("x", 0.0), T: at.get("t", 0.0)}
    return float(sym(source).subs(subs))


# --------------------------------------------------------------------------- valid files

FULL = """\
fingerbg 1
# A comment line, then a blank line

param m = 1.5 [kg]          # a unit and a trailing comment
param w = 2*pi*m            # no unit
param k = 4 [N / m]
Se drive(e = 2*sin(w*t))
I mass(
    mass = m,               # arguments may span lines inside parentheses
    p0 = 0,
)
C spring(stiffness = \\
  k)
R r(resistance = 1)
R r2(damping = 2)
1 v
0 j
drive -> v -> mass, spring
b7: v ->| j
j |-> r
j -> r2
output x = spring.q
output y = x ** 2
"""


@pytest.fixture(scope="module")
def full():
    return parse_model(FULL, "full.bg")


def test_version_and_path(full):
    assert isinstance(full, ast.ModelFile)
    assert full.version == 1
    assert full.path == "full.bg"


def test_params_with_units(full):
    assert [p.name for p in full.params] == ["m", "w", "k"]
    assert [p.unit for p in full.params] == ["kg", None, "N / m"]
    m, w, _ = full.params
    assert m.default == ast.Number("1.5", m.default.location)
    assert m.location.line == 4 and m.location.column == 7
    assert isinstance(w.default, ast.Binary) and w.default.op == "*"


def test_elements(full):
    assert [(e.kind, e.name) for e in full.elements] == [
        ("Se", "drive"), ("I", "mass"), ("C", "spring"), ("R", "r"), ("R", "r2"), ("1", "v"), ("0", "j")]
    by = {e.name: e for e in full.elements}
    assert [a.name for a in by["mass"].arguments] == ["mass", "p0"]
    # multi-line arguments keep their own lines
    assert [a.location.line for a in by["mass"].arguments] == [9, 10]
    assert by["mass"].location.line == 8 and by["mass"].kind_location.column == 1
    # backslash continuation
    (stiff,) = by["spring"].arguments
    assert stiff.name == "stiffness" and stiff.value == ast.Name(("k",), stiff.value.location)
    assert stiff.value.location.line == 13
    assert by["v"].arguments == () and by["j"].arguments == ()


def test_bonds_chain_fanout_labels_strokes(full):
    got = [(b.label, b.source, b.target, b.stroke) for b in full.bonds]
    assert got == [
        (None, "drive", "v", None),     # chain a -> b -> c, fan-out at the end
        (None, "v", "mass", None),
        (None, "v", "spring", None),
        ("b7", "v", "j", "target"),     # ->| : stroke at the target (v sets j's effort)
        (None, "j", "r", "source"),     # |-> : stroke at the source
        (None, "j", "r2", None),
    ]
    assert all(b.location.line == 18 for b in full.bonds[:3])
    assert full.bonds[0].location.column == 7  # the arrow of a single link
    assert full.bonds[3].location.line == 19 and full.bonds[3].location.column == 7
    assert full.bonds[0].source_location.column == 1 and full.bonds[0].target_location.column == 10


def test_outputs(full):
    assert [o.name for o in full.outputs] == ["x", "y"]
    x, y = full.outputs
    assert x.value == ast.Name(("spring", "q"), x.value.location)
    assert x.value.dotted == "spring.q"
    assert isinstance(y.value, ast.Binary) and y.value.op == "^"  # ** is ^


def test_simple_chain_and_fanout():
    m = parse_model("fingerbg 1\na -> b -> c\nd -> e, f, g\n", "c.bg")
    assert [(b.source, b.target) for b in m.bonds] == [("a", "b"), ("b", "c"), ("d", "e"), ("d", "f"), ("d", "g")]
    assert all(b.stroke is None and b.label is None for b in m.bonds)


def test_strokes_in_a_chain():
    m = parse_model("fingerbg 1\na ->| b |-> c -> d\n", "c.bg")
    assert [(b.source, b.target, b.stroke) for b in m.bonds] == [
        ("a", "b", "target"), ("b", "c", "source"), ("c", "d", None)]


def test_crlf_tabs_and_no_final_newline():
    m = parse_model("fingerbg 1\r\n\tparam a = 1\r\nC c(stiffness = a)\r\nc -> d", "w.bg")
    assert [p.name for p in m.params] == ["a"]
    assert [(b.source, b.target) for b in m.bonds] == [("c", "d")]


def test_blank_lines_and_comments_everywhere():
    m = parse_model("\n\n# lead\nfingerbg 1   # version\n\n\n# x\nparam a = 1 # c\n\n", "b.bg")
    assert m.version == 1 and [p.name for p in m.params] == ["a"]


def test_trailing_comma_in_arguments():
    m = parse_model("fingerbg 1\nC c(stiffness = 1, q0 = 2,)\n", "a.bg")
    assert [a.name for a in m.elements[0].arguments] == ["stiffness", "q0"]


def test_junction_kinds_are_strings():
    m = parse_model("fingerbg 1\n0 a\n1 b\n", "j.bg")
    assert [(e.kind, e.name) for e in m.elements] == [("0", "a"), ("1", "b")]


# --------------------------------------------------------------------------- precedence


def test_unary_minus_binds_looser_than_power():
    e = expr_of("-x^2")
    assert isinstance(e, ast.Unary) and e.op == "-"
    assert isinstance(e.operand, ast.Binary) and e.operand.op == "^"
    assert value("-x^2", x=3) == -9.0


def test_power_is_right_associative():
    e = expr_of("2^3^2")
    assert isinstance(e, ast.Binary) and e.op == "^"
    assert isinstance(e.left, ast.Number) and e.left.text == "2"
    assert isinstance(e.right, ast.Binary) and e.right.op == "^"
    assert value("2^3^2") == 512.0
    assert value("2**3**2") == 512.0


@pytest.mark.parametrize("source, expected", [
    ("1 - 2 - 3", -4.0),          # left-associative
    ("8 / 4 / 2", 1.0),
    ("2 * 3 ^ 2", 18.0),
    ("-2 ^ 2", -4.0),
    ("2 ^ -1", 0.5),
    ("(1 + 2) * 3", 9.0),
    ("1 + 2 * 3", 7.0),
    ("-(2 - 5)", 3.0),
    ("+3", 3.0),
    ("1.5e2 + .5", 150.5),
    ("2 * pi", 2 * math.pi),
])
def test_arithmetic(source, expected):
    assert value(source) == pytest.approx(expected, rel=1e-15)


def test_comparison_binds_looser_than_arithmetic_and_tighter_than_and():
    e = expr_of("x + 1 < 2 and not x > 3 or x == 5")
    assert isinstance(e, ast.Binary) and e.op == "or"
    assert e.left.op == "and"
    assert e.left.left.op == "<" and e.left.left.left.op == "+"
    assert isinstance(e.left.right, ast.Unary) and e.left.right.op == "not"


# --------------------------------------------------------------------------- to sympy


@pytest.mark.parametrize("source, x, expected", [
    ("if(x < 1, 2, 3)", 0.0, 2.0),
    ("if(x < 1, 2, 3)", 1.0, 3.0),
    ("if(x >= 1 and x <= 2, 10, -10)", 1.5, 10.0),
    ("if(x >= 1 and x <= 2, 10, -10)", 2.5, -10.0),
    ("if(x < 0 or x > 2, 1, 0)", -1.0, 1.0),
    ("if(not (x < 0), 1, 0)", -1.0, 0.0),
    ("if(x == 2, 1, 0)", 2.0, 1.0),
    ("if(x != 2, 1, 0)", 2.0, 0.0),
    ("step(x)", -1.0, 0.0),
    ("step(x)", 0.0, 1.0),          # step(0) = 1
    ("step(x)", 2.0, 1.0),
    ("step(x - 1)", 0.5, 0.0),
    ("ramp(x)", -2.0, 0.0),
    ("ramp(x)", 0.0, 0.0),
    ("ramp(x)", 2.5, 2.5),
    ("min(x, 1)", 3.0, 1.0),
    ("min(x, 1, -2)", 3.0, -2.0),
    ("max(x, 1)", 3.0, 3.0),
    ("max(x, 1, 7, 2)", 3.0, 7.0),
    ("abs(x)", -4.0, 4.0),
    ("abs(-x)", 4.0, 4.0),
    ("sign(x)", -3.0, -1.0),
    ("sign(x)", 0.0, 0.0),
    ("sign(x)", 2.0, 1.0),
    ("sqrt(x)", 9.0, 3.0),
    ("exp(log(x))", 2.0, 2.0),
    ("atan2(1, x)", 1.0, math.pi / 4),
    ("sin(x)^2 + cos(x)^2", 0.7, 1.0),
    ("tanh(x)", 0.3, math.tanh(0.3)),
])
def test_functions_evaluate(source, x, expected):
    assert value(source, x=x) == pytest.approx(expected, rel=1e-14, abs=1e-15)


def test_time_dependent_expression():
    assert value("if(t < 1, ramp(t), 1)", t=0.5) == 0.5
    assert value("if(t < 1, ramp(t), 1)", t=3.0) == 1.0


def test_integers_stay_exact_and_floats_are_floats():
    assert sym("2") == sp.Integer(2)
    assert sym("1/3") == sp.Rational(1, 3)
    assert isinstance(sym("0.1"), sp.Float)


def test_pi_is_the_constant():
    assert sym("pi") is sp.pi


def test_expression_type_errors():
    with pytest.raises(ModelError, match="first argument of if"):
        sym("if(x, 1, 2)")
    with pytest.raises(ModelError, match="condition cannot be used as a number"):
        sym("(x < 1) + 1")
    with pytest.raises(ModelError, match="expected a condition"):
        sym("x and x < 1")
    with pytest.raises(ModelError, match="division by zero"):
        sym("x / 0")
    with pytest.raises(ModelError, match="out of the range of double"):
        sym("1e999")


def test_expression_error_location():
    with pytest.raises(ModelError) as info:
        sym("1 + (x / 0)")
    assert str(info.value).startswith("e.bg:2:18: error: division by zero")


# --------------------------------------------------------------------------- syntax errors


def test_syntax_error_unexpected_token():
    exc = parse_error("fingerbg 1\nSe drive(e = 1 +)\n")
    assert_diagnostic(exc, "m.bg:2:17", "syntax error", "unexpected ')'", "expected",
                      caret_line="Se drive(e = 1 +)")


def test_syntax_error_unexpected_character():
    exc = parse_error("fingerbg 1\nSe drive(e = 1 $ 2)\n")
    assert_diagnostic(exc, "m.bg:2:16", "syntax error", "unexpected character '$'",
                      caret_line="Se drive(e = 1 $ 2)")


def test_syntax_error_unclosed_parenthesis_at_end_of_file():
    exc = parse_error("fingerbg 1\nSe drive(e = (1\n")
    assert_diagnostic(exc, "m.bg:2:16", "syntax error", "end of file", "')'")


def test_syntax_error_non_ascii_name():
    exc = parse_error("fingerbg 1\nC café(stiffness = 1)\n")
    assert_diagnostic(exc, "m.bg:2:6", "unexpected character 'é'", caret_line="C café(stiffness = 1)")


def test_chained_comparison_is_a_syntax_error():
    exc = parse_error("fingerbg 1\nparam a = 1 < 2 < 3\n")
    assert_diagnostic(exc, "m.bg:2:17", "syntax error", "'<'")


def test_fan_out_must_end_a_chain():
    exc = parse_error("fingerbg 1\na -> j, r1 -> x\n")
    assert_diagnostic(exc, "m.bg:2:9", "fan-out", "last link", caret_line="a -> j, r1 -> x")


def test_label_names_one_bond():
    exc = parse_error("fingerbg 1\nb1: a -> b -> c\n")
    assert_diagnostic(exc, "m.bg:2:1", "label", "single bond", caret_line="b1: a -> b -> c")
    exc = parse_error("fingerbg 1\nb1: a -> b, c\n")
    assert_diagnostic(exc, "m.bg:2:1", "label", "single bond")


def test_empty_file():
    exc = parse_error("")
    assert_diagnostic(exc, "m.bg:1:1", "empty model file", "fingerbg 1")
    exc = parse_error("   \n\n\t\n")
    assert_diagnostic(exc, "m.bg:1:1", "empty model file")


def test_file_with_only_comments():
    exc = parse_error("# only a comment\n\n   # and another\n")
    assert_diagnostic(exc, "m.bg:1:1", "empty model file", "version line", caret_line="# only a comment")


def test_missing_version_line():
    exc = parse_error("Se drive(e = 1)\nC c(stiffness = 1)\n")
    assert_diagnostic(exc, "m.bg:1:1", "missing version line", "fingerbg 1", caret_line="Se drive(e = 1)")


def test_missing_version_line_says_version():
    exc = parse_error("Se drive(e = 1)\n")
    assert "version" in str(exc).splitlines()[0]


def test_wrong_version_number():
    exc = parse_error("fingerbg 2\nSe drive(e = 1)\n")
    assert_diagnostic(exc, "m.bg:1:10", "unsupported language version 2", "version 1", caret_line="fingerbg 2")


def test_version_line_without_number():
    exc = parse_error("fingerbg\nSe drive(e = 1)\n")
    assert_diagnostic(exc, "m.bg:1:9", "syntax error", "integer")


def test_second_version_line_is_an_error():
    exc = parse_error("fingerbg 1\nparam a = 1\nfingerbg 1\n")
    assert_diagnostic(exc, "m.bg:3:1", "syntax error", "'fingerbg'")


# --------------------------------------------------------------------------- reading files


def test_read_valid_file(tmp_path):
    p = tmp_path / "ok.bg"
    p.write_text("fingerbg 1\n# é in a comment is fine\n", encoding="utf-8")
    assert read_model_text(p).startswith("fingerbg 1\n")


def test_binary_file_with_nul_bytes(tmp_path):
    p = tmp_path / "bin.bg"
    p.write_bytes(b"fingerbg 1\n\x00\x01\x02binary")
    with pytest.raises(ModelError) as info:
        read_model_text(p)
    assert_diagnostic(info.value, f"{p}:2:1", "not a text file", "NUL")  # where the first NUL is


def test_invalid_utf8(tmp_path):
    p = tmp_path / "latin1.bg"
    p.write_bytes(b"fingerbg 1\n# caf\xe9\n")
    with pytest.raises(ModelError) as info:
        read_model_text(p)
    assert_diagnostic(info.value, f"{p}:2:6", "not a UTF-8 text file", "0xe9")  # the offending byte


def test_byte_order_mark_is_accepted(tmp_path):
    p = tmp_path / "bom.bg"
    p.write_bytes("\ufefffingerbg 1\nSe s(e = 1)\n".encode())
    assert read_model_text(p).startswith("fingerbg 1")


def test_nonexistent_file(tmp_path):
    p = tmp_path / "nope.bg"
    with pytest.raises(ModelError) as info:
        read_model_text(p)
    text = str(info.value)
    assert text.startswith("error: no such model file")
    assert str(p) in text


def test_directory_is_not_a_model(tmp_path):
    with pytest.raises(ModelError, match="is a directory"):
        read_model_text(tmp_path)


def test_model_text_is_never_evaluated_as_python():
    # A Python expression is not part of the language: it is a syntax error, not executed.
    exc = parse_error("fingerbg 1\nparam a = __import__('os').system('false')\n")
    first = str(exc).splitlines()[0]
    assert first.startswith("m.bg:2:") and "error: syntax error" in first


def test_connectors_typed_ports_and_port_members():
    m = parse_model("fingerbg 1\nconnector Point[3](r[3], s)\n"
                    "model Seg(Point a, (Point p{i}, x{i} for i in 0:2), l)\n    signal a.r = 1\nend\n"
                    "Seg g(a.r = [1, 2, 3], (p{i}.r = 0 for i in 1:2))\n", "m.bg")
    (c,) = m.connectors
    assert (c.name, c.dimension, c.members) == ("Point", 3, (("r", 3), ("s", 1)))
    a, group, last = m.definitions[0].ports
    assert (a.name, a.connector, last.name, last.connector) == ("a", "Point", "l", None)
    assert [(p.name, p.connector) for p in group.ports] == [("p{i}", "Point"), ("x{i}", None)]
    assert m.definitions[0].signals[0].name == "a.r"
    first, rest = m.elements[0].arguments
    assert first.name == "a.r" and rest.arguments[0].name == "p{i}.r"


@pytest.mark.parametrize("text, where", [
    ("connector Point[3](r[3], r)\n", "m.bg:2:26: error: connector Point names the member 'r' twice"),
    ("connector Point[0](r[3])\n", "m.bg:2:17: error: a size is an integer in 1.."),
    ("param a.r = 1\n", "m.bg:2:7: error: a dotted name is declared only by a signal"),
    ("C c.q(stiffness = 1)\n", "m.bg:2:3: error: a dotted name is declared only by a signal"),
])
def test_connector_syntax_errors(text, where):
    assert where in str(parse_error("fingerbg 1\n" + text))


def test_top_level_input():
    """`input` at the top level declares an input of the model (a scalar), with its unit."""
    model = parse_model("fingerbg 1\nparam V0 = 2\ninput u = V0/2 [V]\nSe s(e = u)\n", "m.bg")
    (u,) = model.inputs
    assert (u.name, u.unit, u.location.line, u.location.column) == ("u", "V", 3, 7)
    assert isinstance(u.default, ast.Binary) and model.params[0].name == "V0"


def test_top_level_input_arrays_are_refused():
    exc = parse_error("fingerbg 1\ninput u[3] = 0\n")
    assert_diagnostic(exc, "m.bg:2:7", "a top-level input is a scalar", "'u[...]'", caret_line="input u[3] = 0")


# --------------------------------------------------------------------------- units

def test_outputs_and_signals_carry_a_unit_after_white_space():
    model = parse_model("fingerbg 1\nparam k = 2 [N/m]\nsignal s = k*2 [N]\noutput y = s [N]\noutput z = k\n"
                        "output w = k  [ kg m^2 ]    # spaces inside are trimmed\noutput v = s[1]\n", "u.bg")
    assert [(o.name, o.unit) for o in model.outputs] == [("y", "N"), ("z", None), ("w", "kg m^2"), ("v", None)]
    assert isinstance(model.outputs[3].value, ast.Index)  # `s[1]` without a space is indexing
    assert [(s.name, s.unit) for s in model.signals] == [("s", "N")]


@pytest.mark.parametrize("unit, cause", [
    ("<b>", "holds '<'"), ("a&b", "holds '&'"), ('"', "holds '\"'"), ("a{b}", "holds '{'"), ("N;", "holds ';'"),
    ("N*/m", "holds /* or */"), ("m/*x", "holds /* or */"), ("m" * 41, "is longer than 40 characters")])
@pytest.mark.parametrize("statement", ["output y = k", "signal y = k", "param y = 1", "state y = 0"])
def test_a_unit_is_checked_text(statement, unit, cause):
    # A unit travels to plots, HTML, netCDF attributes and FMU XML: only the signs of unit algebra pass.
    text = f"fingerbg 1\nparam k = 2\n{statement} [{unit}]\n"
    with pytest.raises(ModelError) as caught:
        parse_model(text, "u.bg")
    (diag,) = caught.value.diagnostics
    assert diag.message.startswith(f"the unit [{unit}] {cause}")
    assert (diag.location.line, diag.location.column) == (3, len(statement) + 2)


def test_units_of_every_sign_unit_algebra_uses_parse():
    for unit in ("N*m/rad", "kg m^2", "m/s^2", "-", "1/s", "N/m^2.5", "µm", "Ω", "°C", "%", "(N*m)^-1", "deg_C"):
        (output,) = parse_model(f"fingerbg 1\noutput y = t [{unit}]\n", "u.bg").outputs
        assert output.unit == unit


def test_a_specialisation_is_parsed_with_its_arguments_and_place():
    model = parse_model("fingerbg 1\nmodel A(a)\n    param k = 1\n    R r(resistance = k)\n    a -> r\nend\n"
                        "model B = A(k = 2*pi,\n           )\n", "m.bg")
    (spec,) = model.specialisations
    assert (spec.name, spec.base, [a.name for a in spec.arguments]) == ("B", "A", ["k"])
    assert (spec.location.line, spec.location.column) == (7, 7)
    assert [d.name for d in model.definitions] == ["A"]


def test_a_specialisation_sets_names_only():
    exc = parse_error("fingerbg 1\nmodel B = A((x{i} = 1 for i in 1:2))\n")
    assert_diagnostic(exc, "m.bg:2:14", "a specialisation sets parameters by name")
