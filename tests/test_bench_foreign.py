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
