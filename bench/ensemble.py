"""Many runs (issue 15's targets): the speed-up of `Model.simulate_many` on threads and on a 2-worker
Dask LocalCluster against serial `simulate()` calls, and its overhead per run.

* 64 runs of the planar finger (F_EDC over 1..8 N, 0.2 s each, rtol 1e-6, atol 1e-9): serial, threads
  (one per core) and LocalCluster(n_workers=2, processes=True, threads_per_worker=1); wall times, since
  the point is to use both cores.  The results are checked bit for bit against the serial runs.
* 4,000 runs of the mass-spring-damper (0..1 s, 11 output times): CPU time per run serial and on one
  thread of simulate_many, the difference being the ensemble's own overhead.

    .venv/bin/python bench/ensemble.py [--runs 64] [--quick]

writes bench/results/ensemble.md and .json, with the machine's load at the start and the end (the
ratios mean something on an idle machine only).
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

import fingerbg_compiler as fb

ROOT = Path(__file__).resolve().parent.parent
FINGER = ROOT / "models" / "finger" / "index_finger_planar.bg"
MSD = ROOT / "models" / "examples" / "mass_spring_damper.bg"
FINGER_RUN = dict(t_end=0.2, dt=2e-3, rtol=1e-6, atol=1e-9, max_steps=10**6)
OUT = ROOT / "bench" / "results"


def _best_wall(function, repeats: int) -> tuple[float, object]:
    best, value = np.inf, None
    for _ in range(repeats):
        start = time.perf_counter()
        value = function()
        best = min(best, time.perf_counter() - start)
    return best, value


def finger_sweep(runs: int, repeats: int) -> dict:
    model = fb.compile(FINGER)
    forces = np.linspace(1, 8, runs)

    def serial():
        return [model.simulate(params={"F_EDC": float(f)}, **FINGER_RUN) for f in forces]

    def threads():
        return model.simulate_many({"F_EDC": forces}, progress=False, **FINGER_RUN)

    t_serial, reference = _best_wall(serial, repeats)
    t_threads, ensemble = _best_wall(threads, repeats)
    same = all(np.array_equal(ensemble.result(i).states, r.states) for i, r in enumerate(reference))
    row = {"runs": runs, "serial_s": t_serial, "threads_s": t_threads, "threads_speedup": t_serial / t_threads,
           "threads_bit_identical": same}
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        return row
    with LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        model.simulate_many({"F_EDC": forces[:2]}, client=client, progress=False, **FINGER_RUN)  # ships the model
        t_dask, on_dask = _best_wall(lambda: model.simulate_many({"F_EDC": forces}, client=client, progress=False,
                                                                 **FINGER_RUN), repeats)
    row.update(dask_s=t_dask, dask_speedup=t_serial / t_dask,
               dask_bit_identical=all(np.array_equal(on_dask.result(i).states, r.states)
                                      for i, r in enumerate(reference)))
    return row


def overhead(runs: int) -> dict:
    model = fb.compile(MSD)
    ks = np.linspace(20, 60, runs)
    start = time.process_time()
    for k in ks:
        model.simulate(t_end=1.0, dt=0.1, params={"k": float(k)})
    serial = (time.process_time() - start) / runs
    start = time.process_time()
    model.simulate_many({"k": ks}, workers=1, progress=False, t_end=1.0, dt=0.1)
    many = (time.process_time() - start) / runs
    return {"runs": runs, "serial_us": serial * 1e6, "simulate_many_us": many * 1e6,
            "overhead_us": (many - serial) * 1e6}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=64)
    parser.add_argument("--quick", action="store_true", help="16 finger runs, one repeat, 1,000 msd runs")
    args = parser.parse_args()
    load_before = os.getloadavg()[0]
    finger = finger_sweep(16 if args.quick else args.runs, 1 if args.quick else 3)
    small = overhead(1000 if args.quick else 4000)
    result = {"cores": os.cpu_count(), "load_before": load_before, "load_after": os.getloadavg()[0],
              "finger": finger, "overhead": small}
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "ensemble.json").write_text(json.dumps(result, indent=2))
    lines = [f"# simulate_many (bench/ensemble.py), {result['cores']} cores, load {load_before:.2f} -> "
             f"{result['load_after']:.2f}", "",
             f"Planar finger, {finger['runs']} runs of 0.2 s (wall time, best of the repeats):", "",
             "| how | s | speed-up | bit-identical |", "|---|---:|---:|---|",
             f"| serial simulate() | {finger['serial_s']:.3f} | 1.00 | - |",
             f"| threads | {finger['threads_s']:.3f} | {finger['threads_speedup']:.2f} | "
             f"{finger['threads_bit_identical']} |"]
    if "dask_s" in finger:
        lines.append(f"| Dask LocalCluster, 2 processes | {finger['dask_s']:.3f} | {finger['dask_speedup']:.2f} | "
                     f"{finger['dask_bit_identical']} |")
    lines += ["", f"Mass-spring-damper, {small['runs']} runs (CPU time per run): serial {small['serial_us']:.1f} us, "
              f"simulate_many on one thread {small['simulate_many_us']:.1f} us: overhead "
              f"{small['overhead_us']:.1f} us per run.", ""]
    (OUT / "ensemble.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
