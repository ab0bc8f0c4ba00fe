"""Ensembles (fingerbg_compiler/ensemble.py): every run of simulate_many is bit for bit the serial
simulate() with the same parameters, on threads and on Dask; failures are kept per run; reduce,
the Zarr store, the conversions, Ctrl-C and the `fingerbg sweep` command."""
from __future__ import annotations

import itertools
import json
import os
import pickle
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import fingerbg_compiler as fb
from fingerbg_compiler.cli import main as cli_main
from fingerbg_compiler.ensemble import FAILED, OK, MissingDependency
from fingerbg_compiler.simulation import ArgumentError

REPO = Path(__file__).resolve().parents[1]
MSD = REPO / "models" / "examples" / "mass_spring_damper.bg"
PLANAR = REPO / "models" / "finger" / "index_finger_planar.bg"
SWEEP = fb.grid(k=np.linspace(10.0, 80.0, 16), b=[0.2, 0.8])  # 32 runs
RUN = {"t_end": 2.0, "dt": 0.05}


@pytest.fixture(scope="module")
def msd():
    return fb.compile(MSD)


def serial(model, params: dict, **kwargs):
    return model.simulate(params=params, **kwargs)


def assert_runs_equal_serial(model, ensemble, param_sets: dict, **kwargs) -> None:
    """Every run bit for bit the serial simulate() with its parameters (states, outputs, step count)."""
    ns = len(model.state_names)
    names = list(param_sets)
    for i in range(len(ensemble)):
        params = {n: float(param_sets[n][i]) for n in names}
        assert {n: float(ensemble[n][i]) for n in names} == params
        r = serial(model, params, **kwargs)
        assert ensemble.status[i] == OK
        assert np.array_equal(ensemble.times, r.t)
        assert np.array_equal(ensemble.data[i, :, :ns], r.states), f"run {i}"
        assert np.array_equal(ensemble.data[i, :, ns:], r.outputs), f"run {i}"
        assert ensemble.stats["steps"][i] == r.stats["steps"]


# ------------------------------------------------------------------------------------ parameter sets

def test_grid_is_the_product_first_name_slowest():
    g = fb.grid(a=[1, 2, 3], b=[10, 20])
    assert list(zip(g["a"], g["b"])) == list(itertools.product([1, 2, 3], [10, 20]))
    assert fb.grid({"spring.k": [1, 2]}, m=5)["m"].tolist() == [5, 5]
    with pytest.raises(ArgumentError, match="at least one parameter"):
        fb.grid()
    with pytest.raises(ArgumentError, match="non-empty"):
        fb.grid(a=[])


def test_zipped_arrays_of_unequal_lengths_are_refused_naming_them(msd):
    with pytest.raises(ArgumentError, match=r"k has 3, b has 2"):
        msd.simulate_many({"k": [1, 2, 3], "b": [1, 2]}, t_end=1, progress=False)


@pytest.mark.parametrize("param_sets, kwargs, message", [
    ({"nope": [1, 2]}, {}, "unknown parameter 'nope' in param_sets"),
    ([{"k": 1}, {"b": 2}], {}, r"param_sets\[1\] sets b but param_sets\[0\] sets k"),
    ([{"k": 1}, 5], {}, r"param_sets\[1\] must be a dict"),
    ({"k": ["a", "b"]}, {}, r"param_sets\['k'\] must be numbers"),
    ({"k": [[1, 2]]}, {}, "one number per run"),
    ({"k": []}, {}, "no runs"),
    ({"k": [1]}, {"params": {"b": 1}}, "give the parameters as param_sets"),
    ({"k": [1]}, {"t_endd": 1}, "unexpected keyword argument 't_endd'"),
    ({"k": [1]}, {"rtol": -1}, "rtol must be a non-negative number"),
    ({"k": [1]}, {"reduce": 3}, "reduce must be"),
    ({"k": [1, 2]}, {"initial": [{"spring.q": 1}]}, "a list of 2 dicts"),
    ({"k": [1]}, {"initial": {"nope": 1}}, "unknown state 'nope'"),
])
def test_mistakes_common_to_every_run_are_one_error_before_any_run(msd, param_sets, kwargs, message):
    kwargs = {"t_end": 1, **kwargs}
    with pytest.raises(ArgumentError, match=message):
        msd.simulate_many(param_sets, progress=False, **kwargs)


def test_a_block_larger_than_max_result_bytes_is_refused_before_running(msd):
    with pytest.raises(ArgumentError, match="reduce=.*store="):
        msd.simulate_many(SWEEP, t_end=1, dt=1e-3, max_result_bytes=1000, progress=False)


def test_list_of_dicts_and_scalars_in_a_dict_of_arrays(msd):
    listed = msd.simulate_many([{"k": 20.0, "b": 0.5}, {"k": 30.0, "b": 0.5}], progress=False, **RUN)
    zipped = msd.simulate_many({"k": [20.0, 30.0], "b": 0.5}, progress=False, **RUN)
    assert np.array_equal(listed.data, zipped.data)
    assert_runs_equal_serial(msd, zipped, {"k": [20.0, 30.0], "b": [0.5, 0.5]}, **RUN)


def test_initial_values_per_run(msd):
    initial = [{"spring.q": 0.1 * i} for i in range(3)]
    ensemble = msd.simulate_many({"k": [20.0, 30.0, 40.0]}, initial=initial, progress=False, **RUN)
    for i, table in enumerate(initial):
        r = msd.simulate(params={"k": [20.0, 30.0, 40.0][i]}, initial=table, **RUN)
        assert np.array_equal(ensemble.result(i).states, r.states)


# ------------------------------------------------------------------------------------ threads and Dask

def test_32_runs_on_threads_equal_serial_runs(msd):
    ensemble = msd.simulate_many(SWEEP, workers=2, progress=False, **RUN)
    assert ensemble.data.shape == (32, len(ensemble.times), 6) and ensemble.data.dtype == np.float64
    assert not ensemble.errors and (ensemble.status == OK).all()
    assert_runs_equal_serial(msd, ensemble, SWEEP, **RUN)


@pytest.mark.slow
def test_32_runs_on_a_dask_client_with_thread_workers_equal_serial_runs(msd, tmp_path, capsys):
    distributed = pytest.importorskip("dask.distributed")
    xr = pytest.importorskip("xarray")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        ensemble = msd.simulate_many(SWEEP, client=client, progress=False, **RUN)
        msd.simulate_many(SWEEP, client=client, progress=False, store=str(tmp_path / "d.zarr"), **RUN)
        command = ["sweep", str(MSD), "--grid", "k=10:80:16", "--grid", "b=0.2,0.8", "--t-end", "2", "--dt", "0.05",
                   "--scheduler", cluster.scheduler_address, "-o", str(tmp_path / "cli.nc")]
        assert cli_main(command) == 0
    assert_runs_equal_serial(msd, ensemble, SWEEP, **RUN)
    assert xr.open_zarr(tmp_path / "d.zarr").identical(ensemble.to_xarray())  # (batches written in run order)
    assert np.array_equal(xr.open_dataset(tmp_path / "cli.nc")["x"].values, ensemble["x"])


def _pickle_failure(model) -> str | None:
    try:
        pickle.dumps(model)
    except Exception as exc:  # noqa: BLE001
        return f"{type(exc).__name__}: {exc}"
    return None


@pytest.mark.slow
def test_32_runs_on_a_dask_cluster_of_two_processes_equal_serial_runs(msd):
    distributed = pytest.importorskip("dask.distributed")
    why = _pickle_failure(msd)
    if why:
        pytest.skip(f"Model does not pickle yet ({why}); worker processes need it (issue 15, item 1)")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        ensemble = msd.simulate_many(SWEEP, client=client, progress=False, **RUN)
        shipped = models_on_workers(client)
        again = msd.simulate_many(SWEEP, client=client, progress=False, **RUN)
        assert len(shipped) == 1 and models_on_workers(client) == shipped  # sent once, not once per call
    assert_runs_equal_serial(msd, ensemble, SWEEP, **RUN)
    assert np.array_equal(again.data, ensemble.data)


@pytest.mark.slow
def test_runs_on_a_client_that_names_no_workers_yet_all_run(msd, monkeypatch):
    # (an adaptive cluster can start with none: the batches then go to the scheduler unaddressed,
    # not to the workers known at the start, one batch ahead of each)
    distributed = pytest.importorskip("dask.distributed")
    from fingerbg_compiler import ensemble as ensemble_module
    monkeypatch.setattr(ensemble_module, "_dask_threads", lambda client: {})
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        ensemble = msd.simulate_many(SWEEP, client=client, progress=False, **RUN)
    assert_runs_equal_serial(msd, ensemble, SWEEP, **RUN)


def test_the_dask_settings_are_keys_dask_knows():
    # (a key Dask renamed would be set and silently ignored)
    dask = pytest.importorskip("dask")
    pytest.importorskip("dask.distributed")  # (loads distributed's defaults into dask.config)
    for key, value in fb.DASK_SETTINGS.items():
        dask.config.get(key)  # KeyError when Dask has no such setting
        with dask.config.set({key: value}):
            assert dask.config.get(key) == value


def models_on_workers(client) -> list:
    """The keys of the Model objects the cluster holds (client.scatter names them Model-<id>)."""
    return sorted({str(k) for keys in client.has_what().values() for k in keys if str(k).startswith("Model-")})


@pytest.mark.finger
def test_4_runs_of_the_planar_finger_on_threads_and_dask_equal_serial_runs():
    distributed = pytest.importorskip("dask.distributed")
    finger = fb.compile(PLANAR)
    sweep = fb.grid(F_EDC=[1.0, 3.0], F_DI=[0.0, 2.0])
    run = {"t_end": 0.05, "dt": 0.005, "rtol": 1e-6, "atol": 1e-9, "max_steps": 500_000}
    threads = finger.simulate_many(sweep, workers=2, progress=False, **run)
    assert_runs_equal_serial(finger, threads, sweep, **run)
    processes = not _pickle_failure(finger)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=processes,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        on_dask = finger.simulate_many(sweep, client=client, progress=False, **run)
    assert np.array_equal(on_dask.data, threads.data)


# ------------------------------------------------------------------------------------ failures

def test_a_failing_run_keeps_its_error_and_rows_and_the_others_survive(msd):
    # max_steps bounds the steps between two output times: 150 take k = 40 from t = 0.02 to 1 (97 steps
    # in all), not k = 4000 (704), which stops there with the three rows before.
    sweep = {"k": [20.0, 4000.0, float("nan"), 40.0]}
    run = {"t_eval": [0.0, 0.01, 0.02, 1.0], "max_steps": 150}
    with pytest.warns(fb.simulation.SimulationWarning, match="2 of 4 runs failed"):
        ensemble = msd.simulate_many(sweep, progress=False, **run)
    assert ensemble.status.tolist() == [OK, FAILED, FAILED, OK]
    assert [e.run for e in ensemble.errors] == [1, 2]
    assert ensemble.errors[0].params == {"k": 4000.0}
    with pytest.raises(fb.SimulationError) as serial_failure:
        msd.simulate(params={"k": 4000.0}, **run)
    error = ensemble.errors[0].error
    assert isinstance(error, fb.SimulationError) and error.flag_name == serial_failure.value.flag_name
    assert str(error) == str(serial_failure.value)
    partial = serial_failure.value.result
    rows = len(partial.t)
    assert rows == 3 and len(ensemble.times) == 4
    assert np.array_equal(ensemble.data[1, :rows, :2], partial.states)
    assert np.isnan(ensemble.data[1, rows:]).all()
    assert isinstance(ensemble.errors[1].error, ArgumentError) and "is nan" in str(ensemble.errors[1].error)
    assert np.isnan(ensemble.data[2]).all()
    for i in (0, 3):
        r = msd.simulate(params={"k": sweep["k"][i]}, **run)
        assert np.array_equal(ensemble.data[i, :, 2:], r.outputs)
    assert ensemble.to_xarray()["status"].values.tolist() == ["ok", "failed", "failed", "ok"]


# ------------------------------------------------------------------------------------ reduce and store

def test_reduce_final_keeps_the_last_row_of_each_run(msd):
    final = msd.simulate_many(SWEEP, reduce="final", progress=False, **RUN)
    whole = msd.simulate_many(SWEEP, progress=False, **RUN)
    assert final.times is None and final.data.shape == (32, 6)
    assert np.array_equal(final.data, whole.final().data)
    r = msd.simulate(params={"k": SWEEP["k"][5], "b": SWEEP["b"][5]}, **RUN)
    assert np.array_equal(final.data[5], np.concatenate([r.states[-1], r.outputs[-1]]))
    ds = final.to_xarray()
    assert ds["x"].dims == ("run",) and "time" not in ds.dims


def test_reduce_function_keeps_what_it_returns_and_its_errors_per_run(msd):
    def peak(result):
        if result.parameters["k"] > 75:  # (runs 28 to 31)
            raise ValueError("too stiff for this test")
        return {"x_max": result["x"].max(), "E_end": result["E"][-1]}

    ensemble = msd.simulate_many(SWEEP, reduce=peak, progress=False, **RUN)
    assert ensemble.names == ("x_max", "E_end") and ensemble.data.shape == (32, 2)
    for i in range(32):
        params = {"k": SWEEP["k"][i], "b": SWEEP["b"][i]}
        if params["k"] > 75:
            assert ensemble.status[i] == FAILED and np.isnan(ensemble.data[i]).all()
            continue
        r = msd.simulate(params=params, **RUN)
        assert ensemble.data[i].tolist() == [r["x"].max(), r["E"][-1]]
    assert [e.run for e in ensemble.errors] == [28, 29, 30, 31]
    assert "too stiff" in str(ensemble.errors[0].error)
    with pytest.warns(fb.simulation.SimulationWarning, match="reduce must return a dict"):
        bad = msd.simulate_many({"k": [20.0]}, reduce=lambda r: r["x"], progress=False, **RUN)
    assert bad.status.tolist() == [FAILED]


@pytest.mark.slow
def test_zarr_store_round_trip(msd, tmp_path):
    xr = pytest.importorskip("xarray")
    pytest.importorskip("zarr")
    store = tmp_path / "out.zarr"
    stored = msd.simulate_many(SWEEP, store=str(store), workers=2, progress=False, **RUN)
    assert stored.data is None
    memory = msd.simulate_many(SWEEP, progress=False, **RUN)
    reopened = xr.open_zarr(store)
    assert reopened["x"].chunks[0][0] < 32  # written batch by batch
    assert reopened.identical(memory.to_xarray())
    assert np.array_equal(stored["vel"], memory["vel"])
    assert np.array_equal(stored.final().data, memory.final().data)
    assert np.array_equal(stored.result(7).outputs, memory.result(7).outputs)


# ------------------------------------------------------------------------------------ conversions

def test_to_xarray_dims_coordinates_variables_and_attributes(msd):
    ensemble = msd.simulate_many(SWEEP, progress=False, **RUN)
    ds = ensemble.to_xarray()
    n_times = len(ensemble.times)
    assert dict(ds.sizes) == {"run": 32, "time": n_times}
    assert set(ds.data_vars) == set(msd.state_names + msd.output_names)
    assert ds["k"].dims == ("run",) and np.array_equal(ds["k"].values, SWEEP["k"])
    assert np.array_equal(ds["b"].values, SWEEP["b"])
    assert np.array_equal(ds["time"].values, msd.simulate(**RUN).t)
    assert ds.attrs["n_runs"] == 32 and ds.attrs["n_ok"] == 32 and ds.attrs["n_failed"] == 0
    assert ds.attrs["steps"] == int(ensemble.stats["steps"].sum()) and ds.attrs["t_end"] == 2.0
    # CF-style units where mass_spring_damper.bg writes them (its states, the q and p of C and I, have none)
    assert {n: ds[n].attrs.get("units") for n in ("x", "vel", "P_damp", "E", "k", "b", "spring.q", "time")} == {
        "x": "m", "vel": "m/s", "P_damp": "W", "E": "J", "k": "N/m", "b": "N*s/m", "spring.q": None, "time": None}
    assert ensemble.result(3).units == {"x": "m", "vel": "m/s", "P_damp": "W", "E": "J"}
    one = ds.sel(run=ds.run[(ds.k == SWEEP["k"][9]) & (ds.b == SWEEP["b"][9])])
    r = msd.simulate(params={"k": SWEEP["k"][9], "b": SWEEP["b"][9]}, **RUN)
    assert np.array_equal(one["E"].values[0], r["E"])


def test_to_pandas_is_long_format(msd):
    pytest.importorskip("pandas")
    ensemble = msd.simulate_many(SWEEP, progress=False, **RUN)
    table = ensemble.to_pandas()
    n_times = len(ensemble.times)
    assert len(table) == 32 * n_times
    assert list(table.columns[:5]) == ["run", "time", "status", "k", "b"]
    rows = table[table["run"] == 4]
    assert np.array_equal(rows["time"].to_numpy(), ensemble.times)
    assert np.array_equal(rows["spring.q"].to_numpy(), ensemble["spring.q"][4])
    assert (rows["k"] == SWEEP["k"][4]).all()


def test_plot_colours_each_run_by_the_swept_parameter(msd):
    pytest.importorskip("matplotlib")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ensemble = msd.simulate_many(SWEEP, progress=False, **RUN)
    ax = ensemble.plot("x", hue="k")
    (lines,) = ax.collections
    assert len(lines.get_segments()) == 32
    assert np.array_equal(lines.get_array(), SWEEP["k"])
    assert np.array_equal(lines.get_segments()[3][:, 1], ensemble["x"][3])
    assert ax.figure.axes[1].get_ylabel() == "k [N/m]"  # the colour bar, with the units of the model file
    assert ax.get_ylabel() == "x [m]"
    ax2 = ensemble.final().plot("E", hue="k")  # one line per value of b
    assert [line.get_label() for line in ax2.lines] == ["b = 0.2", "b = 0.8"]
    assert (ax2.get_xlabel(), ax2.get_ylabel()) == ("k [N/m]", "E [J]")
    for line, b in zip(ax2.lines, (0.2, 0.8)):
        x, y = line.get_data()
        rows = np.flatnonzero(SWEEP["b"] == b)
        assert np.array_equal(x, SWEEP["k"][rows]) and np.array_equal(y, ensemble["E"][rows, -1])
    with pytest.raises(ArgumentError, match="hue must be a swept parameter"):
        ensemble.plot("x", hue="m")
    plt.close("all")


def test_repr_is_a_summary(msd):
    ensemble = msd.simulate_many(SWEEP, progress=False, **RUN)
    text = repr(ensemble)
    assert text.startswith("Ensemble: 32 runs (32 ok, 0 failed, 0 cancelled)")
    assert "k (10 .. 80)" in text and len(text.splitlines()) <= 5


def test_a_missing_optional_package_is_named_with_its_extra(msd, monkeypatch):
    ensemble = msd.simulate_many({"k": [20.0]}, progress=False, **RUN)
    monkeypatch.setitem(sys.modules, "xarray", None)  # (import xarray then raises ImportError)
    with pytest.raises(MissingDependency, match=r"needs xarray, which is not installed: pip install "
                                                r"'fingerbg_compiler\[dask\]'"):
        ensemble.to_xarray()
    monkeypatch.setitem(sys.modules, "tqdm", None)
    with pytest.warns(UserWarning, match=r"progress bar of simulate_many needs tqdm"):
        msd.simulate_many({"k": [20.0]}, progress=True, **RUN)


# ------------------------------------------------------------------------------------ Ctrl-C

INTERRUPTED_RUN = textwrap.dedent("""
    import json, signal, sys, threading
    import numpy as np
    import fingerbg_compiler as fb
    signal.signal(signal.SIGINT, signal.default_int_handler)  # (a background job starts with SIGINT ignored)
    model = fb.compile(sys.argv[1])
    started = threading.Event()
    def final_x(result):
        if not started.is_set():
            started.set()
            print("running", flush=True)
        return {"x": result["x"][-1]}
    try:
        model.simulate_many({"k": np.linspace(10, 80, 200000)}, reduce=final_x, workers=2, progress=False,
                            t_end=1.0)
        print(json.dumps({"interrupted": False}))
    except fb.Interrupted as stop:
        e = stop.result
        ok = np.flatnonzero(e.status == 0)
        check = [int(i) for i in ok[:: max(1, len(ok) // 5)]]
        same = all(e.data[i, 0] == model.simulate(params={"k": float(e["k"][i])}, t_end=1.0)["x"][-1] for i in check)
        print(json.dumps({"interrupted": True, "keyboard": isinstance(stop, KeyboardInterrupt),
                          "counts": [int((e.status == c).sum()) for c in range(3)], "same": same,
                          "message": str(stop)}))
""")


def test_ctrl_c_returns_the_finished_runs_and_marks_the_rest_cancelled(msd, tmp_path):
    script = tmp_path / "sweep.py"
    script.write_text(INTERRUPTED_RUN)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    process = subprocess.Popen([sys.executable, str(script), str(MSD)], stdout=subprocess.PIPE, text=True, env=env)
    assert process.stdout.readline().strip() == "running"
    process.send_signal(signal.SIGINT)
    out, _ = process.communicate(timeout=120)
    report = json.loads(out.strip().splitlines()[-1])
    assert report["interrupted"] and report["keyboard"]
    ok, failed, cancelled = report["counts"]
    assert ok >= 1 and failed == 0 and cancelled >= 1 and ok + cancelled == 200000
    assert report["same"]
    assert f"{ok} of 200000 runs finished" in report["message"]


# ------------------------------------------------------------------------------------ fingerbg sweep

@pytest.mark.slow
def test_sweep_command_writes_netcdf_and_csv_with_every_combination(msd, tmp_path, capsys):
    xr = pytest.importorskip("xarray")
    pd = pytest.importorskip("pandas")
    nc, table = tmp_path / "out.nc", tmp_path / "out.csv"
    args = [str(MSD), "--grid", "k=10:80:8", "--grid", "b=0.2,0.8", "--t-end", "2", "--dt", "0.05", "--workers", "2"]
    assert cli_main(["sweep", *args, "-o", str(nc)]) == 0
    assert "wrote" in capsys.readouterr().err
    ds = xr.open_dataset(nc)
    assert ds.sizes["run"] == 16
    assert np.array_equal(ds["k"].values, np.repeat(np.linspace(10, 80, 8), 2))
    r = msd.simulate(params={"k": 20.0, "b": 0.8}, t_end=2, dt=0.05)
    assert np.array_equal(ds["x"].values[3], r["x"])
    assert cli_main(["sweep", *args, "-o", str(table)]) == 0
    frame = pd.read_csv(table)
    assert len(frame) == 16 * len(r.t) and list(frame.columns[:5]) == ["run", "time", "status", "k", "b"]


@pytest.mark.parametrize("extra, message", [
    (["--grid", "k=1:2"], "expected start:stop:count"),
    (["--grid", "k=1:2:x"], "is not a whole number"),
    (["--grid", "k=1,a"], "'a' is not a number"),
    (["--grid", "k"], "expects name=start:stop:count"),
    (["--grid", "k=1,2", "--set", "k=3"], "both with --grid and with --set"),
    (["--grid", "nope=1,2"], "unknown parameter 'nope'"),
])
def test_sweep_command_usage_errors_exit_2(tmp_path, capsys, extra, message):
    code = cli_main(["sweep", str(MSD), "--t-end", "1", "-o", str(tmp_path / "o.csv"), *extra])
    assert code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_sweep_command_unknown_format_and_failed_runs(tmp_path, capsys):
    assert cli_main(["sweep", str(MSD), "--grid", "k=1,2", "--t-end", "1", "-o", str(tmp_path / "o.txt")]) == 2
    assert "the format is chosen by the suffix" in capsys.readouterr().err
    code = cli_main(["sweep", str(MSD), "--grid", "k=20,4000", "--t-end", "1", "--dt", "1", "--max-steps", "150", "--final",
                     "-o", str(tmp_path / "o.csv")])
    assert code == 1
    assert "1 failed" in capsys.readouterr().err


def test_sweep_command_names_a_writer_it_cannot_use(tmp_path, capsys, monkeypatch):
    """A writer whose backend is missing (h5netcdf without h5py gave 'internal error') is a clear error,
    exit 1 as for any output that cannot be written."""
    xr = pytest.importorskip("xarray")

    def no_backend(self, *args, **kwargs):
        raise ImportError("No module named 'h5py', backend not available")
    monkeypatch.setattr(xr.Dataset, "to_netcdf", no_backend)
    out = tmp_path / "o.nc"
    assert cli_main(["sweep", str(MSD), "--grid", "k=1,2", "--t-end", "1", "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"error: cannot write {out}: No module named 'h5py'" in err and "internal error" not in err
