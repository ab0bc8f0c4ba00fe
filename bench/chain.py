"""Compile time against model size (issue 6, section 2): a chain of N spatial bodies with a hook-string.

The family is bench/chain3d.bg, one model file with a structural N (arrays and loops over the
bodies, joints and hooks; the library's `FString(n = N, pulled = true)`), compiled
with define={"N": n}: N rigid bodies `BodyPoints(n = 3)` hung from ground along -x, joined by `Translation3`
and `Joint2In`/`HingeIn`, one string with capstan friction over one hook per body, pulled by a
ramped force.  States: 20 N + 2.  Output `balance` = kinetic + potential + stored energy +
W_diss - W_in is constant up to the integration error.

For each N the script compiles the model cold (empty cache directory, fresh process)
with the time of each stage (front end: parse, flatten, causality, equations, analytic Jacobian;
C generation; the C compiler), the size of the generated C and the Jacobian, then compiles it
warm in another fresh process (a cache hit) and simulates it for 0.05 s.  Times are CPU times of
the process plus its children (gcc), and wall times; the machine is shared.  Also the finger
models (models/finger/index_finger.bg, index_finger_planar.bg) as they are at the time of the run.
Results: bench/results/compile_scaling.md and .json.

    python bench/chain.py [N ...] [--no-finger] [--t-end T]        (default N = 1 2 4 8 16 32 64)
    python bench/chain.py --one MODEL.bg OUT.json [--t-end T] [--define N=n]   (one cold compile; used internally)
"""
from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "results"
FINGERS = [ROOT / "models" / "finger" / "index_finger.bg", ROOT / "models" / "finger" / "index_finger_planar.bg"]
PYTHON = sys.executable

CHAIN = ROOT / "bench" / "chain3d.bg"


# ------------------------------------------------------------------------------------------------
# one cold compile, instrumented (runs in a fresh process: `--one`)
# ------------------------------------------------------------------------------------------------
def cpu() -> float:
    """CPU time of this process and of its finished children (the C compiler)."""
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


STAGES = [("parse", "parse + elaborate"), ("flatten", "flatten"), ("vectors", "vectors"), ("bond_graph", "bond graph"),
          ("causality", "causality"), ("equations", "equations"), ("jacobian", "Jacobian"),
          ("codegen", "C generation"), ("c_compile", "C compiler")]


def instrument(spent: dict) -> None:
    """Time the stages where `fingerbg_compiler.compile` calls them (CPU and wall)."""
    from fingerbg_compiler import equations, model

    def timed(label, function):
        @functools.wraps(function)
        def wrapper(*args, **kwargs):
            c0, w0 = cpu(), time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                spent[label + "_cpu_s"] += cpu() - c0
                spent[label + "_wall_s"] += time.perf_counter() - w0
        return wrapper

    for name, label in [("parse_model", "parse"), ("elaborate", "parse"), ("flatten", "flatten"), ("expand_vectors", "vectors"),
                        ("build_bond_graph", "bond_graph"), ("assign_causality", "causality"),
                        ("derive_equations", "equations"), ("generate_c", "codegen"), ("build_library", "c_compile")]:
        setattr(model, name, timed(label, getattr(model, name)))
    # derive_equations calls derive_jacobian: counted in both; subtracted from "equations" below
    equations.derive_jacobian = timed("jacobian", equations.derive_jacobian)


def measure_one(path: Path, t_end: float, define: dict | None = None) -> dict:
    spent: dict = defaultdict(float)
    instrument(spent)
    import fingerbg_compiler as fb

    cache = Path(tempfile.mkdtemp(prefix="fbg-cold-"))
    c0, w0 = cpu(), time.perf_counter()
    model = fb.compile(path, cache_dir=cache, define=define)
    row = {"cold_cpu_s": cpu() - c0, "cold_wall_s": time.perf_counter() - w0}
    for kind in ("cpu", "wall"):
        spent[f"equations_{kind}_s"] -= spent[f"jacobian_{kind}_s"]
    row.update({k: spent[k] for k in sorted(spent)})
    for kind in ("cpu", "wall"):
        row[f"front_{kind}_s"] = sum(spent[f"{s}_{kind}_s"] for s in
                                     ("parse", "flatten", "vectors", "bond_graph", "causality", "equations", "jacobian"))
        row[f"other_{kind}_s"] = row[f"cold_{kind}_s"] - row[f"front_{kind}_s"] - spent[f"codegen_{kind}_s"] \
            - spent[f"c_compile_{kind}_s"]
    eq = model.equations
    row.update({"states": len(eq.states), "assignments": len(eq.assignments), "jacobian_nnz": eq.jacobian.nnz,
                "c_bytes": len(model.source.code), "c_lines": model.source.code.count("\n"),
                "cache_hit": model.library.from_cache, "cache_dir": str(cache),
                "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024})
    if t_end > 0:
        c0, w0 = time.process_time(), time.perf_counter()
        try:
            result = model.simulate(t_end, dt=t_end / 50)
        except Exception as exc:  # noqa: BLE001 - recorded in the table
            row["sim_error"] = f"{type(exc).__name__}: {exc}"
        else:
            row.update({"sim_t_end": t_end, "sim_cpu_s": time.process_time() - c0,
                        "sim_wall_s": time.perf_counter() - w0, "sim_steps": int(result.stats["steps"]),
                        "sim_linear_solver": result.stats.get("linear_solver")})
            if "balance" in result:
                b = result["balance"]
                row["balance_drift_J"] = float(abs(b - b[0]).max())
                row["W_in_J"] = float(result["W_input"][-1])
            if "tip_y" in result:
                row["tip_y_end_m"] = float(result["tip_y"][-1])
    return row


WARM = """
import json, resource, sys, time
define = json.loads(sys.argv[3])
def cpu():
    c = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + c.ru_utime + c.ru_stime
import fingerbg_compiler as fb
c0, w0 = cpu(), time.perf_counter()
m = fb.compile(sys.argv[1], cache_dir=sys.argv[2], define=define)
print(json.dumps({"warm_cpu_s": cpu() - c0, "warm_wall_s": time.perf_counter() - w0, "warm_hit": m.library.from_cache}))
"""


def run(args: list[str]) -> str:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    done = subprocess.run([PYTHON, *args], capture_output=True, text=True, env=env, cwd=str(ROOT))
    if done.returncode:
        raise RuntimeError(f"{' '.join(args)} failed:\n{done.stderr[-3000:]}")
    return done.stdout


def measure(path: Path, t_end: float, out: Path, define: dict | None = None) -> dict:
    """Cold compile and simulation in one fresh process, then a warm compile in another."""
    defines = [a for k, v in (define or {}).items() for a in ("--define", f"{k}={v}")]
    run([str(Path(__file__).resolve()), "--one", str(path), str(out), "--t-end", str(t_end), *defines])
    row = json.loads(out.read_text())
    row.update(json.loads(run(["-c", WARM, str(path), row["cache_dir"], json.dumps(define or {})])
                          .strip().splitlines()[-1]))
    return row


def slope(xs, ys) -> float:
    """Least-squares slope of log y against log x."""
    lx, ly = [math.log(x) for x in xs], [math.log(y) for y in ys]
    mx, my = sum(lx) / len(lx), sum(ly) / len(ly)
    return sum((a - mx) * (b - my) for a, b in zip(lx, ly)) / sum((a - mx) ** 2 for a in lx)


def report(rows: list[dict], fingers: list[dict]) -> dict:
    chain = [r for r in rows if r["N"] >= 4]
    fits = {}
    if len(chain) >= 2:
        ns = [r["N"] for r in chain]
        fits["total_cpu"] = slope(ns, [r["cold_cpu_s"] for r in chain])
        fits["total_wall"] = slope(ns, [r["cold_wall_s"] for r in chain])
        for key, _ in STAGES + [("front", "")]:
            values = [r[f"{key}_cpu_s"] for r in chain]
            if min(values) > 0:
                fits[key] = slope(ns, values)
    return {"chain": rows, "fingers": fingers, "growth_exponent_N_ge_4": fits}


NOTES = """Notes (from the first runs of this family, 2026-12):
* Two stages were quadratic in N and are fixed: causality rebuilt the set of signal names and the bonds by
  label for every law it read (`modulation_inputs`), and the bond-graph check counted each element's bonds
  by scanning all bonds.  Measured on the chain N = 64 in one process, before -> after: causality
  32.2 s -> 1.1 s, the bond-count check 10.7 s -> 0.02 s (about 43 s of a ~395 s compile); at N = 4 .. 16
  causality had grown with exponent 1.9 before.
* What is left grows nearly linearly: the C compiler is about half of the total, the analytic Jacobian
  (forward differentiation and its CSE) about a quarter; the equations stage (sympy: xreplace, piecewise
  forms, tree CSE) grows by ~2.1-2.4x per doubling under cProfile, inside sympy, with no quadratic loop of
  the compiler's own.
* The machine is shared: wall times run up to twice the CPU times (N = 64: 352 s CPU, 645 s wall)."""


def markdown(data: dict) -> str:
    rows, fingers, fits = data["chain"], data["fingers"], data["growth_exponent_N_ge_4"]
    lines = ["# Compile time against model size (chain of N spatial bodies with a hook-string)", "",
             "Generated by `python bench/chain.py` (issue 6, section 2).  The family: N `BodyPoints(n = 3)` (spatial rigid bodies) hung",
             "from ground, joined by `Translation3` + `Joint2In`/`HingeIn` (quaternions bound as inputs), and one string",
             "with capstan friction (`FString(n = N, pulled = true)`; bench/chain3d.bg) from a fixed ground point over",
             "one hook per body to an insertion on the last body, pulled by a ramped force: 20 N + 2 states.",
             "Cold compile = model file to loaded library with an empty cache directory, in a fresh process; warm = the",
             "same in another fresh process (cache hit).  Times are CPU seconds of the process and its children (gcc;",
             "the machine has 2 shared cores), wall seconds in the JSON.  Front end = parse + flatten + vectors + bond",
             "graph + causality + equations (incl. CSE) + analytic Jacobian (split out below).",
             "`other` = the rest of `compile` (hashing, ModelInfo, loading).  Simulation: 0.05 s of model time,",
             "rtol 1e-6, CPU seconds of the one C call.", "",
             "| model | N | states | Jacobian nnz | C [kB] | parse+flatten+bg | causality | equations | Jacobian | front end | "
             "C generation | C compiler | other | **total** | total wall | total / state [ms] | warm [s] | "
             "peak RSS [MB] | sim steps | sim [s] |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]

    def line(name, n, r):
        pre = r["parse_cpu_s"] + r["flatten_cpu_s"] + r["vectors_cpu_s"] + r["bond_graph_cpu_s"]
        sim = (f"{r['sim_steps']} | {r['sim_cpu_s']:.2f}" if "sim_steps" in r
               else ("failed | –" if "sim_error" in r else "– | –"))
        return (f"| {name} | {n} | {r['states']} | {r['jacobian_nnz']} | {r['c_bytes'] / 1024:.0f} | {pre:.2f} | "
                f"{r['causality_cpu_s']:.2f} | {r['equations_cpu_s']:.2f} | {r['jacobian_cpu_s']:.2f} | "
                f"{r['front_cpu_s']:.2f} | {r['codegen_cpu_s']:.2f} | {r['c_compile_cpu_s']:.2f} | "
                f"{r['other_cpu_s']:.2f} | **{r['cold_cpu_s']:.2f}** | {r['cold_wall_s']:.1f} | "
                f"{1000 * r['cold_cpu_s'] / r['states']:.1f} | "
                f"{r['warm_cpu_s']:.2f} | {r['peak_rss_mb']:.0f} | {sim} |")

    for r in rows:
        lines.append(line("chain", r["N"], r))
    for r in fingers:
        lines.append(line(Path(r["model"]).name, "–", r))
    lines += ["", "Growth exponent (least-squares slope of log CPU time against log N over N >= 4):", ""]
    if fits:
        names = {"total_cpu": "total (CPU)", "total_wall": "total (wall)", "front": "front end"}
        names.update(dict(STAGES))
        lines.append("| " + " | ".join(names.get(k, k) for k in fits) + " |")
        lines.append("|" + "---:|" * len(fits))
        lines.append("| " + " | ".join(f"{v:.2f}" for v in fits.values()) + " |")
    sims = [r for r in rows if "balance_drift_J" in r]
    if sims:
        lines += ["", "Energy balance over the simulation (max |balance(t) - balance(0)|, against the work put in W_in):", "",
                  "| N | W_in [J] | balance drift [J] | tip y at the end [m] | linear solver |", "|---:|---:|---:|---:|---|"]
        for r in sims:
            lines.append(f"| {r['N']} | {r['W_in_J']:.3e} | {r['balance_drift_J']:.1e} | {r['tip_y_end_m']:.4f} | "
                         f"{r.get('sim_linear_solver')} |")
    lines += ["", NOTES]
    errors = [r for r in rows + fingers if "sim_error" in r]
    for r in errors:
        lines.append(f"\nSimulation of {r.get('N', r.get('model'))} failed: {r['sim_error']}")
    return "\n".join(lines) + "\n"


def main() -> None:
    argv = sys.argv[1:]
    t_end = 0.05
    if "--t-end" in argv:
        i = argv.index("--t-end")
        t_end = float(argv[i + 1])
        del argv[i:i + 2]
    define = {}
    while "--define" in argv:
        i = argv.index("--define")
        name, _, value = argv[i + 1].partition("=")
        define[name] = int(value)
        del argv[i:i + 2]
    if argv and argv[0] == "--one":
        Path(argv[2]).write_text(json.dumps(measure_one(Path(argv[1]), t_end, define or None)))
        return
    finger = "--no-finger" not in argv
    sizes = [int(a) for a in argv if not a.startswith("--")] or [1, 2, 4, 8, 16, 32, 64]
    rows, fingers = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            row = {"N": n, **measure(CHAIN, t_end, Path(tmp) / f"chain_{n}.json", {"N": n})}
            rows.append(row)
            print(json.dumps(row), flush=True)
        if finger:
            for path in FINGERS:  # the files as they are now
                row = {"model": str(path.relative_to(ROOT)), "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
                       **measure(path, t_end, Path(tmp) / f"{path.stem}.json")}
                fingers.append(row)
                print(json.dumps(row), flush=True)
    data = report(rows, fingers)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "compile_scaling.json").write_text(json.dumps(data, indent=2))
    text = markdown(data)
    (OUT / "compile_scaling.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
