"""The hand-written 3-D strings (models/lib/spatial/string.bg: String, FString over n hooks, pulled
or anchored, each point one port of the connector Point) against the generated definitions they
replace (String1In .. FPulled4In, with x/y/z ports and position inputs, kept in
tests/fixtures/old_spatial_string/string.bg).

For each n, one model hangs a point mass (Body, gravity -z, air drag) on every kind of string the
old file had for n hooks at once: the rewrite changes how the strings are written, not their
equations, so the trajectories agree to the integration error of tight tolerances:
max|a - b| <= 1e-8 max|b| for every output and every state the two models share, and the
right-hand sides agree to rounding.  The positions are set by arguments (`p1.r = [...]`), as the old
strings' inputs were.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import fingerbg_compiler as fb

ROOT = Path(__file__).resolve().parent.parent
OLD = ROOT / "tests" / "fixtures" / "old_spatial_string" / "string.bg"
NEW = ROOT / "models" / "lib" / "spatial" / "string.bg"
BODY = ROOT / "models" / "lib" / "spatial" / "body.bg"
TIGHT = dict(rtol=1e-10, atol=1e-12, max_steps=10**6)
ANCHOR, MASS = (0.3, 0.1, 0.2), (0.05, -0.04, -0.3)


def points(n: int) -> list[tuple[float, float, float]]:
    """P_0 (fixed), the hooks P_1 .. P_n (fixed), P_{n+1} on the mass."""
    hooks = [(0.2 - 0.06 * h, 0.03 * (-1) ** h, 0.15 - 0.02 * h) for h in range(1, n + 1)]
    return [ANCHOR, *hooks, MASS]


def kinds(n: int) -> list[tuple[str, bool, bool]]:
    """(family, pulled, inputs) of every old definition with n hooks that reads its positions."""
    out = [("FString", False, True)]
    if n >= 1:
        out += [("FString", True, True)]
    if 1 <= n <= 2:
        out += [("String", pulled, True) for pulled in (False, True)]
    return out


def old_name(family: str, n: int, pulled: bool, inputs: bool) -> str:
    base = {("FString", False): "FString", ("FString", True): "FPulled",
            ("String", False): "String", ("String", True): "Pulled"}[family, pulled]
    return f"{base}{n}" + ("In" if inputs else "")


def instance(new: bool, family: str, n: int, pulled: bool, inputs: bool, name: str) -> str:
    pts = points(n)
    if new:
        args = [f"n = {n}", f"pulled = {str(pulled).lower()}"]
        args += [f"r{i}_0 = [{', '.join(map(repr, p))}]" for i, p in enumerate(pts)]
        args += [f"p{i}.r = [{', '.join(map(repr, p))}]" for i, p in enumerate(pts[:-1])]
        args += [f"p{n + 1}.r = [b.rx, b.ry, b.rz]"]
        kind = family
    else:
        args = [f"{c}{i}_0 = {v!r}" for i, p in enumerate(pts) for c, v in zip("xyz", p)]
        args += [f"{c}{i} = {v!r}" for i, p in enumerate(pts[:-1]) for c, v in zip("xyz", p)]
        args += [f"{c}{n + 1} = b.r{c}" for c in "xyz"]
        kind = old_name(family, n, pulled, inputs)
    args.append("EA = 1e3")
    if family == "FString":
        args += ["mu = 0.3", "b = 0.2"]
    lines = [f"{kind} {name}({', '.join(args)})"]
    if pulled:
        lines += [f"Se F_{name}(e = 0.15)", f"F_{name} -> {name}.s"]
    for i in range(0, n + 1):
        if new:
            lines += [f"Sf[3] g_{name}_{i}(f = 0)", f"{name}.p{i} -> g_{name}_{i}"]
        else:
            lines += [line for c in "xyz" for line in (f"Sf g_{name}_{i}{c}(f = 0)", f"{name}.p{i}{c} -> g_{name}_{i}{c}")]
    if new:  # (a junction per string: the forces on the mass add up in the old order, to the bit)
        lines += [f"1[3] J_{name}", f"{name}.p{n + 1} -> J_{name}"]
        lines += [f"J_{name}[{k}] -> j{c}" for k, c in enumerate("xyz", 1)]
    else:
        lines += [f"{name}.p{n + 1}{c} -> j{c}" for c in "xyz"]
    return "\n".join(lines)


def model_text(n: int, new: bool) -> str:
    strings = "\n".join(instance(new, family, n, pulled, inputs, f"s{k}")
                        for k, (family, pulled, inputs) in enumerate(kinds(n)))
    return f"""fingerbg 1
import "{BODY}"
import "{NEW if new else OLD}"
Body b(m = 0.1, J1 = 1, J2 = 1, J3 = 1, rx_0 = {MASS[0]}, ry_0 = {MASS[1]}, rz_0 = {MASS[2]})
1 jx
1 jy
1 jz
R dx(damping = 2)
R dy(damping = 2)
R dz(damping = 2)
jx -> b.vx
jy -> b.vy
jz -> b.vz
jx -> dx
jy -> dy
jz -> dz
Se fw1(e = 0)
Se fw2(e = 0)
Se fw3(e = 0)
fw1 -> b.wx
fw2 -> b.wy
fw3 -> b.wz
{strings}
"""


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_hand_written_strings_reproduce_the_generated_ones(n):
    old, new = fb.compile(model_text(n, new=False)), fb.compile(model_text(n, new=True))
    assert set(old.output_names) == set(new.output_names)
    assert list(old.state_names) == list(new.state_names)
    ra, rb = old.simulate(t_end=0.3, dt=0.003, **TIGHT), new.simulate(t_end=0.3, dt=0.003, **TIGHT)
    worst = 0.0
    pairs = [(s, s) for s in list(old.output_names) + list(old.state_names)]
    bad = []
    for a, b in pairs:
        scale = np.max(np.abs(ra[a]))
        error = np.max(np.abs(ra[a] - rb[b]))
        if error > 1e-8 * scale:
            bad.append((a, error / scale))
        worst = max(worst, error / scale if scale else 0.0)
    print(f"n = {n}: {len(pairs)} trajectories, max |a - b| / max |b| = {worst:.2e}")
    assert not bad, bad
    assert ra["s0.T0"].max() > 0.03  # the anchored strings do carry load
    assert np.abs(ra["s0.slip1"]).max() > 1e-3  # and slip over their hooks
    # the same right-hand sides, to rounding, along the old trajectory
    for k in range(0, len(ra.t), 10):
        x = np.array([ra[s][k] for s in old.state_names])
        f_old, f_new = old.rhs(ra.t[k], x), new.rhs(ra.t[k], x)
        assert np.all(np.abs(f_old - f_new) <= 1e-13 * (np.abs(f_old) + 1e-12))
