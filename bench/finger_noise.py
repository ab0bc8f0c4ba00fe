"""The integration-error floor of the finger's equivalence test (tests/test_finger_equivalence.py).

The reference finger (tests/fixtures/finger_reference/) against itself with the drive force moved
by one ulp (F_EDC in scenario 1, F_FDP in FDP alone), at three tolerances: max|a - b| / max|b| of
each compared output.  Any two computations of the same equations that differ by rounding differ
by about this much, whatever the rewrite; it scales with the tolerance (integration error), not
with the rounding.  Writes bench/results/finger_noise.md.

    PYTHONPATH=. python bench/finger_noise.py [3d|planar ...]
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

import fingerbg_compiler as fb

ROOT = Path(__file__).resolve().parent.parent
REFERENCE = ROOT / "tests" / "fixtures" / "finger_reference" / "finger"
FILES = {"3d": "index_finger.bg", "planar": "index_finger_planar.bg"}
COMPARED = ("theta_MCP", "theta_PIP", "theta_DIP", "T_ES", "T_TE", "E_total")
FORCES = ("F_EDC", "F_EIP", "F_LUM", "F_DI", "F_PI", "F_FDP", "F_FDS")
RUNS = {"scenario1": ({"F_EDC": 4.0, "F_EIP": 3.0, "t_ramp": 0.2}, "F_EDC"),
        "FDP_alone": ({"F_FDP": 10.0, "t_ramp": 0.2}, "F_FDP")}
TOLERANCES = ((1e-10, 1e-12), (1e-11, 1e-13), (1e-12, 1e-14))


def deviations(model, params, force, rtol, atol):
    def run(p):
        return model.simulate(t_end=0.6, dt=0.002, params={**{f: 0.0 for f in FORCES}, **p}, rtol=rtol, atol=atol,
                              max_steps=2_000_000, progress=False)
    b, a = run(params), run({**params, force: float(np.nextafter(params[force], np.inf))})
    return {k: float(np.max(np.abs(a[k] - b[k])) / np.max(np.abs(b[k]))) for k in COMPARED}


def main(variants) -> None:
    rows = []
    for variant in variants:
        model = fb.compile(REFERENCE / FILES[variant])
        for rtol, atol in TOLERANCES:
            for name, (params, force) in RUNS.items():
                d = deviations(model, params, force, rtol, atol)
                rows.append(f"| {variant} | {name} | {rtol:g} / {atol:g} | " + " | ".join(f"{d[k]:.1e}" for k in COMPARED) + " |")
                print(rows[-1], flush=True)
    load = os.getloadavg()[0]
    text = ["# Integration-error floor of the finger equivalence test", "",
            "The reference finger against itself with the drive force moved by one ulp: max|a - b| / max|b| "
            f"(bench/finger_noise.py; load average {load:.1f} on {os.cpu_count()} cores).", "",
            "| variant | run | rtol / atol | " + " | ".join(COMPARED) + " |", "|---|---|---|" + "---:|" * len(COMPARED),
            *rows, ""]
    (ROOT / "bench" / "results" / "finger_noise.md").write_text("\n".join(text))


if __name__ == "__main__":
    main(sys.argv[1:] or sorted(FILES))
