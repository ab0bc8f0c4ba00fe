"""BondGraphTools 0.4.6 against our C path on the mass-spring-damper chain, N = 1, 5, 20 (issue 14, item 7).

The chain is models/examples/mass_chain.bg (N masses joined by springs and dampers, the first held
by a wall; structural N, compiled with define={"N": n}): linear, no switching, which BondGraphTools
can express.  (bench/chain.py's family, spatial bodies with a hook-string, it cannot: no modulated
transformers.)  BondGraphTools draws the same bond graph (bench/bgt_driver.py) and runs in its own
venv (its pins: sympy 1.8, numpy < 2, scipy < 1.12, scikits.odes 2.7.0), driven through a subprocess
so that this process never imports it; where that venv is missing the rows are skipped with a message.

Both simulate t = 0..10 s with outputs every 10 ms at rtol 1e-6, atol 1e-8 from the same initial
state (the first mass displaced by x0): ours `simulate()` (CVODE BDF in C, linear solver auto);
BondGraphTools its residuals (the reduced constitutive relations lambdified by sympy) with scikits.odes'
IDA, as its simulate() calls them but with the tolerances set (simulate() has no tolerance argument).
Reported: the simulation times (wall medians, CPU beside them), the build times, wall (CPU) (ours:
cold compile with an empty cache, gcc included; theirs: building the model, the symbolic reduction
and lambdify),
and the answers: the final positions x_i = -(s[1].q + ... + s[i].q) of both against our tight run
(rtol 1e-10, atol 1e-12).  Writes bench/results/bgt.md and bgt.json.

    python bench/bgt_chain.py [--quick] [--sizes 1,5,20] [--out DIR]
    python bench/bgt_chain.py --setup        (create the venv: ~/.cache/fingerbg/venv-bgt, or $FINGERBG_BGT_VENV)
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
if str(ROOT) not in sys.path:  # this checkout's compiler
    sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(BENCH))

from chain import cpu  # noqa: E402  (CPU of this process and its children: gcc)
from mujoco_finger import uptime  # noqa: E402

import fingerbg_compiler as fb  # noqa: E402

CHAIN = ROOT / "models" / "examples" / "mass_chain.bg"
DRIVER = BENCH / "bgt_driver.py"
OUT = BENCH / "results"
VENV = Path(os.environ.get("FINGERBG_BGT_VENV", Path.home() / ".cache" / "fingerbg" / "venv-bgt"))
PINS = ["BondGraphTools==0.4.6", "sympy==1.8", "numpy<2", "scipy<1.12", "scikits.odes==2.7.0"]
SIZES = (1, 5, 20)
GRID = {"t_end": 10.0, "dt": 0.01}
TOL = {"rtol": 1e-6, "atol": 1e-8}
TIGHT = {"rtol": 1e-10, "atol": 1e-12}
DEADLINE = 1800.0  # seconds for one BondGraphTools size (its symbolic reduction grows fast with N)


def venv_python() -> Path:
    return VENV / "bin" / "python"


def setup() -> None:
    """Create BondGraphTools' venv with its pins (scikits.odes builds against Debian's SUNDIALS 6)."""
    if not venv_python().exists():
        subprocess.run([sys.executable, "-m", "venv", str(VENV)], check=True)
    subprocess.run([str(venv_python()), "-m", "pip", "install", "-q", "--upgrade", "pip", "setuptools", "wheel"],
                   check=True)
    subprocess.run([str(venv_python()), "-m", "pip", "install", "-q", *PINS], check=True,
                   env=dict(os.environ, SUNDIALS_INST=os.environ.get("SUNDIALS_INST", "/usr")))


def unavailable() -> str | None:
    """Why BondGraphTools cannot be run, or None."""
    if not venv_python().exists():
        return f"no BondGraphTools venv at {VENV} (python bench/bgt_chain.py --setup creates it)"
    probe = subprocess.run([str(venv_python()), "-c", "import BondGraphTools, scikits.odes.dae"],
                           capture_output=True, text=True, timeout=300, check=False)
    if probe.returncode:
        return f"BondGraphTools does not import in {VENV}: {probe.stderr.strip().splitlines()[-1:]}"
    return None


def theirs(n: int, defaults: dict, repeats: int, budget: float) -> dict:
    """BondGraphTools on the chain of n masses, in its venv."""
    job = {"N": n, **{k: defaults[k] for k in ("M", "k", "c", "x0")}, **GRID, **TOL,
           "repeats": repeats, "budget": budget}
    try:
        done = subprocess.run([str(venv_python()), str(DRIVER), json.dumps(job)], capture_output=True, text=True,
                              timeout=DEADLINE, cwd=tempfile.gettempdir(), check=False)
    except subprocess.TimeoutExpired:
        return {"failed": f"no answer within {DEADLINE:g} s"}
    if done.returncode:
        return {"failed": (done.stderr.strip().splitlines() or ["(no message)"])[-1][:300]}
    return json.loads(done.stdout.strip().splitlines()[-1])


def positions(states: dict, n: int) -> np.ndarray:
    """x_i = -(s[1].q + ... + s[i].q): s[i].q is x[i-1] - x[i], x[0] = 0 (the wall)."""
    return -np.cumsum([states[f"s[{i}].q"] for i in range(1, n + 1)])


def ours(n: int, repeats: int, budget: float) -> tuple[dict, np.ndarray, np.ndarray, dict]:
    """Our C path on the chain: cold compile and timed runs; the final positions, the tight run's
    and the model's parameters."""
    with tempfile.TemporaryDirectory(prefix="fbg-bgt-cold-") as cache:
        w0, c0 = time.perf_counter(), cpu()
        model = fb.compile(CHAIN, cache_dir=cache, define={"N": n})
        compile_s, compile_cpu = time.perf_counter() - w0, cpu() - c0
        walls, cpus, spent = [], [], 0.0
        while not walls or (len(walls) < repeats and spent + statistics.median(walls) < budget):
            w0, c0 = time.perf_counter(), time.process_time()
            result = model.simulate(**GRID, **TOL)
            walls.append(time.perf_counter() - w0)
            cpus.append(time.process_time() - c0)
            spent += walls[-1]
        tight = model.simulate(**GRID, **TIGHT)
    final = dict(zip(model.state_names, result.states[-1]))
    row = {"compile_seconds": compile_s, "compile_cpu_seconds": compile_cpu, "seconds": statistics.median(walls),
           "min_seconds": min(walls), "cpu_seconds": statistics.median(cpus), "repeats": len(walls),
           "steps": int(result.stats["steps"]), "linear_solver": result.stats.get("linear_solver"),
           "states": len(model.state_names)}
    return row, positions(final, n), positions(dict(zip(model.state_names, tight.states[-1])), n), model.defaults


def compare(n: int, repeats: int, budget: float, skip: str | None) -> dict:
    row, x_ours, x_tight, defaults = ours(n, repeats, budget)
    out = {"N": n, "ours": row, "x_final_tight": x_tight.tolist(),
           "ours_error_m": float(np.max(np.abs(x_ours - x_tight)))}
    if skip:
        out["bgt"] = {"skipped": skip}
        return out
    bgt = theirs(n, defaults, repeats, budget)
    out["bgt"] = bgt
    if "final" in bgt:
        final = dict(zip(bgt["states"], bgt["final"]))
        x_bgt = -np.cumsum([final[f"s{i}.q"] for i in range(1, n + 1)])
        out["bgt_error_m"] = float(np.max(np.abs(x_bgt - x_tight)))
        out["bgt_vs_ours_m"] = float(np.max(np.abs(x_bgt - x_ours)))
        out["ratio"] = bgt["seconds"] / row["seconds"]
        out["cpu_ratio"] = bgt["cpu_seconds"] / row["cpu_seconds"] if row["cpu_seconds"] > 0 else None
    return out


def _f(value, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def markdown(data: dict) -> str:
    meta = data["meta"]
    versions = meta.get("bgt_versions")
    lines = [f"# BondGraphTools and the mass-spring-damper chain ({meta['date']})", "",
             f"`{meta['command']}`; {meta['machine']}, {meta['cpus']} CPUs. **Machine load** before: "
             f"`{meta['load_before']}`; after: `{meta['load_after']}`. The machine is shared: the ratios are provisional.", "",
             "Model: models/examples/mass_chain.bg (define N; M = 1 kg, k = 100 N/m, c = 0.5 N s/m, the first mass "
             "displaced by 0.1 m), drawn bond for bond in BondGraphTools (bench/bgt_driver.py, in its own venv: "
             + (", ".join(f"{k} {v}" for k, v in versions.items()) if versions else "not available") + "). "
             f"t = 0..{GRID['t_end']:g} s, outputs every {1e3 * GRID['dt']:g} ms, rtol {TOL['rtol']:g}, atol {TOL['atol']:g} "
             "for both: ours CVODE BDF in C; BondGraphTools its lambdified residuals with scikits.odes' IDA (as its "
             "simulate() runs them, with the tolerances set). Error: max over the masses of |x_i(t_end) - our tight "
             f"run's| (rtol {TIGHT['rtol']:g}, atol {TIGHT['atol']:g}), in metres. Times: medians of repeats, wall and CPU "
             "(read the CPU ratio: on a loaded machine the longer runs also wait for a core).", ""]
    if meta.get("skipped"):
        lines += [f"**BondGraphTools skipped**: {meta['skipped']}.", ""]
    lines += ["| N | states | ours: compile [s] (CPU) | ours [ms] | ours CPU [ms] | steps | BGT: build [s] (CPU) | BGT [ms] | "
              "BGT CPU [ms] | BGT / ours (wall) | (CPU) | ours error [m] | BGT error [m] | BGT - ours [m] |",
              "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in data["rows"]:
        o, b = r["ours"], r["bgt"]
        theirs_ = (f"{b['build_seconds']:.3g} ({b['build_cpu_seconds']:.3g}) | {1e3 * b['seconds']:.4g} | "
                   f"{1e3 * b['cpu_seconds']:.4g}"
                   if "seconds" in b else f"{b.get('failed') or b.get('skipped')} | - | -")
        lines.append(f"| {r['N']} | {o['states']} | {o['compile_seconds']:.3g} ({o['compile_cpu_seconds']:.3g}) | "
                     f"{1e3 * o['seconds']:.4g} | "
                     f"{1e3 * o['cpu_seconds']:.4g} | {o['steps']} | {theirs_} | {_f(r.get('ratio'), '.3g')} | "
                     f"{_f(r.get('cpu_ratio'), '.3g')} | {r['ours_error_m']:.2g} | {_f(r.get('bgt_error_m'), '.2g')} | "
                     f"{_f(r.get('bgt_vs_ours_m'), '.2g')} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="development: one run per row")
    ap.add_argument("--sizes", default=",".join(map(str, SIZES)), help="chain sizes N (default 1,5,20)")
    ap.add_argument("--out", type=Path, default=OUT, help="folder for bgt.md and bgt.json")
    ap.add_argument("--setup", action="store_true", help="create BondGraphTools' venv and exit")
    args = ap.parse_args(argv)
    if args.setup:
        setup()
        return {}
    repeats, budget = (1, 1.0) if args.quick else (5, 5.0)
    started, load_before = time.perf_counter(), uptime()
    skip = unavailable()
    if skip:
        print(f"BondGraphTools skipped: {skip}")
    rows = [compare(int(n), repeats, budget, skip) for n in args.sizes.split(",") if n.strip()]
    given = sys.argv[1:] if argv is None else list(argv)
    meta = {"command": " ".join(["python bench/bgt_chain.py", *given]), "machine": platform.machine(),
            "cpus": os.cpu_count(), "python": sys.version.split()[0], "date": time.strftime("%Y-%m-%d %H:%M:%S"),
            "load_before": load_before, "load_after": uptime(), "skipped": skip, "quick": args.quick,
            "bgt_versions": next((r["bgt"]["versions"] for r in rows if "versions" in r["bgt"]), None),
            "run_seconds": time.perf_counter() - started}
    data = {"meta": meta, "rows": rows}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bgt.json").write_text(json.dumps(data, indent=1))
    text = markdown(data)
    (args.out / "bgt.md").write_text(text)
    print(text)
    return data


if __name__ == "__main__":
    main()
