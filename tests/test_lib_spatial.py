"""The spatial rigid-body library (models/lib/spatial/body.bg) and the tumbling-body example.

Tolerances: simulations run at rtol 1e-10, atol 1e-12.  At that setting the rotational energy
stays constant to a relative 1e-7 (observed ~3e-9 over 10 s), |h| is constant to round-off
(dh/dt is exactly zero without torques), and the rotation matrix R(q/|q|) is orthonormal to
round-off (asserted < 1e-12, observed ~1e-15) because it is built from the normalised quaternion.
"""
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import fingerbg_compiler as fb

ROOT = Path(__file__).resolve().parent.parent
TUMBLING = ROOT / "models" / "examples" / "tumbling_body.bg"
LIBRARY = ROOT / "models" / "lib" / "spatial" / "body.bg"
TOL = dict(rtol=1e-10, atol=1e-12)
J = np.array([1.0, 2.0, 3.0])  # principal inertias of the example
W0 = np.array([0.01, 2.0, 0.01])  # its initial body-frame angular velocity


@pytest.fixture(scope="module")
def tumbling():
    return fb.compile(TUMBLING)


def rotation(q):
    """Rotation matrix (body -> inertial) of a quaternion (scalar first), normalised."""
    q0, q1, q2, q3 = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([
        [q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3, 2 * (q1 * q2 - q0 * q3), 2 * (q1 * q3 + q0 * q2)],
        [2 * (q1 * q2 + q0 * q3), q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3, 2 * (q2 * q3 - q0 * q1)],
        [2 * (q1 * q3 - q0 * q2), 2 * (q2 * q3 + q0 * q1), q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3]])


def euler(t, w):
    """Euler's equations of a torque-free body in principal axes."""
    return [(J[1] - J[2]) * w[1] * w[2] / J[0], (J[2] - J[0]) * w[2] * w[0] / J[1],
            (J[0] - J[1]) * w[0] * w[1] / J[2]]


def closed(name, ports):
    """Zero effort sources closing the given ports of instance `name` (no load there)."""
    lines = [f"Se zero_{p}(e = 0)\nzero_{p} -> {name}.{p}" for p in ports]
    return "\n".join(lines) + "\n"


def test_tumbling_body_conserves_energy_and_momentum_and_flips(tumbling):
    assert len(tumbling.state_names) == 13
    r = tumbling.simulate(t_end=10, dt=0.01, **TOL)
    energy, h = r["energy"], r["angular_momentum"]
    assert energy[0] == pytest.approx(0.5 * np.sum(J * W0**2), rel=1e-14)
    assert h[0] == pytest.approx(np.linalg.norm(J * W0), rel=1e-14)
    assert np.ptp(energy) < 1e-7 * energy[0]
    assert np.ptp(h) < 1e-12 * h[0]
    # intermediate-axis instability: the body-frame spin about axis 2 reverses
    w2 = r["omega2"]
    assert w2[0] == pytest.approx(2.0) and np.count_nonzero(np.diff(np.sign(w2))) >= 1
    assert w2.min() < -1.9
    # R(q/|q|) is orthonormal to round-off; |q| stays at 1 to the integration error
    assert np.max(np.abs(r["orthogonality_error"])) < 1e-12
    assert np.max(np.abs(r["quaternion_norm_error"])) < 1e-8
    # the body-frame angular velocity the model reports is J_B^-1 R^T h from the states
    k = r.t.size // 2
    R = rotation([r[f"b.q{i}"][k] for i in range(4)])
    hk = np.array([r[f"b.h{c}.p"][k] for c in "xyz"])
    assert np.allclose([r[f"omega{i}"][k] for i in (1, 2, 3)], (R.T @ hk) / J, rtol=1e-12, atol=1e-14)


def test_compiled_path_agrees_with_reference(tumbling):
    kw = dict(t_end=2, dt=0.01, params={"b.q0_0": 0.9, "b.q1_0": 0.3, "b.q2_0": -0.2, "b.q3_0": 0.1}, **TOL)
    r = tumbling.simulate(**kw)
    ref = tumbling.reference().simulate(**kw)
    assert np.allclose(r.states, ref.states, rtol=1e-7, atol=1e-8)
    assert np.allclose(r.outputs, ref.outputs, rtol=1e-7, atol=1e-8)


@pytest.mark.parametrize("q", [(1, 0, 0, 0), (0.9, 0.3, -0.2, 0.1)])
def test_body_frame_angular_velocity_matches_euler_equations(tumbling, q):
    # an arbitrary (unnormalised) initial orientation must not change the body-frame motion
    params = {f"b.q{i}_0": v for i, v in enumerate(q)}
    t = np.linspace(0, 3, 301)
    r = tumbling.simulate(t_eval=t, params=params, **TOL)
    model = np.column_stack([r["omega1"], r["omega2"], r["omega3"]])
    exact = solve_ivp(euler, (0, 3), W0, t_eval=t, rtol=1e-11, atol=1e-13, method="DOP853").y.T
    error = np.linalg.norm(model - exact, axis=1) / np.linalg.norm(exact, axis=1)
    assert error.max() < 1e-6
    # the initial angular momentum in the inertial frame is R0 J w0
    h0 = np.array([r[f"b.h{c}.p"][0] for c in "xyz"])
    assert np.allclose(h0, rotation(q) @ (J * W0), rtol=1e-14, atol=1e-15)


def test_free_body_with_gravity_falls_on_a_parabola(tumbling):
    r0, v0, g = np.array([1.0, -2.0, 3.0]), np.array([0.5, -1.0, 4.0]), 9.81
    params = {"b.g": g, **{f"b.r{c}_0": x for c, x in zip("xyz", r0)},
              **{f"b.v{c}_0": x for c, x in zip("xyz", v0)}}
    r = tumbling.simulate(t_end=2, dt=0.01, params=params, **TOL)
    t = r.t[:, None]
    exact = r0 + v0 * t - 0.5 * g * t**2 * np.array([0, 0, 1])
    position = np.column_stack([r[f"b.r{c}"] for c in "xyz"])
    assert np.max(np.abs(position - exact)) < 1e-9
    # the spin goes on unaffected: gravity acts at the centre of mass
    assert np.ptp(r["angular_momentum"]) < 1e-12 * r["angular_momentum"][0]


def test_points_transmit_force_and_torque_and_move_with_the_body():
    """BodyPoints(n = 2): dh/dt = sum rho x F, dp/dt = sum F + m g, v_P = v + omega x rho (rho = R rho_B)."""
    rho_b = np.array([[0.1, -0.2, 0.3], [-0.4, 0.5, 0.25]])
    forces = np.array([[0.3, -0.7, 1.1], [-1.4, -1.1, 0.15]])
    sources = "".join(f"Se[3] F{k + 1}(e = [{', '.join(map(str, forces[k]))}])\nF{k + 1} -> b.p{k + 1}\n"
                      for k in range(2))
    outputs = "".join(f"output v{k}{c} = b.pt{k}.P[{i}].f\n" for k in (1, 2) for i, c in enumerate("xyz", 1))
    text = (f'fingerbg 1\nimport "{LIBRARY}"\n'
            "BodyPoints b(n = 2, m = 2, J1 = 1, J2 = 2, J3 = 3, a1 = 0.1, b1 = -0.2, c1 = 0.3, a2 = -0.4, b2 = 0.5,"
            " c2 = 0.25)\n"
            + closed("b", ["vx", "vy", "vz", "wx", "wy", "wz"]) + sources + outputs)
    model = fb.compile(text)
    names = model.state_names
    x = np.random.default_rng(1).normal(size=len(names))
    x[names.index("b.core.q0")] += 2  # some unnormalised quaternion
    index = lambda n: names.index(f"b.core.{n}")  # noqa: E731
    q = x[[index(f"q{i}") for i in range(4)]]
    h, p = x[[index(f"h{c}.p") for c in "xyz"]], x[[index(f"p{c}.p") for c in "xyz"]]
    R = rotation(q)
    omega = R @ ((R.T @ h) / J)
    rho = rho_b @ R.T
    xdot = model.rhs(0.0, x)
    dq = 0.5 * np.array([-omega @ q[1:], *(q[0] * omega + np.cross(omega, q[1:]))]) + (1 - q @ q) * q
    assert np.allclose(xdot[[index(f"h{c}.p") for c in "xyz"]], np.cross(rho, forces).sum(axis=0), atol=1e-14)
    assert np.allclose(xdot[[index(f"p{c}.p") for c in "xyz"]], forces.sum(axis=0) - [0, 0, 2 * 9.81], atol=1e-14)
    assert np.allclose(xdot[[index(f"r{c}") for c in "xyz"]], p / 2, atol=1e-15)
    assert np.allclose(xdot[[index(f"q{i}") for i in range(4)]], dq, atol=1e-14)
    # point velocities, from a zero-length simulation started at x
    r = model.simulate(t_eval=[0.0], initial=dict(zip(names, x)))
    for k in range(2):
        v_point = [r[f"v{k + 1}{c}"][0] for c in "xyz"]
        assert np.allclose(v_point, p / 2 + np.cross(omega, rho[k]), atol=1e-14)


def test_body_hanging_from_a_point_on_springs_conserves_energy():
    """A spatial compound pendulum: the point P1 of a BodyPoints held near the origin by three stiff
    springs (scalar, on the components of the point's 3-D junction J)."""
    K, m, g = 2e3, 0.5, 9.81
    a = (0.0, 0.0, 0.2)  # the point, 0.2 m along body axis 3 from the centre of mass
    # start: centre of mass below the anchor, tilted, spinning; P1 at (0, 0, 0) stretched slightly
    text = f'''fingerbg 1
import "{LIBRARY}"
BodyPoints b(m = {m}, J1 = 2e-3, J2 = 3e-3, J3 = 1e-3, g = {g}, a1 = {a[0]}, b1 = {a[1]}, c1 = {a[2]},
        q0_0 = 0.95, q1_0 = 0.3, q2_0 = 0.1, q3_0 = 0, w1_0 = 1, w2_0 = -2, w3_0 = 5, vx_0 = 0.2)
C kx(stiffness = {K}, q0 = 0.001)
C ky(stiffness = {K}, q0 = -0.002)
C kz(stiffness = {K}, q0 = 0.0)
1[3] J
J -> b.p1
kx -> J[1]
ky -> J[2]
kz -> J[3]
''' + closed("b", ["vx", "vy", "vz", "wx", "wy", "wz"]) + f'''
output E = b.energy + (kx.q^2 + ky.q^2 + kz.q^2)*{K}/2 + {m}*{g}*b.core.rz
output sx = kx.q + b.p1.r[1]
output sy = ky.q + b.p1.r[2]
output sz = kz.q + b.p1.r[3]
'''
    model = fb.compile(text)
    # put the centre of mass so that P1 = r + R rho_B starts at the origin
    R0 = rotation([0.95, 0.3, 0.1, 0])
    r0 = -R0 @ np.array(a)
    params = {f"b.r{c}_0": v for c, v in zip("xyz", r0)}
    # (BDF slowly damps the 10 Hz spring oscillation: ~3e-8 of E over 2 s at rtol 1e-10, ~3e-9 at 1e-11)
    r = model.simulate(t_end=2, dt=0.002, params=params, max_steps=200000, rtol=1e-11, atol=1e-13)
    assert np.ptp(r["E"]) < 1e-7 * np.abs(r["E"]).max()
    # the springs' stretch rates are minus the point's velocity: q + r_P stays constant
    for c in "xyz":
        assert np.ptp(r[f"s{c}"]) < 1e-8
    assert np.max(np.abs(r["b.orthogonality_error"])) < 1e-12


@pytest.mark.parametrize("ratio", ["n", "2*x + 0.1*w.f"])
def test_mtf_ratio_may_read_a_signal(ratio):
    """An MTF modulated by a signal (or a flow) is the same system as one modulated by states directly."""
    base = ("fingerbg 1\nstate x = 1\nder(x) = -0.1*x\nsignal n = 2*x + 0.1*w.f\n"
            "Se s(e = sin(t))\nMTF tf(ratio = {ratio})\nI m(mass = 1)\ns -> tf -> m\n"
            "Se s2(e = -0.5)\nI m2(mass = 1, p0 = 1)\n1 w\ns2 -> w -> m2\n")
    direct = fb.compile(base.format(ratio="2*x + 0.1*m2.p"))  # w.f = m2.p/1
    modulated = fb.compile(base.format(ratio=ratio))
    r1 = direct.simulate(t_end=2, dt=0.1, **TOL)
    r2 = modulated.simulate(t_end=2, dt=0.1, **TOL)
    assert np.allclose(r1.states, r2.states, rtol=1e-12, atol=1e-14)
