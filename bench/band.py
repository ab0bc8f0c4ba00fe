"""Dense, band and KLU linear solvers against size and bandwidth: the measurements behind the
automatic choice (choose_linear_solver in csrc/fbg_runtime.c).

The models are chains of n masses joined by springs (2n states; the first mass is tied to
ground by a spring and driven by a force).  The states are numbered in the order the elements
are declared, so the Jacobian's half-bandwidth is set by how the declarations are grouped:
masses and springs declared in blocks of g give a half-bandwidth of about g (g = 1: a
tridiagonal-like pattern; g = n: every mass before every spring, half-bandwidth n).  For each
model and solver this script records the whole simulation's wall time (best of a few runs) and,
from Model.profile(), the cost of one factorization (setup) and one solve.  A second family has
dense bands: a stiff nonlinear reaction-diffusion line of auxiliary states, each coupled to its b
neighbours on either side.  The planar-link chains of bench/chain.py (not banded in their state
order) are measured too.

    python bench/band.py [--quick]      -> bench/results/band.md and band.json
"""
from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "results"
SOLVERS = ("dense", "band", "klu")


def mass_spring_chain(n: int, group: int = 1) -> str:
    """n masses in a row joined by springs, declared in blocks of `group` (sets the bandwidth)."""
    lines = ["fingerbg 1", "param m = 1.0", "param k = 1e4", "param c = 0.5",
             "Se drive(e = sin(3*t))", "C k0(stiffness = k, q0 = 0.01)"]
    for start in range(1, n + 1, group):
        block = range(start, min(start + group, n + 1))
        lines += [f"I m{i}(mass = m*(1 + 0.05*{i % 4}))" for i in block]
        lines += [f"C k{i}(stiffness = k*(1 + 0.1*{i % 3}))" for i in block if i < n]
    for i in range(1, n + 1):
        lines += [f"1 v{i}", f"R d{i}(resistance = c)"]
    lines += [f"0 s{i}" for i in range(1, n)]
    lines += ["drive -> v1", "v1 -> k0"]
    lines += [f"v{i} -> m{i}, d{i}" for i in range(1, n + 1)]
    for i in range(1, n):
        lines += [f"v{i} -> s{i}", f"s{i} -> k{i}, v{i + 1}"]
    lines += [f"output tip = v{n}.f"]
    return "\n".join(lines) + "\n"


def stencil_chain(n: int, b: int) -> str:
    """A stiff nonlinear reaction-diffusion line: n auxiliary states, each coupled to its b
    neighbours on either side (a dense band of half-bandwidth b)."""
    lines = ["fingerbg 1", "param D = 50", "param r = 5",  # and a driven mass (a model needs an element)
             "Se drive(e = sin(t))", "I m(mass = 1)", "1 v", "drive -> v -> m"]
    for i in range(n):
        lines.append(f"state u{i} = {0.5 + 0.4 * ((i * 7) % 5) / 4:.2f}")
    for i in range(n):
        terms = [f"(u{j} - u{i})/{abs(j - i)}" for j in range(max(0, i - b), min(n, i + b + 1)) if j != i]
        lines.append(f"der(u{i}) = D*({' + '.join(terms) or '0'}) + r*u{i}*(1 - u{i})*(u{i} - 0.3)")
    lines.append(f"output mid = u{n // 2}")
    return "\n".join(lines) + "\n"


def best_time(model, solver, repeats=5, **kw):
    """Best CPU time of this process over a few runs (the simulation is single-threaded C; CPU
    time is what other work on the machine disturbs least)."""
    best = float("inf")
    for _ in range(repeats):
        start = time.process_time()
        result = model.simulate(linear_solver=solver, **kw)
        best = min(best, time.process_time() - start)
    return best, result


def measure(model, label: str, sim: dict) -> list[dict]:
    jac = model.equations.jacobian
    upper, lower = jac.bandwidths()
    rows = []
    for solver in SOLVERS:
        wall, result = best_time(model, solver, **sim)
        prof = model.profile(linear_solver=solver, repeats=200, **sim)
        rows.append({"model": label, "states": jac.n, "nnz": jac.nnz, "upper": upper, "lower": lower,
                     "solver": solver, "wall_s": wall, "steps": result.stats["steps"],
                     "lin_setups": result.stats["lin_setups"], "setup_ns": prof["lin_setup_ns"],
                     "solve_ns": prof["lin_solve_ns"], "share_linear_solver": prof["share_linear_solver"],
                     "auto": model.simulate(**sim).stats["linear_solver"]})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main() -> None:
    import fingerbg_compiler as fb

    quick = "--quick" in sys.argv
    sim = {"t_end": 2.0, "dt": 0.01, "rtol": 1e-8, "atol": 1e-10, "max_steps": 1_000_000}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in ([5, 20, 100] if quick else [5, 10, 20, 50, 100, 200]):
            for g in sorted({1, 4, n}):
                model = fb.compile(mass_spring_chain(n, g), cache_dir=tmp)
                rows += measure(model, f"mass-spring n={n} g={g}", sim)
        for n in ([24, 100] if quick else [12, 16, 24, 32, 48, 100, 200]):
            for b in (1, 2, 4, 8, 16):
                if 2 * b < n:
                    model = fb.compile(stencil_chain(n, b), cache_dir=tmp)
                    rows += measure(model, f"stencil n={n} b={b}", {**sim, "t_end": 20.0, "dt": 0.1})
        if not quick:
            sys.path.insert(0, str(ROOT / "bench"))
            from chain import chain_model

            for links in (4, 16):
                model = fb.compile(chain_model(links), cache_dir=tmp)
                rows += measure(model, f"planar chain N={links}", {"t_end": 0.2, "dt": 0.01, "max_steps": 1_000_000})
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "band.json").write_text(json.dumps(rows, indent=1))
    lines = ["# Linear solvers against size and bandwidth", "",
             "`python bench/band.py` on this machine (2 cores, shared with other work: times are CPU "
             "times of the process).  Time: whole simulation, best of 5; "
             "setup / solve: one factorization of I - gamma J and one solve, from Model.profile(); "
             "auto: the solver the automatic choice takes.  upper / lower: half-bandwidths of the "
             "Jacobian's pattern.", "",
             "| model | states | nnz | upper | lower | solver | time [ms] | steps | setups | setup [us] | "
             "solve [us] | linear solver share | auto |",
             "|---|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        lines.append(f"| {r['model']} | {r['states']} | {r['nnz']} | {r['upper']} | {r['lower']} | {r['solver']} | "
                     f"{1e3 * r['wall_s']:.2f} | {r['steps']} | {r['lin_setups']} | {r['setup_ns'] / 1e3:.2f} | "
                     f"{r['solve_ns'] / 1e3:.2f} | {r['share_linear_solver']:.2f} | {r['auto']} |")
    (OUT / "band.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
