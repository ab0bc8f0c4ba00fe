"""The index-finger extensor-mechanism models (issue #5): every test runs on both variants,
models/finger/index_finger_planar.bg and models/finger/index_finger.bg (3-D), the two entry files
of the one hand-written source models/finger/finger.bg (tables and parameters shared).

What is checked, against things the compiler does not produce itself:
  * the interface the scenario scripts rely on (parameter and output names, topology.json points
    that exist as outputs);
  * energy: without any dissipator E_total - W_in is constant (to the solver tolerance); with all of
    them E_total + W_diss - W_in is constant;
  * statics: with constant tendon forces the finger comes to rest, and then Newton's laws hold for
    the finger as a whole (phalanges and the nodes on them), summed here from the model's outputs:
    the cartilage force at the MCP, the strings that cross from the metacarpal into the finger
    (tension times direction), and gravity balance in force (3-D: in all three components); in the
    plane the moment about the MCP, with its passive moment, balances too;
  * the behaviour list of finger_model.md, as signs and orderings (relative to a run with no tendon
    force, so that the passive settling under gravity is taken out);
  * the C path against the pure-Python reference (scikits.odes CVODE) on a short run.

Each model is compiled once (cold, ~20 s and ~60 s on a 2-core machine); tests/test_finger_agreement.py
checks that the 3-D variant kept in the sagittal plane solves the planar variant's equations.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import fingerbg_compiler as fb

ROOT = Path(__file__).resolve().parent.parent
MODELS = {"planar": ROOT / "models" / "finger" / "index_finger_planar.bg",
          "3d": ROOT / "models" / "finger" / "index_finger.bg"}
STATES = {"planar": 135, "3d": 185}
TOPOLOGY = ROOT / "models" / "finger" / "topology.json"
JOINTS = ("theta_MCP", "theta_PIP", "theta_DIP")
RUN = dict(rtol=1e-6, atol=1e-9, max_steps=10**5)
RAMP = 0.1  # [s] the tests' force ramp


@pytest.fixture(scope="module", params=sorted(MODELS))
def finger(request):
    model = fb.compile(MODELS[request.param])
    model.variant = request.param
    return model


def axes(finger):
    return "xyz" if finger.variant == "3d" else "xy"


@pytest.fixture(scope="module")
def baseline(finger):
    """No tendon force beyond the resting tone: the finger settles under gravity and its passive moments."""
    return finger.simulate(t_end=0.4, dt=1e-3, **RUN)


def run(finger, params, t_end=0.4, dt=1e-3, **kw):
    """The forces ramped over RAMP unless the test says otherwise (the model's default is constant)."""
    return finger.simulate(t_end=t_end, dt=dt, params={"t_ramp": RAMP, **params}, **{**RUN, **kw})


def change(result, baseline, name):
    """Final value of an angle relative to the passive run."""
    return result[name][-1] - baseline[name][-1]


def first_time_above(result, baseline, name, threshold, required=True):
    """The first time `name` is `threshold` more flexed than in the passive run (inf if never and not
    `required`)."""
    excess = result[name] - baseline[name]
    above = np.nonzero(excess > threshold)[0]
    if not len(above) and not required:
        return np.inf
    assert len(above), f"{name} never flexes by {threshold} rad"
    return result.t[above[0]]


# =====================================================================================================
# Interface
# =====================================================================================================

def test_topology_file_is_the_models_own_routing():
    """topology.json (the drawing paths the scenarios read) is the routing of the tables `segments`
    of models/finger/finger.bg, read with the compiler's parser: each string from the proximal end
    of its first segment through the distal end of each of its segments, in the table's order."""
    from fingerbg_compiler.syntax import parse_model, read_model_text

    source = ROOT / "models" / "finger" / "finger.bg"
    tables = {t.name: t for t in parse_model(read_model_text(source), str(source)).structure
              if type(t).__name__ == "TableDecl"}
    segments = tables["segments"]
    column = {name: k for k, name in enumerate(segments.columns)}
    paths: dict[str, list[str]] = {}
    for row in segments.rows:
        path = paths.setdefault(row[column["string"]], [row[column["a"]]])
        assert path[-1] == row[column["a"]], row  # the segments of a string are consecutive
        path.append(row[column["b"]])
    assert json.loads(TOPOLOGY.read_text()) == {**paths, "bones": ["MCP", "PIP", "DIP", "tip"]}


def test_interface_names_and_topology(finger):
    params = set(finger.parameter_names)
    for name in ("F_EDC", "F_EIP", "F_LUM", "F_DI", "F_PI", "F_FDP", "F_FDS", "t_ramp", "drive_mtu",
                 "a_EDC", "a_EIP", "a_FDP", "a_FDS", "mu_hook", "mu_bone", "sw_damp", "g"):
        assert name in params, name
    outputs = set(finger.output_names)
    for name in JOINTS + ("T_ES", "T_TE", "E_total", "W_diss", "W_in", "E_balance"):
        assert name in outputs or name in finger.state_names, name
    if finger.variant == "3d":
        assert "abd_MCP" in outputs and "lateral" in params
    for point in ("MCP", "PIP", "DIP", "tip"):
        assert {f"{point}_{ax}" for ax in axes(finger)} <= outputs
    topology = json.loads(TOPOLOGY.read_text())
    assert topology["bones"] == ["MCP", "PIP", "DIP", "tip"]
    tendons = {k: v for k, v in topology.items() if k != "bones"}
    assert {"EDC", "EIP", "LUM", "DI", "PI", "FDP", "FDS", "ES", "TE"} <= set(tendons)
    for path in tendons.values():
        for point in path:
            assert {f"{point}_{ax}" for ax in axes(finger)} <= outputs, point
    # every hook and node has its position as an output, every segment its tension
    top = {n for n in outputs if "." not in n}  # the model's own outputs, not its instances'
    assert sum(n.startswith("hook_") and n.endswith("_x") for n in top) == 13
    assert sum(n.startswith("node_") and n.endswith("_x") for n in top) == 5
    assert len([n for n in top if n.startswith("T_")]) == 38  # 31 segments + 7 tendon ends
    assert len(finger.state_names) == STATES[finger.variant]


def test_straight_finger_geometry(finger):
    """Joint centres of the initial posture from the segment lengths (An 1983) and the flexion angles."""
    p = {"th_MCP0": 0.0, "th_PIP0": 0.0, "th_DIP0": 0.0, "rest_MCP": 0.0, "rest_PIP": 0.0, "rest_DIP": 0.0}
    r = run(finger, {**p, "g": 0.0}, t_end=1e-3, dt=1e-3)
    np.testing.assert_allclose([r["PIP_x"][0], r["DIP_x"][0], r["tip_x"][0]],
                               [0.0436, 0.0436 + 0.0247, 0.0436 + 0.0247 + 0.0197], rtol=1e-12)
    np.testing.assert_allclose([r["PIP_y"][0], r["DIP_y"][0], r["tip_y"][0]], 0.0, atol=1e-15)
    if finger.variant == "3d":
        np.testing.assert_allclose([r["PIP_z"][0], r["DIP_z"][0], r["tip_z"][0]], 0.0, atol=1e-15)
    r = run(finger, {}, t_end=1e-3, dt=1e-3)
    # flexed posture: each bone turned palmarward (clockwise) by the sum of the flexion angles
    a1, a2, a3 = 0.35, 0.35 + 0.45, 0.35 + 0.45 + 0.2
    tip = 0.0436 * np.array([np.cos(a1), -np.sin(a1)]) + 0.0247 * np.array([np.cos(a2), -np.sin(a2)]) \
        + 0.0197 * np.array([np.cos(a3), -np.sin(a3)])
    np.testing.assert_allclose([r["tip_x"][0], r["tip_y"][0]], tip, rtol=1e-12)
    np.testing.assert_allclose([r[j][0] for j in JOINTS], [0.35, 0.45, 0.2], rtol=1e-12)


# =====================================================================================================
# Energy
# =====================================================================================================

def test_energy_is_conserved_without_dissipators(finger):
    """sw_damp = 0 and mu_hook = mu_bone = 0: no element dissipates; E_total changes only by the work of
    the drives.  The strings start pre-stretched and the nodes pressed in, so that the undamped lumps
    oscillate about taut strings instead of rattling through slack (which only costs events)."""
    params = dict(F_EDC=1.0, F_FDP=1.0, t_ramp=0.005, sw_damp=0, mu_hook=0, mu_bone=0,
                  F_tone=0.5, slack0=-2e-5, gap0=-5e-6)
    # rtol 1e-9: at 1e-8 the drift sat at the bound (planar: 1.017e-6 of the swing once the Jacobian program
    # changed only by rounding, under it before)
    r = run(finger, params, t_end=0.01, dt=2e-4, rtol=1e-9, atol=1e-11, max_steps=10**6)
    scale = np.ptp(r["E_total"])
    assert scale > 1e-3 and r["W_in"][-1] > 5e-4  # the drives did work and it was stored
    drift = np.ptp(r["E_total"] - r["W_in"])
    assert drift < 1e-6 * scale, drift / scale
    # nothing dissipated (W_diss includes the node contacts' power less their elastic energy: zero to
    # the integration error)
    assert np.ptp(r["W_diss"]) < 1e-6 * scale


def test_energy_balance_with_dissipators(finger):
    """Everything on (dampers, hook and bone friction): E_total + W_diss - W_in is constant, and the
    dissipated work is a sizeable part of the input."""
    params = dict(F_EDC=1.5, F_EIP=1.0, F_FDP=2.0, F_LUM=0.5, F_DI=0.5, mu_hook=0.2, mu_bone=0.2)
    r = run(finger, params, t_end=0.3, dt=1e-3, rtol=1e-8, atol=1e-11)
    assert np.ptp(r["E_balance"]) < 1e-6 * r["W_in"][-1]
    assert r["W_diss"][-1] > 0.1 * r["W_in"][-1]
    assert np.all(np.diff(r["W_diss"]) > -1e-9 * r["W_in"][-1])  # dissipation is never negative


# =====================================================================================================
# Statics
# =====================================================================================================

# strings that cross from the metacarpal side (fixed hooks, the hood node on the metacarpal head) into
# the finger: (segment, point on the finger it pulls)
CROSSING = [("LUM_1", "hook_LUM_P1"), ("DI_1", "hook_DI_P1"), ("PI_1", "hook_PI_P1"),
            ("FDP_1", "hook_A2"), ("FDS_1", "hook_A2"), ("RS", "node_r"), ("US", "node_u"), ("CS", "node_CS")]


def test_static_equilibrium_balances_the_loads(finger):
    params = dict(F_EDC=1.5, F_EIP=1.0, F_FDP=2.0, F_LUM=0.7, F_DI=0.5, F_PI=0.5, t_ramp=0)
    r = run(finger, params, t_end=1.0, dt=1e-3)
    p = finger.defaults
    end = -1
    ax = axes(finger)
    # at rest: the joint angles and every point of the finger stand still
    assert np.ptp(np.array([r[j][-50:] for j in JOINTS]), axis=1).max() < 1e-5
    points = [f"{p}_{a}" for p in ("PIP", "DIP", "tip", "node_r", "node_CS", "node_TE") for a in ax]
    assert np.ptp(np.array([r[n][-50:] for n in points]), axis=1).max() < 1e-7

    def vec(prefix):
        return np.array([r[f"{prefix}{a}"][end] for a in ax] + [0.0] * (3 - len(ax)))

    # force and moment (about the MCP centre, the origin) on the finger: phalanges + the nodes on them
    F = np.zeros(3)
    M = np.zeros(3)

    def add(force, at):
        nonlocal F, M
        F += force
        M += np.cross(at, force)

    # cartilage at the MCP: Fx, Fy(, Fz) is the force on the metacarpal side; the finger gets the opposite
    add(-vec("MCP_F"), vec("MCP_"))
    M[2] += -r["tau_MCP"][end]  # passive flexion moment on P1 (+ in flexion = clockwise)
    # strings from the metacarpal side pull their finger end back towards where they come from
    for seg, point in CROSSING:
        add(-r[f"T_{seg}"][end] * vec(f"g_{seg}.u_"), vec(f"{point}_"))
    g = p["g"]
    for bone, mass in (("P1", "m1"), ("P2", "m2"), ("P3", "m3")):
        centre = vec(f"{bone}.r_") if finger.variant == "planar" else vec(f"{bone}.r")
        add(np.array([0.0, -p[mass] * g, 0.0]), centre)
    for node in ("node_r", "node_u", "node_CS", "node_TE"):
        add(np.array([0.0, -p["m_node"] * g, 0.0]), vec(f"{node}_"))
    load = sum(abs(r[f"T_{seg}"][end]) for seg, _ in CROSSING)
    assert load > 3.0
    assert np.max(np.abs(F)) < 1e-6 * load, F
    if finger.variant == "planar":  # (the 3-D MCP's moment has ab/adduction and alignment parts too)
        assert abs(M[2]) < 1e-6 * load * 0.01, M  # moment arms ~1 cm
    # the loads are real: the MCP joint carries a compressive force of the order of the tendon loads
    assert np.hypot(r["MCP_Fx"][end], r["MCP_Fy"][end]) > 1.0
    assert r["MCP_Fx"][end] < 0  # the finger is pulled proximally into the metacarpal


# =====================================================================================================
# Behaviour (finger_model.md)
# =====================================================================================================

def test_long_extensors_extend_mcp_and_pip_dip_least(finger, baseline):
    r = run(finger, dict(F_EDC=2.0, F_EIP=1.5))
    d = {j: change(r, baseline, j) for j in JOINTS}
    assert d["theta_MCP"] < -0.05 and d["theta_PIP"] < -0.05 and d["theta_DIP"] < 0  # all extend
    assert abs(d["theta_DIP"]) < min(abs(d["theta_MCP"]), abs(d["theta_PIP"]))  # measured -0.25, -0.26, -0.17


def test_fdp_alone_flexes_pip_then_dip_then_mcp(finger, baseline):
    r = run(finger, dict(F_FDP=1.5))
    for threshold in (0.05, 0.1):
        t = {j: first_time_above(r, baseline, j, threshold) for j in JOINTS}
        assert t["theta_PIP"] < t["theta_DIP"] < t["theta_MCP"], t
    d = {j: change(r, baseline, j) for j in JOINTS}
    assert d["theta_PIP"] > d["theta_DIP"] > d["theta_MCP"] > 0


def test_with_intrinsic_load_mcp_flexes_first(finger, baseline):
    r = run(finger, dict(F_FDP=1.5, F_LUM=1.0, F_DI=1.0, F_PI=1.0))
    alone = run(finger, dict(F_FDP=1.5))
    for threshold in (0.05, 0.1):
        # (an IP joint the intrinsics keep from flexing that far has not flexed first: since the
        # calibration's stiffer lateral bands, the 3-D DIP stays within 0.1 rad)
        t = {j: first_time_above(r, baseline, j, threshold, required=j == "theta_MCP") for j in JOINTS}
        assert t["theta_MCP"] < min(t["theta_PIP"], t["theta_DIP"]), t
    assert change(r, baseline, "theta_MCP") > change(alone, baseline, "theta_MCP")
    assert change(r, baseline, "theta_PIP") < change(alone, baseline, "theta_PIP")


def test_intrinsics_flex_mcp_and_extend_the_ip_joints(finger, baseline):
    r = run(finger, dict(F_LUM=1.0, F_DI=1.5, F_PI=1.5))
    assert change(r, baseline, "theta_MCP") > 0.05
    assert change(r, baseline, "theta_PIP") < -0.05
    assert change(r, baseline, "theta_DIP") < -0.05


def test_extensor_to_interosseous_ratio_shifts_tension_from_es_to_te(finger):
    """At a fixed total (EDC + DI = 3 N) a larger interosseous share sends a larger part of the
    extensor tension to the terminal extensor.  In 3-D the radial band node is where two lines cross:
    the hood's radial slip and the medial slip (pulling it medially), the interosseous and the lateral
    band (pulling it laterally); it slides sideways towards the line that pulls harder, which then
    carries the load on (measured: the TE share T_TE/(T_ES + T_TE) 0.21 -> 0.37 -> 0.45).  In the plane
    the node cannot move sideways and the effect is small (~1 %): the medial slip and the lateral band
    leave it in nearly the same direction."""
    shares = []
    for f_edc in (3.0, 1.5, 0.5):
        r = run(finger, dict(F_EDC=f_edc, F_DI=3.0 - f_edc), t_end=0.4, dt=0.01)
        shares.append(r["T_TE"][-1] / (r["T_ES"][-1] + r["T_TE"][-1]))
    assert shares[0] < shares[1] < shares[2], shares


def _chain(finger, params, forces, t_each):
    """Constant forces held for t_each each, every run started from the previous final state."""
    finals, initial, t0 = [], None, 0.0
    for force in forces:
        r = finger.simulate(t_end=t0 + t_each, dt=t_each / 50, t0=t0,
                            params={**params, "F_FDP": force, "t_ramp": 0}, initial=initial, **RUN)
        finals.append({j: r[j][-1] for j in JOINTS} | {"T_TE": r["T_TE"][-1], "W_diss": r["W_diss"][-1]})
        initial = {n: r[n][-1] for n in finger.state_names}
        t0 += t_each
    return finals


def test_hook_friction_gives_hysteresis(finger):
    """FDP loaded 1 N -> 3 N -> 1 N: with hook friction the finger stays more flexed at 1 N after the
    unloading than before it (the pulleys hold tension back); without hook friction both are the same
    equilibrium.  (mu_bone stays at its default: with mu_bone = 0 too, a node whose bands go slack,
    as the terminal-extensor node does in strong flexion, slides away over its bone under gravity,
    and the unloaded finger does not return to the same network configuration.)"""
    out = {}
    for mu in (0.0, 0.3):
        out[mu] = _chain(finger, dict(mu_hook=mu), (1.0, 3.0, 1.0), 0.3)
    loading, unloading = out[0.3][0], out[0.3][2]
    assert unloading["theta_PIP"] - loading["theta_PIP"] > 0.02  # measured 0.06 rad
    assert unloading["theta_DIP"] - loading["theta_DIP"] > 0.02
    no_fric = out[0.0]
    assert abs(no_fric[2]["theta_PIP"] - no_fric[0]["theta_PIP"]) < 0.1 * (unloading["theta_PIP"]
                                                                           - loading["theta_PIP"])


def test_mtu_drive_extends_and_keeps_the_energy_balance(finger, baseline):
    r = run(finger, dict(drive_mtu=1, a_EDC=0.2, a_EIP=0.2, a_FDP=0.005, a_FDS=0.005))
    assert change(r, baseline, "theta_MCP") < -0.1
    # the tendon end carries the MTU's force once at rest (the end lump and damper take nothing)
    assert r["T_EDC"][-1] == pytest.approx(r["mtu_EDC.F"][-1], rel=1e-3)
    assert np.ptp(r["E_balance"]) < 1e-6 * r["W_in"][-1]


# =====================================================================================================
# C against the pure-Python reference
# =====================================================================================================

@pytest.fixture(scope="module")
def reference(finger):
    return finger.reference()  # ~30-45 s to build for this model


def test_c_matches_reference(finger, reference):
    """The right-hand side agrees to round-off at perturbed states, and a 5 ms run (the strings taking up
    their slack, the nodes meeting their bones, EDC + EIP ramping) agrees event by event.  """
    params = dict(F_EDC=2.0, F_EIP=1.5, t_ramp=RAMP)
    ref = reference
    p = finger.parameter_vector(params)
    x0 = finger.initial_state(p)
    np.testing.assert_allclose(x0, ref.initial_state(p), rtol=1e-15, atol=0)
    rng = np.random.default_rng(5)
    for _ in range(3):
        x = x0 + np.maximum(np.abs(x0), 1e-3) * 1e-3 * rng.normal(size=x0.size)
        a, b = finger.rhs(1e-3, x, params), ref.rhs(1e-3, x, params)
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10 * np.max(np.abs(b)))
    tight = dict(rtol=1e-8, atol=1e-11, max_steps=10**6)
    c = finger.simulate(t_end=5e-3, dt=1e-3, params=params, **tight)
    r = ref.simulate(t_end=5e-3, dt=1e-3, params=params, **tight)
    assert len(c.events) > 50  # the strings have taken up their slack
    # the same switches in the same order, at the same times to well within the event tolerance
    assert [(e.surface, e.direction) for e in c.events] == [(e.surface, e.direction) for e in r.events]
    np.testing.assert_allclose([e.t for e in c.events], [e.t for e in r.events], rtol=0, atol=1e-8)
    for name in JOINTS + ("T_EDC", "T_ES", "T_TE", "node_hood_y", "E_total", "W_in"):
        # a tension is a stiff spring's force (k ~1e5 N/m on a stretch controlled to ~1e-11 m): it is
        # compared to 1e-5 of the drive's 2 N as well as of itself
        scale = max(np.max(np.abs(r[name])), 2.0 if name.startswith("T_") else 0.0)
        assert np.max(np.abs(c[name] - r[name])) <= 1e-5 * scale + 1e-12, name


def test_c_path_does_not_depend_on_the_output_grid(finger):
    tight = dict(rtol=1e-8, atol=1e-11, max_steps=10**6)
    a = finger.simulate(t_end=0.02, dt=1e-3, params=dict(F_EDC=2.0, F_EIP=1.5, t_ramp=RAMP), **tight)
    b = finger.simulate(t_end=0.02, dt=1e-4, params=dict(F_EDC=2.0, F_EIP=1.5, t_ramp=RAMP), **tight)
    assert [round(e.t, 7) for e in a.events] == [round(e.t, 7) for e in b.events]
    for name in JOINTS + ("T_TE", "T_ES"):
        assert abs(a[name][-1] - b[name][-1]) <= 1e-6 * np.max(np.abs(b[name])), name



# Regression: the C runtime recorded every root CVODE returned, and at 1.27 ms of scenario 1 (rtol
# 1e-8) the planar finger's US slip was "taken up" twice, 1.4e-17 s apart (after the restart the state
# lay a hair back across the surface it had just left).  An event is a change of mode: per surface
# the recorded directions alternate, in the C path as in the reference.
def test_events_are_changes_of_mode(finger):
    r = finger.simulate(t_end=0.02, dt=0.01, params=dict(F_EDC=4.0, F_EIP=3.0, t_ramp=0.2),
                        rtol=1e-8, atol=1e-10, max_steps=10**6)
    assert len(r.events) > 20
    last = {}
    for e in r.events:
        assert last.get(e.surface) != e.direction, (e.t, e.description)
        last[e.surface] = e.direction

# Regression (a strict xfail until main was merged; fixed there, presumably by c3655ff "Reference
# simulators settle modes like the C runtime"): the reference's path depended on its output grid.  EDC + EIP ramped, rtol 1e-8: with
# outputs every 0.1 ms node_r's normal law left its surface k delta - c v_N = 0 at 1.0521 ms instead of
# 1.1673 ms and the run ended elsewhere (T_TE at 20 ms: 0.19 N against 0.37 N).
def test_reference_does_not_depend_on_the_output_grid(reference):
    tight = dict(rtol=1e-8, atol=1e-11, max_steps=10**6)
    params = dict(F_EDC=2.0, F_EIP=1.5, t_ramp=RAMP)
    coarse = reference.simulate(t_end=3e-3, dt=1e-3, params=params, **tight)
    fine = reference.simulate(t_end=3e-3, dt=1e-4, params=params, **tight)
    assert [round(e.t, 7) for e in coarse.events] == [round(e.t, 7) for e in fine.events]


# Regression (a strict xfail until main was merged; fixed there, presumably by 3c1a009 "settle a mode
# with a two-step Euler probe"): an unloaded tendon (F_tone = 0) dragged at ~zero tension sits on its slack switch (stretch
# ~1e-17); after a restart the spring's mode was frozen 'slack' although the stretch was positive, no
# root was found as it grew, and the free segment stretched by mm without acting on its end: energy
# was created (E_total + W_diss - W_in drifted by ~0.2 J in 1 s).  The model keeps F_tone = 0.05 N.
def test_unloaded_tendon_on_its_slack_switch_keeps_the_energy_balance(finger):
    if finger.variant == "3d":
        pytest.skip("a runtime regression, covered by the planar variant; the 3-D finger with F_tone = 0 drags "
                    "an unloaded string along its slack switch until the runtime stops with FBG_ERR_CHATTER "
                    "(at 0.9 s): the sliding mode the model's resting tone F_tone exists to avoid")
    r = run(finger, dict(F_EDC=2.0, F_EIP=1.5, F_tone=0.0), t_end=1.0, dt=0.01)
    assert np.ptp(r["E_balance"]) < 1e-6 * r["W_in"][-1]


def test_interossei_abduct_and_adduct_the_mcp(finger):
    """3-D only: the dorsal interosseous (radial side) turns the MCP radially (abduction of the index
    finger, abd_MCP > 0), the palmar interosseous (ulnar side) ulnarly; the long extensors, nearly in
    the sagittal plane, hardly at all."""
    if finger.variant != "3d":
        pytest.skip("the planar MCP has no ab/adduction")
    di = run(finger, dict(F_DI=1.5), t_end=0.3, dt=0.01)
    pi = run(finger, dict(F_PI=1.5), t_end=0.3, dt=0.01)
    ext = run(finger, dict(F_EDC=1.5), t_end=0.3, dt=0.01)
    assert di["abd_MCP"][-1] > 0.01 and pi["abd_MCP"][-1] < -0.01
    assert abs(ext["abd_MCP"][-1]) < 0.3 * min(di["abd_MCP"][-1], -pi["abd_MCP"][-1])
