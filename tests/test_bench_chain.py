"""The generated family of bench/chain.py (compile time against model size): N spatial bodies with a hook-string."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

import fingerbg_compiler as fb

ROOT = Path(__file__).resolve().parent.parent


def _chain():
    spec = importlib.util.spec_from_file_location("bench_chain", ROOT / "bench" / "chain.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_string_over_n_hooks_is_the_library_law():
    # the library holds the driven friction string up to 4 hooks; the generator's text for 4 is the library's
    library = (ROOT / "models" / "lib" / "spatial" / "string.bg").read_text()
    assert _chain().string_definition(4).strip() in library


def test_chain_of_two_bodies_compiles_simulates_and_balances_energy(tmp_path):
    chain = _chain()
    path = tmp_path / "chain_2.bg"
    path.write_text(chain.chain_model(2))
    model = fb.compile(path)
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
