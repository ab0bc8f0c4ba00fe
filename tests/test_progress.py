"""Progress of one simulation and Ctrl-C (issue 15, item 5): the runtime's callback at output times
(fbg_options.progress, csrc/fbg_runtime.c), and simulate()'s bar and Interrupted on top of it
(fingerbg_compiler/progress.py)."""
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from test_fast_switching import SQUARE, square_wave_integral

import fingerbg_compiler as fb
from fingerbg_compiler import model as model_module
from fingerbg_compiler import progress as progress_module
from fingerbg_compiler.progress import COMPILE_STAGES
from fingerbg_compiler.simulation import ArgumentError

# SQUARE: an auxiliary state integrating a square wave; thousands of switching events per second of
# model time make a run long enough to be stopped while it runs.
REPO = Path(__file__).resolve().parents[1]
NO_CHATTER_GUARD = 10**9  # the square wave switches regularly: not chatter


@pytest.fixture(scope="module")
def square():
    return fb.compile(SQUARE.format(law="sign(sin(w*t))"))


def run_with_callback(model, times, callback, interval):
    """fbgm_simulate called directly with a progress callback: (flag, stats, states)."""
    ffi, lib = model._ffi, model._lib
    p = model.parameter_vector(None)
    x0 = model.initial_state(p)
    states = np.empty((len(times), len(model.state_names)))
    outputs = np.empty((len(times), len(model.output_names)))
    atol = np.array([1e-8])
    opts = ffi.new("fbg_options *")
    opts.rtol, opts.atol, opts.n_atol, opts.max_steps = 1e-6, ffi.from_buffer("double[]", atol), 1, 10000
    opts.max_events_per_interval = NO_CHATTER_GUARD
    handle = ffi.callback("int(void *, double, double, long)", callback) if callback else ffi.NULL
    opts.progress, opts.progress_interval = handle, interval
    stats = ffi.new("fbg_stats *")
    times = np.ascontiguousarray(times, dtype=float)
    flag = lib.fbgm_simulate(ffi.from_buffer("double[]", p), ffi.from_buffer("double[]", x0), 0.0,
                             ffi.from_buffer("double[]", times), len(times), opts,
                             ffi.from_buffer("double[]", states), ffi.from_buffer("double[]", outputs), stats)
    return flag, stats, states


def recorder(calls):
    def record(user, t, t_end, steps):
        calls.append((t, t_end, steps))
        return 0
    return record


def test_callback_sees_every_output_time_with_interval_zero(square):
    times = np.linspace(0, 2, 21)
    calls = []
    flag, stats, states = run_with_callback(square, times, recorder(calls), 0.0)
    assert flag == 0, square._ffi.string(stats.message)
    assert [c[0] for c in calls] == times.tolist()  # increasing, ending at the last output time
    assert {c[1] for c in calls} == {2.0}
    steps = [c[2] for c in calls]
    assert steps == sorted(steps) and steps[0] == 0 and steps[-1] == stats.steps > 0
    assert states[-1, square.state_names.index("x")] == pytest.approx(square_wave_integral(1000, 2.0), abs=1e-5)


def test_a_run_shorter_than_the_interval_makes_no_call(square):
    times = np.linspace(0, 1, 11)
    calls = []
    flag, _, _ = run_with_callback(square, times, recorder(calls), 1e9)
    assert flag == 0 and calls == []


def test_a_nonzero_return_stops_the_run_with_the_rows_so_far(square):
    times = np.linspace(0, 2, 21)
    _, _, full = run_with_callback(square, times, None, 0.0)
    calls = []

    def stop_at_the_eighth_row(user, t, t_end, steps):
        calls.append(t)
        return int(len(calls) == 8)

    flag, stats, states = run_with_callback(square, times, stop_at_the_eighth_row, 0.0)
    assert flag == square._lib.FBG_ERR_INTERRUPTED == -1006
    assert square._ffi.string(stats.flag_name) == b"FBG_ERR_INTERRUPTED"
    assert b"interrupted at t = 0.7" in square._ffi.string(stats.message)
    assert stats.n_written == 8 and stats.t_reached == times[7] and calls[-1] == times[7]
    np.testing.assert_array_equal(states[:8], full[:8])  # the same rows as a run to the end


def test_a_bad_interval_is_refused(square):
    flag, stats, _ = run_with_callback(square, np.linspace(0, 1, 3), lambda *args: 0, float("nan"))
    assert flag == square._lib.FBG_ERR_BAD_INPUT
    assert b"progress_interval = nan must be finite" in square._ffi.string(stats.message)


def test_results_are_the_same_with_and_without_progress(square):
    runs = [square.simulate(t_end=2, dt=0.01, progress=progress, max_events_per_interval=NO_CHATTER_GUARD)
            for progress in (False, None, True)]
    for r in runs[1:]:
        np.testing.assert_array_equal(r.states, runs[0].states)
        np.testing.assert_array_equal(r.outputs, runs[0].outputs)
        assert r.stats["steps"] == runs[0].stats["steps"]
        assert r.stats["n_events"] == runs[0].stats["n_events"]


def test_progress_must_be_a_bool_or_none(square):
    with pytest.raises(ArgumentError, match="progress must be None .*, True or False, got 'yes'"):
        square.simulate(t_end=1, progress="yes")


CHILD = """
import signal
import sys
import fingerbg_compiler as fb
# A process started from a terminal has Python's SIGINT handler; one started by a background job
# inherits SIGINT ignored (CI run with nohup ... &), and Python then installs none: restore it.
signal.signal(signal.SIGINT, signal.default_int_handler)
model = fb.compile({text!r})
print("ready", flush=True)
try:
    model.simulate(t_end=1e5, dt=1, max_events_per_interval={guard})
except fb.Interrupted as stopped:
    r = stopped.result
    print(len(r.t), repr(float(r.t[-1])), repr(float(r["x"][-1])), type(stopped).__mro__[1].__name__,
          flush=True)
    sys.exit(3)
print("finished", flush=True)
"""


@pytest.mark.skipif(sys.platform == "win32", reason="SIGINT to a child process is POSIX")
def test_sigint_stops_a_long_run_with_its_partial_result(square):
    """Ctrl-C as a terminal sends it: SIGINT to a process in the middle of a run that would take
    minutes.  The child loads the library the fixture compiled (the same FINGERBG_CACHE)."""
    script = CHILD.format(text=SQUARE.format(law="sign(sin(w*t))"), guard=NO_CHATTER_GUARD)
    child = subprocess.Popen([sys.executable, "-c", textwrap.dedent(script)], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, env=os.environ.copy())
    try:
        assert child.stdout.readline().strip() == "ready"
        time.sleep(1.0)  # into the integration (not an assertion on time)
        child.send_signal(signal.SIGINT)
        out, err = child.communicate(timeout=300)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert child.returncode == 3, (out, err)
    rows, last_t, last_x, base = out.split()
    assert base == "KeyboardInterrupt"
    assert 0 < float(last_t) < 1e5 and int(rows) == float(last_t) + 1  # rows at t = 0, 1, ..., last_t
    assert float(last_x) == pytest.approx(square_wave_integral(1000, float(last_t)), abs=1e-4)


# --------------------------------------------------------------------------- compile()'s stages


SMALL = """\
fingerbg 1
# {tag}
param k = 40 [N/m]
Se drive(e = 1)
C spring(stiffness = k)
R damper(resistance = 1)
1 v
drive -> v -> spring, damper
output x = spring.q [m]
"""


def fresh_model(tmp_path, tag: str):
    """A model text no cache (of this process or on disk) has seen, so that every stage runs."""
    path = tmp_path / f"{tag}.bg"
    path.write_text(SMALL.format(tag=f"{tag} {time.time_ns()}"))
    return path


def shown_stages(text: str, name: str) -> list:
    """The stages a bar (or the plain lines without tqdm) named, in order of first appearance."""
    seen = []
    for stage in re.findall(rf"compile {re.escape(name)}: ([a-zA-Z ]+?)(?: \[| \d)", text):
        if stage not in seen:
            seen.append(stage)
    return seen


def test_compile_with_progress_names_every_stage_in_pipeline_order(tmp_path, capsys):
    pytest.importorskip("tqdm")
    path = fresh_model(tmp_path, "staged")
    start = time.monotonic()
    model = fb.compile(path, cache_dir=tmp_path / "cache", progress=True)
    wall = time.monotonic() - start
    assert shown_stages(capsys.readouterr().err, "staged.bg") == list(COMPILE_STAGES)
    assert list(model.compile_times) == list(COMPILE_STAGES)
    assert all(t >= 0 for t in model.compile_times.values()) and sum(model.compile_times.values()) <= wall
    again = fb.compile(path, cache_dir=tmp_path / "cache", progress=True)  # (the front end kept in this process)
    assert list(again.compile_times) == ["C compile"]
    assert again.simulate(t_end=1, dt=0.5)["x"][-1] == pytest.approx(1 / 40 * (1 - np.exp(-40)), rel=1e-4)


def test_without_tqdm_progress_prints_a_line_per_stage(tmp_path, capsys, monkeypatch):
    from fingerbg_compiler import ensemble

    def no_tqdm(module, feature):
        raise ensemble.MissingDependency(f"{feature} needs tqdm")

    monkeypatch.setattr(ensemble, "require", no_tqdm)
    fb.compile(fresh_model(tmp_path, "plain"), cache_dir=tmp_path / "cache", progress=True)
    lines = capsys.readouterr().err.splitlines()
    assert [line.rsplit(" ", 2)[0] for line in lines] == [f"compile plain.bg: {s}" for s in COMPILE_STAGES]


def test_a_compile_quicker_than_the_delay_shows_nothing_by_default(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(progress_module, "AUTO_BAR_AFTER", 60.0)  # (2 s: a loaded machine may take that here)
    model = fb.compile(fresh_model(tmp_path, "quiet"), cache_dir=tmp_path / "cache")
    assert capsys.readouterr().err == ""
    assert list(model.compile_times) == list(COMPILE_STAGES)  # (timed all the same)


def test_a_slow_compile_shows_its_stages_from_the_first_after_the_delay(tmp_path, capsys, monkeypatch):
    # A large model's parsing made slow by hand: the bar opens at the stage after the delay passed.
    pytest.importorskip("tqdm")
    fb.compile(fresh_model(tmp_path, "warm"), cache_dir=tmp_path / "cache", progress=False)  # (the parser built)
    monkeypatch.setattr(progress_module, "AUTO_BAR_AFTER", 1.0)
    parse = model_module.parse_model

    def slow_parse(*args):
        time.sleep(1.5)
        return parse(*args)

    monkeypatch.setattr(model_module, "parse_model", slow_parse)
    fb.compile(fresh_model(tmp_path, "slow"), cache_dir=tmp_path / "cache")
    assert shown_stages(capsys.readouterr().err, "slow.bg") == list(COMPILE_STAGES[1:])


def test_compile_progress_must_be_none_true_or_false(tmp_path):
    with pytest.raises(ArgumentError, match="progress must be None"):
        fb.compile(fresh_model(tmp_path, "bad"), cache_dir=tmp_path / "cache", progress="yes")


def test_the_command_line_shows_the_stages_with_progress(tmp_path):
    pytest.importorskip("tqdm")
    path = fresh_model(tmp_path, "cli")
    env = dict(os.environ, FINGERBG_CACHE=str(tmp_path / "cache"), PYTHONPATH=str(REPO))
    command = [sys.executable, "-m", "fingerbg_compiler.cli", "compile", str(path), "-o", str(tmp_path / "out")]
    shown = subprocess.run(command + ["--progress"], env=env, capture_output=True, text=True, timeout=300)
    assert shown.returncode == 0, shown.stderr
    assert shown_stages(shown.stderr, "cli.bg") == list(COMPILE_STAGES)
    path.write_text(path.read_text() + "# changed\n")  # (compiled anew: every stage runs again)
    quiet = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
    assert quiet.returncode == 0 and quiet.stderr == "", quiet.stderr  # not a terminal: no bar by default
