"""SymEngine against SymPy on the heavy symbolic steps of compiling chain_model(32)
(bench/results/compile_profile.md).  SymEngine is not a dependency: install it aside, e.g.

    pip install --target /tmp/se symengine
    SYMENGINE_PATH=/tmp/se python bench/symengine_check.py
"""
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.append(os.environ.get("SYMENGINE_PATH", ""))
import symengine as se  # noqa: E402
import sympy as sp  # noqa: E402
from chain import chain_model  # noqa: E402

import fingerbg_compiler.sequence as seq  # noqa: E402
from fingerbg_compiler.model import analyse  # noqa: E402

captured = []
orig = sp.cse
def recording_cse(exprs, *a, **kw):
    t = time.process_time()
    out = orig(exprs, *a, **kw)
    captured.append((list(exprs), time.process_time() - t))
    return out
seq.sp.cse = recording_cse
t = time.process_time()
front = analyse(chain_model(32))
print(f"analyse: {time.process_time() - t:.2f} s CPU")
eq = front.equations
seq.sp.cse = orig
print("cse calls:", [(len(e), round(s, 2)) for e, s in captured], "total", round(sum(s for _, s in captured), 2))

# 1. cse: the largest call (the Jacobian's), sympy vs symengine incl. conversions
exprs, _ = max(captured, key=lambda c: c[1])
t = time.process_time()
sp.cse(exprs, symbols=sp.numbered_symbols("z$", real=True), order="none")
t_sp = time.process_time() - t
t = time.process_time()
sx = [se.sympify(e) for e in exprs]
t_conv = time.process_time() - t
t = time.process_time()
reps, red = se.cse(sx)
t_se = time.process_time() - t
t = time.process_time()
back = [sp.sympify(e) for e in red] + [sp.sympify(e) for _, e in reps]
t_back = time.process_time() - t
print(f"cse of {len(exprs)} expressions: sympy {t_sp:.2f} s; symengine {t_se:.3f} s (+ to symengine {t_conv:.2f} s, back {t_back:.2f} s); "
      f"{len(reps)} shared by symengine")

# 2. differentiation: every RHS assignment by each symbol it reads (what forward_gradients does)
pairs = [(a.expr, s) for a in eq.assignments if hasattr(a, "expr") for s in a.expr.free_symbols]
t = time.process_time()
d_sp = [e.diff(s) for e, s in pairs]
t_sp = time.process_time() - t
t = time.process_time()
conv = [(se.sympify(e), se.sympify(s)) for e, s in pairs]
t_conv = time.process_time() - t
t = time.process_time()
d_se = [e.diff(s) for e, s in conv]
t_se = time.process_time() - t
t = time.process_time()
d_back = [sp.sympify(d) for d in d_se]
t_back = time.process_time() - t
print(f"diff of {len(pairs)} (expression, symbol) pairs: sympy {t_sp:.2f} s; symengine {t_se:.3f} s "
      f"(+ to symengine {t_conv:.2f} s, back {t_back:.2f} s)")
# spot check: the two derivatives agree numerically at a random point (first 300 pairs)
import random  # noqa: E402

bad = 0
for a, b in list(zip(d_sp, d_back))[:300]:
    # (the way back loses the symbols' assumptions, so the same name is a different Symbol)
    values = {s.name: random.uniform(0.1, 1.0) for s in a.free_symbols | b.free_symbols}
    va = complex(a.evalf(subs={s: values[s.name] for s in a.free_symbols}))
    vb = complex(b.evalf(subs={s: values[s.name] for s in b.free_symbols}))
    bad += abs(va - vb) > 1e-9 * max(1.0, abs(va))
print("derivatives that differ at a random point (of 300):", bad)
kinds = {}
for e, _ in pairs:
    for f in e.atoms(sp.Function):
        kinds[type(f).__name__] = kinds.get(type(f).__name__, 0) + 1
print("functions in the expressions:", kinds, "Piecewise:", sum(1 for e, _ in pairs if e.has(sp.Piecewise)))
