"""Tabulated inputs (simulate(inputs=...), csrc/fbg_inputs.c): accuracy against closed forms, and the
cost of the breakpoints, at which the runtime stops and restarts the integrator.

The model is models/examples/rc_driven.bg (tau = R C = 0.5 s).  Accuracy: the largest error of the
capacitor voltage against the closed form (the convolution of the input with exp(-t/tau)/tau) for a
held step sequence and a linear ramp, at several tolerances, on an output grid that does not contain
the breakpoints.  Cost: u = sin(2.3 t) over 10 s given as a linear table of N samples, each a
breakpoint where the integrator restarts; the steps, the right-hand-side calls and the wall time of
the run (best of 3), and the error against the exact response to that piecewise-linear table
(propagated piece by piece in closed form).

    python bench/inputs.py      -> bench/results/inputs.md and inputs.json
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

import fingerbg_compiler as fb

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "results"
TAU = 0.5
STEP_TIMES, STEP_VALUES = [0.0, 0.73, 1.31, 2.17], [1.0, -2.0, 0.5, 3.0]


def held_response(t):
    out, before = np.zeros_like(t), 0.0
    for tk, vk in zip(STEP_TIMES, STEP_VALUES):
        out += np.where(t >= tk, (vk - before) * (1 - np.exp(-np.clip(t - tk, 0, None) / TAU)), 0.0)
        before = vk
    return out


def table_response(grid, values):
    """v_C from rest at the breakpoints of a linear table: on a piece u = a + b s (s from its start,
    length h), v_C(h) = (v_C(0) - a + b tau) exp(-h/tau) + a + b (h - tau)."""
    x = [0.0]
    for k in range(len(grid) - 1):
        h = grid[k + 1] - grid[k]
        a, b = values[k], (values[k + 1] - values[k]) / h
        x.append((x[-1] - a + b * TAU) * np.exp(-h / TAU) + a + b * (h - TAU))
    return np.array(x)


def accuracy(model) -> list[dict]:
    t = np.linspace(0, 3, 7)
    rows = []
    for rtol in (1e-6, 1e-8, 1e-10):
        atol = rtol * 1e-2
        held = model.simulate(t_eval=t, inputs={"u": (STEP_TIMES, STEP_VALUES, "zoh")}, rtol=rtol, atol=atol)
        ramp = model.simulate(t_eval=t, inputs={"u": ([0.0, 3.0], [0.0, 6.0])}, rtol=rtol, atol=atol)
        exact_ramp = 2.0 * (t - TAU * (1 - np.exp(-t / TAU)))
        rows.append({"rtol": rtol, "atol": atol, "held_error": float(np.max(np.abs(held["v_C"] - held_response(t)))),
                     "ramp_error": float(np.max(np.abs(ramp["v_C"] - exact_ramp))),
                     "held_steps": int(held.stats["steps"])})
    return rows


def cost(model) -> list[dict]:
    w, t = 2.3, np.linspace(0, 10, 11)  # (breakpoints of every table below)
    rows = []
    for n in (11, 101, 1001, 10001):
        grid = np.linspace(0, 10, n)
        inputs = {"u": (grid, np.sin(w * grid))}
        exact = np.interp(t, grid, table_response(grid, np.sin(w * grid)))  # (t is among the breakpoints)
        for rtol in (1e-8, 1e-10):
            best = np.inf
            for _ in range(3):
                start = time.perf_counter()
                r = model.simulate(t_eval=t, inputs=inputs, rtol=rtol, atol=rtol / 100)
                best = min(best, time.perf_counter() - start)
            rows.append({"samples": n, "rtol": rtol, "steps": int(r.stats["steps"]),
                         "rhs_evals": int(r.stats["rhs_evals"]), "seconds": best,
                         "error": float(np.max(np.abs(r["v_C"] - exact)))})
    return rows


def main() -> None:
    model = fb.compile(ROOT / "models" / "examples" / "rc_driven.bg")
    load = os.getloadavg()
    results = {"load_average": load, "accuracy": accuracy(model), "cost": cost(model)}
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "inputs.json").write_text(json.dumps(results, indent=2) + "\n")
    lines = ["# Tabulated inputs: accuracy and the cost of breakpoints", "",
             f"bench/inputs.py on models/examples/rc_driven.bg; load average {load[0]:.1f} (1 min).", "",
             "Largest error of v_C against the closed form (output grid 0, 0.5, ..., 3 s; the held steps'",
             "jumps at 0.73, 1.31, 2.17 s fall between output times), atol = rtol / 100:", "",
             "| rtol | held steps | ramp | CVODE steps (held) |", "| ---: | ---: | ---: | ---: |"]
    lines += [f"| {r['rtol']:.0e} | {r['held_error']:.2e} | {r['ramp_error']:.2e} | {r['held_steps']} |"
              for r in results["accuracy"]]
    lines += ["", "u = sin(2.3 t) over 10 s as a linear table of N samples (atol = rtol / 100): each sample is",
              "a breakpoint, a restart of the integrator; error against the exact response to the table:", "",
              "| samples | rtol | CVODE steps | RHS calls | wall time [ms] | error |",
              "| ---: | ---: | ---: | ---: | ---: | ---: |"]
    lines += [f"| {r['samples']} | {r['rtol']:.0e} | {r['steps']} | {r['rhs_evals']} | {1e3 * r['seconds']:.2f} | "
              f"{r['error']:.2e} |" for r in results["cost"]]
    (OUT / "inputs.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
