"""The generated sparse LU against KLU (issue 14, item 5): bench/results/genlu.md and .json.

For each bench model (the examples, both fingers on scenario 1, the chain of bench/chain.py with
N = 1, 4, 16): the size of the generated factorisation (operations, L+U nonzeros, straight-line
or op-list form), the cost of one refactorisation and one solve (fbg_profile_kernels at the state
half-way through the run, gamma = 1e-3; the minimum over rounds of its in-C timings), and the CPU
time per step of whole simulations, KLU and the generated LU (and the other solvers on the small
models) taking turns in one process, with the generated LU's fallbacks to KLU.

    python bench/genlu.py [--rounds R] [--only finger|examples|chain]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import fingerbg_compiler as fb  # noqa: E402
from fingerbg_compiler import sparselu  # noqa: E402
from fingerbg_compiler.simulation import LINEAR_SOLVERS  # noqa: E402

OUT = ROOT / "bench" / "results"
SCENARIO_1 = {"F_EDC": 4.0, "F_EIP": 3.0, "t_ramp": 0.2}


def cases(only):
    found = []
    if only in (None, "examples"):
        for path in sorted((ROOT / "models" / "examples").glob("*.bg")):
            found.append(("examples", path.name, path, {}, 10.0, 0.01))
    if only in (None, "finger"):
        for name in ("index_finger_planar.bg", "index_finger.bg"):
            found.append(("finger", name, ROOT / "models" / "finger" / name, SCENARIO_1, 1.0, 1e-3))
    if only in (None, "chain"):
        import chain
        for n in (1, 4, 16):
            found.append(("chain", f"chain N={n}", chain.chain_model(n), {}, 0.1, 1e-3))
    return found


def kernels(model, params, solver, repeats):
    """Seconds per refactorisation and per solve with `solver`, at the state half-way through a run."""
    run = model.simulate(t_end=0.5, dt=0.05, params=params, linear_solver=solver)
    t = float(run.t[len(run.t) // 2])
    x = np.ascontiguousarray(run.states[len(run.t) // 2], dtype=float)
    p = model._with_modes(t, x, model.parameter_vector(params))
    lib, ffi = model._lib, model._ffi
    out = np.zeros(4)
    rc = lib.fbgm_profile_kernels(ffi.from_buffer("double[]", p), t, ffi.from_buffer("double[]", x),
                                  LINEAR_SOLVERS.index(solver), repeats, ffi.from_buffer("double[]", out))
    if rc != 0:
        raise RuntimeError(f"profile kernels failed: {rc}")
    return out[2], out[3]


def measure(family, name, source, params, t_end, dt, rounds):
    model = fb.compile(source)
    n = len(model.state_names)
    plan = sparselu.plan(n, model.info.jacobian_rows, model.info.jacobian_cols)
    solvers = ["klu", "lu"] + (["dense", "band"] if n < 40 else [])
    row = {"family": family, "model": name, "states": n, "jac_nnz": len(model.info.jacobian_rows),
           "auto": model.simulate(t_end=dt, dt=dt, params=params).stats["linear_solver"]}
    if plan is not None:
        row.update(lu_nnz=plan.lu_nnz, ops=plan.ops, solve_ops=plan.solve_ops,
                   form="straight-line" if plan.straight_line else "op list")
    options = {"params": params, "t_end": t_end, "dt": dt, "max_steps": 10**7}
    cpu = {s: [] for s in solvers}
    stats = {}
    for _ in range(rounds):
        for s in solvers:  # interleaved
            start = time.process_time()
            result = model.simulate(linear_solver=s, **options)
            cpu[s].append(time.process_time() - start)
            stats[s] = result.stats
    for s in solvers:
        st = stats[s]
        row[s] = {"cpu_s": float(np.median(cpu[s])), "steps": st["steps"], "lin_setups": st["lin_setups"],
                  "us_per_step": 1e6 * float(np.median(cpu[s])) / max(st["steps"], 1),
                  "lu_fallbacks": st.get("lu_fallbacks", 0)}
    try:
        repeats = 200 if n > 100 else 2000
        best = {s: [np.inf, np.inf] for s in ("klu", "lu")}
        for _ in range(rounds):
            for s in ("klu", "lu"):
                setup, solve = kernels(model, params, s, repeats)
                best[s] = [min(best[s][0], setup), min(best[s][1], solve)]
        for s in ("klu", "lu"):
            row[s]["refactor_us"], row[s]["solve_us"] = 1e6 * best[s][0], 1e6 * best[s][1]
    except Exception as exc:  # noqa: BLE001 (a result of its own)
        row["kernel_error"] = f"{type(exc).__name__}: {exc}"
    print(json.dumps(row), flush=True)
    return row


def report(rows):
    lines = ["# Generated sparse LU against KLU", "",
             "`python bench/genlu.py` (bench/genlu.py's docstring says what is measured).  CPU time per step is",
             "the median of the rounds, the solvers taking turns in one process; refactor and solve are the",
             "minimum over rounds of fbg_profile_kernels' in-C timing (M = I - 1e-3 J at the run's half-way state).",
             "", "| model | n | nnz J | L+U | ops | form | auto | KLU us/step | LU us/step | LU/KLU | fallbacks/setups | "
             "KLU refactor us | LU refactor us | KLU solve us | LU solve us | dense us/step | band us/step |",
             "|---|---:|---:|---:|---:|---|---|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        k, u = r["klu"], r["lu"]
        extra = " | ".join(f"{r[s]['us_per_step']:.1f}" if s in r else "" for s in ("dense", "band"))
        lines.append(f"| {r['model']} | {r['states']} | {r['jac_nnz']} | {r.get('lu_nnz', '')} | {r.get('ops', '')} | "
                     f"{r.get('form', '')} | {r['auto']} | {k['us_per_step']:.1f} | {u['us_per_step']:.1f} | "
                     f"{u['us_per_step'] / k['us_per_step']:.2f} | {u['lu_fallbacks']}/{u['lin_setups']} | "
                     f"{k.get('refactor_us', float('nan')):.2f} | {u.get('refactor_us', float('nan')):.2f} | "
                     f"{k.get('solve_us', float('nan')):.2f} | {u.get('solve_us', float('nan')):.2f} | {extra} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--only", choices=["finger", "examples", "chain"])
    args = parser.parse_args(argv)
    rows = [measure(*case, args.rounds) for case in cases(args.only)]
    OUT.mkdir(parents=True, exist_ok=True)
    suffix = f"_{args.only}" if args.only else ""
    (OUT / f"genlu{suffix}.json").write_text(json.dumps(rows, indent=1) + "\n")
    (OUT / f"genlu{suffix}.md").write_text(report(rows))
    print(report(rows))


if __name__ == "__main__":
    main()
