"""Stage 2 (bondgraph.py): ModelFile -> BondGraph, with every name and count checked.

Each error is checked for its exact position (``file:line:col``), the key
words of its message and, where the compiler promises one, its note.
"""
from __future__ import annotations

import pytest
import sympy as sp

from fingerbg_compiler.bondgraph import (
    DISPLACEMENT,
    FLOW,
    MOMENTUM,
    TIME,
    build_bond_graph,
    output_symbol,
    parameter_symbol,
    port_symbol,
)
from fingerbg_compiler.errors import ModelError
from fingerbg_compiler.syntax import parse_model

PATH = "g.bg"


def graph(text: str):
    return build_bond_graph(parse_model(text, PATH))


def errors(text: str) -> list:
    with pytest.raises(ModelError) as info:
        graph(text)
    return info.value.diagnostics


def where(diag) -> str:
    return str(diag.location)


def find(diags, *words):
    """The one diagnostic whose message contains all `words`."""
    hits = [d for d in diags if all(w in d.message for w in words)]
    assert len(hits) == 1, f"expected one diagnostic with {words}, got: " + "\n".join(d.format() for d in diags)
    return hits[0]


def check_format(diag, caret_line: str):
    text = diag.format()
    lines = text.splitlines()
    assert lines[0] == f"{diag.location}: error: {diag.message}"
    assert lines[1] == "    " + caret_line
    assert lines[2].startswith("    " + " " * (diag.location.column - 1) + "^")


MSD = """\
fingerbg 1
param m = 1.0 [kg]
param k = 40.0
param b = 0.8
param w = 2*k
Se drive(e = 2*sin(3*t))
I  mass(mass = m)
C  spring(stiffness = k, q0 = 0.05)
R  damper(resistance = b)
1  v
drive -> v -> mass, spring
b5: v -> damper
output x = spring.q
output P = b5.e*b5.f
output twice = 2*x
"""


# --------------------------------------------------------------------------- valid graph


def test_valid_graph_structure():
    g = graph(MSD)
    assert [p.name for p in g.parameters] == ["m", "k", "b", "w"]
    assert g.parameters[3].default == 2 * parameter_symbol("k")
    assert [(e.kind, e.name) for e in g.elements] == [
        ("Se", "drive"), ("I", "mass"), ("C", "spring"), ("R", "damper"), ("1", "v")]
    assert [(b.index, b.name, b.source, b.target) for b in g.bonds] == [
        (1, "b1", "drive", "v"), (2, "b2", "v", "mass"), (3, "b3", "v", "spring"), (4, "b5", "v", "damper")]
    assert [b.name for b in g.bonds_of("v")] == ["b1", "b2", "b3", "b5"]


def test_laws_in_element_variables():
    g = graph(MSD)
    m, k, b = (parameter_symbol(n) for n in "mkb")
    assert g.element("drive").law_variable == "e"
    assert g.element("drive").law == 2 * sp.sin(3 * TIME)
    assert g.element("mass").law_variable == "f" and g.element("mass").law == MOMENTUM / m
    assert g.element("spring").law_variable == "e" and g.element("spring").law == k * DISPLACEMENT
    assert g.element("spring").initial == sp.Float("0.05", 17)
    assert g.element("mass").initial == 0
    assert g.element("damper").law == b * FLOW
    assert g.element("spring").law_text == "stiffness = k"


def test_outputs_resolved():
    g = graph(MSD)
    x, P, twice = g.outputs
    assert x.expr == port_symbol("spring", "q")
    assert P.expr == port_symbol("b5", "e") * port_symbol("b5", "f")
    assert twice.expr == 2 * output_symbol("x")  # an output may use an earlier output


@pytest.mark.parametrize("args, variable, law", [
    ("compliance = 2", "e", DISPLACEMENT / 2),
    ("capacitance = 4", "e", DISPLACEMENT / 4),
    ("e = q^3", "e", DISPLACEMENT**3),
])
def test_c_law_forms(args, variable, law):
    g = graph(f"fingerbg 1\nC c({args})\nR r(resistance = 1)\nr -> c\n")
    c = g.element("c")
    assert c.law_variable == variable and sp.simplify(c.law - law) == 0


@pytest.mark.parametrize("args, variable, law", [
    ("conductance = 2", "f", 2 * sp.Symbol("<e>", real=True)),
    ("e = f^3", "e", FLOW**3),
    ("f = e/5", "f", sp.Symbol("<e>", real=True) / 5),
    ("damping = 3", "e", 3 * FLOW),
])
def test_r_law_forms(args, variable, law):
    g = graph(f"fingerbg 1\nR r({args})\nC c(stiffness = 1)\nr -> c\n")
    r = g.element("r")
    assert r.law_variable == variable and sp.simplify(r.law - law) == 0


# --------------------------------------------------------------------------- name errors


def test_unknown_name_in_expression():
    diags = errors("fingerbg 1\nparam k = 2\nSe s(e = kk*t)\nC c(stiffness = k)\ns -> c\n")
    d = find(diags, "unknown name 'kk'")
    assert where(d) == "g.bg:3:10"
    assert "law of Se 's'" in d.message
    check_format(d, "Se s(e = kk*t)")


def test_unknown_name_in_output():
    diags = errors("fingerbg 1\nSe s(e = 1)\nR r(resistance = 1)\ns -> r\noutput y = nothing + 1\n")
    d = find(diags, "unknown name 'nothing'", "output 'y'")
    assert where(d) == "g.bg:5:12"


def test_element_has_no_such_variable():
    diags = errors("fingerbg 1\nSe s(e = 1)\nR r(resistance = 1)\ns -> r\noutput y = r.q\n")
    d = find(diags, "R 'r' has no variable 'q'")
    assert "e, f" in d.message and where(d) == "g.bg:5:12"


def test_unknown_function():
    diags = errors("fingerbg 1\nSe s(e = foo(t))\nR r(resistance = 1)\ns -> r\n")
    d = find(diags, "unknown function 'foo'")
    assert where(d) == "g.bg:2:10"
    assert "sin" in d.message and "step" in d.message  # lists the known ones
    check_format(d, "Se s(e = foo(t))")


@pytest.mark.parametrize("call, words, col", [
    ("sin(t, 2)", ("sin() takes 1 argument", "got 2"), 10),
    ("atan2(t)", ("atan2() takes 2 arguments", "got 1"), 10),
    ("min(t)", ("min() takes 2 or more arguments", "got 1"), 10),
    ("if(t < 1, 2)", ("if() takes 3 arguments", "got 2"), 10),
    ("1 + step()", ("step() takes 1 argument", "got 0"), 14),
])
def test_wrong_arity(call, words, col):
    diags = errors(f"fingerbg 1\nSe s(e = {call})\nR r(resistance = 1)\ns -> r\n")
    d = find(diags, *words)
    assert where(d) == f"g.bg:2:{col}"


def test_duplicate_name_with_note_at_first_declaration():
    diags = errors("fingerbg 1\nparam k = 2\nSe s(e = 1)\nC s(stiffness = k)\nR r(resistance = 1)\ns -> r\n")
    d = find(diags, "duplicate name 's'")
    assert where(d) == "g.bg:4:3"
    check_format(d, "C s(stiffness = k)")
    (note, loc), = d.notes
    assert note == "first declared here"
    assert str(loc) == "g.bg:3:4"
    assert "g.bg:3:4: note: first declared here\n    Se s(e = 1)\n       ^" in d.format()


@pytest.mark.parametrize("text, line, col, first", [
    ("fingerbg 1\nparam k = 2\nSe k(e = 1)\nR r(resistance = 1)\nk -> r\n", 3, 4, "g.bg:2:7"),
    ("fingerbg 1\nSe s(e = 1)\nR r(resistance = 1)\ns -> r\noutput s = 1\n", 5, 8, "g.bg:2:4"),
    ("fingerbg 1\nSe s(e = 1)\nR r(resistance = 1)\nr: s -> r\n", 4, None, "g.bg:3:3"),
    ("fingerbg 1\nparam a = 1\nparam a = 2\nSe s(e = a)\nR r(resistance = 1)\ns -> r\n", 3, 7, "g.bg:2:7"),
])
def test_one_namespace_for_all_names(text, line, col, first):
    diags = errors(text)
    d = next(d for d in diags if d.message.startswith("duplicate name"))
    assert d.location.line == line
    if col is not None:
        assert d.location.column == col
    assert str(d.notes[0][1]) == first


def test_bond_to_missing_element():
    diags = errors("fingerbg 1\nSe s(e = 1)\nC c(stiffness = 1)\ns -> cc\n")
    d = find(diags, "bond to undeclared element 'cc'")
    assert where(d) == "g.bg:4:6"
    check_format(d, "s -> cc")


def test_bond_to_a_parameter():
    diags = errors("fingerbg 1\nparam k = 1\nSe s(e = 1)\ns -> k\n")
    d = find(diags, "'k' is a parameter, not an element")
    assert where(d) == "g.bg:4:6"


def test_bond_to_itself():
    diags = errors("fingerbg 1\n1 j\nj -> j\n")
    d = find(diags, "bond from element 'j' to itself")
    assert d.location.line == 3


# --------------------------------------------------------------------------- bond counts


def test_c_with_two_bonds():
    diags = errors("fingerbg 1\nSe s(e = 1)\nC c(stiffness = 1)\nR r(resistance = 1)\ns -> c -> r\n")
    d = find(diags, "C 'c' has 2 bonds", "exactly 1")
    assert where(d) == "g.bg:3:3"
    check_format(d, "C c(stiffness = 1)")
    assert [n for n, _ in d.notes] == ["bond b1 here", "bond b2 here"]
    assert [str(loc) for _, loc in d.notes] == ["g.bg:5:3", "g.bg:5:8"]


def test_bond_count_notes_list_the_bonds_in_the_order_written():
    # the bonds of 'c' are written apart, between bonds of other elements
    diags = errors("fingerbg 1\nSe s(e = 1)\nC c(stiffness = 1)\nR r(resistance = 1)\nR q(resistance = 1)\n1 j\n"
                   "s -> j\nj -> c\nj -> r\nq -> c\nc -> r\n")
    d = find(diags, "C 'c' has 3 bonds", "exactly 1")
    assert [n for n, _ in d.notes] == ["bond b2 here", "bond b4 here", "bond b5 here"]
    assert [str(loc) for _, loc in d.notes] == ["g.bg:8:3", "g.bg:10:3", "g.bg:11:3"]
    assert not [x for x in diags if "'j'" in x.message or "'q'" in x.message]  # j has 3 bonds, q 1 (as R needs)


def test_bond_to_itself_counts_once():
    # j has the bond from s and the (erroneous) bond to itself: two, as a junction needs; no count error
    diags = errors("fingerbg 1\n1 j\nSe s(e = 1)\ns -> j\nj -> j\n")
    assert [d.message for d in diags] == ["bond from element 'j' to itself"]


def test_element_with_no_bond():
    diags = errors("fingerbg 1\nSe s(e = 1)\nR r(resistance = 1)\nC lonely(stiffness = 1)\ns -> r\n")
    d = find(diags, "C 'lonely' has 0 bonds")
    assert where(d) == "g.bg:4:3"


def test_tf_with_one_bond():
    diags = errors("fingerbg 1\nSe s(e = 1)\nTF n(ratio = 2)\ns -> n\n")
    d = find(diags, "TF 'n' has 1 bond;", "exactly 2")
    assert where(d) == "g.bg:3:4"
    assert [str(loc) for _, loc in d.notes] == ["g.bg:4:3"]


def test_junction_with_one_bond():
    diags = errors("fingerbg 1\nSe s(e = 1)\n0 j\ns -> j\n")
    d = find(diags, "'j' has 1 bond", "at least 2")
    assert where(d) == "g.bg:3:3"
    check_format(d, "0 j")


def test_tf_with_both_bonds_pointing_in():
    diags = errors("fingerbg 1\nSe a(e = 1)\nTF n(ratio = 2)\nSe b(e = 1)\na -> n\nb -> n\n")
    d = find(diags, "TF 'n' needs one bond pointing in", "both point into it")
    assert where(d) == "g.bg:3:4"
    assert [str(loc) for _, loc in d.notes] == ["g.bg:5:3", "g.bg:6:3"]


def test_gy_with_both_bonds_pointing_out():
    diags = errors("fingerbg 1\nR a(resistance = 1)\nGY g(modulus = 2)\nR b(resistance = 1)\ng -> a\ng -> b\n")
    d = find(diags, "GY 'g' needs one bond pointing in", "both point out of it")
    assert where(d) == "g.bg:3:4"


# --------------------------------------------------------------------------- kinds and arguments


def test_unknown_element_kind():
    diags = errors("fingerbg 1\nCx s(e = 1)\n")
    d = find(diags, "unknown element kind 'Cx'")
    assert where(d) == "g.bg:2:1"
    assert "Se, Sf, C, I, R, TF, GY, 0, 1" in d.message
    check_format(d, "Cx s(e = 1)")
    assert d.format().splitlines()[2] == "    ^~"


def test_unknown_argument():
    diags = errors("fingerbg 1\nSe s(e = 1)\nC c(stiffnes = 1)\ns -> c\n")
    d = find(diags, "has no argument 'stiffnes'")
    assert where(d) == "g.bg:3:5"
    assert "stiffness" in d.message and "q0" in d.message  # says what it takes
    check_format(d, "C c(stiffnes = 1)")
    assert d.format().splitlines()[2] == "        ^~~~~~~~"


def test_argument_given_to_a_junction():
    diags = errors("fingerbg 1\nSe s(e = 1)\nR r(resistance = 1)\n1 j(ratio = 2)\ns -> j -> r\n")
    d = find(diags, "has no argument 'ratio'", "takes no arguments")
    assert where(d) == "g.bg:4:5"


def test_two_laws_on_one_element():
    diags = errors("fingerbg 1\nSe s(e = 1)\nC c(stiffness = 1, compliance = 2)\nR r(resistance=1)\ns -> r\n")
    d = find(diags, "C 'c' has 2 laws", "exactly one of")
    assert where(d) == "g.bg:3:20"  # the second law
    check_format(d, "C c(stiffness = 1, compliance = 2)")


def test_missing_law():
    diags = errors("fingerbg 1\nSe s(e = 1)\nR r\ns -> r\n")
    d = find(diags, "R 'r' needs its law")
    assert where(d) == "g.bg:3:3" and "resistance" in d.message


def test_argument_given_twice():
    diags = errors("fingerbg 1\nSe s(e = 1)\nC c(stiffness = 1, q0 = 1, q0 = 2)\ns -> c\n")
    d = find(diags, "argument 'q0' given twice")
    assert where(d) == "g.bg:3:28"


@pytest.mark.parametrize("element, var, may", [
    ("C c(e = f*2)", "f", "q"),
    ("I m(f = q)", "q", "p"),
    ("R r(e = e + 1)", "e", "f"),
    ("Se s2(e = f)", "f", "only parameters and t"),
])
def test_law_uses_a_variable_it_may_not(element, var, may):
    diags = errors(f"fingerbg 1\n{element}\n")
    d = find(diags, f"cannot use '{var}'")
    assert d.location.line == 2
    assert element[d.location.column - 1] == var
    assert may in d.message


def test_initial_value_may_not_use_time():
    diags = errors("fingerbg 1\nR r(resistance = 1)\nC c(stiffness = 1, q0 = t)\nr -> c\n")
    d = find(diags, "unknown name 't'", "initial value")
    assert where(d) == "g.bg:3:25"


def test_parameter_default_uses_later_parameter():
    diags = errors("fingerbg 1\nparam a = b*2\nparam b = 1\nSe s(e = 1)\nR r(resistance = 1)\ns -> r\n")
    d = find(diags, "unknown name 'b'")
    assert where(d) == "g.bg:2:11"
    assert "default of parameter 'a'" in d.message and "earlier parameters" in d.message
    check_format(d, "param a = b*2")


def test_parameter_default_may_not_use_time():
    diags = errors("fingerbg 1\nparam a = 2*t\nSe s(e = 1)\nR r(resistance = 1)\ns -> r\n")
    d = find(diags, "unknown name 't'", "default of parameter 'a'")
    assert where(d) == "g.bg:2:13"


def test_parameter_default_must_be_finite():
    diags = errors("fingerbg 1\nparam a = log(0)\nSe s(e = a)\nR r(resistance = 1)\ns -> r\n")
    d = find(diags, "parameter default must be")
    assert d.location.line == 2


@pytest.mark.parametrize("text, name, what, line, col", [
    ("fingerbg 1\nparam t = 1\n", "t", "parameter", 2, 7),
    ("fingerbg 1\nparam pi = 3\n", "pi", "parameter", 2, 7),
    ("fingerbg 1\nSe t(e = 1)\n", "t", "element", 2, 4),
    ("fingerbg 1\nSe s(e = 1)\nR r(resistance = 1)\ns -> r\noutput t = 1\n", "t", "output", 5, 8),
    ("fingerbg 1\nSe s(e = 1)\nR r(resistance = 1)\nt: s -> r\n", "t", "bond", 4, None),
])
def test_reserved_names(text, name, what, line, col):
    diags = errors(text)
    d = find(diags, f"'{name}' is reserved", what)
    assert d.location.line == line
    if col is not None:
        assert d.location.column == col


@pytest.mark.parametrize("text", [
    "fingerbg 1\nSe s(e = 1)\nR r(resistance = 1)\nt: s -> r\n",
    "fingerbg 1\nSe s(e = 1)\nR r(resistance = 1)\nr: s -> r\n",
])
def test_label_errors_point_at_the_label(text):
    d = errors(text)[0]
    assert (d.location.line, d.location.column) == (4, 1)


def test_reserved_element_message_grammar():
    d = errors("fingerbg 1\nSe t(e = 1)\n")[0]
    assert "cannot name an element" in d.message


def test_no_elements():
    diags = errors("fingerbg 1\nparam a = 1\n")
    d = find(diags, "no elements")
    assert where(d) == "g.bg:1:1"


# --------------------------------------------------------------------------- several errors at once


def test_several_errors_reported_together():
    text = """\
fingerbg 1
Se s(e = zz)
C c(stiffness = foo(1))
R r(resist = 1)
Qq w
s -> c
x -> r
"""
    diags = errors(text)
    lines = [(d.location.line, d.location.column) for d in diags]
    assert (2, 10) in lines  # unknown name zz
    assert (3, 17) in lines  # unknown function foo
    assert (4, 5) in lines   # unknown argument resist
    assert (5, 1) in lines   # unknown kind Qq
    assert (7, 1) in lines   # undeclared element x
    assert len({line for line, _ in lines}) >= 5
    # and the CLI-facing text has one "error:" header per diagnostic
    with pytest.raises(ModelError) as info:
        graph(text)
    assert str(info.value).count(": error: ") == len(diags)


# --------------------------------------------------------------------------- documented bugs


def test_law_error_does_not_cause_false_bond_count_error():
    diags = errors("fingerbg 1\nSe s(e = kk*t)\nC c(stiffness = 1)\ns -> c\n")
    assert [d.message for d in diags] == ["unknown name 'kk' in the law of Se 's'"]


def test_missing_bond_end_does_not_cause_false_bond_count_error():
    diags = errors("fingerbg 1\nSe s(e = 1)\ns -> cc\n")
    assert [d.message for d in diags] == ["bond to undeclared element 'cc'"]


def test_bad_parameter_default_is_reported_once():
    diags = errors("fingerbg 1\nparam a = b*2\nSe s(e = a)\nR r(resistance = 1)\ns -> r\n")
    assert [str(d.location) for d in diags] == ["g.bg:2:11"]


def test_parameter_named_like_a_law_variable():
    text = "fingerbg 1\nparam p = 40\nC c(stiffness = p)\nR r(resistance = 1)\nr -> c\n"
    try:
        g = graph(text)
    except ModelError as exc:
        # acceptable: the declaration itself is rejected as reserved
        d = exc.diagnostics[0]
        assert str(d.location) == "g.bg:2:7" and "reserved" in d.message
    else:
        assert g.element("c").law == parameter_symbol("p") * DISPLACEMENT


def test_label_equal_to_automatic_bond_name():
    from fingerbg_compiler.model import load_equations
    from fingerbg_compiler.reference import ReferenceModel

    template = """\
fingerbg 1
Se drive(e = 1)
I  mass(mass = 1)
C  spring(stiffness = 4)
R  damper(resistance = 0.5)
1  v
drive -> v -> mass, spring
LABEL: v -> damper
"""
    good = ReferenceModel(load_equations(template.replace("LABEL", "bd")))
    try:
        clash = ReferenceModel(load_equations(template.replace("LABEL", "b1")))
    except ModelError as exc:  # acceptable: the clash is reported at the label
        assert exc.diagnostics[0].location.line == 8
        return
    x = [0.3, 0.1]
    assert list(clash.rhs(0.0, x)) == pytest.approx(list(good.rhs(0.0, x)))


INPUT = """\
fingerbg 1
param m = 1.0
{extra}
Se push(e = u)
I mass(mass = m)
push -> mass
"""


def test_a_top_level_input_is_its_own_symbol():
    g = graph(INPUT.format(extra="param F0 = 2\ninput u = F0/2 [N]"))
    (u,) = g.inputs
    assert (u.name, u.unit, u.default) == ("u", "N", parameter_symbol("F0") / 2)
    assert g.element("push").law == u.symbol and u.symbol.name == "u@input"
    assert "u" not in {p.name for p in g.parameters}


@pytest.mark.parametrize("extra, at, words", [
    ("input u = mass.p", "g.bg:3:11", ("unknown name 'mass.p' in the default of input 'u'", "parameters only")),
    ("input u = 2*t", "g.bg:3:13", ("unknown name 't' in the default of input 'u'",)),
    ("input u = 0\nparam u = 2", "g.bg:3:7", ("duplicate name 'u'",)),  # (the parameters are declared first)
    ("input u = 0\ninput q = 1", "g.bg:4:7", ("'q' is reserved and cannot name an input",)),
    ("input u = 0\nparam k = u", "g.bg:4:11", ("unknown name 'u' in the default of parameter 'k'",)),
])
def test_input_errors(extra, at, words):
    diag = find(errors(INPUT.format(extra=extra)), *words)
    assert where(diag) == at


# --------------------------------------------------------------------------- units of outputs

def test_an_output_has_its_own_unit_or_that_of_the_name_it_is():
    from fingerbg_compiler import analyse  # (through elaboration: units of definitions, their inputs, prefixed names)

    front = analyse("""fingerbg 1
model Spring(a)
    param k = 50 [N/m]
    input x0 = 0 [m]
    C c(stiffness = k)
    a -> c
    output F = c.e [N]
    output stretch = c.q
end
param F0 = 1 [N]
param m = 2 [kg]
Se drive(e = F0)
I mass(mass = m)
Spring s(x0 = 0.01)
1 v
drive -> v -> mass, s.a
signal T = s.c.e [N]
state W = 0 [J]
der(W) = drive.e*drive.f
output out_T = T
output minus_T = -(T)
output F0_again = +F0
output W_in = W
output s_F = s.F
output s_F_neg = -s_F
output x0_of_s = s.x0
output k_in_mN = 1000*s.k [mN/m]
output double_T = 2*T
output stretch = s.stretch
""")
    units = {o.name: o.unit for o in front.causal.graph.outputs}
    assert units == {"s.F": "N", "s.stretch": None, "out_T": "N", "minus_T": "N", "F0_again": "N", "W_in": "J",
                     "s_F": "N", "s_F_neg": "N", "x0_of_s": "m", "k_in_mN": "mN/m", "double_T": None, "stretch": None}
    from fingerbg_compiler.info import model_units

    states, params, outputs = model_units(front)
    by_name = dict(zip(front.equations.state_names, states))
    assert by_name["W"] == "J" and by_name["mass.p"] == "" and by_name["s.c.q"] == ""
    assert dict(zip(front.equations.parameter_names, params))["s.k"] == "N/m"
    assert dict(zip(front.equations.output_names, outputs))["double_T"] == ""
