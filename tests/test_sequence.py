"""The common-subexpression elimination of straight-line programs (sequence.py): each repeated
subtree named once, the programs computing what they computed, and the same sharing as sympy's
tree_cse (the independent reference)."""
import random

import sympy as sp
from sympy.simplify.cse_main import tree_cse

from fingerbg_compiler.sequence import Assignment, share_subexpressions, shared_subtrees

x, y, z = sp.symbols("x y z", real=True)
mode = sp.Symbol("mode[0]")


def _evaluated(expr):
    """expr rebuilt through sympy's evaluating constructors (canonical argument order)."""
    return expr if expr.is_Atom else expr.func(*map(_evaluated, expr.args))


def _random_expr(rng, depth):
    if depth == 0:
        return rng.choice([x, y, z, sp.Integer(rng.randint(1, 3)), sp.Float("0.5")])
    a, b = _random_expr(rng, depth - 1), _random_expr(rng, depth - 1)
    return rng.choice([a + b, a * b, a - 2 * b, sp.sin(a) * b, sp.exp(a) + b**2, a / (b + 3),
                       sp.Piecewise((a, x > 0), (b, True))])


def _programs(seed):
    rng = random.Random(seed)
    return [_random_expr(rng, rng.randint(1, 4)) for _ in range(12)]


def test_same_names_and_expressions_as_sympy_tree_cse():
    named = 0
    for seed in range(10):
        exprs = _programs(seed)
        mine, reduced = shared_subtrees(exprs, "z$")
        theirs, their_reduced = tree_cse(exprs, sp.numbered_symbols("z$", real=True), opt_subs={}, order="none")
        assert [s for s, _ in mine] == [s for s, _ in theirs]
        assert [_evaluated(e) for _, e in mine] == [e for _, e in theirs]
        assert [_evaluated(e) for e in reduced] == their_reduced
        named += len(mine)
    assert named > 10  # the programs do repeat subtrees


def test_substituting_the_names_back_gives_the_expressions():
    for seed in range(10):
        exprs = _programs(seed)
        replacements, reduced = shared_subtrees(exprs, "z$")
        values = {}
        for symbol, e in replacements:  # each reads only names made before it
            assert e.free_symbols <= {x, y, z} | set(values)
            values[symbol] = e.xreplace(values)
        assert [_evaluated(e.xreplace(values)) for e in reduced] == [_evaluated(e) for e in exprs]


def test_each_repeated_subtree_named_once_and_nothing_else():
    s = sp.sin(x + y)
    replacements, reduced = shared_subtrees([s * z + s, sp.exp(s) * (x + y), z + 1], "z$")
    z0, z1 = sp.symbols("z$0 z$1", real=True)
    assert [(name, _evaluated(e)) for name, e in replacements] == [(z0, x + y), (z1, sp.sin(z0))]
    assert [_evaluated(e) for e in reduced[:2]] == [z1 * z + z1, sp.exp(z1) * z0]
    assert reduced[2] is not None and reduced[2] == z + 1  # nothing repeated in it


def test_generated_names_skip_names_already_used():
    taken = sp.Symbol("z$0", real=True)
    replacements, _ = shared_subtrees([sp.sin(x + y) * taken, sp.sin(x + y) * 2], "z$")
    assert [s.name for s, _ in replacements] == ["z$1"]


def test_a_sequence_stays_valid_and_computes_the_same():
    a, b = sp.symbols("a b", real=True)
    steps = [Assignment(a, sp.cos(x) * y + sp.cos(x), "line 1"), Assignment(b, sp.cos(x) * a + sp.exp(y * z), "line 2")]
    results = [sp.exp(y * z) + b, a * b]
    out, values = share_subexpressions(steps, results, "w")
    env = {x: 0.3, y: -1.2, z: 0.7}
    for step in out:
        assert step.expr.free_symbols <= set(env)  # each step after what it reads
        env[step.target] = float(step.expr.subs(env))
    reference = {x: 0.3, y: -1.2, z: 0.7}
    reference[a] = float(steps[0].expr.subs(reference))
    reference[b] = float(steps[1].expr.subs(reference))
    assert [float(v.subs(env)) for v in values] == [float(r.subs(reference)) for r in results]
    assert sum(1 for s in out if s.origin == "shared subexpression") == 2  # cos(x), exp(y*z)
