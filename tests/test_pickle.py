"""A compiled Model pickles, and saves to one file (model.py: Model.__reduce__, Model.save, load).

The pickle carries the model library, the runtime library, the ModelInfo and the SUNDIALS the
libraries were built against.  It is unpickled in a fresh process with an empty cache, a broken
C compiler (CC=/bin/false) and the model file gone: it must simulate bit for bit what the model
did here, and install its libraries into that cache, from which the next process loads them.
"""
from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import fingerbg_compiler as fb
from fingerbg_compiler.errors import BuildError

REPO = Path(__file__).resolve().parent.parent
SLIDING = REPO / "models" / "examples" / "sliding_on_surface.bg"  # switching, expression defaults

UNPICKLE = r"""
import json, pickle, sys, warnings
import fingerbg_compiler as fb
warnings.simplefilter("error")  # no CacheWarning: nothing is damaged
with open(sys.argv[1], "rb") as f:
    model = pickle.load(f) if sys.argv[2] == "pickle" else fb.load(sys.argv[1])
r = model.simulate(t_end=0.5, dt=0.05, params={"mu": 0.2})
print(json.dumps({"states": r.states.tolist(), "events": len(r.events), "from_cache": model.library.from_cache,
                  "names": list(model.state_names), "library": str(model.library.path)}))
"""


def fresh_process(path: Path, how: str, cache: Path, **env_changes) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("SUNDIALS_DIR",)}
    env.update(FINGERBG_CACHE=str(cache), PYTHONPATH=str(REPO), CC="/bin/false", LDSHARED="/bin/false",
               **env_changes)
    return subprocess.run([sys.executable, "-c", UNPICKLE, str(path), how], env=env, capture_output=True,
                          text=True, timeout=300, cwd=str(path.parent))


def answer(proc) -> dict:
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    """The sliding node compiled from a copy of its file, which is then removed."""
    folder = tmp_path_factory.mktemp("pickled_model")
    text = SLIDING.read_text().replace('import "../lib/', f'import "{REPO}/models/lib/')
    copy = folder / "sliding.bg"
    copy.write_text(text)
    compiled = fb.compile(copy)
    copy.unlink()
    return compiled


@pytest.fixture(scope="module")
def expected(model):
    return model.simulate(t_end=0.5, dt=0.05, params={"mu": 0.2})


@pytest.mark.parametrize("how", ["pickle", "save"])
def test_a_fresh_process_without_compiler_or_source_simulates_the_same(model, expected, tmp_path, how):
    path = tmp_path / ("model.pkl" if how == "pickle" else "model.fbgm")
    if how == "pickle":
        path.write_bytes(pickle.dumps(model))
    else:
        model.save(path)
    cache = tmp_path / "empty_cache"
    first = answer(fresh_process(path, how, cache))
    assert first["names"] == list(model.state_names) and first["events"] == len(expected.events) > 0
    np.testing.assert_array_equal(np.array(first["states"]), expected.states)
    assert first["from_cache"] is False and Path(first["library"]).is_relative_to(cache)
    # ... and installed into that cache, whole: the next process loads it from there
    second = answer(fresh_process(path, how, cache))
    assert second["from_cache"] is True and second["library"] == first["library"]
    np.testing.assert_array_equal(np.array(second["states"]), expected.states)


def test_a_pickle_in_the_same_process_is_the_same_library(model, expected):
    again = pickle.loads(pickle.dumps(model))
    assert again.library.lib is model.library.lib
    np.testing.assert_array_equal(again.simulate(t_end=0.5, dt=0.05, params={"mu": 0.2}).states, expected.states)
    assert again.defaults == model.defaults and again.info == model.info
    assert again.equations.state_names == model.state_names  # the model text travels too


def test_another_sundials_is_a_clear_error(model, tmp_path):
    path = tmp_path / "model.pkl"
    path.write_bytes(pickle.dumps(model))
    proc = fresh_process(path, "pickle", tmp_path / "cache", SUNDIALS_DIR=str(tmp_path / "other-sundials"))
    assert proc.returncode != 0
    last = proc.stderr.strip().splitlines()[-1]
    assert "BuildError" in last and "compiled against SUNDIALS" in last and "other-sundials" in last, last


def test_a_file_that_is_no_saved_model_is_refused(tmp_path):
    path = tmp_path / "not_a_model.fbgm"
    path.write_bytes(b"PK\x03\x04 nothing")
    with pytest.raises(BuildError, match="is not a model saved by Model.save"):
        fb.load(path)


def test_a_model_unpickled_again_in_a_process_is_the_one_restored_before(model, expected):
    # (a Dask worker receives the model again at every simulate_many: its first run, which evaluates
    # the parameter defaults, is not paid again)
    data = pickle.dumps(model)
    first = pickle.loads(data)
    assert pickle.loads(data) is first and first is not model
    np.testing.assert_array_equal(first.simulate(t_end=0.5, dt=0.05, params={"mu": 0.2}).states, expected.states)
