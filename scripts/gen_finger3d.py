"""Generate models/finger/index_finger.bg (the 3-D index finger) and models/finger/topology3d.json.

The model text is deterministic; edit this generator (the geometry tables below), not the .bg file.
Run:  python scripts/gen_finger3d.py
"""
from __future__ import annotations

import json
import os
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "models" / "finger"

# ------------------------------------------------------------------------------------------------
# bones: name, Body kind, length parameter, centre of mass x (expression), points (name, a, b, c) in
# body axes from the centre of mass (expressions of parameters)
# ------------------------------------------------------------------------------------------------
BONES = {
    "P1": dict(kind="Body8", m="m_P1", J=("J1_P1", "J2_P1", "J3_P1"), x="L1/2", points=[
        ("MCP", "-L1/2", "0", "0"),
        ("PIP", "L1/2", "0", "0"),
        ("ES_P1", "0.1*L1", "y_ES_P1", "0"),
        ("LB_P1r", "L1/2 - 0.002", "0.18*L2", "0.27*L2"),
        ("LB_P1u", "L1/2 - 0.002", "0.13*L2", "-0.31*L2"),
        ("FDP_P1a", "-L1/2 + 0.008", "-y_A2", "0"),
        ("FL_P1b", "L1/2 - 0.004", "-y_A3", "0"),
        ("FDS_P1a", "-L1/2 + 0.010", "-y_A2 - 0.0015", "0")]),
    "P2": dict(kind="Body6", m="m_P2", J=("J1_P2", "J2_P2", "J3_P2"), x="L1 + L2/2", points=[
        ("PIP", "-L2/2", "0", "0"),
        ("DIP", "L2/2", "0", "0"),
        ("ins_ES", "-L2/2 + 0.1*L2", "y_ins_ES", "0"),
        ("TE_P2", "L2/2 - 0.002", "y_TE_P2", "0"),
        ("FDP_P2", "0", "-y_A4", "0"),
        ("ins_FDS", "-L2/2 + 0.004", "-0.004", "0")]),
    "P3": dict(kind="Body3", m="m_P3", J=("J1_P3", "J2_P3", "J3_P3"), x="L1 + L2 + L3/2", points=[
        ("DIP", "-L3/2", "0", "0"),
        ("ins_TE", "-L3/2 + 0.002", "0.199*L3", "0"),
        ("ins_FDP", "-L3/2 + 0.004", "-0.0035", "0")]),
}
# fixed points on the metacarpal (ground), {0} coordinates
GROUND = {
    "EDC_0": ("-0.10", "0.008", "0"), "EDC_MC": ("-0.010", "0.0085", "0"),
    "EIP_0": ("-0.10", "0.008", "-0.003"), "EIP_MC": ("-0.010", "0.0085", "-0.002"),
    "LUM_0": ("-0.06", "-0.008", "0.008"), "LUM_MC": ("-0.006", "-0.005", "0.0085"),
    "DI_0": ("-0.06", "0", "0.011"), "DI_MC": ("-0.006", "-0.002", "0.0095"),
    "PI_0": ("-0.06", "0", "-0.011"), "PI_MC": ("-0.006", "-0.002", "-0.0095"),
    "FDP_0": ("-0.10", "-0.009", "0"), "FDP_MC": ("-0.008", "-0.0095", "0"),
    "FDS_0": ("-0.10", "-0.011", "0"), "FDS_MC": ("-0.008", "-0.0115", "0"),
}
# floating nodes: name, bone (None: metacarpal = ground), initial position ({0}), surface
NODES = {
    "hood": dict(bone=None, pos=("0.002", "sqrt((R_hood + 5e-6)^2 - 0.002^2)", "0"),
                 surf=dict(Ra="R_hood", Rb="R_hood", Rc="R_hood", cyl="0")),
    "band_r": dict(bone="P1", pos=("L1/2", "0.003", "Rc_P1*sqrt(1 - (0.003/Rb_P1)^2) + 5e-6"),
                   surf=dict(Ra="1", Rb="Rb_P1", Rc="Rc_P1", cyl="1")),
    "band_u": dict(bone="P1", pos=("L1/2", "0.003", "-Rc_P1*sqrt(1 - (0.003/Rb_P1)^2) - 5e-6"),
                   surf=dict(Ra="1", Rb="Rb_P1", Rc="Rc_P1", cyl="1")),
    "TE": dict(bone="P2", pos=("L1 + L2/2", "Rb_P2 + 5e-6", "0"),
               surf=dict(Ra="1", Rb="Rb_P2", Rc="Rc_P2", cyl="1")),
}
# strings: name, definition, points (proximal -> distal), drive (force parameter or None), EA, output name
STRINGS = [
    ("edc", "FPulled1", ["g:EDC_0", "g:EDC_MC", "n:hood"], "EDC", "EA_ext", [("T_EDC", "T0")]),
    ("eip", "FPulled1", ["g:EIP_0", "g:EIP_MC", "n:hood"], "EIP", "EA_ext", [("T_EIP", "T0")]),
    ("lum", "FPulled1", ["g:LUM_0", "g:LUM_MC", "n:band_r"], "LUM", "EA_int", [("T_LUM", "T0")]),
    ("di", "FPulled1", ["g:DI_0", "g:DI_MC", "n:band_r"], "DI", "EA_int", [("T_DI", "T0")]),
    ("pi", "FPulled1", ["g:PI_0", "g:PI_MC", "n:band_u"], "PI", "EA_int", [("T_PI", "T0")]),
    ("fdp", "FPulled4", ["g:FDP_0", "g:FDP_MC", "b:P1:FDP_P1a", "b:P1:FL_P1b", "b:P2:FDP_P2", "b:P3:ins_FDP"],
     "FDP", "EA_flex", [("T_FDP", "T0"), ("T_FDP_ins", "T4")]),
    ("fds", "FPulled3", ["g:FDS_0", "g:FDS_MC", "b:P1:FDS_P1a", "b:P1:FL_P1b", "b:P2:ins_FDS"],
     "FDS", "EA_flex", [("T_FDS", "T0"), ("T_FDS_ins", "T3")]),
    ("es", "FString1", ["n:hood", "b:P1:ES_P1", "b:P2:ins_ES"], None, "EA_ES", [("T_ES", "T1"), ("T_ES_prox", "T0")]),
    ("lsr", "FString0", ["n:hood", "n:band_r"], None, "EA_slip", [("T_LS_r", "T0")]),
    ("lsu", "FString0", ["n:hood", "n:band_u"], None, "EA_slip", [("T_LS_u", "T0")]),
    ("lbr", "FString1", ["n:band_r", "b:P1:LB_P1r", "n:TE"], None, "EA_LB", [("T_LB_r", "T0"), ("T_LB_r_dist", "T1")]),
    ("lbu", "FString1", ["n:band_u", "b:P1:LB_P1u", "n:TE"], None, "EA_LB", [("T_LB_u", "T0"), ("T_LB_u_dist", "T1")]),
    ("te", "FString1", ["n:TE", "b:P2:TE_P2", "b:P3:ins_TE"], None, "EA_TE", [("T_TE", "T1"), ("T_TE_prox", "T0")]),
]
MTUS = {"EDC": ("Fmax_EDC", "lopt_EDC"), "EIP": ("Fmax_EIP", "lopt_EIP"),
        "FDP": ("Fmax_FDP", "lopt_FDP"), "FDS": ("Fmax_FDS", "lopt_FDS")}
JOINTS = [("mcp", "Joint2", None, "P1", "MCP"), ("pip", "Hinge", "P1", "P2", "PIP"), ("dip", "Hinge", "P2", "P3", "DIP")]

PARAMS = '''# ================================================================================================
# Parameters (SI units).  Sources: finger_model.md "Numbers from public sources" unless marked
# "chosen" (with the reason).
# ================================================================================================
# --- interface: drives and switches
param F_EDC = 0 [N]          # force drives (muscle-side tension of each tendon), ramped over t_ramp
param F_EIP = 0 [N]
param F_LUM = 0 [N]
param F_DI = 0 [N]
param F_PI = 0 [N]
param F_FDP = 0 [N]
param F_FDS = 0 [N]
param t_ramp = 0.1 [s]       # forces ramp linearly 0 -> F over t_ramp, then hold (0: constant from t = 0)
param drive_mtu = 0          # 0: force drive; 1: Hill MTUs (muscle.bg) for EDC, EIP, FDP, FDS (their F_* then add)
param a_EDC = 0              # MTU activations (reached over max(t_ramp, 10 ms) from a_min)
param a_EIP = 0
param a_FDP = 0
param a_FDS = 0
param mu_hook = 0.1          # hook (pulley) friction coefficient (chosen: lubricated tendon sheath ~0.02-0.1)
param mu_bone = 0.1          # friction of the floating nodes on the bone (chosen, as planar Node)
param diss = 1               # 1: all dissipators on; 0: off (joint and cartilage dampers, node damping and
                             #   friction, hook slip: hooks then stick, each segment is a conservative spring)
# --- bones: An 1983 (lengths), Wu et al. 2008 (masses, principal inertias, long axis first)
param L1 = 0.0436 [m]
param L2 = 0.0247 [m]
param L3 = 0.0197 [m]
param m_P1 = 1.55e-2 [kg]
param m_P2 = 6.79e-3 [kg]
param m_P3 = 3.91e-3 [kg]
param J1_P1 = 6.48e-7 [kg*m^2]
param J2_P1 = 2.86e-6 [kg*m^2]
param J3_P1 = 2.83e-6 [kg*m^2]
param J1_P2 = 2.32e-7 [kg*m^2]
param J2_P2 = 4.84e-7 [kg*m^2]
param J3_P2 = 4.51e-7 [kg*m^2]
param J1_P3 = 1.04e-7 [kg*m^2]
param J2_P3 = 1.90e-7 [kg*m^2]
param J3_P3 = 1.70e-7 [kg*m^2]
param g = 9.81 [m/s^2]       # gravity along -y (y dorsal up)
# --- joints: cartilage couplings (finger_model.md: k 1e5-1e6 N/m, damping near critical for gram-scale bones)
param k_cart = 2e5 [N/m]
param c_cart = 20 [N*s/m]    # ~critical 2 sqrt(k m_P1) = 112 / 3 (chosen: well damped, not stiffer than needed)
# passive moments (Jindrich 2004 and others: 0.03-0.5 N*m/rad, damping ~1e-3 N*m*s/rad; chosen within)
param k_MCP = 0.3 [N*m/rad]   # the stiffest joint (chosen within the range: with 0.1 FDP alone flexes the MCP first)
param k_PIP = 0.05 [N*m/rad]
param k_DIP = 0.03 [N*m/rad]
param b_joint = 1e-3 [N*m*s/rad]
param k_abd = 0.1 [N*m/rad]  # MCP ab/adduction (chosen = k_MCP)
param k_align = 5 [N*m/rad]  # hinge-axis alignment penalty (chosen: 50-170 x the passive stiffness)
param b_align = 1e-3 [N*m*s/rad]
# ranges of motion (flexion +): MCP -20..90 deg, PIP -5..100 deg, DIP -10..80 deg, MCP ab/ad +-20 deg (chosen,
# typical active ranges); limit moments A e^{B (excess)}: A = 1e-3 N*m, B = 20 /rad (as the planar Rotation)
param MCP_min = -0.35 [rad]
param MCP_max = 1.57 [rad]
param PIP_min = -0.09 [rad]
param PIP_max = 1.75 [rad]
param DIP_min = -0.17 [rad]
param DIP_max = 1.40 [rad]
param ABD_max = 0.35 [rad]
param A_rom = 1e-3 [N*m]
param B_rom = 20 [1/rad]
# --- hooks (via points): AnyBody index finger (Wu et al. 2008) where finger_model.md gives them (lateral bands
# over the PIP y 0.18/0.13, z +0.27/-0.31 of L2; terminal extensor insertion y 0.199 L3), otherwise chosen
# from the bone half-thicknesses below (a pulley/hook sits on the bone surface)
param y_ES_P1 = 0.0065 [m]   # central slip over the P1 dorsum (chosen: ~Rb_P1 + 1 mm)
param y_ins_ES = 0.0045 [m]  # central slip insertion on the P2 base (chosen; finger_model.md's 0.278 is given
                             #   normalised without the reference length, 0.278 L2 = 6.9 mm is above the bone)
param y_TE_P2 = 0.0042 [m]   # terminal extensor over the DIP (chosen)
param y_A2 = 0.0065 [m]      # flexor pulleys A2 (P1 base), A3 (PIP), A4 (P2 middle), palmar (chosen)
param y_A3 = 0.0060 [m]
param y_A4 = 0.0045 [m]
# --- bone surfaces for the floating nodes (chosen: typical half-thicknesses of the index phalanges)
param R_hood = 0.0085 [m]    # metacarpal head (sphere about the MCP centre)
param Rb_P1 = 0.0055 [m]     # P1 shaft, dorsal-palmar half-thickness (ellipse semi-axis along y)
param Rc_P1 = 0.0070 [m]     #    radial-ulnar half-width (along z)
param Rb_P2 = 0.0040 [m]
param Rc_P2 = 0.0055 [m]
# --- nodes (as planar Node; chosen)
param m_node = 1e-4 [kg]
param k_node = 1e5 [N/m]
param c_node = 10 [s/m]
# --- tendons: axial stiffness EA (k = EA/l per segment).  Extensor bands: 275 N/mm (central band) and 40 N/mm
# (intercrossing fibres) over ~20 mm (Garcia-Elias 1991) -> EA ~ 5.5e3 N and 8e2 N; flexor tendons
# E ~ 1.2 GPa x 10 mm^2 (chosen, typical) -> 1.2e4 N
param EA_ext = 5e3 [N]
param EA_ES = 5.5e3 [N]
param EA_LB = 3e3 [N]        # lateral bands (chosen between the two Garcia-Elias values)
param EA_TE = 3e3 [N]
param EA_slip = 8e2 [N]      # lateral slips of the hood (intercrossing fibres, Garcia-Elias 1991)
param EA_int = 3e3 [N]       # intrinsic tendons (chosen)
param EA_flex = 1.2e4 [N]
param b_hook = 1 [N*s/m]     # slip resistance of the regularised capstan law (as planar CapstanString2)
# --- MTUs (Haeufle et al. 2014 model, muscle.bg): Fmax = PCSA x 30 N/cm^2 (finger_model.md); optimal fibre
# lengths ~ Lieber et al. 1992 (chosen, approximate); tendon slack length chosen 0.2 m
param Fmax_EDC = 42 [N]
param Fmax_EIP = 34 [N]
param Fmax_FDP = 144 [N]
param Fmax_FDS = 144 [N]
param lopt_EDC = 0.07 [m]
param lopt_EIP = 0.06 [m]
param lopt_FDP = 0.07 [m]
param lopt_FDS = 0.07 [m]
param lSEE_0 = 0.2 [m]
# --- muscle ends: each tendon's proximal end is a small mass moving along x (the drives act on it)
param m_end = 1e-3 [kg]      # chosen: a muscle-tendon junction lump; gives the drive junction a state (no loop)
param c_end = 2 [N*s/m]      # chosen: damps the end mass on the tendon spring (zeta ~ 0.1)
'''


def pt_pos(spec: str):
    """{0} initial position expressions of a point spec g:NAME, b:BONE:NAME, n:NODE."""
    kind, *rest = spec.split(":")
    if kind == "g":
        return GROUND[rest[0]]
    if kind == "n":
        return NODES[rest[0]]["pos"]
    bone, name = rest
    b = BONES[bone]
    a, bb, c = next(p[1:] for p in b["points"] if p[0] == name)
    return (f"{b['x']} + ({a})", bb, c)


def point_index(bone: str, name: str) -> int:
    return [p[0] for p in BONES[bone]["points"]].index(name) + 1


def main() -> None:
    L = []
    w = L.append
    w("fingerbg 1")
    w(HEADER)
    w('import "../lib/spatial/body.bg"')
    w('import "../lib/spatial/coupling.bg"')
    w('import "../lib/spatial/string.bg"')
    w('import "../lib/spatial/node.bg"')
    w('import "../lib/muscle.bg"')
    w("")
    w(PARAMS)
    w("signal ramp_f = min(t/max(t_ramp, 1e-9), 1)")
    w("")
    # gather junctions: every body port and body point, every node port, is one bond; several things meet there
    attach: dict[str, list[str]] = {}   # target port -> list of source ports (bonds point into the target)

    def to(target: str, source: str) -> None:
        attach.setdefault(target, []).append(source)

    w("# ---- bones")
    for name, b in BONES.items():
        pts = ", ".join(f"a{i} = {a}, b{i} = {bb}, c{i} = {c}" for i, (_, a, bb, c) in enumerate(b["points"], 1))
        w(f"{b['kind']} {name}(m = {b['m']}, J1 = {b['J'][0]}, J2 = {b['J'][1]}, J3 = {b['J'][2]}, g = g, gx = 0, gy = 1, gz = 0,")
        w(f"        rx_0 = {b['x']}, {pts})")
    w("")
    w("# ---- joints: cartilage (translation) + rotation couplings; flexion + palmarward (sgn = -1: about -z)")
    for jn, kind, a, bname, pname in JOINTS:
        K = pname
        extra = (", k_psi = k_abd, b_psi = diss*b_joint, psi_min = -ABD_max, psi_max = ABD_max, A1p = A_rom, B1p = B_rom, "
                 "A2p = A_rom, B2p = B_rom") if kind == "Joint2" else ""
        w(f"Translation3 {jn}_t(k = k_cart, c = diss*c_cart)")
        # the bodies' quaternions as inputs (a ground side keeps the defaults 1, 0, 0, 0)
        quats = "".join(f", q{s_}{i} = {bn}.core.q{i}" for s_, bn in (("a", a), ("b", bname)) if bn for i in range(4))
        w(f"{kind}In {jn}(sgn = -1, k_theta = k_{K}, b_theta = diss*b_joint, theta_min = {K}_min, theta_max = {K}_max,")
        w(f"    A1 = A_rom, B1 = B_rom, A2 = A_rom, B2 = B_rom, k_al = k_align, b_al = diss*b_align{extra},")
        w(f"    {quats[2:]})")
        for c in "xyz":
            if a is None:
                w(f"Sf gnd_{jn}_t{c}(f = 0)\n{jn}_t.a{c} -> gnd_{jn}_t{c}")
                w(f"Sf gnd_{jn}_w{c}(f = 0)\n{jn}.wa{c} -> gnd_{jn}_w{c}")
            else:
                to(f"{a}.p{point_index(a, pname)}{c}", f"{jn}_t.a{c}")
                to(f"{a}.w{c}", f"{jn}.wa{c}")
            to(f"{bname}.p{point_index(bname, pname)}{c}", f"{jn}_t.b{c}")
            to(f"{bname}.w{c}", f"{jn}.wb{c}")
    w("")
    w("# ---- floating nodes (Winslow's rhombus)")
    for nn, nd in NODES.items():
        s = nd["surf"]
        # the bone's pose as inputs (O = its centre of mass; the metacarpal = ground keeps the defaults)
        bn = nd["bone"]
        pose = "" if bn is None else (", " + ", ".join(f"o_{c} = {bn}.core.r{c}" for c in "xyz") + ",\n    "
                                       + ", ".join(f"o{i} = {bn}.core.q{i}" for i in range(4)))
        x, y, z = nd["pos"]
        w(f"Node3In {nn}(m = m_node, g = g, gx = 0, gy = 1, gz = 0, x0 = {x}, y0 = {y}, z0 = {z},")
        w(f"    Ra = {s['Ra']}, Rb = {s['Rb']}, Rc = {s['Rc']}, cyl = {s['cyl']},")
        w(f"    k = k_node, c_n = diss*c_node, mu = diss*mu_bone{pose})")
        for c in "xyz":
            if nd["bone"] is None:
                w(f"Sf gnd_{nn}_v{c}(f = 0)\n{nn}.b{c} -> gnd_{nn}_v{c}")
                w(f"Sf gnd_{nn}_w{c}(f = 0)\n{nn}.bw{c} -> gnd_{nn}_w{c}")
            else:
                to(f"{nd['bone']}.v{c}", f"{nn}.b{c}")
                to(f"{nd['bone']}.w{c}", f"{nn}.bw{c}")
    w("")
    w("# ---- tendons: strings over hooks with capstan friction (mu_hook) and slack")
    topo = {}
    pin_terms, ekin_terms, diss_terms = [], [], []
    for sn, kind, pts, drive, EA, outs in STRINGS:
        if drive:
            kind = kind.replace("FPulled", "FString")
        init = ", ".join(f"x{i}_0 = {p[0]}, y{i}_0 = {p[1]}, z{i}_0 = {p[2]}" for i, p in enumerate(map(pt_pos, pts)))
        # the point positions as inputs: a body point's position signal, a node's position state, a ground
        # point's constant coordinates; the driven end (P0, moving along x with the end mass) its own state
        binds = []
        for i, spec in enumerate(pts):
            kindp, *rest = spec.split(":")
            for c, v in zip("xyz", pt_pos(spec)):
                if kindp == "g" and drive and i == 0 and c == "x":
                    v = f"x_end_{sn}"
                elif kindp == "n":
                    v = f"{rest[0]}.r_{c}"
                elif kindp == "b":
                    v = f"{rest[0]}.r{point_index(*rest)}{c}"
                binds.append(f"{c}{i} = {v}")
        if drive:
            w(f"state x_end_{sn} = {pt_pos(pts[0])[0]} [m]")
            w(f"der(x_end_{sn}) = E_{sn}.f")
        w(f"{kind}In {sn}({init},")
        w(f"    EA = {EA}, mu = mu_hook, b = b_hook, slip_on = diss,")
        w(f"    {', '.join(binds)})")
        for i, spec in enumerate(pts):
            kindp, *rest = spec.split(":")
            for c in "xyz":
                port = f"{sn}.p{i}{c}"
                if kindp == "g" and drive and i == 0 and c == "x":
                    w(f"{port} -> E_{sn}")
                elif kindp == "g":
                    w(f"Sf gnd_{sn}_{i}{c}(f = 0)\n{port} -> gnd_{sn}_{i}{c}")
                elif kindp == "n":
                    # node ports point into the node: gather
                    attach.setdefault(f"{rest[0]}.p{c}", []).append(port)
                else:
                    bone, name = rest
                    to(f"{bone}.p{point_index(bone, name)}{c}", port)
        names = []
        for spec in pts:
            kindp, *rest = spec.split(":")
            nm = rest[-1]
            names.append(("node_" + nm) if kindp == "n" else ("ins_" + nm[4:] if nm.startswith("ins_") else "hook_" + nm))
        topo[outs[0][0][2:]] = names
        if drive:
            # the muscle end: a 1-D mass moving along x (the string's P0), pulled by the force drive and the MTU
            w(f"1 E_{sn}")
            w(f"I mend_{sn}(mass = m_end)\nE_{sn} -> mend_{sn}")
            w(f"R dend_{sn}(damping = diss*c_end)\nE_{sn} -> dend_{sn}")
            w(f"Se drive_{sn}(e = -F_{drive}*ramp_f)\ndrive_{sn} -> E_{sn}")
            pin_terms.append(f"drive_{sn}.e*drive_{sn}.f")
            ekin_terms.append(f"mend_{sn}.p^2/(2*m_end)")
            diss_terms.append(f"dend_{sn}.e*dend_{sn}.f")
            if drive in MTUS and os.environ.get('FINGER_NO_MTU') is None:
                fm, lo = MTUS[drive]
                w(f"MTU mtu_{sn}(Fmax = {fm}, l_opt = {lo}, l_SEE0 = lSEE_0, l_CE0 = 0.95*{lo}, l_SEE_init = 1.001*lSEE_0,")
                w(f"    a_max = max(a_{drive}, 0.005), t_rise = max(t_ramp, 0.01))")
                w(f"Sf gnd_mtu_{sn}(f = 0)\nmtu_{sn}.a -> gnd_mtu_{sn}")
                w(f"0 M_{sn}\nmtu_{sn}.b -> M_{sn}")
                w(f"MTF sel_{sn}(ratio = -drive_mtu)\nE_{sn} -> sel_{sn} -> M_{sn}")
                pin_terms.append(f"(-sel_{sn}.e1*sel_{sn}.f1)")
    w("")
    w("# ---- gathering junctions (several bonds meet at a body point, a body's centre of mass or rotation, a node)")
    jn = 0
    for target, sources in attach.items():
        if len(sources) == 1:
            w(f"{sources[0]} -> {target}")
        else:
            jn += 1
            j = "G_" + target.replace(".", "_")
            w(f"1 {j}")
            for s_ in sources:
                w(f"{s_} -> {j}")
            w(f"{j} -> {target}")
    # close unconnected body ports
    used = set(attach)
    for name, b in BONES.items():
        for c in "xyz":
            for port in (f"{name}.v{c}", f"{name}.w{c}"):
                if port not in used:
                    w(f"Se free_{port.replace('.', '_')}(e = 0)\nfree_{port.replace('.', '_')} -> {port}")
            for i in range(1, len(b["points"]) + 1):
                port = f"{name}.p{i}{c}"
                if port not in used:
                    w(f"Se free_{port.replace('.', '_')}(e = 0)\nfree_{port.replace('.', '_')} -> {port}")
    w("")
    w("# ---- energy and work")
    ebody = " + ".join(f"({n}.core.px.p^2 + {n}.core.py.p^2 + {n}.core.pz.p^2)/(2*{BONES[n]['m']}) + "
                       f"0.5*({n}.core.hx.p*{n}.core.Wx.f + {n}.core.hy.p*{n}.core.Wy.f + {n}.core.hz.p*{n}.core.Wz.f) + "
                       f"{BONES[n]['m']}*g*{n}.core.ry" for n in BONES)
    ecoup = " + ".join(f"{j}_t.energy + {j}.energy" for j, *_ in JOINTS)
    estr = " + ".join(f"{s[0]}.energy" for s in STRINGS)
    enode = " + ".join(f"{n}.energy" for n in NODES)
    dcoup = " + ".join(f"{j}_t.power_diss + {j}.power_diss" for j, *_ in JOINTS)
    dstr = " + ".join(f"{s[0]}.power_diss" for s in STRINGS)
    dnode = " + ".join(f"{n}.power_diss" for n in NODES)
    pin = " + ".join(pin_terms)
    w(f"signal E_bodies = {ebody}")
    w(f"signal E_springs = {ecoup} + {estr} + {enode} + {' + '.join(ekin_terms)}")
    w("state W_diss = 0 [J]")
    w("state W_in = 0 [J]")
    w(f"der(W_diss) = {dcoup} + {dstr} + {dnode} + {' + '.join(diss_terms)}")
    w(f"der(W_in) = {pin}")
    w("output E_total = E_bodies + E_springs")
    w("output W_dissipated = W_diss")
    w("output W_input = W_in")
    w("output balance = E_bodies + E_springs + W_diss - W_in")
    w("")
    w("# ---- outputs")
    w("output theta_MCP = mcp.th.q\noutput theta_PIP = pip.th.q\noutput theta_DIP = dip.th.q\noutput abd_MCP = mcp.ps.q")
    w("output theta_MCP_geo = mcp.theta_g\noutput theta_PIP_geo = pip.theta_g\noutput theta_DIP_geo = dip.theta_g")
    for sn, kind, pts, drive, EA, outs in STRINGS:
        for o, t in outs:
            w(f"output {o} = {sn}.Z{t[1:]}.e")
    # joint centres and tip
    for jname, bone in (("MCP", "P1"), ("PIP", "P2"), ("DIP", "P3")):
        i = point_index(bone, jname)
        for c in "xyz":
            w(f"output {jname}_{c} = {bone}.r{i}{c}")
    for c, row in zip("xyz", ("1", "2", "3")):
        w(f"output tip_{c} = P3.core.r{c} + P3.core.R{row}1*L3/2")
    # hooks and insertions on bones, ground hooks, nodes
    for name, b in BONES.items():
        for i, (pn, *_r) in enumerate(b["points"], 1):
            if pn in ("MCP", "PIP", "DIP"):
                continue
            label = "ins_" + pn[4:] if pn.startswith("ins_") else "hook_" + pn
            for c in "xyz":
                w(f"output {label}_{c} = {name}.r{i}{c}")
    for gname, (x, y, z) in GROUND.items():
        if gname.endswith("_0"):   # the muscle end (moves along x with its end mass)
            sn = gname[:-2].lower()
            w(f"output hook_{gname}_x = x_end_{sn}\noutput hook_{gname}_y = {y}\noutput hook_{gname}_z = {z}")
            continue
        for c, v in zip("xyz", (x, y, z)):
            w(f"output hook_{gname}_{c} = {v}")
    for nn in NODES:
        for c in "xyz":
            w(f"output node_{nn}_{c} = {nn}.r_{c}")
        w(f"output N_{nn} = -{nn}.normal.e")
    (Path(os.environ.get("FINGER_OUT", OUT / "index_finger.bg"))).write_text("\n".join(L) + "\n")
    (OUT / "topology3d.json").write_text(json.dumps({"tendons": topo, "bones": ["MCP", "PIP", "DIP", "tip"]}, indent=2) + "\n")


HEADER = '''# The 3-D index finger (issue #5): phalanges as spatial rigid bodies coupled by compliant cartilage and
# passive joint moments, tendons as strings over hooks with capstan friction, Winslow's rhombus as floating
# nodes on the bone surfaces.  Built only from models/lib.  GENERATED by scripts/gen_finger3d.py (edit that).
#
# Frames: {0} has x along the straight finger (distal), y dorsal (+), z radial (+); the MCP joint centre is
# the origin; gravity along -y.  The metacarpal is ground.  Each phalanx is a Body* (models/lib/spatial/body.bg)
# with its long axis along body axis 1; at t = 0 the finger is straight and every body frame is {0}.
# Joints: MCP Joint2 (flexion about z, ab/adduction), PIP and DIP Hinge, each with a Translation3 at the joint
# centre (cartilage); flexion angles positive palmarward (rotation about -z), 0 straight.
# The couplings, strings and nodes are the library's *In variants: they read the bodies' quaternions, point
# positions and poses (and the nodes' positions) as inputs, with no integrated copies of them.
# Tendons (proximal -> distal; topology3d.json lists the points):
#   EDC, EIP: origin -> hook on the metacarpal head -> hood node (sphere of the metacarpal head, ground)
#   LUM, DI: origin -> hook at the MCP (palmar to its axis) -> radial band node (P1 radial side)
#   PI: origin -> hook -> ulnar band node (P1 ulnar side)
#   central slip ES: hood -> hook on the P1 dorsum -> insertion on the P2 base (dorsal)
#   lateral slips LS_r, LS_u: hood -> band nodes; lateral bands LB_r, LB_u: band node -> hook over the PIP
#   (side of the P1 head) -> terminal-extensor node TE (P2 dorsum); terminal extensor: TE node -> hook over the
#   DIP -> insertion on the P3 base (dorsal)
#   FDP: origin -> A1 (metacarpal) -> A2 (P1 base) -> A3 (P1 head) -> A4 (P2) -> insertion on the P3 base
#   FDS: origin -> A1 -> A2 -> A3 -> insertion on the P2 base (palmar)
#   Not modelled: the small slips from the band nodes to the central slip, the DI's bony insertion, the
#   transverse retinacular ligaments, the juncturae.
# Drives: each of the seven tendons ends proximally at a small mass m_end moving along x (the muscle-tendon
# junction; the string's P0), pulled by Se -F_X*ramp and, for EDC, EIP, FDP, FDS, by an MTU (muscle.bg) through
# an MTF of ratio -drive_mtu (0 decouples the MTU, 1 adds its force).  The mass gives the drive junction a state:
# an effort source straight at the string end would put the MTU's damper, the hook slip and the string end in one
# algebraic loop (Newton fails at t = 0).  W_in integrates the power of all drives.
# Dissipation: diss = 0 switches off every dissipator (dampers, node friction/damping, hook slip); then
# E_total - W_in is constant.  With diss = 1, E_total + W_diss - W_in is constant (output balance).
# Outputs (interface): theta_MCP, theta_PIP, theta_DIP, abd_MCP; T_EDC .. T_FDS (drive-side tensions),
# T_ES, T_TE, T_LB_r/u, T_LS_r/u, T_FDP_ins, T_FDS_ins, ...; MCP_/PIP_/DIP_/tip_ x/y/z; hook_*, ins_*, node_* x/y/z;
# N_<node> (normal forces); E_total, W_diss, W_in (states; also outputs W_dissipated, W_input), balance.'''

if __name__ == "__main__":
    main()
