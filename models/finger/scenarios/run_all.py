"""Run the six finger scenarios in one process (the model is compiled once) and print their runtimes.

    python models/finger/scenarios/run_all.py [--variant planar|3d] [--out DIR] [other common options]

Options are passed to every scenario (only the common ones: --variant, --t-end, --dt, --out, --rtol,
--atol); give --t-end only if one value suits all scenarios.
"""
from __future__ import annotations

import importlib
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import scenario_common as sc  # noqa: E402

SCENARIOS = ("scenario1_extensors", "scenario2_flexion_order", "scenario3_ratio_sweep",
             "scenario4_hook_friction", "scenario5_band_shift", "scenario6_split")


def main(argv=None) -> dict:
    argv = list(sys.argv[1:] if argv is None else argv)
    times = {}
    for name in SCENARIOS:
        sc.log(f"\n=== {name} ===")
        t0 = time.perf_counter()
        importlib.import_module(name).main(argv)
        times[name] = time.perf_counter() - t0
    sc.log("\nruntimes (the first includes compiling the model):")
    for name, t in times.items():
        sc.log(f"  {name:28s} {t:6.1f} s")
    return times


if __name__ == "__main__":
    main()
