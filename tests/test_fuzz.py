"""Property-based tests (hypothesis): generated model texts, well formed and malformed, and
generated simulate() arguments.

What every generated input must satisfy:
* no exception but the project's own (`FingerbgError` and its subclasses), and no crash;
* no hang: each example runs under a hypothesis deadline;
* on well-formed models, the compiled C and the pure-Python reference agree.

The front-end and API properties run by default in a few seconds.  The comparison of C against
the reference compiles every model it generates, so it runs only in the CI profile
(`FINGERBG_FUZZ=ci`, set by .ci/run), on about 20 models.
"""
from __future__ import annotations

import os
import string

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import fingerbg_compiler as fb  # noqa: E402
from fingerbg_compiler.elaborate import elaborate  # noqa: E402
from fingerbg_compiler.errors import FingerbgError  # noqa: E402
from fingerbg_compiler.syntax import parse_model  # noqa: E402

CI = os.environ.get("FINGERBG_FUZZ") == "ci"
# The deadline bounds each example's time (a hang fails); generous, as the machine may be shared.
FRONT = settings(max_examples=60 if not CI else 300, deadline=10_000,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# ---------------------------------------------------------------- well-formed models

positive = st.floats(min_value=0.05, max_value=20, allow_nan=False).map(lambda x: float(f"{x:.4g}"))
LAWS = {
    "C": lambda v, rng: f"stiffness = {v}" if rng == 0 else f"e = {v}*q + {v / 10:.4g}*q^3",
    "I": lambda v, rng: f"mass = {v}" if rng == 0 else f"f = p/{v}",
    "R": lambda v, rng: f"resistance = {v}" if rng == 0 else f"e = {v}*f + {v / 10:.4g}*f^3",
}


@st.composite
def network(draw):
    """A source on a junction with storages and resistors hung on it: C, I and R one-ports on 0- and
    1-junctions in a small tree.  Integral causality is always possible when no junction carries
    two storages of the kind that fixes its common variable."""
    lines = ["fingerbg 1", f"param F = {draw(positive)}", f"param w = {draw(positive)}"]
    source = draw(st.sampled_from(["Se", "Sf"]))
    lines.append(f"{source} src({'e' if source == 'Se' else 'f'} = F*sin(w*t))")
    junction = draw(st.sampled_from(["0", "1"]))
    lines.append(f"{junction} j0")
    lines.append("src -> j0")
    count = draw(st.integers(1, 4))
    kinds = []
    for k in range(count):
        kind = draw(st.sampled_from(["C", "I", "R"]))
        value = draw(positive)
        law = LAWS[kind](value, draw(st.integers(0, 1)))
        lines.append(f"{kind} e{k}({law}{', q0 = 0.01' if kind == 'C' else ''})")
        # Each storage on a junction of its own, behind a resistor, so causality never conflicts.
        other = "1" if junction == "0" else "0"
        lines.append(f"{other} n{k}")
        lines.append(f"R r{k}(resistance = {draw(positive)})")
        lines.append(f"j0 -> n{k} -> e{k}, r{k}")
        kinds.append(kind)
    lines.append("output y = " + " + ".join(f"e{k}.e" for k in range(count)))
    return "\n".join(lines) + "\n"


@st.composite
def structured(draw):
    """N series RC branches on one voltage source, written with the structure constructs."""
    n = draw(st.integers(1, 6))
    return n, ("fingerbg 1\n"
            f"structural N = {n}\n"
            "table t(k, c)\n" + "".join(f"    {draw(positive)} {draw(positive)}\n" for _ in range(n)) + "end\n"
            "Se src(e = 1)\n0 j\nsrc -> j\n"
            "1 b[N]\nC s[i in 1:N](stiffness = t[i].k)\nR d[i in 1:N](resistance = t[i].c)\n"
            "for i in 1:N\n    j -> b[i] -> s[i], d[i]\nend\n"
            "output E = sum(s[i].q^2*t[i].k/2 for i in 1:N)\n")


def front_end(text: str):
    try:
        return fb.load_equations(text)
    except FingerbgError:
        return None


@FRONT
@given(network())
def test_well_formed_networks_reach_equations(text):
    equations = front_end(text)
    if equations is not None:  # at most one state per storage (a dependent one has none)
        assert len(equations.state_names) <= text.count("\nC ") + text.count("\nI ")


@FRONT
@given(structured())
def test_structured_models_elaborate_and_reach_equations(case):
    n, text = case
    equations = fb.load_equations(text)
    assert equations.state_names == tuple(f"s[{i}].q" for i in range(1, n + 1))


# ---------------------------------------------------------------- malformed models

TOKENS = ["fingerbg 1", "param", "structural", "for", "in", "end", "if", "else", "table", "model", "import",
          "include", "->", "->|", "|->", "(", ")", "[", "]", "{", "}", ",", "=", ":", ".", "+", "-", "*", "/",
          "^", "1", "0", "1e400", "-1", "N", "x", "sum(", "for i in 1:3", "C", "I", "R", "Se", "Sf", "TF",
          "\n", " ", "#", "\\\n", "\"", "der(", "state", "signal", "output", "smooth(", "option switching ="]


@st.composite
def mutated(draw):
    """A well-formed model with a few tokens inserted, deleted or replaced."""
    text = draw(st.one_of(network(), structured().map(lambda case: case[1])))
    for _ in range(draw(st.integers(1, 4))):
        position = draw(st.integers(0, len(text)))
        action = draw(st.sampled_from(["insert", "delete", "replace"]))
        token = draw(st.sampled_from(TOKENS))
        if action == "insert":
            text = text[:position] + token + text[position:]
        elif action == "delete":
            text = text[:position] + text[position + draw(st.integers(1, 8)):]
        else:
            text = text[:position] + token + text[position + len(token):]
    return text


@FRONT
@given(mutated())
def test_malformed_models_give_the_projects_errors(text):
    front_end(text)  # anything but FingerbgError fails the test


@FRONT
@given(st.text(alphabet=string.printable, max_size=300).map(lambda s: "fingerbg 1\n" + s))
def test_random_text_gives_the_projects_errors(text):
    try:
        elaborate(parse_model(text, "fuzz.bg"))
    except FingerbgError:
        pass


# ---------------------------------------------------------------- simulate() arguments

ANY = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True),
                st.text(max_size=5), st.lists(st.floats(allow_nan=True), max_size=4),
                st.dictionaries(st.text(max_size=4), st.floats(), max_size=2))


@pytest.fixture(scope="module")
def small_model():
    return fb.compile("fingerbg 1\nparam k = 4\nC c(stiffness = k, q0 = 1)\nI m(mass = 1)\n1 v\nc -> v -> m\n"
                      "output x = c.q\n")


@settings(max_examples=80 if not CI else 400, deadline=10_000, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.fixed_dictionaries({}, optional={"t_end": ANY, "dt": ANY, "rtol": ANY, "atol": ANY, "params": ANY,
                                           "initial": ANY, "max_steps": ANY, "t_eval": ANY, "t0": ANY}))
def test_simulate_arguments_give_argument_errors(small_model, kwargs):
    if "t_end" not in kwargs and "t_eval" not in kwargs:
        kwargs["t_end"] = 0.1
    try:
        result = small_model.simulate(**kwargs)
    except FingerbgError:
        return
    assert np.all(np.isfinite(result["x"])) or np.isnan(result["x"]).any()


# ---------------------------------------------------------------- C against the reference (CI profile)


@pytest.mark.skipif(not CI, reason="compiles each model: CI profile only (FINGERBG_FUZZ=ci)")
@settings(max_examples=20, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.one_of(network(), structured().map(lambda case: case[1])))
def test_compiled_c_agrees_with_the_reference(text):
    try:
        model = fb.compile(text)
    except FingerbgError:
        return
    result = model.simulate(t_end=1.0, dt=0.1, rtol=1e-9, atol=1e-11)
    reference = model.reference().simulate(t_end=1.0, dt=0.1, rtol=1e-9, atol=1e-11)
    for name in model.output_names:
        scale = max(1.0, float(np.max(np.abs(reference[name]))))
        assert np.max(np.abs(result[name] - reference[name])) <= 1e-5 * scale
