"""Stage 3 (causality.py): SCAP on the flat bond graph.

Correct models are checked bond by bond (which element sets the effort, and
why); broken ones for the element, the bonds and the hint named in the error.
"""
from __future__ import annotations

import pytest

from fingerbg_compiler.bondgraph import build_bond_graph
from fingerbg_compiler.causality import assign_causality
from fingerbg_compiler.errors import ModelError
from fingerbg_compiler.syntax import parse_model

PATH = "c.bg"


def causal(text: str):
    return assign_causality(build_bond_graph(parse_model(text, PATH)))


def causal_error(text: str) -> ModelError:
    graph = build_bond_graph(parse_model(text, PATH))  # the graph itself is fine
    with pytest.raises(ModelError) as info:
        assign_causality(graph)
    return info.value


def table(cbg) -> list[tuple[str, str, str, str]]:
    return [(bc.bond.name, bc.effort_setter, bc.flow_setter, bc.cause.kind) for bc in cbg.bonds]


def note_texts(diag) -> list[str]:
    return [n for n, _ in diag.notes]


def note_locations(diag) -> list[str]:
    return [str(loc) for _, loc in diag.notes if loc is not None]


MSD = """\
fingerbg 1
Se drive(e = 2*sin(3*t))
I  mass(mass = 1)
C  spring(stiffness = 40, q0 = 0.05)
R  damper(resistance = 0.8)
1  v
drive -> v -> mass, spring, damper
"""


# --------------------------------------------------------------------------- correct models


def test_mass_spring_damper_assignment():
    cbg = causal(MSD)
    assert table(cbg) == [
        ("b1", "drive", "v", "source"),        # Se sets its effort
        ("b2", "v", "mass", "integral"),       # I receives effort, gives flow
        ("b3", "spring", "v", "propagated"),   # C gives effort
        ("b4", "damper", "v", "propagated"),   # R in resistance causality
    ]
    assert cbg.warnings == ()
    assert cbg.bonds[3].cause.element == "v" and cbg.bonds[3].cause.via_bond == 2


def test_equations_are_in_a_valid_evaluation_order():
    cbg = causal(MSD)
    produced = set()
    for eq in cbg.equations:
        for var in eq.inputs:
            assert var in produced, f"{eq} reads {var} before it is computed"
        produced.add(eq.target)
    # every bond's effort and flow is computed exactly once
    assert sorted(produced) == sorted((i, v) for i in range(1, 5) for v in "ef")
    assert len(cbg.equations) == 8


TF_GY = """\
fingerbg 1
Se a(e = 1)
TF n(ratio = 2)
GY g(modulus = 3)
C  c(stiffness = 1)
R  r(resistance = 0.5)
0  j
a -> n -> g -> j -> c, r
"""


def test_tf_gy_chain_assignment():
    cbg = causal(TF_GY)
    assert table(cbg) == [
        ("b1", "a", "n", "source"),
        ("b2", "n", "g", "propagated"),   # TF passes the effort through
        ("b3", "j", "g", "propagated"),   # GY turns it into a flow: j sets the effort on g
        ("b4", "c", "j", "integral"),
        ("b5", "j", "r", "propagated"),   # R in conductance causality
    ]


def test_gy_with_flow_source_feeds_an_inertia():
    cbg = causal("""\
fingerbg 1
Sf s(f = 1)
GY g(modulus = 2)
I  m(mass = 1)
R  r(resistance = 1)
1  j
s -> g -> j -> m, r
""")
    assert table(cbg) == [
        ("b1", "g", "s", "source"),
        ("b2", "g", "j", "propagated"),   # GY sets both efforts
        ("b3", "j", "m", "integral"),
        ("b4", "r", "j", "propagated"),
    ]


def test_tf_reversed_direction_of_causality():
    # An effort coming back out of port 2 must be passed to port 1.
    cbg = causal("""\
fingerbg 1
Sf s(f = 1)
TF n(ratio = 2)
C  c(stiffness = 1)
R  r(resistance = 1)
0  j
s -> j -> c
j -> n -> r
""")
    rows = {name: (eff, why) for name, eff, _, why in table(cbg)}
    assert rows["b2"] == ("c", "integral")
    assert rows["b3"] == ("j", "propagated")   # port 1 of n: j sets its effort
    assert rows["b4"] == ("n", "propagated")   # so n sets the effort on r


# --------------------------------------------------------------------------- causal conflicts


def test_two_effort_sources_on_a_0_junction():
    exc = causal_error("""\
fingerbg 1
Se a(e = 1)
Se b(e = 2)
0  j
R  r(resistance = 1)
a -> j
b -> j
j -> r
""")
    (d,) = exc.diagnostics
    assert str(d.location) == "c.bg:3:4"          # the second source
    assert d.message.startswith("causal conflict while assigning sources")
    assert "b2" in d.message and "'b'" in d.message and "'j'" in d.message
    notes = note_texts(d)
    assert any(n.startswith("bond b2 (b -> j)") for n in notes)
    assert any(n.startswith("bond b1 (a -> j)") and "source Se 'a'" in n for n in notes)
    assert any("hint:" in n for n in notes)
    assert "c.bg:7:3" in note_locations(d) and "c.bg:6:3" in note_locations(d)
    text = str(exc)
    assert text.startswith("c.bg:3:4: error: causal conflict")
    assert "    Se b(e = 2)\n       ^" in text


def test_two_flow_sources_on_a_1_junction():
    exc = causal_error("""\
fingerbg 1
Sf a(f = 1)
Sf b(f = 2)
1  j
R  r(resistance = 1)
a -> j
b -> j
j -> r
""")
    (d,) = exc.diagnostics
    assert str(d.location) == "c.bg:3:4"
    assert "causal conflict" in d.message and "b2" in d.message
    assert any("source Sf 'a'" in n for n in note_texts(d))
    assert any("hint:" in n for n in note_texts(d))


# --------------------------------------------------------------------------- derivative causality


def _derivative(text):
    """Dependent storages are reported (as notes) and kept for the equations stage to eliminate."""
    (dep,) = causal(text).dependent
    d = dep.diagnostic
    assert d.severity == "note"
    assert d.message.startswith("derivative causality:")
    assert any("M(x) dx/dt = f(x)" in n and "compliance" in n for n in note_texts(d))
    return d


def test_two_inertias_on_a_1_junction():
    d = _derivative("""\
fingerbg 1
Se a(e = 1)
I  m1(mass = 1)
I  m2(mass = 2)
1  j
a -> j -> m1, m2
""")
    assert str(d.location) == "c.bg:4:4"
    assert "I 'm2'" in d.message and "bond b3" in d.message
    # the explanation goes back to the storage that took the integral causality
    assert any("integral causality of I 'm1'" in n for n in note_texts(d))
    assert any("the chain starts at I 'm1'" in n for n in note_texts(d))


def test_two_capacitors_on_a_0_junction():
    d = _derivative("""\
fingerbg 1
Sf a(f = 1)
C  c1(stiffness = 1)
C  c2(stiffness = 2)
0  j
a -> j -> c1, c2
""")
    assert str(d.location) == "c.bg:4:4"
    assert "C 'c2'" in d.message and "bond b3" in d.message
    assert any("integral causality of C 'c1'" in n for n in note_texts(d))


def test_inertia_fed_by_a_flow_source():
    d = _derivative("""\
fingerbg 1
Sf a(f = 1)
I  m(mass = 1)
R  r(resistance = 1)
1  j
a -> j -> m, r
""")
    assert str(d.location) == "c.bg:3:4"
    assert "I 'm'" in d.message and "bond b2" in d.message
    assert any("source Sf 'a'" in n for n in note_texts(d))
    assert any("the chain starts at Sf 'a'" in n for n in note_texts(d))


def test_capacitor_fed_by_an_effort_source():
    d = _derivative("fingerbg 1\nSe s(e = 1)\nC c(stiffness = 1)\ns -> c\n")
    assert str(d.location) == "c.bg:3:3"
    assert "C 'c'" in d.message and "bond b1" in d.message


def test_derivative_message_names_the_imposed_variable():
    c = _derivative("fingerbg 1\nSf a(f = 1)\nC c1(stiffness = 1)\nC c2(stiffness = 2)\n0 j\na -> j -> c1, c2\n")
    assert "C 'c2' has its effort imposed" in c.message
    i = _derivative("fingerbg 1\nSe a(e = 1)\nI m1(mass = 1)\nI m2(mass = 2)\n1 j\na -> j -> m1, m2\n")
    assert "I 'm2' has its flow imposed" in i.message


# --------------------------------------------------------------------------- algebraic loops

# An effort source drives R1 in series with R2 || R3: no storage anywhere, so the
# current through R1 and the voltage across R2 || R3 determine each other.
LOOP = """\
fingerbg 1
Se s(e = 1)
R  r1(resistance = 1)
R  r2(resistance = 2)
R  r3(resistance = 3)
1  j1
0  j0
s -> j1 -> r1, j0
j0 -> r2, r3
"""


def test_algebraic_loop_names_elements_and_bonds():
    (loop,) = causal(LOOP).loops
    d = loop.diagnostic
    assert str(d.location) == "c.bg:3:4"  # the first element of the loop
    assert d.severity == "note"
    assert d.message == "algebraic loop through R 'r1', R 'r2', R 'r3', 1 'j1', 0 'j0' (bonds b2, b3, b4, b5)"
    notes = note_texts(d)
    assert any(n.startswith("bond b2: effort set by 'r1'") for n in notes)
    hint = notes[-1]
    assert "solves them together" in hint and "add a small C or I" in hint and "bond b2" in hint
    lines = {loc.split(":")[1] for loc in note_locations(d)}
    assert lines == {"8", "9"}  # every bond note points into the bond lines
    assert d.format().startswith("c.bg:3:4: note: algebraic loop")
    # the loop's equations are one block of the causal order
    assert {eq.element for eq in loop.equations} == {"r1", "r2", "r3", "j1", "j0"}


def test_parallel_resistors_on_a_flow_source_are_a_loop():
    cbg = causal("""\
fingerbg 1
Sf s(f = 1)
R  r1(resistance = 1)
R  r2(resistance = 2)
0  j
s -> j -> r1, r2
""")
    (loop,) = cbg.loops
    assert loop.diagnostic.message.startswith("algebraic loop through R 'r1', R 'r2', 0 'j' (bonds b2, b3)")


def test_storage_breaks_the_loop():
    # the same network with a capacitor across R2 || R3 has no loop
    cbg = causal(LOOP.replace("j0 -> r2, r3", "j0 -> r2, r3, cap").replace("0  j0", "0  j0\nC cap(stiffness = 1)"))
    assert {name: eff for name, eff, _, _ in table(cbg)}["b6"] == "cap"


# --------------------------------------------------------------------------- causal preferences


def test_preference_consistent_with_causality_is_honoured_silently():
    cbg = causal(MSD.replace("drive -> v -> mass, spring, damper",
                             "drive -> v -> mass, spring\nv |-> damper\nb9: v ->| mass"
                             ).replace("v -> mass, spring", "v -> spring"))
    rows = {name: eff for name, eff, _, _ in table(cbg)}
    assert rows["b3"] == "damper" and rows["b9"] == "v"
    assert cbg.warnings == ()


def test_preference_decides_a_free_choice():
    # A free resistor choice only exists where the resistors form a loop (a free R
    # causality after the storage step always means an algebraic loop), so the
    # honoured preference is seen in the loop report: with the stroke on r1's end,
    # j sets r1's effort (conductance), and r2 must take resistance causality.
    base = "fingerbg 1\nSf s(f = 1)\nR r1(resistance = 1)\nR r2(resistance = 2)\n0 j\ns -> j\nj ARROW r1\nj -> r2\n"
    plain = causal(base.replace("ARROW", "->")).loops[0].diagnostic
    assert "bond b2: effort set by 'r1' (resistance causality chosen for R 'r1')" in note_texts(plain)
    pref = causal(base.replace("ARROW", "->|")).loops[0].diagnostic
    assert "bond b2: effort set by 'j' (the causal preference written on the bond)" in note_texts(pref)
    assert "bond b3: effort set by 'r2' (propagation through 0 'j')" in note_texts(pref)
    other = causal(base.replace("ARROW", "|->")).loops[0].diagnostic
    assert "bond b2: effort set by 'r1' (the causal preference written on the bond)" in note_texts(other)


def test_preference_that_cannot_be_honoured_warns():
    cbg = causal(MSD.replace("drive -> v -> mass, spring, damper",
                             "drive -> v -> mass, spring\nb5: v ->| damper"))
    rows = {name: eff for name, eff, _, _ in table(cbg)}
    assert rows["b5"] == "damper"  # causality wins over the preference
    (w,) = cbg.warnings
    assert w.severity == "warning"
    assert str(w.location) == "c.bg:8:7"
    assert w.message.startswith("causal preference on bond b5 not honoured")
    assert "'damper'" in w.message and "propagation through 1 'v'" in w.message
    assert w.format().startswith("c.bg:8:7: warning: causal preference")


def test_preference_for_derivative_causality_is_not_honoured():
    cbg = causal(MSD.replace("drive -> v -> mass, spring, damper",
                             "drive -> v -> spring, damper\nv |-> mass"))
    rows = {name: (eff, why) for name, eff, _, why in table(cbg)}
    assert rows["b4"] == ("v", "integral")
    (w,) = cbg.warnings
    assert "bond b4 not honoured" in w.message and "integral causality of I 'mass'" in w.message


# --------------------------------------------------------------------------- modulation inputs

MODULATED = """\
fingerbg 1
signal g = 1 + c.q^2
Se s(e = g*sin(t))
I m(mass = 1)
TF n(ratio = 3)
C c(stiffness = 2)
R r(resistance = 1 + n.f2^2)
R d(resistance = 1 + lab.e^2 + m.f^2)
1 j
0 z
s -> j -> m
lab: j -> n
n -> z -> c, r
j -> d
"""


def test_modulation_inputs_of_signals_labelled_bonds_and_two_port_variables():
    eqs = {(eq.element, eq.target): eq.inputs for eq in causal(MODULATED).equations}
    assert eqs[("s", (1, "e"))] == (("g", "signal"),)           # reads a signal
    assert eqs[("r", (6, "f"))] == ((6, "e"), (4, "f"))         # its own effort, then TF n's port-2 flow
    assert eqs[("d", (7, "e"))] == ((7, "f"), (3, "e"), (2, "f"))  # labelled bond lab = b3, then m's flow


def test_modulation_lookups_built_once_give_the_same_equations(monkeypatch):
    """The signal names and bond labels are looked up once per graph (they were rebuilt for every law:
    quadratic in the model size); the causal equations are those of the per-law lookups."""
    import fingerbg_compiler.causality as causality

    shared = causal(MODULATED).equations
    per_law = causality.modulation_inputs
    monkeypatch.setattr(causality, "modulation_inputs", lambda graph, a, expr, lookups=None: per_law(graph, a, expr))
    assert causal(MODULATED).equations == shared
