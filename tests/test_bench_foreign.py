"""The benchmark's smoothing transform (bench/foreign.py): the foreign tools run models with switching
surfaces smoothed, `option switching = smooth(w)`, next to our C path on the same smoothed model."""
import sys
from pathlib import Path

import numpy as np

import fingerbg_compiler as fb

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))
import foreign  # noqa: E402

# A mass dropped onto a tendon that carries tension only in stretch (slack below q = 0), the tendon
# imported from another folder, the model asking for exact switching explicitly.
TENDON = """fingerbg 1
model Tendon(a)
    param k = 1000
    param drop = 0.01
    C spring(e = k*max(q, 0), q0 = -drop)
    a -> spring
    output q = spring.q
end
"""
DROP = """fingerbg 1
import "lib/tendon.bg"
option switching = events
param m = 0.1
param g = 9.81
Se weight(e = m*g)
I mass(mass = m)
Tendon tendon
1 v
weight -> v -> mass
v -> tendon.a
output q = tendon.q
"""


def test_smoothed_model_has_no_surfaces_and_stays_near_the_exact_one(tmp_path, monkeypatch):
    (tmp_path / "lib").mkdir()
    (tmp_path / "lib" / "tendon.bg").write_text(TENDON)
    path = tmp_path / "drop.bg"
    path.write_text(DROP)
    exact = fb.compile(path)
    assert len(exact.equations.surfaces) == 1

    text = foreign.smoothed_text(path, 1e-6)
    assert "option switching = events" not in text and text.rstrip().endswith("option switching = smooth(1e-06)")
    monkeypatch.chdir(tmp_path.parent)  # the imports were made absolute: the text compiles from anywhere
    smooth = fb.compile(text)
    assert smooth.equations.surfaces == ()
    assert foreign.skip_reason(smooth.equations) is None and foreign.skip_reason(exact.equations) is not None

    grid = dict(t_end=0.3, dt=0.001, rtol=1e-10, atol=1e-12, max_steps=10**6)
    q_exact, q_smooth = exact.simulate(**grid)["q"], smooth.simulate(**grid)["q"]
    assert q_exact.min() < -0.01 + 1e-9 and q_exact.max() > 0  # it falls, bounces, flies
    # the blend's error is of order w = 1 um where the tendon goes slack or taut
    assert np.max(np.abs(q_smooth - q_exact)) < 1e-7


# ---------------------------------------------------------------------------------------------
# MuJoCo on the FDP task (bench/mujoco_finger.py, bench/fdp_finger.bg) and BondGraphTools on the
# mass-spring-damper chain (bench/bgt_chain.py, bench/bgt_driver.py): the wiring, cheaply.

import dataclasses  # noqa: E402
import importlib.util  # noqa: E402

import mujoco_finger  # noqa: E402
import pytest  # noqa: E402

from fingerbg_compiler.syntax import Number, parse_model  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def _plain(cell):
    """A table cell without its source location: a name, a number, or an expression's fields."""
    if isinstance(cell, str):
        return cell
    if isinstance(cell, Number):
        return float(cell.text)
    if dataclasses.is_dataclass(cell):
        return (type(cell).__name__,) + tuple(_plain(getattr(cell, f.name)) for f in dataclasses.fields(cell)
                                              if f.name != "location")
    if isinstance(cell, tuple):
        return tuple(_plain(c) for c in cell)
    return cell


def _rows(path: Path) -> dict[str, dict[str, dict]]:
    """Each table's rows keyed by their `name` cell (else their first), the cells without locations."""
    parsed = parse_model(path.read_text(encoding="utf-8"), str(path))
    out = {}
    for decl in parsed.structure:
        if type(decl).__name__ == "TableDecl":
            rows = [dict(zip(decl.columns, map(_plain, row))) for row in decl.rows]
            out[decl.name] = {r.get("name", r[decl.columns[0]]): r for r in rows}
    return out


def test_fdp_task_holds_the_finger_s_numbers():
    ours, finger = _rows(mujoco_finger.MODEL), _rows(ROOT / "models" / "finger" / "finger.bg")
    for table in ("bones", "joints", "points", "fixed", "segments"):
        assert ours[table], table
        for key, row in ours[table].items():
            assert {c: finger[table][key][c] for c in row} == row, (table, key)
    # the task's tendons are the finger's FDP and FDS, every segment of them
    assert {s["name"] for s in finger["segments"].values() if s["string"] in ("FDP", "FDS")} == set(ours["segments"])


@pytest.mark.skipif(importlib.util.find_spec("mujoco") is None, reason="MuJoCo not installed (pip install mujoco)")
def test_mujoco_model_is_the_bg_model():
    finger = mujoco_finger.finger_of(mujoco_finger.MODEL, mujoco_finger.TASK)
    model = fb.compile(mujoco_finger.MODEL)
    assert finger.paths == {"FDP": ["hook_A1", "hook_A2", "hook_A4", "ins_FDP"], "FDS": ["hook_A1", "hook_A2", "ins_FDS"]}
    sim = mujoco_finger.MujocoFinger(finger, 1e-4)
    assert np.allclose(sim.model.body_mass[1:], [b["m"] for b in finger.bones], rtol=0, atol=0)
    # the tendons' lengths at the initial posture, by MuJoCo's kinematics and by the .bg's bodies
    import mujoco
    sim.reset()
    mujoco.mj_forward(sim.model, sim.data)
    result = model.simulate(t_end=0.05, dt=mujoco_finger.DT_OUT, params=mujoco_finger.TASK, rtol=1e-10, atol=1e-13)
    for k, (name, path) in enumerate(finger.paths.items()):
        segments = [f"length_{name}_{i}" for i in range(1, len(path))]
        assert sim.data.ten_length[k] == pytest.approx(sum(result[s][0] for s in segments), rel=1e-12)
    # a short run: the two tools' joint angles agree to MuJoCo's first-order step error (~1e-3 deg here)
    angles = sim.run(t_end=0.05)
    ours = np.column_stack([result[f"theta_{j}"] for j in mujoco_finger.JOINTS])
    assert np.degrees(np.max(np.abs(ours[-1] - ours[0]))) > 5  # it flexes
    assert np.degrees(np.max(np.abs(angles - ours))) < 0.01


import bgt_chain  # noqa: E402


@pytest.mark.skipif(bgt_chain.unavailable() is not None, reason="no BondGraphTools venv (bench/bgt_chain.py --setup)")
def test_bondgraphtools_chain_agrees_with_ours(monkeypatch):
    monkeypatch.setattr(bgt_chain, "GRID", {"t_end": 2.0, "dt": 0.01})
    row = bgt_chain.compare(3, repeats=1, budget=0.0, skip=None)
    assert row["bgt"]["states"] == ["m1.p", "m2.p", "m3.p", "s1.q", "s2.q", "s3.q"]
    assert abs(row["x_final_tight"][0]) > 1e-3  # still moving at t_end: the comparison is not of zeros
    assert row["bgt_vs_ours_m"] < 1e-5 and row["bgt_error_m"] < 1e-5
