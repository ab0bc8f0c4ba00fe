"""Many runs (issue 15's targets): the speed-up of `Model.simulate_many` on threads and on a 2-worker
Dask LocalCluster against serial `simulate()` calls, and its overhead per run.

* 64 runs of the planar finger (F_EDC over 1..8 N, 0.2 s each, rtol 1e-6, atol 1e-9): serial, threads
  (one per core) and LocalCluster(n_workers=2, processes=True, threads_per_worker=1), timed in turn in
  each repeat; wall times, since the point is to use both cores, and the CPU time each took (of the
  workers too), which says how much of a shortfall is the ensemble's own work and how much the
  machine's other load.  The results are checked bit for bit against the serial runs.  The cluster
  is started with fb.DASK_SETTINGS (--dask-defaults: Dask's own).  For the Dask call: the CPU of the
  workers' task threads, of their own threads and of the nannies (per thread, /proc), the task
  stream's timeline per worker (first batch, gaps, idle at the end, busy fraction), and from these
  the wall time two idle cores would take, which a loaded machine cannot measure.
* 4,000 runs of the mass-spring-damper (0..1 s, 11 output times): CPU time per run serial and on one
  thread of simulate_many, the difference being the ensemble's own overhead.

    .venv/bin/python bench/ensemble.py [--runs 64] [--quick] [--dask-defaults]

writes bench/results/ensemble.md and .json, with `uptime` at the start and the end (the wall-time
ratios mean something on an idle machine only).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import threading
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


def _thread_cpu() -> dict:
    """{thread name: CPU seconds so far} of this process's threads (Linux /proc; elsewhere the
    process as one)."""
    task = Path("/proc/self/task")
    if not task.is_dir():
        return {"process": _cpu()}
    names = {t.native_id: t.name for t in threading.enumerate()}
    tick, out = os.sysconf("SC_CLK_TCK"), {}
    for entry in task.iterdir():
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:  # (a thread that ended meanwhile)
            continue
        name = names.get(int(entry.name), f"thread {entry.name}")
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def _timed(function, threads=None) -> tuple[float, float, object]:
    """(wall s, CPU s, value) of one call: the CPU of this process, less that of its threads
    which `threads` rejects (by name) and which live on (a thread pool's threads end before
    their CPU can be read, the cluster's stay)."""
    before, cpu, start = _thread_cpu() if threads else {}, _cpu(), time.perf_counter()
    value = function()
    wall, cpu = time.perf_counter() - start, _cpu() - cpu
    after = _thread_cpu() if threads else {}
    others = sum(after[k] - before[k] for k in after.keys() & before.keys() if not threads(k))
    return wall, cpu - others, value


# The threads of this process that serial and thread-pool runs use: the scheduler of the
# LocalCluster lives here too, and its event loop (about 0.06 CPU s a second) is not theirs.
SERIAL_THREADS = {"serial": lambda name: name == "MainThread",
                  "threads": lambda name: name == "MainThread" or name.startswith("fingerbg")}


def _task_thread(name: str) -> bool:
    return "Dask-Default-Threads" in name  # (the worker's executor: where the batches run)


def _pause(seconds: float) -> int:
    time.sleep(seconds)  # (a task that holds a task thread without CPU, as the GIL-free C call does)
    return 0


class DaskProbe:
    """One simulate_many(client=...) call timed with what the cluster did meanwhile: the CPU of
    each worker's task threads and of its own threads (event loop: heartbeats, profiler, monitors),
    of the nannies and of this process (client and scheduler), and the task stream (when each
    batch ran on which worker).  Before each call, the same CPU over a second of tasks that only
    sleep: what the cluster spends by the clock, not by the work."""

    def __init__(self, client) -> None:
        self.client = client
        client.get_task_stream(start=time.time())  # (starts the scheduler's recording)

    def _snapshot(self) -> tuple:
        return _cpu(), self.client.run(_thread_cpu), self.client.run(_thread_cpu, nanny=True)

    @staticmethod
    def _spent(before: tuple, after: tuple) -> dict:
        (cpu0, workers0, nannies0), (cpu1, workers1, nannies1) = before, after
        per = {w: {k: v - workers0[w].get(k, 0.0) for k, v in d.items()} for w, d in workers1.items()}
        return {"client_cpu_s": cpu1 - cpu0,
                "task_cpu_s": {w: sum(v for k, v in d.items() if _task_thread(k)) for w, d in per.items()},
                "worker_own_cpu_s": sum(v for d in per.values() for k, v in d.items() if not _task_thread(k)),
                "nanny_cpu_s": sum(sum(d.values()) - sum(nannies0.get(n, {}).values()) for n, d in nannies1.items())}

    def clock_rate(self, seconds: float = 1.0) -> float:
        """CPU s a second that the client, scheduler, workers' own threads and nannies take while
        every task thread runs a task that does nothing."""
        before, start = self._snapshot(), time.perf_counter()
        self.client.gather([self.client.submit(_pause, seconds, pure=False, workers=[w])
                            for w in self.client.scheduler_info()["workers"]])
        spent, wall = self._spent(before, self._snapshot()), time.perf_counter() - start
        return (spent["client_cpu_s"] + spent["worker_own_cpu_s"] + spent["nanny_cpu_s"]) / wall

    def __call__(self, function) -> tuple[float, float, object, dict]:
        rate = self.clock_rate()
        before = self._snapshot()
        began = time.time()
        wall, _, value = _timed(function)
        figures = self._spent(before, self._snapshot())
        figures["clock_cpu_per_s"] = rate
        figures.update(_timeline(self.client.get_task_stream(start=began - 1), began, began + wall))
        cpu = figures["client_cpu_s"] + sum(figures["task_cpu_s"].values()) + figures["worker_own_cpu_s"]
        return wall, cpu, value, figures


def _timeline(stream: list, began: float, ended: float) -> dict:
    """Per worker, from the task stream of one call: when its first batch started, the gaps between
    its batches, when its last ended, and the fraction of the call it computed."""
    computes: dict = {}
    for task in stream:
        for part in task.get("startstops", ()):
            if part["action"] == "compute" and part["start"] >= began - 1e-3:
                computes.setdefault(task["worker"], []).append((part["start"], part["stop"]))
    rows = {}
    for worker, spans in computes.items():
        spans.sort()
        rows[worker] = {"batches": len(spans), "first_start_s": spans[0][0] - began,
                        "gaps_s": sum(b[0] - a[1] for a, b in zip(spans, spans[1:])),
                        "idle_at_end_s": ended - spans[-1][1],
                        "busy": sum(b - a for a, b in spans) / (ended - began)}
    return {"timeline": rows}


def finger_sweep(runs: int, repeats: int, dask_defaults: bool) -> dict:
    """Serial, threads and Dask timed in turn in each repeat (side by side: the machine's load
    changes between repeats, not within one), the best wall time of each kept.  The cluster is
    started with fb.DASK_SETTINGS unless `dask_defaults`."""
    model = fb.compile(FINGER)
    forces = np.linspace(1, 8, runs)
    cases = {"serial": lambda: [model.simulate(params={"F_EDC": float(f)}, **FINGER_RUN) for f in forces],
             "threads": lambda: model.simulate_many({"F_EDC": forces}, progress=False, **FINGER_RUN)}
    cluster = client = probe = None
    row = {"runs": runs, "dask_settings": "Dask's defaults" if dask_defaults else "fb.DASK_SETTINGS"}
    try:
        import dask
        from dask.distributed import Client, LocalCluster
    except ImportError:
        LocalCluster = None
    if LocalCluster is not None:
        start = time.perf_counter()
        with dask.config.set({} if dask_defaults else fb.DASK_SETTINGS):
            cluster = LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None)
        client = Client(cluster)
        client.wait_for_workers(2)
        row["cluster_start_s"] = time.perf_counter() - start  # (not in the timings below)
        start = time.perf_counter()
        model.simulate_many({"F_EDC": forces[:2]}, client=client, progress=False, **FINGER_RUN)  # ships the model
        row["first_call_s"] = time.perf_counter() - start  # (the workers import the package and load the model)
        cases["dask"] = lambda: model.simulate_many({"F_EDC": forces}, client=client, progress=False, **FINGER_RUN)
        probe = DaskProbe(client)
    best: dict = {}
    try:
        for _ in range(repeats):
            for name, function in cases.items():
                timing = probe(function) if name == "dask" else _timed(function, SERIAL_THREADS[name]) + ({},)
                if name not in best or timing[0] < best[name][0]:
                    best[name] = timing
    finally:
        if client is not None:
            client.close()
            cluster.close()
    reference = best["serial"][2]
    for name, (wall, cpu, value, figures) in best.items():
        row[f"{name}_s"], row[f"{name}_cpu_s"] = wall, cpu
        if name != "serial":
            row[f"{name}_speedup"] = best["serial"][0] / wall
            row[f"{name}_bit_identical"] = all(np.array_equal(value.result(i).states, r.states)
                                               for i, r in enumerate(reference))
            # What two idle cores could give at most with this much CPU time: the serial CPU time
            # over half the CPU time of the run (this process, and for Dask also its two workers).
            row[f"{name}_cpu_bound"] = 2 * best["serial"][1] / cpu
        if name == "dask":
            row["dask"] = figures
            row["dask"]["predicted_idle"] = _idle_prediction(figures, best["serial"][1], wall)
    return row


def _idle_prediction(figures: dict, serial_cpu: float, wall: float) -> dict:
    """The wall time T two idle cores would take.  Each worker's task CPU (its batches, with the
    balance the feeding gave) shares its core with half of what everything else takes: the
    cluster's clock-driven CPU (profiler, heartbeats, monitors; `clock_cpu_per_s`, measured on idle
    tasks) over T, and the rest, which the work caused (sending batches, results).  Without waits,
    T = busiest + (rate T + work) / 2.  With them, a worker computes only its busy fraction of the
    call (the timeline's, taken to hold on an idle machine too, which is pessimistic: load
    stretches the message latencies): T = max over workers of (task + work / 2) / (busy - rate / 2).
    A loaded machine stretches this call's wall time and so its clock-driven CPU, which is why that
    part is taken as a rate."""
    others = figures["client_cpu_s"] + figures["worker_own_cpu_s"] + figures["nanny_cpu_s"]
    rate = figures["clock_cpu_per_s"]
    work = max(0.0, others - rate * wall)
    tasks = figures["task_cpu_s"]
    busiest = max(tasks.values())
    no_waits = (busiest + work / 2) / (1 - rate / 2) if rate < 2 else math.inf
    busy = {w: t["busy"] for w, t in figures["timeline"].items()}
    waits = max(((tasks[w] + work / 2) / (busy[w] - rate / 2) if busy.get(w, 0) > rate / 2 else math.inf)
                for w in tasks)
    return {"wall_s": no_waits, "speedup": serial_cpu / no_waits, "with_waits_wall_s": waits,
            "with_waits_speedup": serial_cpu / waits, "balance": busiest / (sum(tasks.values()) / len(tasks)),
            "clock_cpu_per_s": rate, "work_cpu_s": work, "task_cpu_over_serial": sum(tasks.values()) / serial_cpu}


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


def _dask_lines(finger: dict) -> list[str]:
    """The Dask call of the best repeat: where its CPU went and its timeline."""
    d, runs = finger["dask"], finger["runs"]
    p, tasks = d["predicted_idle"], sum(d["task_cpu_s"].values())
    lines = [f"Dask ({finger['dask_settings']}), the best repeat: CPU {tasks:.3f} s in the workers' task threads "
             f"({tasks / runs * 1e3:.1f} ms a run against {finger['serial_cpu_s'] / runs * 1e3:.1f} ms serial; "
             + ", ".join(f"{v:.3f}" for v in d["task_cpu_s"].values()) + " s per worker), "
             f"{d['worker_own_cpu_s']:.3f} s in the workers' own threads (event loop, heartbeats, profiler, monitors), "
             f"{d['nanny_cpu_s']:.3f} s in the nannies and {d['client_cpu_s']:.3f} s in this process (client and "
             f"scheduler). Starting the cluster took {finger['cluster_start_s']:.2f} s and the first call (the "
             f"workers import the package and load the model) {finger['first_call_s']:.2f} s, neither counted.", "",
             "Timeline (task stream; wall times, which a loaded machine stretches):", "",
             "| worker | batches | first batch starts s | gaps between batches s | idle at the end s | busy |",
             "|---|---:|---:|---:|---:|---:|"]
    for worker, t in sorted(d["timeline"].items()):
        lines.append(f"| {worker} | {t['batches']} | {t['first_start_s']:.3f} | {t['gaps_s']:.3f} | "
                     f"{t['idle_at_end_s']:.3f} | {t['busy']:.1%} |")
    batches = sum(t["batches"] for t in d["timeline"].values())
    gaps = sum(t["gaps_s"] for t in d["timeline"].values())
    between = batches - len(d["timeline"])
    lines += ["", f"Per batch: {gaps / between * 1e3 if between else 0:.1f} ms between the end of one and the start of "
              f"the next on a worker ({batches} batches).", "",
              f"Predicted on 2 idle cores (the busiest worker's task CPU, and half of the cluster's other CPU: "
              f"{p['clock_cpu_per_s']:.3f} CPU s a second by the clock, measured on tasks that sleep, and "
              f"{p['work_cpu_s']:.3f} s for this call's work): without waits {p['wall_s']:.3f} s, a speed-up of "
              f"{p['speedup']:.2f} over the serial CPU time; with each worker busy only the fraction of the call "
              f"the timeline shows {p['with_waits_wall_s']:.3f} s, {p['with_waits_speedup']:.2f}. The busiest "
              f"worker's task CPU is {p['balance']:.3f} x the mean, and the task threads took "
              f"{p['task_cpu_over_serial']:.3f} x the serial CPU."]
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=64)
    parser.add_argument("--quick", action="store_true", help="16 finger runs, one repeat, 1,000 msd runs")
    parser.add_argument("--dask-defaults", action="store_true",
                        help="start the LocalCluster with Dask's defaults instead of fb.DASK_SETTINGS")
    args = parser.parse_args()
    uptime_before = _uptime()
    finger = finger_sweep(16 if args.quick else args.runs, 1 if args.quick else 3, args.dask_defaults)
    small = overhead(1000 if args.quick else 4000)
    result = {"cores": os.cpu_count(), "uptime_before": uptime_before, "uptime_after": _uptime(),
              "finger": finger, "overhead": small}
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "ensemble.json").write_text(json.dumps(result, indent=2))
    lines = [f"# simulate_many (bench/ensemble.py), {result['cores']} cores", "",
             f"uptime before: {uptime_before}  ", f"uptime after: {result['uptime_after']}", "",
             f"Planar finger, {finger['runs']} runs of 0.2 s: wall time (best of the repeats, the three timed in turn "
             "in each), CPU time (serial: the calling thread; threads: it and the pool's; Dask: this process, client "
             "and scheduler, and the two worker processes, not the nannies), and the speed-up those CPU "
             "seconds allow on two idle cores (2 x serial CPU / CPU): an upper bound, not a measurement:", "",
             "| how | wall s | speed-up | CPU s | bound on 2 idle cores | bit-identical |",
             "|---|---:|---:|---:|---:|---|",
             f"| serial simulate() | {finger['serial_s']:.3f} | 1.00 | {finger['serial_cpu_s']:.3f} | - | - |"]
    for name, label in (("threads", "threads (one per core)"),
                        ("dask", f"Dask LocalCluster, 2 processes, {finger['dask_settings']}")):
        if f"{name}_s" in finger:
            lines.append(f"| {label} | {finger[f'{name}_s']:.3f} | {finger[f'{name}_speedup']:.2f} | "
                         f"{finger[f'{name}_cpu_s']:.3f} | {finger[f'{name}_cpu_bound']:.2f} | "
                         f"{finger[f'{name}_bit_identical']} |")
    if "dask_s" in finger:
        lines += [""] + _dask_lines(finger)
    lines += ["", f"Mass-spring-damper, {small['runs']} runs (CPU time per run): serial {small['serial_us']:.1f} us, "
              f"simulate_many on one thread {small['simulate_many_us']:.1f} us: overhead "
              f"{small['overhead_us']:.1f} us per run.", ""]
    (OUT / "ensemble.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
