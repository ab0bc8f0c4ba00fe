"""fit() with and without sensitivities (issue 16, items 4 and 5), on the two synthetic trajectory fits of
tests/test_fitting.py, side by side in one run:

* the mass-spring-damper, k and b from x with noise sigma = 2e-3 (6 s, 301 points);
* the series RLC, R and L from i and v_C with noise 1e-3 (2 s, 201 points; a switching event at t_on);
* the same data, fitting R, L, C and V0 (four parameters: a finite-difference Jacobian costs four simulations).

For each: jacobian="finite-differences" (scipy's 2-point differences, one simulation per parameter per
Jacobian) and jacobian="sensitivities" (one simulation with CVODES forward sensitivities per Jacobian),
with the staggered and the simultaneous corrector; least_squares' evaluations (nfev) and Jacobians (njev),
the estimate, and the best wall time of `--repeats` fits.  A third table times one simulation with and
without sensitivities of each model (the cost of the sensitivities themselves).

    .venv/bin/python bench/fit.py [--repeats 3]

writes bench/results/fit.md and .json, with the machine's load at the start and the end (the ratios mean
something on an idle machine only).
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
from ensemble import _best_wall  # (bench/ensemble.py: the best wall time of repeated calls)

import fingerbg_compiler as fb

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "models" / "examples"
OUT = ROOT / "bench" / "results"


def noisy(result, names, sigma, seed):
    rng = np.random.default_rng(seed)
    return {"t": result.t, **{n: result[n] + sigma * rng.standard_normal(result.t.size) for n in names}}


def problems():
    msd = fb.compile(EXAMPLES / "mass_spring_damper.bg")
    truth = {"k": 40.0, "b": 0.8}
    data = noisy(msd.simulate(t_end=6.0, dt=0.02, params=truth, rtol=1e-10, atol=1e-12), ["x"], 2e-3, seed=7)
    yield ("mass-spring-damper (k, b)", msd, data, {"k": (10.0, 100.0, 30.0), "b": (0.05, 5.0, 2.0)},
           dict(weights=1 / 2e-3), truth)
    rlc = fb.compile(EXAMPLES / "rlc_series.bg")
    truth = {"R": 2.0, "L": 0.5}
    data = noisy(rlc.simulate(t_end=2.0, dt=0.01, params=truth, rtol=1e-10, atol=1e-12), ["i", "v_C"], 1e-3, seed=11)
    yield ("series RLC (R, L), with an event", rlc, data, {"R": (0.5, 10.0, 1.0), "L": (0.1, 2.0, 0.8)},
           dict(outputs=["i", "v_C"], weights={"i": 1e3, "v_C": 1e3}, absolute_sigma=True), truth)
    truth = {"R": 2.0, "L": 0.5, "C": 0.02, "V0": 1.0}  # (not in the tests: four parameters)
    yield ("series RLC (R, L, C, V0), with an event", rlc, data,
           {"R": (0.5, 10.0, 1.0), "L": (0.1, 2.0, 0.8), "C": (0.005, 0.1, 0.03), "V0": (0.2, 5.0, 1.5)},
           dict(outputs=["i", "v_C"], weights={"i": 1e3, "v_C": 1e3}, absolute_sigma=True), truth)


VARIANTS = [("finite differences", dict(jacobian="finite-differences")),
            ("sensitivities, staggered", dict(jacobian="sensitivities")),
            ("sensitivities, simultaneous", dict(jacobian="sensitivities", sensitivity_method="simultaneous"))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    load_start = os.getloadavg()
    rows, sims = [], []
    for title, model, data, params, options, truth in problems():
        for name, variant in VARIANTS:
            model.simulate(t_end=0.1, sensitivities=list(params))  # (the sensitivity library built before timing)
            seconds, fit = _best_wall(lambda: fb.fit(model, data, params, **options, **variant), args.repeats)
            rows.append({"problem": title, "variant": name, "seconds": seconds, "nfev": fit.nfev, "njev": fit.njev,
                         "estimate": fit.estimate, "stderr": fit.stderr, "truth": truth, "success": fit.success})
        t_end = float(data["t"][-1])
        plain, _ = _best_wall(lambda: model.simulate(t_eval=data["t"], rtol=1e-10, atol=1e-12), 5 * args.repeats)
        with_sens, run = _best_wall(lambda: model.simulate(t_eval=data["t"], rtol=1e-10, atol=1e-12,
                                                        sensitivities=list(params)), 5 * args.repeats)
        sims.append({"problem": title, "t_end": t_end, "plain_s": plain, "sensitivities_s": with_sens,
                     "steps_with": run.stats["steps"]})
    load_end = os.getloadavg()
    OUT.mkdir(exist_ok=True)
    (OUT / "fit.json").write_text(json.dumps({"fits": rows, "simulations": sims, "load": [load_start, load_end]},
                                             indent=1))
    lines = ["# fit() with and without sensitivities", "",
             f"`bench/fit.py --repeats {args.repeats}`; load average (1, 5, 15 min) at the start "
             f"{', '.join(f'{v:.2f}' for v in load_start)}, at the end {', '.join(f'{v:.2f}' for v in load_end)} "
             "(2 cores shared with other work: compare the rows with each other, not with other files).", "",
             "The two synthetic trajectory fits of tests/test_fitting.py (rtol 1e-10, atol 1e-12: fit's defaults). "
             "nfev: residual evaluations, njev: Jacobians; a finite-difference Jacobian costs one simulation per "
             "parameter, a sensitivity Jacobian none beyond the residuals' own simulation (with sensitivities).", "",
             "| problem | Jacobian | nfev | njev | best wall time [s] | ratio to FD | estimate |",
             "|---|---|---:|---:|---:|---:|---|"]
    for row in rows:
        fd = next(r for r in rows if r["problem"] == row["problem"] and r["variant"] == "finite differences")
        estimate = ", ".join(f"{k} = {v:.6g}" for k, v in row["estimate"].items())
        lines.append(f"| {row['problem']} | {row['variant']} | {row['nfev']} | {row['njev']} | {row['seconds']:.3f} | "
                     f"{row['seconds'] / fd['seconds']:.2f} | {estimate} |")
    lines += ["", "One simulation over the data's times, without and with the sensitivities of the fitted parameters:", "",
              "| problem | plain [ms] | with sensitivities [ms] | ratio |", "|---|---:|---:|---:|"]
    for s in sims:
        lines.append(f"| {s['problem']} | {1e3 * s['plain_s']:.2f} | {1e3 * s['sensitivities_s']:.2f} | "
                     f"{s['sensitivities_s'] / s['plain_s']:.2f} |")
    (OUT / "fit.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
