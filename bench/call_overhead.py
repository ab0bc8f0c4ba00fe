"""The cost of one short `simulate()` call (issue 14, item 6), before and after, side by side.

A short run (the mass-spring-damper over 1 ms: 9 CVODE steps) is mostly the cost of the call
itself: Python's argument checks, making the SUNDIALS objects, building the result.  This script
times such calls on several source trees in one run: this one ("after") and one or more "before"
trees extracted with `git archive` (default: the commit before the one that introduced the
runtime's workspace, fbg_workspace_new; `--before REV REV ...` for others).  Each tree runs in a
worker process of its own, with its own cache folder, and the workers take turns round by round,
so that all see the same machine load.  Per case it reports the median over the rounds of each
round's median time per call, as thread CPU time (less disturbed by other processes on a loaded
machine than wall time) and wall time.

It also checks that the trees give bit-identical results: every example model, with the dense and
the KLU solver, states and outputs compared as bytes (runs through one Model, so that "after"
reuses its workspace between them).

    PYTHONPATH=. .venv/bin/python bench/call_overhead.py [--before REV ...] [--rounds 15] [--calls 400]

writes bench/results/call_overhead.md and .json, with the machine's load at the start and the end.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "results"
MSD = "models/examples/mass_spring_damper.bg"
SWITCHING = "models/examples/sliding_on_surface.bg"

# name -> (model file, simulate() keyword arguments, given as text so that the worker evaluates none)
CASES = {
    "msd, t_eval=[0, 1e-3] (auto: dense)": (MSD, {"t_eval": [0.0, 1e-3]}),
    "msd, t_eval=[0, 1e-3], klu": (MSD, {"t_eval": [0.0, 1e-3], "linear_solver": "klu"}),
    "msd, t_eval=[0] (no step)": (MSD, {"t_eval": [0.0]}),
    "msd, t_end=1 (101 rows)": (MSD, {"t_end": 1.0}),
    "msd, t_eval=[0, 1e-3], params given": (MSD, {"t_eval": [0.0, 1e-3], "params": {"k": 41.0}}),
    "switching example, t_end=0.1": (SWITCHING, {"t_end": 0.1}),
}


# ---------------------------------------------------------------------------------------------- worker


def worker(calls: int) -> None:
    """Answer each line on stdin: "round" -> the median seconds per call of every case (one JSON
    line), "digest" -> the digests of the examples' results."""
    import warnings

    import fingerbg_compiler as fb

    warnings.simplefilter("ignore")  # (the examples' invariant warnings, at loose tolerances)
    models = {path: fb.compile(ROOT_OF_TREE / path) for path, _ in CASES.values()}
    for path, kwargs in CASES.values():
        for _ in range(50):
            models[path].simulate(**kwargs)  # warm: this thread's workspace made, caches filled
    for line in sys.stdin:
        if line.strip() == "round":
            print(json.dumps({name: one_case(models[path], kwargs, calls) for name, (path, kwargs) in CASES.items()}),
                  flush=True)
        elif line.strip() == "digest":
            print(json.dumps(digests(fb)), flush=True)


def one_case(model, kwargs: dict, calls: int) -> dict:
    cpu, wall = [], []
    for _ in range(calls):
        c, w = time.thread_time(), time.perf_counter()
        model.simulate(**kwargs)
        wall.append(time.perf_counter() - w)
        cpu.append(time.thread_time() - c)
    return {"cpu": statistics.median(cpu), "wall": statistics.median(wall)}


def digests(fb) -> dict:
    """sha256 of the states and outputs of every example, dense and KLU, run one after the other on
    one Model with different settings in between."""
    out = {}
    for path in sorted((ROOT_OF_TREE / "models" / "examples").glob("*.bg")):
        model = fb.compile(path)
        for solver in ("dense", "klu"):
            for kwargs in ({"t_end": 1.0}, {"t_end": 1.0, "rtol": 1e-9, "atol": 1e-12, "max_order": 3},
                           {"t_end": 1.0, "h_max": 0.01}, {"t_end": 1.0}):
                try:
                    r = model.simulate(linear_solver=solver, max_steps=100000, progress=False, **kwargs)
                    text = r.states.tobytes() + r.outputs.tobytes() + repr(r.stats["steps"]).encode()
                except Exception as exc:  # noqa: BLE001 (a failure is a result to compare too)
                    text = f"{type(exc).__name__}: {exc}".encode()
                key = f"{path.name} {solver} {sorted(kwargs.items())}"
                out[key] = hashlib.sha256(text).hexdigest()[:16]
    return out


# ---------------------------------------------------------------------------------------------- driver


def before_revision() -> str:
    first = subprocess.run(["git", "log", "--format=%H", "--reverse", "-S", "fbg_workspace_new", "--",
                            "csrc/fbg_runtime.h"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    if not first:
        raise SystemExit("no commit introduces fbg_workspace_new: give --before REV")
    return first[0] + "^"


def extract(revision: str, folder: Path) -> str:
    archive = subprocess.run(["git", "archive", revision], cwd=ROOT, capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive, check=True)
    return subprocess.run(["git", "rev-parse", "--short", revision], cwd=ROOT, capture_output=True, text=True,
                          check=True).stdout.strip()


def start_worker(tree: Path, cache: Path, calls: int) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(tree), FINGERBG_CACHE=str(cache))
    return subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--worker", str(tree), "--calls", str(calls)],
                            env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)


def ask(process: subprocess.Popen, what: str) -> dict:
    process.stdin.write(what + "\n")
    process.stdin.flush()
    line = process.stdout.readline()
    if not line:
        raise SystemExit(f"a worker stopped (exit {process.wait()})")
    return json.loads(line)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", nargs="+", help="the revisions to compare with (default: before fbg_workspace_new)")
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--calls", type=int, default=400, help="calls per case and round")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        global ROOT_OF_TREE
        ROOT_OF_TREE = Path(args.worker)
        worker(args.calls)
        return
    load_start = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="fbg-call-overhead-") as tmp:
        workers = {}
        for k, given in enumerate(args.before or [before_revision()]):
            tree = Path(tmp) / f"before-{k}"
            tree.mkdir()
            revision = extract(given, tree)
            workers[revision] = start_worker(tree, Path(tmp) / f"cache-before-{k}", args.calls)
        workers["after"] = start_worker(ROOT, Path(tmp) / "cache-after", args.calls)
        try:
            same = {name: ask(w, "digest") for name, w in workers.items()}
            rounds = {name: [] for name in workers}
            for _ in range(args.rounds):
                for name, w in workers.items():
                    rounds[name].append(ask(w, "round"))
        finally:
            for w in workers.values():
                w.stdin.close()
                w.wait()
    befores = [name for name in workers if name != "after"]
    rows = []
    for case in CASES:
        row = {"case": case}
        for name in workers:
            for clock in ("cpu", "wall"):
                row[f"{name}_{clock}_us"] = statistics.median(r[case][clock] for r in rounds[name]) * 1e6
        for name in befores:
            row[f"speedup_cpu_{name}"] = row[f"{name}_cpu_us"] / row["after_cpu_us"]
        rows.append(row)
    # per before-tree, the runs both trees have (an example added since is not in the older tree)
    compared = {name: sorted(set(same["after"]) & set(same[name])) for name in befores}
    differing = {name: [k for k in compared[name] if same["after"][k] != same[name][k]] for name in befores}
    data = {"before": befores, "rounds": args.rounds, "calls": args.calls, "load_start": load_start,
            "load_end": os.getloadavg(), "rows": rows, "runs": len(same["after"]),
            "runs_compared": {name: len(keys) for name, keys in compared.items()}, "differing": differing}
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "call_overhead.json").write_text(json.dumps(data, indent=1))
    (OUT / "call_overhead.md").write_text(markdown(data))
    print(markdown(data))


def markdown(d: dict) -> str:
    befores = d["before"]
    lines = ["# The cost of one short simulate() call", "",
             f"Before: {', '.join(befores)}; after: this tree.  {d['rounds']} rounds of {d['calls']} calls per case, "
             "the trees taking turns; the median over the rounds of each round's median, in µs per call.  "
             f"Load average (1, 5, 15 min) at the start {', '.join(f'{v:.2f}' for v in d['load_start'])}, at the "
             f"end {', '.join(f'{v:.2f}' for v in d['load_end'])} (2 cores).", "",
             "| case | " + " | ".join(f"{b} CPU" for b in befores) + " | after CPU | "
             + " | ".join(f"{b} wall" for b in befores) + " | after wall | "
             + " | ".join(f"speed-up (CPU) on {b}" for b in befores) + " |",
             "|---|" + "---:|" * (3 * len(befores) + 2)]
    for r in d["rows"]:
        cells = ([f"{r[f'{b}_cpu_us']:.1f}" for b in befores] + [f"{r['after_cpu_us']:.1f}"]
                 + [f"{r[f'{b}_wall_us']:.1f}" for b in befores] + [f"{r['after_wall_us']:.1f}"]
                 + [f"{r[f'speedup_cpu_{b}']:.2f}x" for b in befores])
        lines.append(f"| {r['case']} | " + " | ".join(cells) + " |")
    lines += ["", f"Results compared bit for bit, of {d['runs']} runs (every example, dense and KLU, four settings "
              "one after the other on one Model), those the before-tree has too: "
              + "; ".join(f"{b}: {d['runs_compared'][b]}, "
                          + ("all identical" if not d["differing"][b]
                             else f"{len(d['differing'][b])} differ: {', '.join(d['differing'][b])}")
                          for b in befores) + ".",
              "", "Command: `PYTHONPATH=. .venv/bin/python bench/call_overhead.py"
              + (f" --before {' '.join(befores)}`" if befores else "`"), ""]
    return "\n".join(lines)


ROOT_OF_TREE = ROOT

if __name__ == "__main__":
    main()
