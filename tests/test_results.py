"""One Result as xarray, pandas and a plot, its summaries, and the display of a Model
(the thin methods of simulation.Result and model.Model; fingerbg_compiler/ensemble.py does it)."""
from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

import fingerbg_compiler as fb
from fingerbg_compiler.simulation import ArgumentError, Event

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "models" / "examples"


@pytest.fixture(scope="module")
def msd():
    return fb.compile(EXAMPLES / "mass_spring_damper.bg")


@pytest.fixture(scope="module")
def twitch():
    """A model with switching events (8 in 10 s) and 19 outputs."""
    return fb.compile(EXAMPLES / "muscle_twitch.bg")


@pytest.fixture()
def plt():
    pytest.importorskip("matplotlib")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    yield plt
    plt.close("all")


def test_to_xarray_has_every_series_on_time_and_the_stats_as_attributes(msd):
    pytest.importorskip("xarray")
    r = msd.simulate(t_end=2, dt=0.1, params={"k": 60})
    ds = r.to_xarray()
    assert dict(ds.sizes) == {"time": len(r.t)} and np.array_equal(ds["time"].values, r.t)
    assert list(ds.data_vars) == list(r.names)
    for name in r.names:
        assert np.array_equal(ds[name].values, r[name])
    assert ds.attrs["steps"] == r.stats["steps"] and ds.attrs["linear_solver"] == r.stats["linear_solver"]
    assert "events" not in ds.attrs
    assert ds["E"].attrs == {"units": "J"} and ds["mass.p"].attrs == {}  # (the model file gives E one, mass.p none)


def test_to_pandas_is_indexed_by_time(msd):
    pytest.importorskip("pandas")
    r = msd.simulate(t_end=2, dt=0.1)
    frame = r.to_pandas()
    assert frame.index.name == "time" and np.array_equal(frame.index.to_numpy(), r.t)
    assert list(frame.columns) == list(r.names)
    assert np.array_equal(frame["E"].to_numpy(), r["E"]) and np.array_equal(frame["mass.p"].to_numpy(), r["mass.p"])


def test_plot_draws_the_named_series_with_their_units(msd, plt):
    r = msd.simulate(t_end=2, dt=0.1)
    assert r.units == {"x": "m", "vel": "m/s", "P_damp": "W", "E": "J"}  # as mass_spring_damper.bg writes them
    ax = r.plot("x", "vel", "mass.p")  # (the momentum of an I has no unit: see info.model_units)
    assert [line.get_label() for line in ax.lines] == ["x [m]", "vel [m/s]", "mass.p"]
    assert np.array_equal(ax.lines[1].get_ydata(), r["vel"]) and np.array_equal(ax.lines[0].get_xdata(), r.t)
    assert ax.get_xlabel() == "t"  # the model gives time no unit; units= adds or replaces some
    given = r.plot("x", "vel", units={"vel": "mm/s", "t": "s"})
    assert [line.get_label() for line in given.lines] == ["x [m]", "vel [mm/s]"] and given.get_xlabel() == "t [s]"
    one = r.plot("E")
    assert one.get_ylabel() == "E [J]"
    assert r.plot("mass.p").get_ylabel() == "mass.p"
    everything = r.plot()  # (the outputs of a model with few of them)
    assert [line.get_label() for line in everything.lines] == [f"{n} [{r.units[n]}]" for n in r.output_names]
    with pytest.raises(KeyError, match="no state or output named 'nope'"):
        r.plot("nope")


def test_plot_without_names_asks_for_them_when_there_are_many(twitch, plt):
    r = twitch.simulate(t_end=1)
    with pytest.raises(ArgumentError, match="has 19 outputs; name the ones to plot"):
        r.plot()


def test_repr_summarises_without_arrays_or_events(twitch):
    r = twitch.simulate(t_end=10)
    assert r.stats["n_events"] >= 1
    many = dataclasses.replace(r, stats={**r.stats, "events": [Event(0.1 * k, 0, 1, "surface") for k in range(5000)],
                                         "n_events": 5000})
    for result, events in ((r, r.stats["n_events"]), (many, 5000)):
        text = repr(result)
        assert len(text.splitlines()) == 5 and len(text) < 1000
        assert "Event(" not in text and "array(" not in text
        assert f"{events} switching events" in text
        assert f"{len(r.t)} output times" in text and "19 outputs: muscle.F" in text and "(11 more)" in text
        assert f"{r.stats['steps']} steps" in text
        page = result._repr_html_()
        assert "Event(" not in page and len(page) < 20_000 and f"{events} switching events" in page


def test_result_html_tables_hold_the_final_values(msd):
    r = msd.simulate(t_end=2, dt=0.1)
    page = r._repr_html_()
    assert f"<td>E</td><td>{r['E'][-1]:.6g}</td>" in page
    assert page.count("<tr>") == 1 + 2 + 1 + 4 + 1 + sum(
        1 for v in r.stats.values() if isinstance(v, (int, float, str)) and not isinstance(v, bool))


def test_model_html_lists_states_parameters_and_outputs(msd):
    page = msd._repr_html_()
    for name in msd.state_names + msd.parameter_names + msd.output_names:
        assert f"<td>{name}</td>" in page
    assert "<td>k</td><td>40</td><td>N/m</td>" in page  # the default and the unit
    assert "<td>P_damp</td><td>W</td>" in page and "<td>mass.p</td><td>0</td><td></td>" in page
    initial = msd.initial_state(msd.parameter_vector(None))
    assert f"<td>spring.q</td><td>{initial[msd.state_names.index('spring.q')]:.6g}</td>" in page
    assert re.search(r"2 states, 6 parameters, 4 outputs", page)
    assert repr(msd).endswith("2 states, 6 parameters, 4 outputs>")

