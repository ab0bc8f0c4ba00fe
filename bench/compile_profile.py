"""Where the time of `fingerbg_compiler.compile` goes on a large model (chain_model(N) of bench/chain.py).

The stages and the heavy symbolic steps are timed by wrapping them (few calls, so the wrappers
cost nothing measurable); the times are CPU times of this process (the C compiler: of the child
processes), since the machine is shared.  Nested steps are also counted in the stage that calls
them.  With --cprofile the whole compile also runs under cProfile (CPU timer) and the functions
with the largest own time are listed (cProfile inflates many-small-call code: shares only).

    python bench/compile_profile.py [N | MODEL_FILE] [--cprofile]       (default N = 32)
"""
from __future__ import annotations

import cProfile
import functools
import pstats
import resource
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))

spent: dict[str, float] = defaultdict(float)
calls: dict[str, int] = defaultdict(int)


def cpu() -> float:
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def timed(label, function):
    @functools.wraps(function)
    def wrapper(*args, **kwargs):
        start = cpu()
        try:
            return function(*args, **kwargs)
        finally:
            spent[label] += cpu() - start
            calls[label] += 1
    return wrapper


def instrument() -> None:
    from fingerbg_compiler import build, codegen, equations, jacobian, model, sequence, simulation

    for name, label in [("parse_model", "parse"), ("flatten", "flatten"), ("build_bond_graph", "bond graph"),
                        ("assign_causality", "causality"), ("derive_equations", "state equations (all)"),
                        ("generate_c", "C generation (all)"), ("build_library", "build_library: cffi + gcc")]:
        setattr(model, name, timed(label, getattr(model, name)))
    equations.derive_jacobian = timed("  analytic Jacobian (all)", equations.derive_jacobian)
    jacobian.forward_gradients = timed("    forward differentiation", jacobian.forward_gradients)
    sequence.shared_subtrees = timed("  CSE (share_subexpressions)", sequence.shared_subtrees)
    codegen.surface_timescales = timed("  surface_timescales", codegen.surface_timescales)
    codegen._Printer.doprint = timed("  sympy C printing", codegen._Printer.doprint)
    simulation.Simulator.__init__ = timed("Model(): parameter defaults", simulation.Simulator.__init__)
    build._compile = timed("  C compiler (cffi, gcc)", build._compile)


def main() -> None:
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    instrument()
    import fingerbg_compiler as fb

    if args and not args[0].isdigit():  # a model file, e.g. models/finger/index_finger.bg
        text, name = Path(args[0]), args[0]
    else:
        from chain import chain_model
        n = int(args[0]) if args else 32
        text, name = chain_model(n), f"chain_model({n})"
    profiler = cProfile.Profile(time.process_time) if "--cprofile" in sys.argv else None
    start = cpu()
    if profiler:
        profiler.enable()
    compiled = fb.compile(text, cache_dir=tempfile.mkdtemp(prefix="fbg-profile-"))
    if profiler:
        profiler.disable()
    total = cpu() - start
    print(f"compile({name}): {total:.2f} s CPU (gcc included)")
    order = ["parse", "flatten", "bond graph", "causality", "state equations (all)", "  analytic Jacobian (all)",
             "    forward differentiation", "  CSE (share_subexpressions)", "C generation (all)",
             "  sympy C printing", "  surface_timescales", "build_library: cffi + gcc", "  C compiler (cffi, gcc)", "Model(): parameter defaults"]
    for label in order:
        print(f"  {label:40s} {spent[label]:7.2f} s  {100 * spent[label] / total:5.1f} %  ({calls[label]} calls)")
    print("  wall seconds by stage (model.compile_times):",
          ", ".join(f"{k} {v:.1f}" for k, v in compiled.compile_times.items()))
    if profiler:
        pstats.Stats(profiler).sort_stats("tottime").print_stats(25)


if __name__ == "__main__":
    main()
