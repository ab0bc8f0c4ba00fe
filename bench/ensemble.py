"""Many runs (issue 15's targets): the speed-up of `Model.simulate_many` on threads and on a 2-worker
Dask LocalCluster against serial `simulate()` calls, and its overhead per run.

* 64 runs of the planar finger (F_EDC over 1..8 N, 0.2 s each, rtol 1e-6, atol 1e-9): serial, threads
  (one per core) and LocalCluster(n_workers=2, processes=True, threads_per_worker=1), timed in turn in
  each repeat; wall times, since the point is to use both cores, and the CPU time each took (of the
  workers too), which says how much of a shortfall is the ensemble's own work and how much the
  machine's other load.  The results are checked bit for bit against the serial runs.
* 4,000 runs of the mass-spring-damper (0..1 s, 11 output times): CPU time per run serial and on one
  thread of simulate_many, the difference being the ensemble's own overhead.

    .venv/bin/python bench/ensemble.py [--runs 64] [--quick]

writes bench/results/ensemble.md and .json, with `uptime` at the start and the end (the wall-time
ratios mean something on an idle machine only).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import time
from pathlib import Path

import numpy as np

import fingerbg_compiler as fb

ROOT = Path(__file__).resolve().parent.parent
FINGER = ROOT / "models" / "finger" / "index_finger_planar.bg"
MSD = ROOT / "models" / "examples" / "mass_spring_damper.bg"
FINGER_RUN = dict(t_end=0.2, dt=2e-3, rtol=1e-6, atol=1e-9, max_steps=10**6)
OUT = ROOT / "bench" / "results"


def _cpu() -> float:
    """CPU seconds of this process so far (user and system, all its threads)."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _timed(function, worker_cpu=None) -> tuple[float, float, float, object]:
    """(wall s, CPU s of this process, CPU s of the Dask workers, value) of one call."""
    before = worker_cpu() if worker_cpu else 0.0
    cpu, start = _cpu(), time.perf_counter()
    value = function()
    wall, cpu = time.perf_counter() - start, _cpu() - cpu
    return wall, cpu, (worker_cpu() - before) if worker_cpu else 0.0, value


def finger_sweep(runs: int, repeats: int) -> dict:
    """Serial, threads and Dask timed in turn in each repeat (side by side: the machine's load
    changes between repeats, not within one), the best wall time of each kept."""
    model = fb.compile(FINGER)
    forces = np.linspace(1, 8, runs)
    cases = {"serial": lambda: [model.simulate(params={"F_EDC": float(f)}, **FINGER_RUN) for f in forces],
             "threads": lambda: model.simulate_many({"F_EDC": forces}, progress=False, **FINGER_RUN)}
    cluster = client = worker_cpu = None
    row = {"runs": runs}
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        LocalCluster = None
    if LocalCluster is not None:
        start = time.perf_counter()
        cluster = LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None)
        client = Client(cluster)
        client.wait_for_workers(2)
        row["cluster_start_s"] = time.perf_counter() - start  # (not in the timings below)
        start = time.perf_counter()
        model.simulate_many({"F_EDC": forces[:2]}, client=client, progress=False, **FINGER_RUN)  # ships the model
        row["first_call_s"] = time.perf_counter() - start  # (the workers import the package and load the model)
        cases["dask"] = lambda: model.simulate_many({"F_EDC": forces}, client=client, progress=False, **FINGER_RUN)
        worker_cpu = lambda: sum(client.run(_cpu).values())  # noqa: E731
    best: dict = {}
    try:
        for _ in range(repeats):
            for name, function in cases.items():
                timing = _timed(function, worker_cpu if name == "dask" else None)
                if name not in best or timing[0] < best[name][0]:
                    best[name] = timing
    finally:
        if client is not None:
            client.close()
            cluster.close()
    reference = best["serial"][3]
    for name, (wall, cpu, workers, value) in best.items():
        row[f"{name}_s"], row[f"{name}_cpu_s"] = wall, cpu + workers
        if name != "serial":
            row[f"{name}_speedup"] = best["serial"][0] / wall
            row[f"{name}_bit_identical"] = all(np.array_equal(value.result(i).states, r.states)
                                               for i, r in enumerate(reference))
            # What two idle cores could give at most with this much CPU time: the serial CPU time
            # over half the CPU time of the run (this process, and for Dask also its two workers).
            row[f"{name}_cpu_bound"] = 2 * best["serial"][1] / (cpu + workers)
        if name == "dask":
            row["dask_client_cpu_s"], row["dask_workers_cpu_s"] = cpu, workers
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


def _uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "load average: " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=64)
    parser.add_argument("--quick", action="store_true", help="16 finger runs, one repeat, 1,000 msd runs")
    args = parser.parse_args()
    uptime_before = _uptime()
    finger = finger_sweep(16 if args.quick else args.runs, 1 if args.quick else 3)
    small = overhead(1000 if args.quick else 4000)
    result = {"cores": os.cpu_count(), "uptime_before": uptime_before, "uptime_after": _uptime(),
              "finger": finger, "overhead": small}
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "ensemble.json").write_text(json.dumps(result, indent=2))
    lines = [f"# simulate_many (bench/ensemble.py), {result['cores']} cores", "",
             f"uptime before: {uptime_before}  ", f"uptime after: {result['uptime_after']}", "",
             f"Planar finger, {finger['runs']} runs of 0.2 s: wall time (best of the repeats, the three timed in turn "
             "in each), CPU time (this process, and for Dask its two worker processes too), and the speed-up those CPU "
             "seconds allow on two idle cores (2 x serial CPU / CPU): an upper bound, not a measurement:", "",
             "| how | wall s | speed-up | CPU s | bound on 2 idle cores | bit-identical |",
             "|---|---:|---:|---:|---:|---|",
             f"| serial simulate() | {finger['serial_s']:.3f} | 1.00 | {finger['serial_cpu_s']:.3f} | - | - |"]
    for name, label in (("threads", "threads (one per core)"), ("dask", "Dask LocalCluster, 2 processes")):
        if f"{name}_s" in finger:
            lines.append(f"| {label} | {finger[f'{name}_s']:.3f} | {finger[f'{name}_speedup']:.2f} | "
                         f"{finger[f'{name}_cpu_s']:.3f} | {finger[f'{name}_cpu_bound']:.2f} | "
                         f"{finger[f'{name}_bit_identical']} |")
    if "dask_s" in finger:
        lines += ["", f"Dask: CPU {finger['dask_client_cpu_s']:.3f} s in this process (client and scheduler), "
                  f"{finger['dask_workers_cpu_s']:.3f} s in the workers; starting the cluster took "
                  f"{finger['cluster_start_s']:.2f} s and the first call (the workers import the package and load "
                  f"the model) {finger['first_call_s']:.2f} s, neither counted above."]
    lines += ["", f"Mass-spring-damper, {small['runs']} runs (CPU time per run): serial {small['serial_us']:.1f} us, "
              f"simulate_many on one thread {small['simulate_many_us']:.1f} us: overhead "
              f"{small['overhead_us']:.1f} us per run.", ""]
    (OUT / "ensemble.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
