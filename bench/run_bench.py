"""Benchmark: the compiled C path against the pure-Python reference, side by side in one run.

For every model in models/examples/ (and any paths given on the command line) it times
`simulate` with the same tolerances on each simulator (median of repeats), checks each answer
against a tight-tolerance solution of the C path, and writes bench/results/bench.md and
bench.json.  Benchmarks only: nothing here is asserted.

Foreign tools on the same equations (bench/foreign.py), when installed (`pip install casadi jitcode`):
CasADi's cvodes integrator (SX, jit off and on) and JiTCODE (LSODA).  Our compile is measured cold:
FINGERBG_CACHE points at an empty temporary folder for the whole run.
"""
from __future__ import annotations

import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import fingerbg_compiler as fb
from fingerbg_compiler.simulation import time_grid

sys.path.insert(0, str(Path(__file__).resolve().parent))
import foreign  # noqa: E402  (bench/foreign.py: optional CasADi and JiTCODE)

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "results"
T_END, DT, RTOL, ATOL = 10.0, 0.01, 1e-6, 1e-8


def timed(fn, repeats: int):
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


def error(states, tight) -> float:
    scale = np.maximum(np.max(np.abs(tight.states), axis=0), 1e-300)
    return float(np.max(np.abs(np.asarray(states) - tight.states) / scale))


FOREIGN_REPEATS = {"casadi": 21, "jitcode": 3}  # CasADi runs in C like ours; JiTCODE steps from Python
FOREIGN = [  # label, tool, builder(equations, x0, p, times, workdir) -> (run, setup_seconds, info)
    ("CasADi cvodes (SX, jit off)", "casadi",
     lambda eq, x0, p, times, wd: foreign.casadi_cvodes(eq, x0, p, times, RTOL, ATOL, 10**6, jit=False)),
    ("CasADi cvodes (SX, jit on)", "casadi",
     lambda eq, x0, p, times, wd: foreign.casadi_cvodes(eq, x0, p, times, RTOL, ATOL, 10**6, jit=True,
                                                        workdir=wd)),
    ("JiTCODE LSODA (substituted)", "jitcode",
     lambda eq, x0, p, times, wd: foreign.jitcode_ode(eq, x0, p, times, RTOL, ATOL, 10**6, "LSODA", workdir=wd)),
]


def foreign_runs(model, tight, installed: dict, workdir: str) -> dict:
    """The foreign tools on the model's equations, same grid, tolerances, parameters and initial state."""
    runs = {}
    eq = model.equations
    p = model.parameter_vector(None)
    x0 = model.initial_state(p)
    times = time_grid(T_END, DT)
    skip = foreign.skip_reason(eq)
    for label, tool, build in FOREIGN:
        row = {"seconds": None, "steps": None, "rhs_evals": None, "error": None, "compile_seconds": None}
        if not installed[tool]:
            runs[label] = {**row, "note": "not installed"}
            continue
        if skip:
            runs[label] = {**row, "note": skip}
            continue
        try:
            run, setup_s, info = build(eq, x0, p, times, workdir)
            seconds, (states, stats) = timed(run, FOREIGN_REPEATS[tool])
        except foreign.Unsupported as exc:
            runs[label] = {**row, "note": f"translator: {exc}"}
            continue
        except Exception as exc:  # a tool's failure is a result, not a crash of the benchmark
            runs[label] = {**row, "note": f"failed: {type(exc).__name__}: {str(exc).strip().splitlines()[-1][:120]}"}
            continue
        runs[label] = {"seconds": seconds, "steps": stats.get("steps"), "rhs_evals": stats.get("rhs_evals"),
                       "error": error(states, tight), "compile_seconds": setup_s, "info": info}
    return runs


def bench_model(path: Path, installed: dict, workdir: str) -> dict:
    start = time.perf_counter()
    model = fb.compile(path)
    compile_s = time.perf_counter() - start
    grid = dict(t_end=T_END, dt=DT)
    tight = model.simulate(**grid, rtol=1e-12, atol=1e-14, max_steps=10**6)
    runs = {}

    def reference(method):
        start = time.perf_counter()
        sim = model.reference(method)
        return sim, time.perf_counter() - start

    ref_cvode, ref_cvode_s = reference("cvode")
    ref_scipy, ref_scipy_s = reference("scipy")
    simulators = [("C, dense, analytic J", model, 21, "dense", compile_s),
                  ("C, KLU, analytic J", model, 21, "klu", None),
                  ("C, dense, CVODE FD J", model, 21, "dense-fd", None),
                  ("Python ref (scikits.odes CVODE)", ref_cvode, 3, "auto", ref_cvode_s),
                  ("Python ref (scipy BDF)", ref_scipy, 3, "auto", ref_scipy_s)]
    for label, sim, repeats, solver, setup_s in simulators:
        seconds, result = timed(lambda: sim.simulate(**grid, rtol=RTOL, atol=ATOL, max_steps=10**6,
                                                     linear_solver=solver), repeats)
        runs[label] = {"seconds": seconds, "steps": result.stats.get("steps"),
                       "rhs_evals": result.stats.get("rhs_evals"), "error": error(result.states, tight),
                       "compile_seconds": setup_s}
    runs.update(foreign_runs(model, tight, installed, workdir))
    c_time = runs["C, dense, analytic J"]["seconds"]
    for r in runs.values():
        r["ratio_to_C"] = r["seconds"] / c_time if r["seconds"] is not None else None
    return {"model": str(path.relative_to(ROOT)), "states": len(model.state_names),
            "compile_seconds_cold_or_cached": compile_s, "cache_hit": model.library.from_cache,
            "c_build_seconds": model.library.build_seconds, "runs": runs}


def call_overhead() -> dict:
    """Cost of simulate() itself: a call that integrates nothing (the only output time is t0)."""
    model = fb.compile(ROOT / "models" / "examples" / "mass_spring_damper.bg")
    seconds, _ = timed(lambda: model.simulate(t_eval=[0.0]), 2001)
    start = time.perf_counter()
    fb.compile(ROOT / "models" / "examples" / "mass_spring_damper.bg")
    warm = time.perf_counter() - start
    return {"simulate_t0_only_us": seconds * 1e6, "warm_compile_ms": warm * 1e3}


def _cell(value, fmt: str, missing: str = "-") -> str:
    return missing if value is None else format(value, fmt)


def main() -> None:
    paths = [Path(p).resolve() for p in sys.argv[1:]] or sorted((ROOT / "models" / "examples").glob("*.bg"))
    versions = foreign.versions()
    cache = tempfile.mkdtemp(prefix="fingerbg-bench-cache-")  # empty: every compile below is cold
    workdir = tempfile.mkdtemp(prefix="fingerbg-bench-foreign-")  # the foreign tools' compiler scratch
    os.environ["FINGERBG_CACHE"] = cache
    try:
        rows = [bench_model(p, versions, workdir) for p in paths]
        overhead = call_overhead()
    finally:
        shutil.rmtree(cache, ignore_errors=True)
        shutil.rmtree(workdir, ignore_errors=True)
    OUT.mkdir(parents=True, exist_ok=True)
    meta = {"python": sys.version.split()[0], "machine": platform.machine(), "processor": platform.processor(),
            "t_end": T_END, "dt": DT, "rtol": RTOL, "atol": ATOL, "date": time.strftime("%Y-%m-%d %H:%M:%S"),
            "foreign": versions, "foreign_install": "pip install casadi jitcode"}
    (OUT / "bench.json").write_text(json.dumps({"meta": meta, "models": rows, "call_overhead": overhead}, indent=2))
    tools = ", ".join(f"{k} {v}" if v else f"{k} not installed" for k, v in versions.items())
    lines = [f"# fingerbg benchmark ({meta['date']})", "",
             f"Each simulation: t = 0..{T_END} s, output every {DT} s, rtol = {RTOL}, atol = {ATOL}; "
             "wall time is the median of repeats (21 for C and CasADi, 3 for Python and JiTCODE); × C is "
             "against the C path with the dense analytic Jacobian. Error: max over states of "
             "|x - x_tight| / max|x_tight|, against the C path at rtol 1e-12.", "",
             "Cold compile [s]: ours is model file to loaded library (parse, equations, C, gcc) with an empty "
             "cache, once per model (the KLU and FD rows use the same library); Python ref: building the "
             "lambdified functions; CasADi: translating our program to SX plus constructing the integrator "
             "(SX function and AD Jacobian; with jit on, also gcc on them); JiTCODE: translating with the "
             "program substituted into each derivative, its symbolic Jacobian (with its default "
             "simplification) and gcc.", "",
             f"Foreign tools: {tools} (bench/foreign.py; `pip install casadi jitcode`). They run the same "
             "equations, parameters as run-time inputs, same initial state, grid and tolerances; models with "
             "switching surfaces or algebraic-loop solves are skipped for them.", "",
             "| model | states | simulator | cold compile [s] | time [ms] | × C time | steps | RHS evals | error |",
             "|---|---:|---|---:|---:|---:|---:|---:|---:|"]
    for row in rows:
        for label, r in row["runs"].items():
            name = row["model"].rsplit("/", 1)[-1]
            if r["seconds"] is None:
                lines.append(f"| {name} | {row['states']} | {label} | - | {r['note']} | - | - | - | - |")
                continue
            compile_cell = _cell(r["compile_seconds"], ".3f", "(same)" if label.startswith("C,") else "-")
            lines.append(f"| {name} | {row['states']} | {label} | {compile_cell} | "
                         f"{r['seconds'] * 1e3:.3f} | {r['ratio_to_C']:.1f} | {r['steps'] or '-'} | "
                         f"{r['rhs_evals'] or '-'} | {r['error']:.1e} |")
    swell = [f"{row['model'].rsplit('/', 1)[-1]} {r['info']['program_ops']} → {r['info']['substituted_ops']}"
             for row in rows for label, r in row["runs"].items() if label.startswith("JiTCODE") and r.get("info")]
    if any(v for v in versions.values()):
        lines += ["", "Foreign rows: CasADi's cvodes is SUNDIALS CVODES (BDF, Newton) with CasADi's own linear "
                  "solver (its default, \"qr\") on the AD Jacobian, called once for the whole grid; jit on "
                  "compiles its DAE and Jacobian functions with gcc -O2. JiTCODE LSODA is scipy's solve_ivp "
                  "LSODA (switching Adams/BDF) stepped from Python with JiTCODE's compiled f and Jacobian, "
                  "one integrate() call per output time (it reports no step count)."]
    if swell:
        lines += ["", "Expression swell of the JiTCODE input (operations in our straight-line program → in the "
                  "derivatives with the program substituted, as trees): " + ", ".join(swell)]
    lines += ["", "Our cold compile (model file to loaded library, empty cache; C compiler part in brackets): "
              + ", ".join(f"{r['model'].rsplit('/', 1)[-1]} {r['compile_seconds_cold_or_cached']:.2f} s "
                          f"({r['c_build_seconds']:.2f} s){' (cache hit)' if r['cache_hit'] else ''}" for r in rows),
        "", f"Python overhead of one simulate() call (one output time, t_eval=[0]): "
        f"{overhead['simulate_t0_only_us']:.1f} µs median; a warm compile (cache hit in a new process "
        f"would also parse and reduce): {overhead['warm_compile_ms']:.1f} ms in-process"]
    (OUT / "bench.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
