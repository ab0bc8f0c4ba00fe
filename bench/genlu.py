"""The generated sparse LU against KLU (issue 14, item 5): bench/results/genlu.md and .json.

For each bench model (the examples, both fingers on scenario 1, the chain of bench/chain.py with
N = 1, 4, 16): the size of the generated factorisation (operations, L+U nonzeros, straight-line
or op-list form), the cost of one refactorisation and one solve (fbg_profile_kernels at the state
half-way through the run, gamma = 1e-3; the minimum over rounds of its in-C timings), and the CPU
time per step of whole simulations, KLU and the generated LU (and the other solvers on the small
models) taking turns in one process, with the generated LU's fallbacks to KLU.

    python bench/genlu.py [--rounds R] [--only finger|examples|chain]   (--only: genlu_<part>.md/.json)
    python bench/genlu.py --merge        (genlu.md/.json from the three parts)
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
STRAIGHT_LINE_BENCH_MAX = 10_000  # bench forms(): the planar finger's 8,090 operations, not the 3-D one's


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
            found.append(("chain", f"chain N={n}", (chain.CHAIN, {"N": n}), {}, 0.1, 1e-3))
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


_HARNESS = """
int h_factor(const double *m, double *lu) { return model_lu_factor(m, lu, 1e-8); }
double h_bench(const double *m, double *lu, double *b, long reps, int which)
{
    struct timespec a, z;
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &a);
    for (long r = 0; r < reps; r++) {
        if (which == 0)
            model_lu_factor(m, lu, 1e-8);
        else
            model_lu_solve(lu, b);
    }
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &z);
    return ((double)(z.tv_sec - a.tv_sec) + 1e-9 * (double)(z.tv_nsec - a.tv_nsec)) / (double)reps;
}
"""


def forms(model, rounds):
    """The generated LU alone in each form (straight-line, up to STRAIGHT_LINE_BENCH_MAX operations:
    gcc takes a minute on the 3-D finger's; the column kernel), compiled by gcc at -O2 and -O1:
    gcc's CPU time, the machine code's size, and the CPU time of one factorisation and one solve of
    M = I - 1e-3 J (J random on the model's pattern)."""
    import resource
    import subprocess
    import tempfile

    import cffi

    from fingerbg_compiler import codegen
    n = len(model.state_names)
    rows, cols = list(model.info.jacobian_rows), list(model.info.jacobian_cols)
    ffi = cffi.FFI()
    ffi.cdef("int h_factor(const double *m, double *lu); double h_bench(const double *m, double *lu, double *b, "
             "long reps, int which);")
    rng = np.random.default_rng(1)
    jac = np.zeros((n, n))
    jac[rows, cols] = 100 * rng.standard_normal(len(rows))
    matrix = np.eye(n) - 1e-3 * jac
    found = []
    saved = sparselu.STRAIGHT_LINE_MAX_OPS
    try:
        for form, straight in (("straight-line", 10**9), ("column kernel", -1)):
            sparselu.STRAIGHT_LINE_MAX_OPS = straight
            plan = sparselu.plan(n, rows, cols)
            if form == "straight-line" and plan.ops > STRAIGHT_LINE_BENCH_MAX:
                continue
            text = codegen._environment().get_template("sparse_lu.c.j2").render(
                lu=sparselu.template_context(plan, model.state_names))
            values = np.array([matrix[plan.m_rowind[k], j] for j in range(n)
                               for k in range(plan.m_colptr[j], plan.m_colptr[j + 1])])
            for flag in ("-O2", "-O1"):
                with tempfile.TemporaryDirectory() as tmp:
                    source, library = Path(tmp) / "lu.c", Path(tmp) / "lu.so"
                    source.write_text("#define _POSIX_C_SOURCE 199309L\n#include <math.h>\n#include <time.h>\n"
                                      + text + _HARNESS)
                    before = resource.getrusage(resource.RUSAGE_CHILDREN)
                    subprocess.run(["gcc", flag, "-g0", "-std=c99", "-fno-math-errno", "-fPIC", "-shared", "-o",
                                    str(library), str(source)], check=True)
                    after = resource.getrusage(resource.RUSAGE_CHILDREN)
                    size = subprocess.run(["size", "-A", str(library)], capture_output=True, text=True).stdout
                    machine_code = int(size.split(".text")[1].split()[0])
                    lib = ffi.dlopen(str(library))
                    lu = np.zeros(plan.n_values)
                    b = np.ones(n)
                    args = [ffi.from_buffer("double[]", a) for a in (values, lu, b)]
                    assert lib.h_factor(args[0], args[1]) == -1
                    reps = max(20, int(2e7 / max(plan.ops, 1)))
                    factor = min(lib.h_bench(*args, reps, 0) for _ in range(rounds))
                    solve = min(lib.h_bench(*args, reps * 5, 1) for _ in range(rounds))
                found.append({"form": form, "flag": flag, "ops": plan.ops,
                              "gcc_cpu_s": after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime,
                              "c_bytes": len(text), "machine_code_bytes": machine_code,
                              "factor_us": 1e6 * factor, "solve_us": 1e6 * solve})
                print(json.dumps(found[-1]), flush=True)
    finally:
        sparselu.STRAIGHT_LINE_MAX_OPS = saved
    return found


def measure(family, name, source, params, t_end, dt, rounds):
    model = fb.compile(source[0], define=source[1]) if isinstance(source, tuple) else fb.compile(source)
    n = len(model.state_names)
    plan = sparselu.plan(n, model.info.jacobian_rows, model.info.jacobian_cols)
    solvers = ["klu", "lu"] + (["dense", "band"] if n < 40 else [])
    row = {"family": family, "model": name, "states": n, "jac_nnz": len(model.info.jacobian_rows),
           "auto": model.simulate(t_end=dt, dt=dt, params=params).stats["linear_solver"]}
    if plan is not None:
        row.update(lu_nnz=plan.lu_nnz, ops=plan.ops, solve_ops=plan.solve_ops,
                   form="straight-line" if plan.straight_line else "column kernel")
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
    if family == "finger":
        row["forms"] = forms(model, rounds)
    print(json.dumps(row), flush=True)
    return row


def report(rows):
    lines = ["# Generated sparse LU against KLU", "",
             "`python bench/genlu.py` (bench/genlu.py's docstring says what is measured).  CPU time per step is",
             "the median of the rounds, the solvers taking turns in one process; refactor and solve are the",
             "minimum over rounds of fbg_profile_kernels' in-C wall-clock timing (M = I - 1e-3 J at the run's half-way",
             "state; its refactor is (Jacobian + setup) minus the Jacobian, so small values drown in the noise",
             "of a loaded machine, even below zero).  `auto`: the solver the automatic choice took in this run.",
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
    lines += ["", "The generated LU alone, in each form (bench/genlu.py `forms`: gcc's CPU time, the machine code, "
              "CPU time per factorisation and solve of I - 1e-3 J with J random on the pattern, the minimum over rounds):",
              "", "| model | form | gcc flag | gcc CPU s | C kB | machine code kB | factor us | solve us |",
              "|---|---|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        for f in r.get("forms", []):
            lines.append(f"| {r['model']} | {f['form']} | {f['flag']} | {f['gcc_cpu_s']:.2f} | "
                         f"{f['c_bytes'] / 1e3:.0f} | {f['machine_code_bytes'] / 1e3:.0f} | {f['factor_us']:.2f} | "
                         f"{f['solve_us']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--only", choices=["finger", "examples", "chain"])
    parser.add_argument("--merge", action="store_true",
                        help="write genlu.md and .json from the genlu_{examples,finger,chain}.json of --only runs")
    args = parser.parse_args(argv)
    if args.merge:
        rows = [r for part in ("examples", "finger", "chain")
                for r in json.loads((OUT / f"genlu_{part}.json").read_text())]
        (OUT / "genlu.json").write_text(json.dumps(rows, indent=1) + "\n")
        (OUT / "genlu.md").write_text(report(rows))
        return
    rows = [measure(*case, args.rounds) for case in cases(args.only)]
    OUT.mkdir(parents=True, exist_ok=True)
    suffix = f"_{args.only}" if args.only else ""
    (OUT / f"genlu{suffix}.json").write_text(json.dumps(rows, indent=1) + "\n")
    (OUT / f"genlu{suffix}.md").write_text(report(rows))
    print(report(rows))


if __name__ == "__main__":
    main()
