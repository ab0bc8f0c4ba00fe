"""fit() on the finger calibration (issue 16, item 6) with and without sensitivities.

The fit of models/finger/calibrate.py: the band stiffnesses FITTED (EA_CS, EA_RM, EA_ES, EA_LB_r, bounds
0.1 EA .. 10 EA) to Lee's ratio T_TE/T_ES = 1.7 in the held postures FIT_POSTURES under the three loads
(nine held steady states per residual evaluation, kind="steady_state").  The same data (the same guess
runs), the same start and bounds, fitted twice in one process:

* jacobian="finite-differences": scipy's 2-point differences, one more set of nine steady states per
  parameter per Jacobian (each from the last solution, so a few Newton steps);
* jacobian="sensitivities": each equilibrium's derivatives by the implicit function theorem
  (Model.steady_state(sensitivities=...), fingerbg_compiler/analysis.py), one linear solve per
  steady state.

For each: least_squares' residual evaluations (nfev) and Jacobians (njev), the steady states solved, the
CPU time of the process (measured, with one BLAS thread: on a loaded 2-core machine a threaded BLAS
spins) and the wall time, the final cost, the estimate and its standard errors.

    .venv/bin/python bench/fit_finger.py [--variant planar|3d|both] [--start neutral|file] [--max-nfev 100]

`--start file` (the default) starts at finger.bg's values (the calibrated ones: calibrate.py's run);
`moved` at those times 1.6, 0.6, 1.4, 0.7; `neutral` every band at EA, the fit as first made (the guess
runs then at the start's values).  Writes bench/results/fit_finger.md and .json.
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # (before numpy: see the docstring)
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "models" / "finger"))
import calibrate as cal  # noqa: E402

import fingerbg_compiler as fb  # noqa: E402

OUT = ROOT / "bench" / "results"
JACOBIANS = ("finite-differences", "sensitivities")


class Counted:
    """model.steady_state, counting its calls and their CPU time."""

    def __init__(self, solve) -> None:
        self.solve, self.calls, self.cpu = solve, 0, 0.0

    def __call__(self, *args, **kwargs):
        began = time.process_time()
        try:
            return self.solve(*args, **kwargs)
        finally:
            self.calls += 1
            self.cpu += time.process_time() - began


def one_fit(model, data, bounds, jacobian: str, max_nfev: int) -> dict:
    counter = Counted(model.steady_state)
    model.steady_state = counter  # (an instance attribute: fit's steady states go through it)
    cpu, wall = time.process_time(), time.perf_counter()
    try:
        result = fb.fit(model, data, bounds, kind="steady_state", weights=1 / cal.RATIO_SIGMA, t=cal.GUESS_RUN["t_end"],
                        jacobian=jacobian, max_nfev=max_nfev)
        error = None
    except fb.FingerbgError as exc:
        result, error = None, str(exc)[:300]
    finally:
        del model.steady_state
    row = {"jacobian": jacobian, "cpu_s": time.process_time() - cpu, "wall_s": time.perf_counter() - wall,
           "steady_states": counter.calls, "steady_state_cpu_s": counter.cpu, "error": error}
    if result is not None:
        row |= {"nfev": result.nfev, "njev": result.njev, "cost": result.cost, "chi2": result.chi2,
                "success": result.success, "message": result.message, "estimate": result.estimate,
                "stderr": result.stderr, "at_bounds": list(result.at_bounds),
                "ratio_rms": result.report["TE_per_ES"]["rms"], "ratio_max": result.report["TE_per_ES"]["max_abs"]}
    return row


def start_values(model, start: str) -> dict:
    """The fit's start: every band at EA (neutral), finger.bg's values (file), or those moved by
    factors 1.6, 0.6, 1.4, 0.7 (moved)."""
    if start == "neutral":
        return {n: model.defaults["EA"] for n in cal.FITTED}
    factors = dict(zip(cal.FITTED, (1.6, 0.6, 1.4, 0.7))) if start == "moved" else {}
    return {n: model.defaults[n] * factors.get(n, 1.0) for n in cal.FITTED}


def fit_data_at(model, start: dict) -> list[dict]:
    """calibrate.fit_data, with the guess runs made at the start values (calibrate's are at finger.bg's:
    from another start its first held steady states fail, the strings' lengths far from the guess)."""
    if all(start[n] == model.defaults[n] for n in start):
        return cal.fit_data(model)
    data = []
    for posture in cal.FIT_POSTURES:
        for load in cal.LOADS:
            params = cal.experiment_params(posture, load)
            data.append({"TE_per_ES": cal.RATIO, "params": params, "fixed": cal.hold(model, posture),
                         "guess": cal.guess_run(model, {**params, **start}, posture)})
    return data


def bench_variant(variant: str, start: str, max_nfev: int) -> dict:
    model = cal.compile_variant(variant)
    model.sensitivity_library()  # (built, or found in the cache, before timing)
    x0 = start_values(model, start)
    began = time.process_time()
    data = fit_data_at(model, x0)
    guess_cpu = time.process_time() - began
    EA = model.defaults["EA"]
    bounds = {n: (0.1 * EA, 10 * EA, x0[n]) for n in cal.FITTED}
    rows = [one_fit(model, data, bounds, jacobian, max_nfev) for jacobian in JACOBIANS]
    return {"variant": variant, "start": start, "bounds": bounds, "guess_runs_cpu_s": guess_cpu,
            "experiments": len(data), "fits": rows}


def agreement(rows) -> str:
    fd, sens = rows
    if fd.get("estimate") is None or sens.get("estimate") is None:
        return "not compared (a fit failed)"
    free = [n for n in fd["estimate"] if math.isinf(fd["stderr"][n]) or math.isinf(sens["stderr"][n])]
    fixed = [n for n in fd["estimate"] if n not in free]
    worst = max(abs(sens["estimate"][n] / fd["estimate"][n] - 1) for n in fixed) if fixed else math.nan
    aside = f" ({', '.join(free)}: not identified by the data, infinite stderr, left out)" if free else ""
    return (f"estimates agree to {worst:.2g} (relative){aside}; cost {fd['cost']:.6g} (FD) and {sens['cost']:.6g} "
            "(sensitivities)")


def markdown(runs, load_start, load_end, argv) -> str:
    lines = ["# fit() on the finger calibration, with and without sensitivities", "",
             f"`bench/fit_finger.py {' '.join(argv)}`; load average (1, 5, 15 min) at the start "
             f"{', '.join(f'{v:.2f}' for v in load_start)}, at the end {', '.join(f'{v:.2f}' for v in load_end)} "
             "(2 cores shared with other work: compare the rows with each other; CPU time is this process's, "
             "one BLAS thread).", "",
             "models/finger/calibrate.py's fit: EA_CS, EA_RM, EA_ES, EA_LB_r (bounds 0.1 EA .. 10 EA) to T_TE/T_ES "
             "= 1.7 (sigma 0.15) held at MCP 0, IP 0/30/60 deg under EDC, EIP and both (9 held steady states per "
             "evaluation, kind=\"steady_state\").  nfev: residual evaluations, njev: Jacobians (scipy's "
             "least_squares, trf); steady states: every Model.steady_state the fit called (a finite-difference "
             "Jacobian costs 4 x 9 more; a sensitivity Jacobian none: each steady state's linear solve).", ""]
    for run in runs:
        lines += [f"## {run['variant']}, start {run['start']} "
                  f"({', '.join(f'{n} = {b[2]:.5g}' for n, b in run['bounds'].items())})", "",
                  f"Guess runs (not in the fits' times): {run['guess_runs_cpu_s']:.1f} s CPU for {run['experiments']} "
                  "experiments.", "",
                  "| Jacobian | nfev | njev | steady states | CPU [s] | of it steady states [s] | wall [s] | final cost "
                  "| estimate (+- stderr) | T_TE/T_ES rms, max miss |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|---|---|"]
        for r in run["fits"]:
            if r["error"]:
                lines.append(f"| {r['jacobian']} | | | {r['steady_states']} | {r['cpu_s']:.1f} | "
                             f"{r['steady_state_cpu_s']:.1f} | {r['wall_s']:.1f} | failed: {r['error']} | | |")
                continue
            estimate = ", ".join(f"{n} = {v:.5g} +- {r['stderr'][n]:.2g}" for n, v in r["estimate"].items())
            lines.append(f"| {r['jacobian']} | {r['nfev']} | {r['njev']} | {r['steady_states']} | {r['cpu_s']:.1f} | "
                         f"{r['steady_state_cpu_s']:.1f} | {r['wall_s']:.1f} | {r['cost']:.6g} | {estimate} | "
                         f"{r['ratio_rms']:.3g}, {r['ratio_max']:.3g} |")
        fd, sens = run["fits"]
        lines += ["", f"{agreement(run['fits'])}; CPU ratio sensitivities / FD "
                  f"{sens['cpu_s'] / fd['cpu_s']:.2f}.  Messages: FD: {fd.get('message', fd['error'])}; "
                  f"sensitivities: {sens.get('message', sens['error'])}.", ""]
    return "\n".join(lines)


def combine(names, out: str) -> None:
    """One file of the runs kept in bench/results/<name>.json, each with its own command and loads."""
    runs, sections = [], []
    for name in names:
        stored = json.loads((OUT / f"{name}.json").read_text())
        runs += stored["runs"]
        command = stored.get("argv") or [f"--out {name}"]
        sections.append(markdown(stored["runs"], *stored["load"], command))
    (OUT / f"{out}.json").write_text(json.dumps({"runs": runs, "parts": names}, indent=1, default=float))
    title = "# fit() on the finger calibration, with and without sensitivities"
    text = "\n".join([title, ""] + [section.replace(title + "\n\n", "", 1) for section in sections])
    (OUT / f"{out}.md").write_text(text)
    print(text)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--variant", choices=("planar", "3d", "both"), default="planar")
    parser.add_argument("--start", choices=("neutral", "file", "moved"), default="file")
    parser.add_argument("--max-nfev", type=int, default=100)
    parser.add_argument("--out", default="fit_finger", help="the results' file name (without .md/.json)")
    parser.add_argument("--combine", nargs="+", metavar="NAME",
                        help="no fit: write --out from the runs in bench/results/NAME.json (runs made in turn)")
    args = parser.parse_args(argv)
    argv = sys.argv[1:] if argv is None else argv
    if args.combine:
        return combine(args.combine, args.out)
    load_start = os.getloadavg()
    variants = ("planar", "3d") if args.variant == "both" else (args.variant,)
    runs = []
    for variant in variants:
        runs.append(bench_variant(variant, args.start, args.max_nfev))
        print(json.dumps(runs[-1], indent=1, default=str), flush=True)
    load_end = os.getloadavg()
    OUT.mkdir(exist_ok=True)
    (OUT / f"{args.out}.json").write_text(json.dumps({"runs": runs, "load": [load_start, load_end], "argv": argv},
                                                     indent=1, default=float))
    text = markdown(runs, load_start, load_end, argv)
    (OUT / f"{args.out}.md").write_text(text)
    print(text)


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
