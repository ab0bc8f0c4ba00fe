"""Benchmark: the compiled C path against the pure-Python reference, side by side in one run.

For every model in models/examples/ (and any paths given on the command line) it times
`simulate` with the same tolerances on each simulator (median of repeats), checks each answer
against a tight-tolerance solution of the C path, and writes bench/results/bench.md and
bench.json.  Benchmarks only: nothing here is asserted.
"""
from __future__ import annotations

import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

import fingerbg_compiler as fb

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


def error(result, tight) -> float:
    scale = np.maximum(np.max(np.abs(tight.states), axis=0), 1e-300)
    return float(np.max(np.abs(result.states - tight.states) / scale))


def bench_model(path: Path) -> dict:
    start = time.perf_counter()
    model = fb.compile(path)
    compile_s = time.perf_counter() - start
    grid = dict(t_end=T_END, dt=DT)
    tight = model.simulate(**grid, rtol=1e-12, atol=1e-14, max_steps=10**6)
    runs = {}
    simulators = [("C, dense, analytic J", model, 21, "dense"), ("C, KLU, analytic J", model, 21, "klu"),
                  ("C, dense, CVODE FD J", model, 21, "dense-fd"),
                  ("Python ref (scikits.odes CVODE)", model.reference(), 3, "auto"),
                  ("Python ref (scipy BDF)", model.reference("scipy"), 3, "auto")]
    for label, sim, repeats, solver in simulators:
        seconds, result = timed(lambda: sim.simulate(**grid, rtol=RTOL, atol=ATOL, max_steps=10**6,
                                                     linear_solver=solver), repeats)
        runs[label] = {"seconds": seconds, "steps": result.stats.get("steps"),
                       "rhs_evals": result.stats.get("rhs_evals"), "error": error(result, tight)}
    c_time = runs["C, dense, analytic J"]["seconds"]
    for r in runs.values():
        r["ratio_to_C"] = r["seconds"] / c_time
    return {"model": str(path.relative_to(ROOT)), "states": len(model.state_names),
            "compile_seconds_cold_or_cached": compile_s, "cache_hit": model.library.from_cache, "runs": runs}


def call_overhead() -> dict:
    """Cost of simulate() itself: a call that integrates nothing (the only output time is t0)."""
    model = fb.compile(ROOT / "models" / "examples" / "mass_spring_damper.bg")
    seconds, _ = timed(lambda: model.simulate(t_eval=[0.0]), 2001)
    start = time.perf_counter()
    fb.compile(ROOT / "models" / "examples" / "mass_spring_damper.bg")
    warm = time.perf_counter() - start
    return {"simulate_t0_only_us": seconds * 1e6, "warm_compile_ms": warm * 1e3}


def main() -> None:
    paths = [Path(p).resolve() for p in sys.argv[1:]] or sorted((ROOT / "models" / "examples").glob("*.bg"))
    rows = [bench_model(p) for p in paths]
    overhead = call_overhead()
    OUT.mkdir(parents=True, exist_ok=True)
    meta = {"python": sys.version.split()[0], "machine": platform.machine(), "processor": platform.processor(),
            "t_end": T_END, "dt": DT, "rtol": RTOL, "atol": ATOL, "date": time.strftime("%Y-%m-%d %H:%M:%S")}
    (OUT / "bench.json").write_text(json.dumps({"meta": meta, "models": rows, "call_overhead": overhead}, indent=2))
    lines = [f"# fingerbg benchmark ({meta['date']})", "",
             f"Each simulation: t = 0..{T_END} s, output every {DT} s, rtol = {RTOL}, atol = {ATOL}; "
             "wall time is the median of repeats (21 for C, 3 for Python); × C is against the C path "
             "with the dense analytic Jacobian. Error: max over states of "
             "|x - x_tight| / max|x_tight|, against the C path at rtol 1e-12.", "",
             "| model | states | simulator | time [ms] | × C time | steps | RHS evals | error |",
             "|---|---:|---|---:|---:|---:|---:|---:|"]
    for row in rows:
        for label, r in row["runs"].items():
            lines.append(f"| {row['model'].rsplit('/', 1)[-1]} | {row['states']} | {label} | "
                         f"{r['seconds'] * 1e3:.3f} | {r['ratio_to_C']:.1f} | {r['steps'] or '-'} | "
                         f"{r['rhs_evals'] or '-'} | {r['error']:.1e} |")
    lines += ["", "Compile (model file to loaded library): " + ", ".join(
        f"{r['model'].rsplit('/', 1)[-1]} {r['compile_seconds_cold_or_cached']:.2f} s"
        f"{' (cache hit)' if r['cache_hit'] else ''}" for r in rows),
        "", f"Python overhead of one simulate() call (one output time, t_eval=[0]): "
        f"{overhead['simulate_t0_only_us']:.1f} µs median; a warm compile (cache hit in a new process "
        f"would also parse and reduce): {overhead['warm_compile_ms']:.1f} ms in-process"]
    (OUT / "bench.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
