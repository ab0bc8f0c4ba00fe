"""The finger calibrated to Lee et al. 2008 (issue 16, item 6): the issue's acceptance checks, computed
by the model at the values in models/finger/finger.bg (nothing here is a stored result).

* The terminal : central slip force ratio T_TE/T_ES in 1.4-2.0 near extension under EDC alone, EIP
  alone and both (4 N each), and in at least three held postures; the slip forces fall as the IP joints
  flex (Lee's statements; models/finger/calibrate.py holds the finger with Model.steady_state(fixed=...)).
* The held steady state is the rest of the dynamics: a long simulation with the joints made very stiff
  springs about the posture (CVODE, an independent solver) ends at the same slip forces.
* With 15 N on any single tendon no joint passes its range-of-motion limit by more than 3 degrees
  (simulated runs, the limit law of finger.bg).
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "models" / "finger"))
import calibrate as cal  # noqa: E402

import fingerbg_compiler as fb  # noqa: E402

LOW, HIGH = cal.RATIO_BAND


# Measured at the file's values (band stiffnesses and retinacular tissue fitted on the planar variant; the 3-D
# variant is compiled without the tissue, calibrate.DEFINES): the 3-D finger's held split is far from Lee's
# (single-tendon ratio 0.80-0.92; with the planar tissue values its single-tendon held states are not solved).
# A strict expected failure, which turns into a failure once the 3-D variant reaches the band.
NOT_REACHED_3D = ("not reached in 3-D (issue 16 item 6): the band stiffnesses and the tissue are fitted on the planar "
                  "variant and do not carry over (the 3-D band nodes sit beside P1 and carry the hood's force to the "
                  "central slip)")


def check(variant: str, ok: bool, detail) -> None:
    """assert ok, but for the 3-D variant, where the target is known not to be reached (strict)."""
    if variant == "3d":
        if ok:
            pytest.fail("the 3-D variant now reaches the target: drop its expected failure")
        pytest.xfail(f"{NOT_REACHED_3D}: {detail}")
    assert ok, detail


@pytest.fixture(scope="module", params=["planar", "3d"])
def finger(request, fingerbg_cache):
    return request.param, cal.compile_variant(request.param)


def test_ratio_near_extension_under_each_load(finger):
    variant, model = finger
    ratios = {}
    for load in cal.LOADS:
        try:
            ss = cal.held_split(model, (0, 0, 0), load)
        except fb.SteadyStateError as exc:
            ratios[load] = str(exc)[:100]
            continue
        assert ss["TE_per_ES"] == pytest.approx(ss["T_TE"] / ss["T_ES"], rel=1e-6)
        ratios[load] = ss["T_TE"] / ss["T_ES"]
    check(variant, all(isinstance(r, float) and LOW <= r <= HIGH for r in ratios.values()), ratios)


@pytest.fixture(scope="module")
def table(finger):
    return finger[0], cal.split_table(finger[1], postures=cal.POSTURES)


def test_ratio_in_the_band_in_three_held_postures(table):
    variant, rows = table
    inside = {(r["MCP_deg"], r["PIP_deg"], r["DIP_deg"]) for r in rows
              if all(LOW <= q["TE_per_ES"] <= HIGH for q in rows
                     if (q["MCP_deg"], q["PIP_deg"], q["DIP_deg"]) == (r["MCP_deg"], r["PIP_deg"], r["DIP_deg"]))}
    check(variant, len(inside) >= 3, [(r["MCP_deg"], r["PIP_deg"], r["load"], round(r["TE_per_ES"], 3)) for r in rows])


def test_the_slip_forces_fall_with_ip_flexion(table):
    """Lee's (L2), at MCP 0 and 45 deg under each load: T_TE and T_ES fall from IP 0 to 30 to 60 deg."""
    variant, rows = table
    rising = []
    for mcp in (0, 45):
        for load in cal.LOADS:
            series = sorted((r for r in rows if r["MCP_deg"] == mcp and r["load"] == load), key=lambda r: r["PIP_deg"])
            for slip in ("T_TE", "T_ES"):
                values = [r[slip] for r in series]
                if not all(b < a for a, b in zip(values, values[1:])):
                    rising.append((mcp, load, slip, [round(v, 3) for v in values]))
    check(variant, not rising, rising)


def test_mcp_flexion_lowers_the_slip_forces_by_more_than_30_percent(table):
    """Lee's (L3): with the IP joints straight, MCP 45 deg against MCP 0, under each load."""
    variant, rows = table
    at = {(r["MCP_deg"], r["load"]): r for r in rows if r["PIP_deg"] == 0}
    falls = {(load, slip): at[(45, load)][slip] / at[(0, load)][slip] for load in cal.LOADS for slip in ("T_TE", "T_ES")}
    check(variant, all(f < 0.7 for f in falls.values()), {k: round(v, 3) for k, v in falls.items()})


def test_held_state_is_the_rest_of_a_stiffly_held_simulation(finger):
    variant, model = finger
    posture, load = (0, 30, 30), "both"
    try:
        ss = cal.held_split(model, posture, load)
    except fb.SteadyStateError as exc:
        check(variant, False, f"no held steady state: {exc}")
    params = cal.experiment_params(posture, load)
    stiff = {f"k_{j}": 300.0 for j in cal.JOINTS} | {f"b_{j}": 0.1 for j in cal.JOINTS}
    stiff |= {f"rest_{j}": math.radians(a) for j, a in zip(cal.JOINTS, posture)}
    run = model.simulate(t_eval=[0.0, 1.5], params=params | stiff | {"t_ramp": 0.05}, rtol=1e-9, atol=1e-11,
                         max_steps=10**7)
    held_angle = max(abs(run[f"theta_{j}"][-1] - math.radians(a)) for j, a in zip(cal.JOINTS, posture))
    assert held_angle < 1e-3  # (the moments over 300 N m/rad)
    for slip in ("T_TE", "T_ES"):  # the slip forces move by ~1e-3 per mrad of posture
        assert run[slip][-1] == pytest.approx(ss[slip], rel=5e-3), (variant, slip)


def test_joint_limits_hold_under_15_N_on_any_single_tendon(finger):
    variant, model = finger
    over = cal.overshoot(model)
    worst = max(v for by in over.values() for v in by.values())
    assert worst <= cal.OVERSHOOT_LIMIT_DEG, (variant, over)
    assert worst > -5.0  # (some tendon drives a joint to its limit: the check is not vacuous)
    assert np.isfinite(worst)


def test_the_fit_guesses_at_its_start_values(fingerbg_cache):
    """calibrate(neutral=True) starts at EA for every band: its warm starts are loaded runs at those values,
    so that each is near the held steady state there (not near the file's values: the bug of `--neutral`)."""
    model = cal.compile_variant("planar")
    neutral = {name: model.defaults["EA"] for name in cal.FITTED}
    (experiment, *_) = cal.fit_data(model, postures=((0, 0, 0),), start=neutral)
    held = cal.held_split(model, (0, 0, 0), "EDC", neutral)
    at_file = cal.held_split(model, (0, 0, 0), "EDC")
    guessed = float(experiment["guess"]["T_TE"][-1])
    assert abs(held["T_TE"] - at_file["T_TE"]) > cal.ACCEPT * abs(held["T_TE"])  # (the start matters)
    assert guessed == pytest.approx(held["T_TE"], rel=cal.ACCEPT)
    assert experiment["params"] == cal.experiment_params((0, 0, 0), "EDC")  # (the fit sets the bands itself)
