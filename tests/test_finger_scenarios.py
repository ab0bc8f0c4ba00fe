"""The finger scenarios (models/finger/scenarios/) run end to end with a short t_end.

Each scenario's main() runs on the planar finger model (skipped while
models/finger/index_finger_planar.bg does not exist), or, while it is missing (or with
FINGER_STANDIN=1 in the environment), on the kinematic stand-in of tests/finger_standin/ (which only checks the
scripts' plumbing, never the finger's behaviour):
the CSV and PNG files are written, the time-series CSVs have the columns t, states, outputs, all
numbers are finite, and the summaries of scenarios 2 and 3 have the right structure.  No tuned
numbers are asserted.
"""
from __future__ import annotations

import csv
import importlib
import math
import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCENARIOS = REPO / "models" / "finger" / "scenarios"
PLANAR = REPO / "models" / "finger" / "index_finger_planar.bg"
STANDIN = Path(__file__).resolve().parent / "finger_standin"

sys.path.insert(0, str(SCENARIOS))
pytest.importorskip("matplotlib")

MODELS = {
    "planar": ["--variant", "planar"],
    "standin": ["--model", str(STANDIN / "standin_planar.bg"), "--topology", str(STANDIN / "topology.json")],
}

# short runs: (module, extra arguments)
RUNS = {
    1: ("scenario1_extensors", ["--t-end", "0.05", "--t-ramp", "0.03"]),
    2: ("scenario2_flexion_order", ["--t-end", "0.06", "--t-ramp", "0.03", "--dt", "0.002"]),
    3: ("scenario3_ratio_sweep", ["--t-end", "0.04", "--t-ramp", "0.02", "--points", "3"]),
    4: ("scenario4_hook_friction", ["--t-end", "0.06", "--steps", "1"]),
    5: ("scenario5_band_shift", ["--t-end", "0.04", "--t-ramp", "0.02", "--points", "2"]),
    6: ("scenario6_split", ["--points", "2", "--ip-max", "30", "--mcp", "0"]),
}


@pytest.fixture(params=list(MODELS))
def model_args(request):
    """The planar finger model; the stand-in only while the planar model is missing (it checks the
    scripts' plumbing, and compiling the real model already dominates the test time)."""
    if request.param == "planar" and not PLANAR.exists():
        pytest.skip(f"{PLANAR.relative_to(REPO)} does not exist yet")
    if request.param == "standin" and PLANAR.exists() and not os.environ.get("FINGER_STANDIN"):
        pytest.skip("the planar finger model exists (FINGER_STANDIN=1 runs the stand-in too)")
    return request.param, MODELS[request.param]


def run(n: int, model_args, out: Path) -> dict:
    module, extra = RUNS[n]
    main = importlib.import_module(module).main
    return main(model_args[1] + ["--out", str(out)] + extra)


def read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


def check_files(out: Path, n: int) -> tuple[list[Path], list[Path]]:
    csvs = sorted(out.glob(f"scenario{n}_*.csv"))
    pngs = sorted(out.glob(f"scenario{n}_*.png"))
    assert csvs, f"scenario {n} wrote no CSV"
    assert pngs, f"scenario {n} wrote no PNG"
    for p in pngs:
        assert p.stat().st_size > 1000 and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    return csvs, pngs


def check_timeseries_csv(path: Path) -> None:
    """Header t, states, outputs (those of the model the scenario compiled), finite numbers."""
    import scenario_common as sc

    header, rows = read_csv(path)
    assert header[0] == "t"
    assert any(header == ["t", *m.state_names, *m.output_names] for m in sc._COMPILED.values())
    for name in ("theta_MCP", "theta_PIP", "theta_DIP", "W_diss", "E_total"):
        assert name in header
    assert any(h.startswith("T_") for h in header)
    assert len(rows) >= 2
    for row in rows:
        assert len(row) == len(header)
        assert all(math.isfinite(float(v)) for v in row), path
    t = [float(r[0]) for r in rows]
    assert all(b >= a for a, b in zip(t, t[1:]))


def check_table_csv(path: Path, columns: list[str], allow_inf: tuple[str, ...] = ()) -> list[dict]:
    header, rows = read_csv(path)
    for c in columns:
        assert c in header, (c, header)
    table = [dict(zip(header, r)) for r in rows]
    for row in table:
        for k, v in row.items():
            try:
                x = float(v)
            except ValueError:
                continue  # a label column (scenario 4's branch)
            assert math.isfinite(x) or (k in allow_inf and x == math.inf), (path, k, v)
    return table


def test_scenario1_extensors(model_args, tmp_path):
    summary = run(1, model_args, tmp_path)
    csvs, _ = check_files(tmp_path, 1)
    check_timeseries_csv(tmp_path / "scenario1_extensors.csv")
    assert set(summary["final_deg"]) == {"MCP", "PIP", "DIP"}
    assert sorted(summary["order_of_extension"]) == ["DIP", "MCP", "PIP"]
    assert all(math.isfinite(v) for v in summary["final_deg"].values())


def test_scenario2_flexion_order(model_args, tmp_path):
    summary = run(2, model_args, tmp_path)
    check_files(tmp_path, 2)
    for name in ("scenario2_fdp_alone.csv", "scenario2_fdp_intrinsic.csv"):
        check_timeseries_csv(tmp_path / name)
    assert (tmp_path / "scenario2_flexion_order_angles.png").exists()
    assert set(summary["runs"]) == {"fdp_alone", "fdp_intrinsic"}
    for run_summary in summary["runs"].values():
        times = run_summary["crossing_time_s"]
        assert set(times) == {"MCP", "PIP", "DIP"}
        for t in times.values():
            assert t is None or 0 <= t <= 0.06 + 1e-9
        order = run_summary["order"]
        assert len(set(order)) == len(order) and set(order) <= {"MCP", "PIP", "DIP"}
        assert order == sorted(order, key=lambda j: times[j])
        assert set(order) == {j for j, t in times.items() if t is not None}
    assert summary["runs"]["fdp_intrinsic"]["params"]["F_LUM"] > 0
    assert summary["runs"]["fdp_alone"]["params"]["F_LUM"] == 0


def test_scenario3_ratio_sweep(model_args, tmp_path):
    summary = run(3, model_args, tmp_path)
    check_files(tmp_path, 3)
    table = check_table_csv(tmp_path / "scenario3_ratio_sweep.csv",
                            ["share_EDC", "ratio_EDC_DI", "T_ES", "T_TE", "theta_PIP_deg"], allow_inf=("ratio_EDC_DI",))
    assert len(table) == 3
    for name in ("share_EDC", "T_ES", "T_TE", "ES_fraction"):
        assert len(summary[name]) == 3
    assert summary["share_EDC"] == sorted(summary["share_EDC"])
    assert summary["share_EDC"][0] == 0 and summary["share_EDC"][-1] == 1
    assert all(math.isfinite(v) for v in summary["T_ES"] + summary["T_TE"])
    for s in summary["share_EDC"]:
        check_timeseries_csv(tmp_path / f"scenario3_share_{s:.2f}.csv")


def test_scenario4_hook_friction(model_args, tmp_path):
    summary = run(4, model_args, tmp_path)
    csvs, _ = check_files(tmp_path, 4)
    table = check_table_csv(tmp_path / "scenario4_hook_friction.csv",
                            ["mu_hook", "step", "branch", "F_applied", "T_insertion", "W_diss"])
    assert len(table) == 2 * 2  # two runs of 1 step up + 1 down
    ts = [p for p in csvs if p.name.startswith("scenario4_mu_")]
    assert len(ts) == 2
    for p in ts:
        check_timeseries_csv(p)
    assert len(summary["runs"]) == 2
    for r in summary["runs"].values():
        assert math.isfinite(r["W_diss_J"]) and math.isfinite(r["max_gap_N"])


def test_scenario5_band_shift(model_args, tmp_path):
    summary = run(5, model_args, tmp_path)
    check_files(tmp_path, 5)
    table = check_table_csv(tmp_path / "scenario5_band_shift.csv",
                            ["shift_mm", "theta_PIP_deg", "PIP_extension_change_deg"])
    assert len(table) == 2
    assert summary["hook_parameters"]
    assert summary["PIP_extension_change_deg"][0] == 0
    assert math.isfinite(summary["slope_deg_per_mm"])


def test_scenario6_split(model_args, tmp_path):
    if model_args[0] == "standin":
        pytest.skip("scenario 6 holds the finger's joints in steady states: the kinematic stand-in has no network")
    summary = run(6, model_args, tmp_path)
    check_files(tmp_path, 6)
    table = check_table_csv(tmp_path / "scenario6_split_planar.csv", ["MCP_deg", "PIP_deg", "T_TE", "T_ES", "TE_per_ES"])
    assert len(table) == 2 * 3  # IP 0 and 30 under three loads
    rows = summary["planar"]["rows"]
    assert [r["PIP_deg"] for r in rows] == [0, 0, 0, 30, 30, 30]
    for r in rows:
        assert r["TE_per_ES"] == pytest.approx(r["T_TE"] / r["T_ES"], rel=1e-9)


def test_no_stand_in_by_default():
    """The scenario scripts use the real finger model unless told otherwise."""
    import scenario_common as sc

    parsed = sc.parser("x", 1.0, 0.1).parse_args([])
    assert parsed.model is None and parsed.variant == "3d"
    assert sc.MODEL_FILES["planar"] == PLANAR
    for module, _ in RUNS.values():
        assert "standin" not in (SCENARIOS / f"{module}.py").read_text()
    assert "standin" not in (SCENARIOS / "scenario_common.py").read_text()
