"""Benchmark on the finger models: scenario 1 (EDC + EIP ramped), 1 s, side by side in one run.

For each finger model (models/finger/index_finger_planar.bg, index_finger.bg, or the paths
given): cold compile (empty cache: wall and CPU time, the C compiler's included), warm compile
(cache hit), then t = 0..1 s with output every 1 ms at rtol 1e-6, atol 1e-8 on our C path with
each linear solver (KLU, band, dense with the analytic Jacobian, dense with CVODE's
finite-difference Jacobian), the pure-Python reference (scikits.odes CVODE with the Python
right-hand side) and scipy's BDF with the lambdified right-hand side and Jacobian; each answer
against a tight (rtol 1e-10) C solution.  CasADi/JiTCODE (bench/foreign.py) are tried as in
run_bench.py; they skip models with switching surfaces.  Wall times are medians of repeats; the
machine may be shared, so CPU times are recorded too.  Writes bench/results/finger.md, .json.

    python bench/finger.py [MODEL ...]
"""
from __future__ import annotations

import json
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "results"
sys.path.insert(0, str(Path(__file__).resolve().parent))

T_END, DT, RTOL, ATOL = 1.0, 1e-3, 1e-6, 1e-8
# The Python simulators are far slower on the finger: they run a shorter span, and the ratio is
# taken against the C path (KLU) on that same span.
REFERENCE_T_END = {"index_finger_planar.bg": 0.2, "index_finger.bg": 0.01}
SCENARIO_1 = {"F_EDC": 4.0, "F_EIP": 3.0, "t_ramp": 0.2}  # scenario1_extensors.py's defaults


def cpu_seconds() -> float:
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def timed(fn, repeats: int):
    walls, cpus, result = [], [], None
    for _ in range(repeats):
        w, c = time.perf_counter(), cpu_seconds()
        result = fn()
        walls.append(time.perf_counter() - w)
        cpus.append(cpu_seconds() - c)
    return statistics.median(walls), statistics.median(cpus), result


def error(states, tight) -> float:
    """Largest difference from the tight solution in units of the requested tolerance,
    |x - x_tight| / (rtol max|x_tight| + atol) over states and times (1 = the tolerance asked for;
    a plain relative error is meaningless for the states that stay near zero, a slack string's)."""
    scale = RTOL * np.max(np.abs(tight.states), axis=0) + ATOL
    return float(np.max(np.abs(np.asarray(states) - tight.states) / scale))


def bench(path: Path) -> dict:
    import fingerbg_compiler as fb

    w, c = time.perf_counter(), cpu_seconds()
    model = fb.compile(path)
    cold = (time.perf_counter() - w, cpu_seconds() - c)
    w = time.perf_counter()
    fb.compile(path)
    warm = time.perf_counter() - w
    params = {k: v for k, v in SCENARIO_1.items() if k in model.parameter_names}
    grid = dict(t_end=T_END, dt=DT, params=params)
    tight = model.simulate(**grid, rtol=1e-10, atol=1e-12, max_steps=10**7)
    rows = {}
    t_ref = REFERENCE_T_END.get(path.name, T_END)
    w = time.perf_counter()
    references = {"cvode": model.reference("cvode"), "scipy": model.reference("scipy")}
    reference_setup = time.perf_counter() - w
    span = dict(t_end=t_ref, dt=min(DT, t_ref / 10), params=params)
    tight_short = model.simulate(**span, rtol=1e-10, atol=1e-12, max_steps=10**7) if t_ref < T_END else tight
    few = 1 if len(model.state_names) > 100 else 3  # the slow solvers on the large model: once
    simulators = [("C, KLU, analytic J", model, 3, "klu", grid, tight),
                  ("C, band, analytic J", model, few, "band", grid, tight),
                  ("C, dense, analytic J", model, few, "dense", grid, tight),
                  ("C, dense, CVODE FD J", model, few, "dense-fd", grid, tight),
                  ("C, auto", model, 3, "auto", grid, tight)]
    if t_ref < T_END:
        simulators.append((f"C, KLU, analytic J (t = 0..{t_ref:g} s)", model, 5, "klu", span, tight_short))
    simulators += [(f"Python ref (scikits.odes CVODE, t = 0..{t_ref:g} s)", references["cvode"], 1, "auto", span,
                    tight_short),
                   (f"Python ref (scipy BDF, t = 0..{t_ref:g} s)", references["scipy"], 1, "auto", span, tight_short)]
    for label, sim, repeats, solver, run_grid, reference in simulators:
        try:
            wall, cpu, r = timed(lambda: sim.simulate(**run_grid, rtol=RTOL, atol=ATOL, max_steps=10**6,
                                                      linear_solver=solver), repeats)
        except Exception as exc:  # a failure is a result
            rows[label] = {"note": f"failed: {type(exc).__name__}: {str(exc).splitlines()[0][:160]}"}
            continue
        rows[label] = {"seconds": wall, "cpu_seconds": cpu, "steps": r.stats.get("steps"),
                       "rhs_evals": r.stats.get("rhs_evals"), "jac_evals": r.stats.get("jac_evals"),
                       "solver": r.stats.get("linear_solver", r.stats.get("solver")),
                       "error": error(r.states, reference), "t_end": run_grid["t_end"]}
    for r in rows.values():
        same_span = [x for k, x in rows.items() if k.startswith("C, KLU") and x.get("t_end") == r.get("t_end")]
        base = same_span[0].get("cpu_seconds") if same_span else None
        r["cpu_ratio_to_C_klu"] = r["cpu_seconds"] / base if base and "cpu_seconds" in r else None
    try:
        profile = model.profile(t_end=T_END, dt=DT, params=params, rtol=RTOL, atol=ATOL)
    except Exception as exc:
        profile = {"note": f"failed: {exc}"}
    return {"model": str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path),
            "states": len(model.state_names), "jacobian_nnz": model.equations.jacobian.nnz,
            "surfaces": len(model.equations.surfaces), "cold_compile_wall": cold[0], "cold_compile_cpu": cold[1],
            "warm_compile_wall": warm, "reference_setup_seconds": reference_setup, "runs": rows, "profile": profile if isinstance(profile, dict) else
            {k: v for k, v in vars(profile).items() if isinstance(v, (int, float, str))}}


def main() -> None:
    paths = [Path(p).resolve() for p in sys.argv[1:]] or [ROOT / "models" / "finger" / "index_finger_planar.bg",
                                                           ROOT / "models" / "finger" / "index_finger.bg"]
    with tempfile.TemporaryDirectory() as cache:
        os.environ["FINGERBG_CACHE"] = cache
        results = [bench(p) for p in paths if p.exists()]
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "finger.json").write_text(json.dumps(results, indent=1, default=str))
    lines = ["# Finger models: scenario 1 (EDC 4 N + EIP 3 N ramped over 0.2 s), t = 0..1 s",
             "", f"`python bench/finger.py`; rtol {RTOL}, atol {ATOL}, output every {DT} s; error: max over states "
             "and times of |x - x_tight| / (rtol max|x_tight| + atol), in units of the requested tolerance, against "
             "a C run at rtol 1e-10 (the finger's many switches make its trajectories sensitive: errors of 10-1000 "
             "tolerances are its conditioning, not a solver's fault).  Wall: median of repeats; CPU: the "
             "process's CPU time (the machine may be shared).", ""]
    for r in results:
        lines += [f"## {r['model']}: {r['states']} states, {r['jacobian_nnz']} Jacobian nonzeros, "
                  f"{r['surfaces']} switching surfaces", "",
                  f"Cold compile {r['cold_compile_wall']:.1f} s wall, {r['cold_compile_cpu']:.1f} s CPU (C compiler "
                  f"included); warm (cache hit) {r['warm_compile_wall']:.2f} s; building the two Python "
                  f"references {r['reference_setup_seconds']:.1f} s.", "",
                  "| simulator | wall [s] | CPU [s] | CPU × C KLU | steps | RHS evals | Jacobian evals | error |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|"]
        for label, row in r["runs"].items():
            if "note" in row:
                lines.append(f"| {label} | {row['note']} | | | | | | |")
                continue
            ratio = f"{row['cpu_ratio_to_C_klu']:.1f}" if row["cpu_ratio_to_C_klu"] else "-"
            lines.append(f"| {label} ({row['solver']}) | {row['seconds']:.3f} | {row['cpu_seconds']:.3f} | {ratio} | "
                         f"{row['steps']} | {row['rhs_evals']} | {row['jac_evals']} | {row['error']:.1e} |")
        lines += ["", f"Profile (C, auto): {r['profile']}", ""]
    lines += ["CPU × C KLU: against the C path with KLU over the same span.  The references' per-step cost "
              "is that of the Python right-hand side (and, for scikits.odes, CVODE's difference-quotient dense "
              "Jacobian on top of it)."]
    (OUT / "finger.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
