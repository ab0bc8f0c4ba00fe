"""What the finger scenarios share: arguments, compiling and running the finger model, CSV, plots.

Every scenario script (`scenarioN_<name>.py` next to this file) is run as

    python models/finger/scenarios/scenarioN_<name>.py [--variant planar|3d] [--t-end T] [--out DIR]

and writes `DIR/scenarioN_*.csv` and `DIR/scenarioN_*.png` (DIR defaults to `results/` at the
repository root).  The model is `models/finger/index_finger.bg` (`--variant 3d`, the default) or
`models/finger/index_finger_planar.bg` (`--variant planar`); if the 3-D file is missing the planar
one is used, with a message.  `--model FILE` / `--topology FILE` run another model file with the
same interface (only for development and tests; by default the real finger model is always used).

Interface of the finger model relied on (both variants): parameters F_EDC, F_EIP, F_LUM, F_DI,
F_PI, F_FDP, F_FDS (N), t_ramp (s), drive_mtu, mu_hook, mu_bone; outputs theta_MCP, theta_PIP,
theta_DIP (rad, + = flexion; abd_MCP in 3-D), tensions T_*, hooks hook_<name>_x/_y(/_z), floating
nodes node_<name>_x/_y(/_z), joint centres and tip MCP_, PIP_, DIP_, tip_ x/y(/z), E_total, W_diss,
W_in.  Tensions, hooks and nodes are discovered from the output names, not hard-coded.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[2]
if str(REPO) not in sys.path:  # use this checkout's compiler, not another installed one
    sys.path.insert(0, str(REPO))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import fingerbg_compiler as fb  # noqa: E402
from fingerbg_compiler.simulation import Result  # noqa: E402

FINGER_DIR = REPO / "models" / "finger"
MODEL_FILES = {"3d": FINGER_DIR / "index_finger.bg", "planar": FINGER_DIR / "index_finger_planar.bg"}
TOPOLOGY_FILE = FINGER_DIR / "topology.json"
DEFAULT_OUT = REPO / "results"
JOINTS = ("MCP", "PIP", "DIP")
FORCES = ("F_EDC", "F_EIP", "F_LUM", "F_DI", "F_PI", "F_FDP", "F_FDS")


def log(message: str = "") -> None:
    print(message, flush=True)


# ---------------------------------------------------------------------------------------------
# arguments and the model

def parser(description: str, t_end: float, dt: float) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--variant", choices=("planar", "3d"), default="3d",
                   help="finger model: 3d (models/finger/index_finger.bg, default; falls back to planar "
                        "if missing) or planar (models/finger/index_finger_planar.bg)")
    p.add_argument("--t-end", type=float, default=t_end, help=f"simulated time per run [s] (default {t_end})")
    p.add_argument("--dt", type=float, default=dt, help=f"output interval [s] (default {dt})")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output directory (default results/ at the repo root)")
    p.add_argument("--rtol", type=float, default=1e-6, help="CVODE relative tolerance")
    p.add_argument("--atol", type=float, default=1e-9, help="CVODE absolute tolerance")
    p.add_argument("--model", type=Path, default=None, help=argparse.SUPPRESS)     # development/tests only
    p.add_argument("--topology", type=Path, default=None, help=argparse.SUPPRESS)  # development/tests only
    return p


def model_path(variant: str, override: Path | None = None) -> tuple[Path, str]:
    """The model file of `variant` (3d falls back to planar with a message) and the variant used."""
    if override is not None:
        if not Path(override).exists():
            raise SystemExit(f"error: model file {override} does not exist")
        return Path(override), variant
    path = MODEL_FILES[variant]
    if path.exists():
        return path, variant
    if variant == "3d" and MODEL_FILES["planar"].exists():
        log(f"note: the 3-D finger model {path.relative_to(REPO)} is not there (yet); "
            f"using the planar model {MODEL_FILES['planar'].relative_to(REPO)} instead")
        return MODEL_FILES["planar"], "planar"
    raise SystemExit(f"error: the finger model {path} does not exist"
                     + ("" if variant == "planar" else f" (nor {MODEL_FILES['planar']})"))


_COMPILED: dict = {}


def compile_model(path: Path, define: dict | None = None):
    """Compile once per process (the C library is also cached on disk by the compiler); `define`: the
    model's structural options (finger.bg's tissue)."""
    key = (str(Path(path).resolve()), os.path.getmtime(path), tuple(sorted((define or {}).items())))
    if key not in _COMPILED:
        t0 = time.perf_counter()
        _COMPILED[key] = fb.compile(Path(path), define=define)
        log(f"compiled {path} in {time.perf_counter() - t0:.1f} s "
            f"({len(_COMPILED[key].state_names)} states, {len(_COMPILED[key].output_names)} outputs)")
    return _COMPILED[key]


def load_topology(path: Path | None) -> dict:
    """{"tendons": {name: [point, ...]}, "bones": [...]} from topology.json (either layout:
    tendons under "tendons" or as top-level lists); empty if the file is missing."""
    path = Path(path) if path is not None else TOPOLOGY_FILE
    if not path.exists():
        log(f"note: no topology file {path}; tendon paths are not drawn")
        return {"tendons": {}, "bones": ["MCP", "PIP", "DIP", "tip"]}
    data = json.loads(path.read_text())
    bones = data.get("bones", ["MCP", "PIP", "DIP", "tip"])
    if isinstance(data.get("tendons"), dict):
        tendons = data["tendons"]
    else:
        tendons = {k: v for k, v in data.items()
                   if k != "bones" and isinstance(v, list) and all(isinstance(s, str) for s in v)}
    # a tendon may be given as {"points": [...], ...}
    tendons = {k: (v.get("points", v.get("path", [])) if isinstance(v, dict) else v) for k, v in tendons.items()}
    return {"tendons": tendons, "bones": bones}


@dataclass
class Finger:
    """The compiled finger model and what a scenario needs around it."""

    model: object
    path: Path
    variant: str
    topology: dict
    out: Path
    args: argparse.Namespace
    runtime: dict = field(default_factory=dict)

    @property
    def is3d(self) -> bool:
        return self.variant == "3d" and "MCP_z" in self.model.output_names

    @property
    def parameters(self) -> tuple[str, ...]:
        return self.model.parameter_names

    def defaults(self) -> dict:
        return self.model.defaults

    def zero_forces(self) -> dict:
        """All tendon forces 0 and the force drive (not the MTU drive)."""
        p = {f: 0.0 for f in FORCES if f in self.parameters}
        if "drive_mtu" in self.parameters:
            p["drive_mtu"] = 0.0
        return p

    def check_params(self, params: dict) -> dict:
        missing = [k for k in params if k not in self.parameters]
        if missing:
            raise SystemExit(f"error: the model {self.path.name} has no parameter(s) {', '.join(missing)}")
        return params

    def simulate(self, t_end: float, params: dict, dt: float | None = None, initial: dict | None = None,
                 t0: float = 0.0, partial_ok: bool = True) -> Result:
        """One run.  If the solver fails and `partial_ok`, the rows up to the failure are returned with
        result.stats["failure"] (the message) set, and a warning is printed; else the script stops."""
        dt = dt if dt is not None else self.args.dt
        dt = min(dt, (t_end - t0) / 10)
        params = self.check_params(dict(params))
        try:
            return self.model.simulate(t_end=t_end, dt=dt, t0=t0, params=params, initial=initial,
                                       rtol=self.args.rtol, atol=self.args.atol, max_steps=500_000)
        except fb.SimulationError as exc:
            shown = {k: v for k, v in params.items() if v}
            r = exc.result
            if not partial_ok or r is None or len(r.t) < 2:
                raise SystemExit(f"error: simulation failed with {shown}: {exc}") from exc
            r.stats["failure"] = str(exc)
            log(f"WARNING: simulation failed with {shown}: {exc}; keeping the {len(r.t)} rows up to t = {r.t[-1]:.4g}")
            return r

    def file(self, name: str) -> Path:
        return self.out / name


def setup(args: argparse.Namespace, define: dict | None = None) -> Finger:
    path, variant = model_path(args.variant, args.model)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    model = compile_model(path, define)
    if args.model is not None:  # another model file: its variant from its outputs
        variant = "3d" if "MCP_z" in model.output_names else "planar"
    if args.topology is not None:
        topology_file = args.topology
    elif args.model is not None:
        topology_file = path.parent / "topology.json"
    else:
        topology_file = TOPOLOGY_FILE  # both variants share it (the routing of finger.bg's tables)
    topology = load_topology(topology_file)
    log(f"model {path.name} ({variant}), output to {out}")
    return Finger(model, path, variant, topology, out, args)


def failed(result: Result) -> bool:
    return "failure" in result.stats


def first_name(result, *names: str) -> str | None:
    """The first of `names` the result has (the energy outputs are spelt W_diss or W_dissipated...)."""
    return next((n for n in names if n in result), None)


def w_diss_name(result) -> str | None:
    return first_name(result, "W_diss", "W_dissipated")


def final_state(result: Result) -> dict:
    return dict(zip(result.state_names, result.states[-1].tolist()))


def concatenate(results: list[Result]) -> Result:
    """Runs chained in time (each started from the end of the previous) as one Result."""
    first = results[0]
    ts, xs, ys = [first.t], [first.states], [first.outputs]
    for r in results[1:]:
        k = 1 if len(r.t) > 1 and r.t[0] <= ts[-1][-1] else 0
        ts.append(r.t[k:]), xs.append(r.states[k:]), ys.append(r.outputs[k:])
    events = [e for r in results for e in r.events]
    return Result(np.concatenate(ts), first.state_names, first.output_names, np.vstack(xs), np.vstack(ys),
                  {"events": events}, dict(first.parameters))


# ---------------------------------------------------------------------------------------------
# names in the results

def tension_names(result: Result) -> list[str]:
    """Top-level tension outputs T_* (names with a '.' belong to submodels and are skipped)."""
    return [n for n in result.output_names if n.startswith("T_") and "." not in n]


def main_tension_names(result: Result) -> list[str]:
    """T_* without the per-segment ones (T_<tendon>_<k>) when T_<tendon> exists."""
    names = tension_names(result)
    return [n for n in names if not ((m := re.fullmatch(r"(T_.+)_\d+", n)) and m.group(1) in names)]


def _points(result: Result, prefix: str) -> list[str]:
    names = set(result.output_names)
    pat = re.compile(rf"^{prefix}([^.]+)_x$")  # top-level points only (a '.' is inside a submodel)
    return [m.group(1) for n in result.output_names if (m := pat.match(n)) and f"{prefix}{m.group(1)}_y" in names]


def hook_names(result: Result) -> list[str]:
    return _points(result, "hook_")


def node_names(result: Result) -> list[str]:
    return _points(result, "node_")


def insertion_names(result: Result) -> list[str]:
    return _points(result, "ins_")


def joint_names(result: Result) -> list[str]:
    return [f"theta_{j}" for j in JOINTS if f"theta_{j}" in result] + (["abd_MCP"] if "abd_MCP" in result else [])


def point(result: Result, name: str, axes: str = "xy") -> np.ndarray | None:
    """(n, len(axes)) positions of point `name` (outputs name_x, name_y, ...), None if absent."""
    cols = [f"{name}_{a}" for a in axes]
    if not all(c in result for c in cols):
        return None
    return np.column_stack([result[c] for c in cols])


def value_at(result: Result, name: str, t: float) -> float:
    return float(np.interp(t, result.t, result[name]))


def final(result: Result, name: str) -> float:
    return float(result[name][-1])


# ---------------------------------------------------------------------------------------------
# files

def write_csv(result: Result, path: Path) -> Path:
    result.write_csv(path)
    log(f"wrote {path}")
    return path


def write_table(rows: list[dict], path: Path) -> Path:
    keys = list(rows[0])
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(keys)
        for row in rows:
            w.writerow([repr(float(row[k])) if isinstance(row[k], (int, float, np.floating)) else row[k]
                        for k in keys])
    log(f"wrote {path}")
    return path


def save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    log(f"wrote {path}")
    return path


# ---------------------------------------------------------------------------------------------
# plots

def plot_angles(runs: dict, path: Path, title: str = "joint angles") -> Path:
    """Joint angles (degrees, + = flexion) of one or more runs {label: Result}."""
    first = next(iter(runs.values()))
    names = joint_names(first)
    fig, axes = plt.subplots(len(names), 1, figsize=(7, 2.0 * len(names) + 0.6), sharex=True, squeeze=False)
    for ax, name in zip(axes[:, 0], names):
        for label, r in runs.items():
            ax.plot(r.t, np.degrees(r[name]), label=label)
        ax.set_ylabel(f"{name} [deg]")
        ax.grid(True, alpha=0.3)
    axes[0, 0].set_title(title + "  (+ = flexion)")
    if len(runs) > 1:
        axes[0, 0].legend(fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    return save(fig, path)


def plot_tensions(result: Result, path: Path, title: str = "tendon tensions") -> Path:
    """Tendon and band tensions (left) and, if the model has them, the per-segment tensions
    T_<tendon>_<k> (right)."""
    main = main_tension_names(result)
    segments = [n for n in tension_names(result) if n not in main]
    panels = [(main, "tendons and bands")] + ([(segments, "per segment (T_<tendon>_<k>, 0 = pulled end)")]
                                               if segments else [])
    fig, axes = plt.subplots(1, len(panels), figsize=(8.5 * len(panels), 4.8), squeeze=False)
    cmap = plt.get_cmap("tab20")
    for ax, (names, what) in zip(axes[0], panels):
        for i, name in enumerate(names):
            ax.plot(result.t, result[name], label=name, color=cmap(i % 20), lw=1.2,
                    ls="-" if i < 20 else "--")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("tension [N]")
        ax.set_title(f"{title}: {what}", fontsize=10)
        ax.grid(True, alpha=0.3)
        if names:
            ax.legend(fontsize=6, ncol=2 if len(names) > 10 else 1, loc="center left", bbox_to_anchor=(1.0, 0.5))
    return save(fig, path)


def _planes(finger: Finger) -> list[str]:
    return ["xy", "xz"] if finger.is3d else ["xy"]


_AXIS_LABEL = {"x": "x (distal) [mm]", "y": "y (dorsal) [mm]", "z": "z (radial) [mm]"}


def plot_trajectories(finger: Finger, result: Result, path: Path, title: str = "hook and node trajectories") -> Path:
    """Paths of the hooks (thin) and floating nodes (thick) in the x-y plane (and x-z in 3-D),
    start marked o, end marked x; the finger at the start (grey) and the end (black) behind."""
    planes = _planes(finger)
    fig, axes = plt.subplots(1, len(planes), figsize=(7 * len(planes), 5.5), squeeze=False)
    cmap = plt.get_cmap("tab20")
    for ax, plane in zip(axes[0], planes):
        for k, colour in ((0, "0.75"), (-1, "0.2")):
            b = _bones(finger, result, k, plane)
            if b is not None:
                ax.plot(b[:, 0], b[:, 1], "-", color=colour, lw=3, alpha=0.6, zorder=1)
        items = ([("hook_" + h, 1.0) for h in hook_names(result)] + [("ins_" + h, 1.0) for h in insertion_names(result)]
                 + [("node_" + n, 2.2) for n in node_names(result)])
        for i, (name, lw) in enumerate(items):
            p = point(result, name, plane)
            if p is None:
                continue
            p = 1e3 * p
            c = cmap(i % 20)
            ax.plot(p[:, 0], p[:, 1], "-", color=c, lw=lw, label=name, zorder=2)
            ax.plot(p[0, 0], p[0, 1], "o", color=c, ms=3, zorder=3)
            ax.plot(p[-1, 0], p[-1, 1], "x", color=c, ms=5, zorder=3)
        ax.set_xlabel(_AXIS_LABEL[plane[0]])
        ax.set_ylabel(_AXIS_LABEL[plane[1]])
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
        ax.set_title(f"{title} ({plane[0]}-{plane[1]})")
    if axes[0, -1].get_legend_handles_labels()[0]:
        axes[0, -1].legend(fontsize=6, ncol=2, loc="center left", bbox_to_anchor=(1.0, 0.5))
    return save(fig, path)


def _bones(finger: Finger, result: Result, k: int, plane: str) -> np.ndarray | None:
    pts = [point(result, b, plane) for b in finger.topology.get("bones", ["MCP", "PIP", "DIP", "tip"])]
    pts = [p[k] for p in pts if p is not None]
    return 1e3 * np.array(pts) if len(pts) >= 2 else None


def draw_finger(finger: Finger, runs: dict, path: Path, times: list[float] | None = None, n: int = 5,
                title: str = "finger") -> Path:
    """The finger at several instants in one picture per run ({label: Result}): bones as thick lines
    MCP-PIP-DIP-tip, hooks as dots, floating nodes as squares, tendon paths (topology.json) as thin
    lines, later instants darker.  One row per run, one column per plane (x-y; x-z in 3-D)."""
    planes = _planes(finger)
    fig, axes = plt.subplots(len(runs), len(planes), figsize=(6.5 * len(planes), 4.8 * len(runs)), squeeze=False)
    tcmap = plt.get_cmap("viridis")
    tendon_cmap = plt.get_cmap("tab20")
    for row, (label, r) in enumerate(runs.items()):
        inst = times if times is not None else list(np.linspace(r.t[0], r.t[-1], n))
        idx = [int(np.argmin(np.abs(r.t - t))) for t in inst]
        for col, plane in enumerate(planes):
            ax = axes[row, col]
            for j, k in enumerate(idx):
                shade = tcmap(0.85 * j / max(len(idx) - 1, 1))
                alpha = 0.35 + 0.65 * (j + 1) / len(idx)
                b = _bones(finger, r, k, plane)
                if b is not None:
                    ax.plot(b[:, 0], b[:, 1], "-o", color=shade, lw=4, ms=5, alpha=alpha, zorder=3,
                            label=f"t = {r.t[k]:.3g} s")
                for ti, (tendon, names) in enumerate(finger.topology.get("tendons", {}).items()):
                    pts = [point(r, nm, plane) for nm in names]
                    pts = np.array([1e3 * p[k] for p in pts if p is not None])
                    if len(pts) >= 2:
                        ax.plot(pts[:, 0], pts[:, 1], "-", color=tendon_cmap(ti % 20), lw=1.0, alpha=alpha,
                                zorder=2, label=tendon if j == len(idx) - 1 else None)
                for h in hook_names(r):
                    p = point(r, "hook_" + h, plane)
                    if p is not None:
                        ax.plot(1e3 * p[k, 0], 1e3 * p[k, 1], ".", color="k", ms=4, alpha=alpha, zorder=4)
                for h in insertion_names(r):
                    p = point(r, "ins_" + h, plane)
                    if p is not None:
                        ax.plot(1e3 * p[k, 0], 1e3 * p[k, 1], "^", color="k", ms=4, alpha=alpha, zorder=4)
                for nd in node_names(r):
                    p = point(r, "node_" + nd, plane)
                    if p is not None:
                        ax.plot(1e3 * p[k, 0], 1e3 * p[k, 1], "s", mfc="none", color="crimson", ms=5,
                                alpha=alpha, zorder=4)
            ax.set_xlabel(_AXIS_LABEL[plane[0]])
            ax.set_ylabel(_AXIS_LABEL[plane[1]])
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(True, alpha=0.3)
            ax.set_title(f"{title}: {label} ({plane[0]}-{plane[1]}); dots hooks, triangles insertions, "
                         "squares nodes", fontsize=9)
            if col == len(planes) - 1 and ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=6, loc="center left", bbox_to_anchor=(1.0, 0.5))
    return save(fig, path)


def standard_outputs(finger: Finger, result: Result, prefix: str, label: str = "") -> list[Path]:
    """CSV of all states and outputs, and the four standard plots, named prefix_*.csv/png."""
    out = finger.out
    files = [write_csv(result, out / f"{prefix}.csv"),
             plot_angles({label or prefix: result}, out / f"{prefix}_angles.png", f"{label or prefix}: joint angles"),
             plot_tensions(result, out / f"{prefix}_tensions.png", f"{label or prefix}: tendon tensions"),
             plot_trajectories(finger, result, out / f"{prefix}_trajectories.png", f"{label or prefix}"),
             draw_finger(finger, {label or prefix: result}, out / f"{prefix}_finger.png", title="finger")]
    return files


def deg(x: float) -> float:
    return math.degrees(x)


class Timer:
    def __enter__(self):
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.seconds = time.perf_counter() - self.t0
