"""The chain family of bench/chain.py (compile time against model size): bench/chain3d.bg, N spatial
bodies with a hook-string over N hooks, written once with a structural N."""
from __future__ import annotations

from pathlib import Path

import numpy as np

import fingerbg_compiler as fb

ROOT = Path(__file__).resolve().parent.parent
CHAIN = ROOT / "bench" / "chain3d.bg"


def test_chain_of_two_bodies_compiles_simulates_and_balances_energy():
    model = fb.compile(CHAIN, define={"N": 2})
    # 13 per body, Translation3 3 + rotation coupling 3 per joint, 2 string segments with springs, W_diss, W_in
    assert len(model.state_names) == 20 * 2 + 2
    result = model.simulate(0.05, dt=0.001)
    w_in = result["W_input"]
    assert w_in[-1] > 1e-4  # the pull did work on the chain
    drift = np.abs(result["balance"] - result["balance"][0]).max()
    assert drift < 1e-5 * w_in[-1]  # kinetic + potential + stored + dissipated = work in
    assert result["tip_y"][-1] > 0.005  # the string on the +y side curls the chain towards +y
    assert abs(result["T_pull"][-1] - 1.0) < 1e-9  # segment 0 carries the drive, F = 1 N after the ramp
    assert result["theta_last"][-1] > 0  # flexion (sgn = -1: rotation about -z positive)


def test_one_body_more_is_twenty_states_more():
    # the structure follows N: the string over N hooks, the joints and the bodies
    assert len(fb.load_equations(CHAIN, define={"N": 3}).states) == 20 * 3 + 2
