"""The optimised SUNDIALS (scripts/build_sundials.sh) against Debian's unoptimised package: same answers,
time per step.

Each SUNDIALS runs in its own child process (a process holds one libsundials_cvodes), with its own
model cache.  A child compiles the planar finger and the examples, runs scenario 1 on the finger
(F_EDC 4 N, F_EIP 3 N ramped over 0.2 s, t = 0..0.6 s, dt 2 ms, rtol 1e-6, atol 1e-9, KLU: as
models/finger/scenarios/scenario1_extensors.py) and each example over 0..10 s, and saves the
trajectories.  The parent compares them (largest difference relative to each series' largest
magnitude) and the finger's time per step (the best of ten simulate() calls, CPU time).

    nice .venv/bin/python bench/sundials_build.py [--optimised PREFIX] [--debian /usr]

writes bench/results/sundials_build.md and .json.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
FINGER = ROOT / "models" / "finger" / "index_finger_planar.bg"
FORCES = ("F_EDC", "F_EIP", "F_LUM", "F_DI", "F_PI", "F_FDP", "F_FDS")  # scenario_common.FORCES
SCENARIO_1 = {"F_EDC": 4.0, "F_EIP": 3.0, "t_ramp": 0.2}
REPEATS = 10  # the best of these: the machine is shared (2 cores), and the minimum is the least disturbed run


def child(out: Path) -> None:
    """Run in a process of its own, with SUNDIALS_DIR naming the SUNDIALS to use."""
    sys.path.insert(0, str(ROOT))
    import fingerbg_compiler as fb
    from fingerbg_compiler.build import sundials_prefix, sundials_version

    arrays, info = {}, {"sundials_dir": sundials_prefix(), "version": sundials_version()}
    finger = fb.compile(FINGER)
    params = {f: 0.0 for f in FORCES if f in finger.parameter_names} | SCENARIO_1
    if "drive_mtu" in finger.parameter_names:
        params["drive_mtu"] = 0.0
    runs = []
    for _ in range(REPEATS):
        cpu, wall = time.process_time(), time.perf_counter()
        r = finger.simulate(t_end=0.6, dt=0.002, params=params, rtol=1e-6, atol=1e-9, max_steps=500_000,
                            linear_solver="klu")
        runs.append((time.process_time() - cpu, time.perf_counter() - wall))
    steps = r.stats["steps"]
    info["finger"] = {"steps": steps, "cpu_s": min(c for c, _ in runs), "wall_s": min(w for _, w in runs),
                      "us_per_step": 1e6 * min(c for c, _ in runs) / steps, "runs": runs}
    arrays["finger"] = np.hstack([r.t[:, None], r.states, r.outputs])
    for path in sorted((ROOT / "models" / "examples").glob("*.bg")):
        r = fb.compile(path).simulate(t_end=10, dt=0.01, rtol=1e-8, atol=1e-10)
        arrays[path.name] = np.hstack([r.t[:, None], r.states, r.outputs])
    np.savez(out, **arrays)
    out.with_suffix(".json").write_text(json.dumps(info))


def run_child(label: str, sundials_dir: str, scratch: Path) -> tuple[dict, dict]:
    out = scratch / f"{label}.npz"
    env = dict(os.environ, SUNDIALS_DIR=sundials_dir, FINGERBG_CACHE=str(scratch / f"cache-{label}"))
    subprocess.run([sys.executable, __file__, "--child", str(out)], env=env, check=True)
    return json.loads(out.with_suffix(".json").read_text()), dict(np.load(out))


def relative_difference(a: np.ndarray, b: np.ndarray) -> float:
    """max |a - b| / max |a| per column, the largest over the columns (inf if the shapes differ)."""
    if a.shape != b.shape:
        return float("inf")
    scale = np.maximum(np.max(np.abs(a), axis=0), 1e-300)
    return float(np.max(np.max(np.abs(a - b), axis=0) / scale))


def main(argv=None) -> None:
    sys.path.insert(0, str(ROOT))
    from fingerbg_compiler.build import optimised_sundials_prefix

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--optimised", default=str(optimised_sundials_prefix()), help="the optimised prefix")
    p.add_argument("--debian", default="/usr", help="Debian's SUNDIALS prefix (default /usr)")
    args = p.parse_args(argv)
    if args.child:
        return child(args.child)
    scratch = Path(tempfile.mkdtemp(prefix="fingerbg-sundials-bench-"))
    opt_info, opt = run_child("optimised", args.optimised, scratch)
    deb_info, deb = run_child("debian", args.debian, scratch)
    differences = {name: relative_difference(deb[name], opt[name]) for name in deb}
    identical = [name for name in deb if deb[name].shape == opt[name].shape and np.array_equal(deb[name], opt[name])]
    ratio = deb_info["finger"]["us_per_step"] / opt_info["finger"]["us_per_step"]
    result = {"date": time.strftime("%Y-%m-%d %H:%M"), "optimised": opt_info, "debian": deb_info,
              "speedup_per_step": ratio, "max_relative_difference": differences, "bit_identical": identical}
    results = ROOT / "bench" / "results"
    results.mkdir(exist_ok=True)
    (results / "sundials_build.json").write_text(json.dumps(result, indent=1))
    lines = [f"# Optimised SUNDIALS against Debian's ({result['date']})", "",
             "`nice .venv/bin/python bench/sundials_build.py` (bench/sundials_build.py's docstring says what runs).", "",
             "| SUNDIALS | prefix | steps | CPU s (best of 10) | us per step |", "|---|---|---:|---:|---:|"]
    for label, info in (("optimised", opt_info), ("Debian", deb_info)):
        f = info["finger"]
        lines.append(f"| {label} {info['version']} | `{info['sundials_dir']}` | {f['steps']} | {f['cpu_s']:.4f} | "
                     f"{f['us_per_step']:.1f} |")
    lines += ["", f"Planar finger, scenario 1, 0.6 s: **{ratio:.2f}x** less CPU time per step with the optimised build.",
              "", "| model | bit-identical | max relative difference |", "|---|---|---:|"]
    for name, diff in differences.items():
        lines.append(f"| {name} | {'yes' if name in identical else 'no'} | {diff:.3g} |")
    (results / "sundials_build.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
