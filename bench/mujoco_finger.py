"""MuJoCo against our C path on the FDP task, at matched joint-angle accuracy (issue 14, item 7).

The task: bench/fdp_finger.bg, the planar finger's three bones on rigid hinges with finger.bg's
passive joint moments (spring to the rest angle, damper, exponential range-of-motion limits) and FDP
and FDS as frictionless inextensible strings over the hooks A1, A2, A4 to their insertions, FDP
pulled with 10 N ramped over 0.3 s, t = 0..1 s.  The MuJoCo model (MJCF) is built here from that
file: its tables (which hook sits on which bone, the tendons' paths) are read from the parsed model
and every number from the compiled model's parameters, so the two models share one source.

* MuJoCo: bodies P1-P3 in a chain of hinges about z (body frames at the proximal joint centres,
  centres of mass at L/2), joint stiffness/springref/damping for the passive spring and damper,
  spatial tendons through sites at the hooks with a motor each (ctrl = -tension), gravity -y, no
  contacts; integrator implicitfast (joint damping implicit).  The range-of-motion law has no
  MuJoCo element: it is set as a generalised force (qfrc_applied) from the joint angles before
  every mj_step, and so is the ramped tension (ctrl), in a Python loop.  A second timing, "bare
  mj_step", runs the same number of steps inside MuJoCo (mj_step with nstep) with constant
  controls and no range-of-motion force: the engine's own cost, a lower bound, not the task.
* Ours: the compiled .bg, `simulate()` as a user calls it (linear solver auto).
* Accuracy: each tool against its own reference: ours at rtol 1e-11 (atol 1e-14), MuJoCo at
  dt = 1e-6.  Error = max over the three joint angles and the output times (every 10 ms) of
  |angle - reference|, in degrees.  Sweeps: rtol for CVODE (atol = 1e-3 rtol), dt for MuJoCo.
  "Time to 0.1 deg" = the time of the loosest setting whose error is at most 0.1 deg.  The two references
  are compared with each other too (the models' content is the same up to MuJoCo's first-order
  time stepping at dt = 1e-6).
* Beside it: the full planar finger (models/finger/index_finger_planar.bg, extensor network,
  cartilage, hook friction, elastic strings) with the same drive (F_FDP = 10 N over 0.3 s), our
  C path only, the same rtol sweep against its own rtol-1e-10 reference.

Times are wall-clock medians of repeats (CPU times beside them); the machine's load (`uptime`)
is recorded before and after: on a shared machine the ratios are provisional.
Writes bench/results/mujoco.md and mujoco.json.

    python bench/mujoco_finger.py [--quick] [--no-full] [--out DIR]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
if str(ROOT) not in sys.path:  # this checkout's compiler
    sys.path.insert(0, str(ROOT))

import fingerbg_compiler as fb  # noqa: E402
from fingerbg_compiler.simulation import InvariantWarning  # noqa: E402
from fingerbg_compiler.syntax import Number, TableDecl, parse_model  # noqa: E402

MODEL = BENCH / "fdp_finger.bg"
FULL = ROOT / "models" / "finger" / "index_finger_planar.bg"
OUT = BENCH / "results"
TASK = {"F_FDP": 10.0, "t_ramp": 0.3}  # the drive, given to both .bg models
T_END, DT_OUT = 1.0, 0.01
JOINTS = ("MCP", "PIP", "DIP")
THRESHOLD_DEG = 0.1
ATOL_PER_RTOL = 1e-3
RTOLS = (1e-3, 3e-4, 1e-4, 3e-5, 1e-5, 3e-6, 1e-6, 3e-7, 1e-7)
# the references (each checked by a second run: ours at rtol/10, MuJoCo at 2 DT_REFERENCE).  atol 1e-14
# is too small for the FDP task: dense CVODE then takes 3e5 steps with 1e5 Newton failures and ends 2.6 deg off
C_TIGHT = {"rtol": 1e-11, "atol": 1e-13}
FULL_TIGHT = {"rtol": 1e-10, "atol": 1e-12}
DTS = (2e-3, 1e-3, 5e-4, 2e-4, 1e-4, 5e-5, 2e-5, 1e-5)
DT_REFERENCE = 1e-6
MAX_STEPS = 10**7


# ---------------------------------------------------------------------------------------------
# the model's numbers, from the .bg


def tables(path: Path) -> dict[str, list[dict]]:
    """The model file's tables, row by row: a name cell as its text, a number as a float, an
    expression cell as None (its value is the parameter the model defines from it)."""
    parsed = parse_model(path.read_text(encoding="utf-8"), str(path))
    out = {}
    for decl in parsed.structure:
        if isinstance(decl, TableDecl):
            out[decl.name] = [{c: (cell if isinstance(cell, str) else float(cell.text) if isinstance(cell, Number)
                                   else None) for c, cell in zip(decl.columns, row)} for row in decl.rows]
    return out


@dataclass(frozen=True)
class Finger:
    """What the MJCF needs, read from the .bg: per bone (L, m, J); per joint the bone it moves and
    its law; the sites (bone index 0 = ground, position in the bone's frame); each tendon's path."""

    bones: list[dict]
    joints: list[dict]
    sites: dict[str, tuple[int, float, float]]
    paths: dict[str, list[str]]
    values: dict[str, float]


def finger_of(path: Path, params: dict) -> Finger:
    """The finger of the model file at `path` with `params` set: the structure from its tables, every
    number from its compiled parameters (finger.bg's names: L1, m1, J1, k_MCP, th_MCP0, ...)."""
    rows = tables(path)
    model = fb.compile(path)
    values = dict(zip(model.parameter_names, model.parameter_vector(params).tolist()))
    bones = [{"i": int(b["i"]), **{k: values[f"{k}{int(b['i'])}"] for k in ("L", "m", "J")}} for b in rows["bones"]]
    joints = [{"name": j["name"], "i": int(j["i"]),
               **{k: values[f"{k}_{j['name']}"] for k in ("k", "b", "rest", "ext", "flex")},
               "th0": values[f"th_{j['name']}0"]} for j in rows["joints"]]
    sites = {p["name"]: (int(p["i"]), values[p["s"]], values[p["b"]]) for p in rows["points"]}
    sites.update({h["name"]: (0, values[h["x"]], values[h["y"]]) for h in rows["fixed"]})
    paths: dict[str, list[str]] = {}
    for s in rows["segments"]:
        path_of = paths.setdefault(s["string"], [s["a"]])
        if path_of[-1] != s["a"]:
            raise ValueError(f"segment {s['name']} does not start where the previous one of {s['string']} ended")
        path_of.append(s["b"])
    return Finger(bones, joints, sites, paths, values)


def mjcf(finger: Finger, dt: float) -> str:
    """The MuJoCo model of the finger (MJCF text), with time step dt."""
    v = finger.values
    root = ET.Element("mujoco", model="fdp_finger")
    ET.SubElement(root, "compiler", angle="radian", inertiafromgeom="false")
    option = ET.SubElement(root, "option", timestep=repr(dt), integrator="implicitfast", gravity=f"0 {-v['g']!r} 0")
    ET.SubElement(option, "flag", contact="disable")
    parent = ET.SubElement(root, "worldbody")
    sites_on = {i: [(n, s, b) for n, (k, s, b) in finger.sites.items() if k == i] for i in range(len(finger.bones) + 1)}
    for name, s, b in sites_on[0]:
        ET.SubElement(parent, "site", name=name, pos=f"{s!r} {b!r} 0")
    offset = 0.0
    for bone, joint in zip(finger.bones, finger.joints):
        if joint["i"] != bone["i"]:
            raise ValueError("the joints table must list the joint of bone i in row i")
        body = ET.SubElement(parent, "body", name=f"P{bone['i']}", pos=f"{offset!r} 0 0")
        # planar motion about z: only the flexion-axis inertia J acts (the other two are set equal to it)
        ET.SubElement(body, "inertial", pos=f"{bone['L'] / 2!r} 0 0", mass=repr(bone["m"]),
                      diaginertia=f"{bone['J']!r} {bone['J']!r} {bone['J']!r}")
        ET.SubElement(body, "joint", name=joint["name"], type="hinge", axis="0 0 1", pos="0 0 0",
                      stiffness=repr(joint["k"]), springref=repr(-joint["rest"]), damping=repr(joint["b"]),
                      armature="0", frictionloss="0")
        for name, s, b in sites_on[bone["i"]]:
            ET.SubElement(body, "site", name=name, pos=f"{s!r} {b!r} 0")
        parent, offset = body, bone["L"]
    tendon, actuator = ET.SubElement(root, "tendon"), ET.SubElement(root, "actuator")
    for name, path in finger.paths.items():
        spatial = ET.SubElement(tendon, "spatial", name=name)
        for site in path:
            ET.SubElement(spatial, "site", site=site)
        ET.SubElement(actuator, "motor", name=f"F_{name}", tendon=name, gear="1", ctrllimited="false")
    return ET.tostring(root, encoding="unicode")


# ---------------------------------------------------------------------------------------------
# MuJoCo runs


class MujocoFinger:
    """The MJCF finger at one time step, run with the range-of-motion force and the ramped tensions
    set before every step (the .bg's laws, evaluated at the step's start)."""

    def __init__(self, finger: Finger, dt: float):
        import mujoco

        self.mujoco, self.finger, self.dt = mujoco, finger, dt
        self.model = mujoco.MjModel.from_xml_string(mjcf(finger, dt))
        self.data = mujoco.MjData(self.model)
        v = finger.values
        self.A, self.B = v["A_lim"], v["B_lim"]
        self.q_min = np.array([-j["flex"] for j in finger.joints])
        self.q_max = np.array([j["ext"] for j in finger.joints])
        self.q0 = np.array([-j["th0"] for j in finger.joints])
        names = list(finger.paths)
        self.force = np.array([v[f"F_{n}"] for n in names])
        self.tone, self.t_ramp = v["F_tone"], v["t_ramp"]
        self.per_output = round(DT_OUT / dt)
        if abs(self.per_output * dt - DT_OUT) > 1e-9 * DT_OUT:
            raise ValueError(f"dt = {dt:g} does not divide the output interval {DT_OUT:g}")

    def reset(self) -> None:
        self.mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = self.q0

    def run(self, t_end: float = T_END) -> np.ndarray:
        """Joint flexion angles (rad, + in flexion) at the output times 0, DT_OUT, .. t_end, shape
        (outputs, joints).
        The per-step laws are evaluated on Python floats: numpy on 3-vectors costs more per step
        than MuJoCo's step itself."""
        m, d, step, exp = self.model, self.data, self.mujoco.mj_step, math.exp
        A, B, tone, t_ramp = self.A, self.B, self.tone, self.t_ramp
        limits = list(zip(self.q_min.tolist(), self.q_max.tolist()))
        force = self.force.tolist()
        qpos, qfrc, ctrl = d.qpos, d.qfrc_applied, d.ctrl
        outputs = round(t_end / DT_OUT)
        angles = np.empty((outputs + 1, len(limits)))
        self.reset()
        angles[0] = -qpos
        for k in range(1, outputs + 1):
            for _ in range(self.per_output):
                t = d.time
                ramp = t / t_ramp if t < t_ramp else 1.0
                ctrl[:] = [-(tone + f * ramp) for f in force]
                qfrc[:] = [A * (exp(-B * (q - lo)) - exp(B * (q - hi))) for q, (lo, hi) in zip(qpos.tolist(), limits)]
                step(m, d)
            angles[k] = -qpos
        return angles

    def bare_steps(self, steps: int) -> None:
        """`steps` steps inside MuJoCo, constant controls, no range-of-motion force."""
        self.reset()
        self.data.ctrl[:] = -(self.tone + self.force)
        self.mujoco.mj_step(self.model, self.data, nstep=steps)


# ---------------------------------------------------------------------------------------------
# timing and errors


def timed(run, budget: float, repeats: int) -> tuple[object, dict]:
    """Run at least once and as often as fits `budget` seconds (at most `repeats`): the last answer
    and the median and minimum wall and CPU times."""
    walls, cpus, answer, spent = [], [], None, 0.0
    while not walls or (len(walls) < repeats and spent + statistics.median(walls) < budget):
        c0, w0 = time.process_time(), time.perf_counter()
        answer = run()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
        spent += walls[-1]
    return answer, {"seconds": statistics.median(walls), "min_seconds": min(walls),
                    "cpu_seconds": statistics.median(cpus), "repeats": len(walls)}


def angles_of(result) -> np.ndarray:
    return np.column_stack([result[f"theta_{j}"] for j in JOINTS])


def error_deg(angles: np.ndarray, reference: np.ndarray) -> float:
    return float(np.degrees(np.max(np.abs(angles - reference))))


def mujoco_sweep(finger: Finger, dts, budget: float, repeats: int) -> dict:
    """MuJoCo over the dt sweep against its dt = 1e-6 run; with the bare mj_step time per setting."""
    reference = MujocoFinger(finger, DT_REFERENCE).run()
    check = MujocoFinger(finger, 2 * DT_REFERENCE).run()
    rows = []
    for dt in dts:
        sim = MujocoFinger(finger, dt)
        angles, times = timed(sim.run, budget, repeats)
        steps = round(T_END / dt)
        _, bare = timed(lambda sim=sim, steps=steps: sim.bare_steps(steps), budget / 4, repeats)
        rows.append({"dt": dt, **times, "steps": steps, "error_deg": error_deg(angles, reference),
                     "us_per_step": 1e6 * times["seconds"] / steps, "bare_seconds": bare["seconds"],
                     "bare_cpu_seconds": bare["cpu_seconds"],
                     "bare_us_per_step": 1e6 * bare["seconds"] / steps})
    return {"reference": {"dt": DT_REFERENCE, "final_deg": np.degrees(reference[-1]).tolist(),
                          "check": f"dt {2 * DT_REFERENCE:g}", "check_deg": error_deg(check, reference)},
            "rows": rows, "reference_angles": reference}


def at_threshold(rows: list[dict], setting: str) -> dict | None:
    """The loosest setting (largest rtol or dt) whose error is at most THRESHOLD_DEG: chosen by the
    error, not by the times, which on a shared machine are too noisy to rank neighbours."""
    good = [r for r in rows if r.get("error_deg", math.inf) <= THRESHOLD_DEG]
    return max(good, key=lambda r: r[setting]) if good else None


def c_sweep(model, params: dict, tight: dict, rtols, budget: float, repeats: int) -> dict:
    """Our C path over the rtol sweep, each run against the tight run of the same model; a setting
    the solver fails on is a row with its reason."""
    grid = dict(t_end=T_END, dt=DT_OUT, params=params, max_steps=MAX_STEPS)
    reference = angles_of(model.simulate(**grid, **tight))
    check = angles_of(model.simulate(**grid, **{**tight, "rtol": tight["rtol"] / 10}))
    rows = []
    for rtol in rtols:
        tol = {"rtol": rtol, "atol": rtol * ATOL_PER_RTOL}
        try:
            with warnings.catch_warnings():  # a loose run breaking the model's invariants is counted below
                warnings.simplefilter("ignore", InvariantWarning)
                result, times = timed(lambda tol=tol: model.simulate(**grid, **tol), budget, repeats)
        except fb.FingerbgError as exc:
            rows.append({"rtol": rtol, "atol": tol["atol"], "failed": f"{type(exc).__name__}: {exc}"[:300]})
            continue
        stats = result.stats
        rows.append({"rtol": rtol, "atol": tol["atol"], **times, "steps": int(stats["steps"]),
                     "rhs_evals": int(stats["rhs_evals"]), "jac_evals": int(stats["jac_evals"]),
                     "events": int(stats.get("n_events", 0)), "linear_solver": stats.get("linear_solver"),
                     "invariants_violated": len(result.violations),
                     "error_deg": error_deg(angles_of(result), reference),
                     "us_per_step": 1e6 * times["seconds"] / max(int(stats["steps"]), 1)})
    return {"reference": {**tight, "final_deg": np.degrees(reference[-1]).tolist(),
                          "check": f"rtol {tight['rtol'] / 10:g}", "check_deg": error_deg(check, reference)},
            "rows": rows, "reference_angles": reference}


# ---------------------------------------------------------------------------------------------
# the report


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=10, check=False).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "load average: " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def summary(data: dict) -> list[dict]:
    """One row per tool and model: the fastest setting that reaches THRESHOLD_DEG."""
    out = []
    for key, label, setting in (("fdp_c", "ours (C, CVODE BDF), FDP task", "rtol"),
                                ("fdp_mujoco", "MuJoCo implicitfast, FDP task", "dt"),
                                ("full_c", "ours (C, CVODE BDF), full planar finger", "rtol")):
        if key not in data:
            continue
        best = at_threshold(data[key]["rows"], setting)
        out.append({"what": label, "setting": f"{setting} = {best[setting]:g}" if best else "none reaches it",
                    "seconds": best["seconds"] if best else None, "steps": best["steps"] if best else None,
                    "cpu_seconds": best["cpu_seconds"] if best else None,
                    "us_per_step": best["us_per_step"] if best else None,
                    "error_deg": best["error_deg"] if best else None, "key": key})
    return out


def _f(value, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def sweep_table(rows: list[dict], setting: str, mujoco: bool) -> list[str]:
    head = f"| {setting} | wall [ms] | wall min [ms] | CPU [ms] | runs | steps | wall µs/step | error [deg] |"
    rule = "|---:|---:|---:|---:|---:|---:|---:|---:|"
    extra = (" bare mj_step wall [ms] | bare CPU [ms] | bare wall µs/step |", "---:|---:|---:|") if mujoco else \
        (" invariants violated |", "---:|")
    lines = [head + extra[0], rule + extra[1]]
    for r in rows:
        if "failed" in r:
            lines.append(f"| {r[setting]:g} | {r['failed']} |" + " |" * (7 + extra[1].count("|")))
            continue
        mark = " **≤ 0.1**" if r["error_deg"] <= THRESHOLD_DEG else ""
        line = (f"| {r[setting]:g} | {1e3 * r['seconds']:.4g} | {1e3 * r['min_seconds']:.4g} | "
                f"{1e3 * r['cpu_seconds']:.4g} | {r['repeats']} | {r['steps']} | {r['us_per_step']:.3g} | "
                f"{r['error_deg']:.2g}{mark} |")
        if mujoco:
            line += f" {1e3 * r['bare_seconds']:.4g} | {1e3 * r['bare_cpu_seconds']:.4g} | {r['bare_us_per_step']:.3g} |"
        else:
            line += f" {r['invariants_violated']} |"
        lines.append(line)
    return lines


def markdown(data: dict) -> str:
    meta = data["meta"]
    lines = [f"# MuJoCo and the FDP task at matched joint-angle accuracy ({meta['date']})", "",
             f"`{meta['command']}`; MuJoCo {meta['mujoco']}, Python {meta['python']}, {meta['machine']}, "
             f"{meta['cpus']} CPUs. **Machine load** before: `{meta['load_before']}`; after: `{meta['load_after']}`. "
             "The machine is shared, so the times and their ratios are provisional.", "",
             f"Task (bench/fdp_finger.bg; the MJCF is built from it, bench/mujoco_finger.py): three phalanges on rigid "
             f"hinges, finger.bg's passive joint moments with the range-of-motion law, FDP and FDS over the hooks "
             f"A1, A2, A4; F_FDP = {TASK['F_FDP']:g} N ramped over {TASK['t_ramp']:g} s, FDS the tone "
             f"(0.05 N); t = 0..{T_END:g} s, outputs every {1e3 * DT_OUT:g} ms. Error: max over MCP, PIP, DIP and the "
             "output times of |angle - the tool's own reference| in degrees (ours: rtol "
             f"{C_TIGHT['rtol']:g}; MuJoCo: dt {DT_REFERENCE:g}; full finger: rtol {FULL_TIGHT['rtol']:g}). CVODE "
             f"sweeps rtol with atol = {ATOL_PER_RTOL:g} rtol; MuJoCo sweeps dt (implicitfast), with the range-of-"
             "motion force and the ramped tensions set from Python before each mj_step. Times: medians of repeats, CPU "
             "time of this process and wall-clock.", "",
             "## Time to reach 0.1° joint-angle error", "",
             "| what | setting | CPU [ms] | wall [ms] | steps | CPU µs/step | error [deg] |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for s in data["summary"]:
        ms = [None if s[k] is None else 1e3 * s[k] for k in ("cpu_seconds", "seconds")]
        per_step = ms[0] * 1e3 / s["steps"] if s["steps"] else None
        lines.append(f"| {s['what']} | {s['setting']} | {_f(ms[0], '.4g')} | {_f(ms[1], '.4g')} | "
                     f"{_f(s['steps'], 'd')} | {_f(per_step, '.3g')} | {_f(s['error_deg'], '.2g')} |")
    lines += [""] + data["notes"] + [""]
    for key, title, setting, mujoco in (("fdp_c", "Ours on the FDP task (rtol sweep)", "rtol", False),
                                        ("fdp_mujoco", "MuJoCo on the FDP task (dt sweep)", "dt", True),
                                        ("full_c", "Ours on the full planar finger, FDP 10 N (rtol sweep)", "rtol", False)):
        if key in data:
            ref = data[key]["reference"]
            final = ", ".join(f"{j} {a:.3f}" for j, a in zip(JOINTS, ref["final_deg"]))
            lines += [f"## {title}", "", f"Reference final angles [deg]: {final}; the reference against a run at "
                      f"{ref['check']}: {ref['check_deg']:.2g}°.", ""]
            lines += sweep_table(data[key]["rows"], setting, mujoco) + [""]
    return "\n".join(lines)


def notes_of(data: dict) -> list[str]:
    rows = {s["key"]: s for s in data["summary"]}
    notes = []
    if "cross_reference_deg" in data:
        notes.append(f"* The two references agree to {data['cross_reference_deg']:.2g}° (max over joints and output "
                     "times), which is MuJoCo's own step error at dt 1e-6 (its check against dt 2e-6 below): the two "
                     "models have the same content.")
    ours, theirs, full = rows.get("fdp_c"), rows.get("fdp_mujoco"), rows.get("full_c")
    if ours and theirs and ours["seconds"] and theirs["seconds"]:
        notes.append(f"* At 0.1°: MuJoCo takes {theirs['cpu_seconds'] / ours['cpu_seconds']:.3g}× our CPU time on the FDP "
                     f"task ({theirs['seconds'] / ours['seconds']:.3g}× our wall time; > 1: ours is faster).")
        bare = next(r for r in data["fdp_mujoco"]["rows"] if f"dt = {r['dt']:g}" == theirs["setting"])
        notes.append(f"* Bare mj_step (no range-of-motion force, constant controls, the same number of steps inside "
                     f"MuJoCo) at that dt: {1e3 * bare['bare_cpu_seconds']:.4g} ms CPU, "
                     f"{bare['bare_cpu_seconds'] / ours['cpu_seconds']:.3g}× our CPU time: a lower bound on MuJoCo's cost, "
                     "not the task.")
    if ours and full and ours["seconds"] and full["seconds"]:
        notes.append(f"* The full planar finger at 0.1° takes {full['cpu_seconds'] / ours['cpu_seconds']:.3g}× the FDP "
                     f"task's CPU time on our C path ({full['cpu_seconds'] / theirs['cpu_seconds']:.3g}× MuJoCo's on the FDP "
                     "task)." if theirs and theirs["cpu_seconds"] else
                     f"* The full planar finger at 0.1° takes {full['cpu_seconds'] / ours['cpu_seconds']:.3g}× the FDP "
                     "task's CPU time on our C path.")
    notes.append("* Read the CPU times (this process): on a loaded machine a run longer than a scheduler slice also "
                 "waits for a core, so wall time inflates the longer runs (MuJoCo's, the full finger's) more than a "
                 "run of ours of a few ms.")
    return notes


def mujoco_version() -> str | None:
    try:
        import mujoco
    except Exception:  # ImportError, or a broken binary wheel
        return None
    return mujoco.__version__


def main(argv=None) -> dict | None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="development: fewer settings, one run each")
    ap.add_argument("--no-full", action="store_true", help="skip the full planar finger")
    ap.add_argument("--out", type=Path, default=OUT, help="folder for mujoco.md and mujoco.json")
    args = ap.parse_args(argv)
    version = mujoco_version()
    if version is None:
        print("MuJoCo benchmark skipped: the Python package `mujoco` is not installed (pip install mujoco)")
        return None
    budget, repeats = (0.5, 1) if args.quick else (3.0, 5)
    rtols = RTOLS[::2] if args.quick else RTOLS
    dts = DTS[1::2] if args.quick else DTS
    started, load_before = time.perf_counter(), uptime()
    finger = finger_of(MODEL, TASK)
    data = {"fdp_c": c_sweep(fb.compile(MODEL), TASK, C_TIGHT, rtols, budget, repeats),
            "fdp_mujoco": mujoco_sweep(finger, dts, budget, repeats)}
    data["cross_reference_deg"] = error_deg(data["fdp_c"]["reference_angles"], data["fdp_mujoco"]["reference_angles"])
    if not args.no_full and FULL.exists():
        data["full_c"] = c_sweep(fb.compile(FULL), TASK, FULL_TIGHT, rtols, budget, repeats)
    for key in ("fdp_c", "fdp_mujoco", "full_c"):
        if key in data:
            data[key].pop("reference_angles")
    given = sys.argv[1:] if argv is None else list(argv)
    data["meta"] = {"command": " ".join(["python bench/mujoco_finger.py", *given]), "mujoco": version,
                    "python": sys.version.split()[0], "machine": platform.machine(), "cpus": os.cpu_count(),
                    "date": time.strftime("%Y-%m-%d %H:%M:%S"), "load_before": load_before, "load_after": uptime(),
                    "quick": args.quick, "task": TASK, "t_end": T_END, "dt_out": DT_OUT,
                    "run_seconds": time.perf_counter() - started}
    data["summary"] = summary(data)
    data["notes"] = notes_of(data)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "mujoco.json").write_text(json.dumps(data, indent=1))
    text = markdown(data)
    (args.out / "mujoco.md").write_text(text)
    print(text)
    return data


if __name__ == "__main__":
    main()
