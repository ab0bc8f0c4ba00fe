"""-O1 against -O2 for large generated C: compile time and simulation time (bench/results/compile_flags.md).

For each chain of bench/chain.py the C is generated once and built with each optimisation level
into an empty cache (cold: the C compiler runs), then simulated: the best of a few runs of the
same simulation, once with the solver the automatic choice takes (KLU for these chains) and
once with dense (where the RHS and Jacobian code, the part the flags change, weigh more).

    python bench/compile_flags.py [N ...]      (default 4 8 16 32 64)
"""
from __future__ import annotations

import resource
import sys
import tempfile
import time
from pathlib import Path
from unittest import mock

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "results"
sys.path.insert(0, str(ROOT / "bench"))

LEVELS = ("-O1", "-O2")


def flags_for(level: str, base: list[str]) -> list[str]:
    return [level if f.startswith("-O") else f for f in base]


def best(model, repeats: int, **kw) -> float:
    """Best CPU time of this process (the machine is shared: CPU time is disturbed least)."""
    times = []
    for _ in range(repeats):
        start = time.process_time()
        model.simulate(**kw)
        times.append(time.process_time() - start)
    return min(times)


def kernel_costs(model, sim, tries: int = 10) -> dict:
    """One right-hand side and one Jacobian [ns], timed in C: the least of several tries, so that
    the other work on the machine shows as little as possible."""
    runs = [model.profile(repeats=300, **sim) for _ in range(tries)]
    costs = {"rhs_ns": min(r["rhs_ns"] for r in runs), "jac_ns": min(r["jacobian_ns"] for r in runs)}
    return {**costs, **cpu_kernel_costs(model, sim)}


def cpu_kernel_costs(model, sim, tries: int = 7) -> dict:
    """The same in CPU time of this process, called through cffi (includes the call, ~0.1-0.2 us)."""
    import numpy as np

    ffi, lib = model._ffi, model._lib
    x = np.ascontiguousarray(model.simulate(**sim).states[-1])
    p = model.parameter_vector(None)
    jx, xdot = np.zeros(max(model.equations.jacobian.nnz, 1)), np.zeros(len(x))
    X, P, J, XD = (ffi.from_buffer("double[]", a) for a in (x, p, jx, xdot))
    rhs = jac = float("inf")
    for _ in range(tries):
        start = time.process_time()
        for _ in range(300):
            lib.fbgm_jacobian(sim["t_end"], X, P, J)
        jac = min(jac, (time.process_time() - start) / 300)
        start = time.process_time()
        for _ in range(3000):
            lib.fbgm_rhs(sim["t_end"], X, P, XD)
        rhs = min(rhs, (time.process_time() - start) / 3000)
    return {"rhs_cpu_ns": rhs * 1e9, "jac_cpu_ns": jac * 1e9}


def children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def measure(n: int) -> list[dict]:
    from chain import chain_model

    from fingerbg_compiler import build
    from fingerbg_compiler.codegen import generate_c
    from fingerbg_compiler.model import Model, analyse

    front = analyse(chain_model(n))
    source = generate_c(front.equations)
    rows = []
    for level in LEVELS:
        flags = flags_for(level, build.COMPILE_FLAGS)
        with tempfile.TemporaryDirectory() as cache, \
                mock.patch.object(build, "compile_flags", lambda source, flags=flags: flags):
            start, wall = children_cpu(), time.perf_counter()
            library = build.build_library(source, Path(cache))
            compile_s, compile_wall_s = children_cpu() - start, time.perf_counter() - wall
            model = Model(front, source, library)
            sim = {"t_end": 0.5, "dt": 0.01, "max_steps": 1_000_000}
            stats = model.simulate(**sim).stats
            rows.append({"N": n, "states": len(front.equations.states), "c_bytes": len(source.code),
                         "level": level, "compile_s": compile_s, "compile_wall_s": compile_wall_s,
                         "auto_solver": stats["linear_solver"],
                         "steps": stats["steps"], "sim_auto_s": best(model, 5, **sim),
                         "sim_dense_s": best(model, 3, linear_solver="dense", **sim),
                         **kernel_costs(model, sim)})
        print(rows[-1], flush=True)
    return rows


def main() -> None:
    sizes = [int(a) for a in sys.argv[1:]] or [4, 8, 16, 32, 64]
    rows = [r for n in sizes for r in measure(n)]
    lines = ["# -O1 against -O2 on large generated C", "",
             "`python bench/compile_flags.py` on this machine (2 cores, gcc "
             f"{_gcc_version()}; the machine is shared with other work, so times are CPU times).  Chains of N "
             "planar links (bench/chain.py); compile: cold build of the generated C and the runtime into an "
             "empty cache, CPU time of the C compiler (wall time in brackets); simulation: t = 0..0.5 s, best of "
             "5 (auto) or 3 (dense) runs, with the automatic solver choice and with dense; RHS, Jacobian: one "
             "evaluation, ns, timed in C (Model.profile, least of 10 tries), and in CPU time through cffi "
             "(least of 7 tries, the call included).", "",
             "| N | states | C [MB] | flags | compile [s] | steps | simulation, auto [ms] | simulation, dense [ms] "
             "| RHS [ns] | Jacobian [ns] | RHS, CPU [ns] | Jacobian, CPU [ns] |",
             "|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['N']} | {r['states']} | {r['c_bytes'] / 1e6:.2f} | {r['level']} | {r['compile_s']:.1f} ({r['compile_wall_s']:.1f}) | "
                     f"{r['steps']} | {1e3 * r['sim_auto_s']:.1f} ({r['auto_solver']}) | {1e3 * r['sim_dense_s']:.1f} "
                     f"| {r['rhs_ns']:.0f} | {r['jac_ns']:.0f} | {r['rhs_cpu_ns']:.0f} | {r['jac_cpu_ns']:.0f} |")
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / "compile_flags.md"
    text = "\n".join(lines) + "\n"
    if path.exists() and "## Rule" in path.read_text():  # keep the hand-written conclusions
        text += "\n" + path.read_text()[path.read_text().index("## Rule"):]
    path.write_text(text)
    print(text)


def _gcc_version() -> str:
    import subprocess

    out = subprocess.run(["gcc", "-dumpfullversion"], capture_output=True, text=True).stdout.strip()
    return out or "?"


if __name__ == "__main__":
    main()
