"""CVODE's BDF settings per model class (issue 14, item 2): time and error of each setting.

For every model of a class, each setting runs the model's usual simulation and is compared with
a tight-tolerance run of the same model (rtol 1e-10, CVODE's default settings) and timed:

* error: for the examples the largest deviation of any state from the tight run over the output
  grid, relative to that state's largest magnitude in the tight run; for the fingers the largest
  joint-angle deviation (theta_MCP, theta_PIP, theta_DIP, and abd_MCP in 3-D) in degrees;
* time: the median CPU time of `repeats` runs, the settings taking turns run by run, so that
  they share the machine's load; its ratio to the default setting's time;
* steps, Newton-matrix setups (lin_setups) and Jacobians, from the runs' statistics.

The classes: the smooth examples (models/examples without switching surfaces), the switching
examples, the planar finger and the 3-D finger (models/finger, scenario 1: EDC 4 N + EIP 3 N
ramped over 0.2 s, 1 s, rtol 1e-6, atol 1e-9, as the scenario scripts run it).  The tight run's own
error is estimated by one tighter still (rtol 1e-11) and reported beside it.

    PYTHONPATH=. .venv/bin/python bench/solver_settings.py [--repeats 3] [--only fingers|examples]

writes bench/results/solver_settings.md and .json, with the machine's load at the start and end.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
import warnings
from pathlib import Path

import numpy as np

import fingerbg_compiler as fb

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "results"
EXAMPLES = ROOT / "models" / "examples"
FINGERS = {"planar finger": ROOT / "models" / "finger" / "index_finger_planar.bg",
           "3-D finger": ROOT / "models" / "finger" / "index_finger.bg"}
SCENARIO_1 = {"F_EDC": 4.0, "F_EIP": 3.0, "t_ramp": 0.2}  # models/finger/scenarios/scenario1_extensors.py
FINGER_RUN = dict(t_end=1.0, dt=1e-3, rtol=1e-6, atol=1e-9, max_steps=500_000)
EXAMPLE_RUN = dict(t_end=10.0, dt=0.01, rtol=1e-6, atol=1e-8, max_steps=500_000)
TIGHT = dict(rtol=1e-10)
TIGHTER = dict(rtol=1e-11)

SETTINGS = {
    "default (order 5)": {},
    "max_order 4": {"max_order": 4},
    "max_order 3": {"max_order": 3},
    "max_order 2": {"max_order": 2},
    "stability limit detection": {"stability_limit_detection": True},
    "delta_gamma_max 0.1": {"delta_gamma_max": 0.1},
    "delta_gamma_max 0.6": {"delta_gamma_max": 0.6},
    "lsetup_frequency 5": {"lsetup_frequency": 5},
    "lsetup_frequency 50": {"lsetup_frequency": 50},
    "max_order 3, lsetup_frequency 50": {"max_order": 3, "lsetup_frequency": 50},
    "max_order 3, stability limit detection": {"max_order": 3, "stability_limit_detection": True},
    "max_order 3, delta_gamma_max 0.1": {"max_order": 3, "delta_gamma_max": 0.1},
}


class Case:
    """One model of a class with its run and its error measure."""

    def __init__(self, name: str, model, run: dict, params: dict | None, angles: list[str] | None) -> None:
        self.name, self.model, self.run, self.params, self.angles = name, model, run, params, angles
        self.tight = self.simulate(TIGHT)
        self.tight_error = self.error(self.simulate(TIGHTER))

    def simulate(self, settings: dict):
        kwargs = dict(self.run, **settings)
        if "rtol" in settings and settings["rtol"] < self.run["rtol"]:  # the tight runs: a tighter atol too
            kwargs["atol"] = self.run["atol"] * settings["rtol"] / self.run["rtol"]
            kwargs["max_steps"] = 10**7
        return self.model.simulate(params=self.params, progress=False, **kwargs)

    def error(self, r) -> float:
        if self.angles:
            return max(float(np.max(np.abs(r[a] - self.tight[a]))) for a in self.angles) * 180 / math.pi
        scale = np.maximum(np.max(np.abs(self.tight.states), axis=0), 1e-300)
        return float(np.max(np.abs(r.states - self.tight.states) / scale))


def cases(only: str | None) -> dict[str, list[Case]]:
    warnings.simplefilter("ignore")  # (invariant warnings of the examples at the loose tolerances)
    out: dict[str, list[Case]] = {"smooth examples": [], "switching examples": []}
    if only != "fingers":
        for path in sorted(EXAMPLES.glob("*.bg")):
            model = fb.compile(path)
            kind = "switching examples" if model.info.surfaces else "smooth examples"
            out[kind].append(Case(path.name, model, EXAMPLE_RUN, None, None))
    if only != "examples":
        for name, path in FINGERS.items():
            model = fb.compile(path)
            angles = [a for a in ("theta_MCP", "theta_PIP", "theta_DIP", "abd_MCP") if a in model.output_names]
            out[name] = [Case(path.name, model, FINGER_RUN, SCENARIO_1, angles)]
    return {k: v for k, v in out.items() if v}


def measure(case: Case, repeats: int) -> list[dict]:
    times = {name: [] for name in SETTINGS}
    results = {}
    for _ in range(repeats):
        for name, settings in SETTINGS.items():
            start = time.process_time()
            try:
                results[name] = case.simulate(settings)
            except fb.SimulationError as exc:
                results[name] = exc
            times[name].append(time.process_time() - start)
    rows = []
    for name in SETTINGS:
        r, seconds = results[name], statistics.median(times[name])
        row = {"model": case.name, "setting": name, "cpu_s": seconds}
        if isinstance(r, Exception):
            row["failed"] = str(r)[:200]
        else:
            row.update(error=case.error(r), steps=r.stats["steps"], lin_setups=r.stats["lin_setups"],
                       jac_evals=r.stats["jac_evals"], solver=r.stats["linear_solver"])
        rows.append(row)
    base = rows[0]["cpu_s"]
    for row in rows:
        row["time_ratio"] = row["cpu_s"] / base
    return rows


# A model whose tight run is not converged (its error against the tighter one above this: relative
# for the examples, degrees for the fingers) has no error to compare; it is left out of the summary.
UNCONVERGED = 1e-4


def summary(rows: list[dict], tight_errors: dict) -> list[dict]:
    """Per setting over the models of a class: the geometric mean of the time ratios, and of the
    error ratios to the default's error (a model where the default has no error counts as 1)."""
    out = []
    rows = [r for r in rows if tight_errors[r["model"]] <= UNCONVERGED]
    for name in SETTINGS:
        mine = [r for r in rows if r["setting"] == name]
        base = {r["model"]: r for r in rows if r["setting"] == "default (order 5)"}
        ok = [r for r in mine if "failed" not in r]
        time_ratio = math.exp(statistics.mean(math.log(r["time_ratio"]) for r in ok)) if ok else float("nan")
        errors = [r["error"] / base[r["model"]]["error"] if base[r["model"]].get("error") else 1.0 for r in ok]
        error_ratio = math.exp(statistics.mean(math.log(max(e, 1e-300)) for e in errors)) if ok else float("nan")
        out.append({"setting": name, "time_ratio": time_ratio, "error_ratio": error_ratio,
                    "worst_time_ratio": max((r["time_ratio"] for r in ok), default=float("nan")),
                    "worst_error_ratio": max(errors, default=float("nan")), "failed": len(mine) - len(ok)})
    return out


def markdown(data: dict) -> str:
    lines = ["# CVODE's BDF settings per model class", "",
             "Each setting against the default (BDF order up to 5, delta_gamma_max 0.3, lsetup_frequency 20, no "
             "stability limit detection), on each model's usual run; error against a run at rtol 1e-10 "
             "(examples: the largest state deviation relative to the state's largest magnitude; fingers: the "
             "largest joint-angle deviation in degrees); CPU time, median of "
             f"{data['repeats']} runs, the settings taking turns.  Load average (1, 5, 15 min) at the start "
             f"{', '.join(f'{v:.2f}' for v in data['load_start'])}, at the end "
             f"{', '.join(f'{v:.2f}' for v in data['load_end'])} (2 cores).", ""]
    for kind, block in data["classes"].items():
        lines += [f"## {kind}", "", "Over the class (geometric means; a ratio below 1 is better):", "",
                  "| setting | time / default | error / default | worst time ratio | worst error ratio | failed |",
                  "|---|---:|---:|---:|---:|---:|"]
        for s in block["summary"]:
            lines.append(f"| {s['setting']} | {s['time_ratio']:.3f} | {s['error_ratio']:.3g} | "
                         f"{s['worst_time_ratio']:.3f} | {s['worst_error_ratio']:.3g} | {s['failed']} |")
        lines += ["", "| model | setting | CPU ms | time / default | error | steps | setups | Jacobians |",
                  "|---|---|---:|---:|---:|---:|---:|---:|"]
        for r in block["rows"]:
            if "failed" in r:
                lines.append(f"| {r['model']} | {r['setting']} | {r['cpu_s'] * 1e3:.1f} | - | failed: {r['failed']} "
                             "| | | |")
                continue
            lines.append(f"| {r['model']} | {r['setting']} | {r['cpu_s'] * 1e3:.1f} | {r['time_ratio']:.3f} | "
                         f"{r['error']:.3g} | {r['steps']} | {r['lin_setups']} | {r['jac_evals']} |")
        lines += ["", "The tight runs' own error (rtol 1e-11 against 1e-10, same measure): "
                  + ", ".join(f"{m} {e:.3g}" for m, e in block["tight_errors"].items())
                  + f"; models above {UNCONVERGED:g} are left out of the summary (no converged reference).", ""]
    lines += ["Command: `PYTHONPATH=. .venv/bin/python bench/solver_settings.py`", ""]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--only", choices=("fingers", "examples"))
    args = parser.parse_args()
    load_start = os.getloadavg()
    classes = {}
    for kind, members in cases(args.only).items():
        rows = [row for case in members for row in measure(case, args.repeats)]
        tight = {c.name: c.tight_error for c in members}
        classes[kind] = {"rows": rows, "summary": summary(rows, tight), "tight_errors": tight}
        print(f"{kind}: done", flush=True)
    data = {"repeats": args.repeats, "load_start": load_start, "load_end": os.getloadavg(), "classes": classes}
    OUT.mkdir(parents=True, exist_ok=True)
    suffix = f"_{args.only}" if args.only else ""
    (OUT / f"solver_settings{suffix}.json").write_text(json.dumps(data, indent=1))
    (OUT / f"solver_settings{suffix}.md").write_text(markdown(data))
    print(markdown(data))


if __name__ == "__main__":
    main()
