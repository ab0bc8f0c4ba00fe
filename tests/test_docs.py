"""The API reference (pdoc, from the docstrings): it builds with warnings as errors, and every public
name of the documented modules has a docstring.  `make docs` builds the same pages into docs/api/."""
from __future__ import annotations

import importlib
import warnings

import pytest

pdoc = pytest.importorskip("pdoc")
pdoc_doc = pytest.importorskip("pdoc.doc")

# The public API: the package's exports (compile, analyse, load_equations, Model, Result, ...), the
# builder, the error types users catch and read, and simulation.py, where Model.simulate is defined.
API_MODULES = ("fingerbg_compiler", "fingerbg_compiler.builder", "fingerbg_compiler.errors",
               "fingerbg_compiler.simulation")


def test_the_api_reference_builds_without_warnings(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pdoc.pdoc(*API_MODULES, output_directory=tmp_path)
    package = (tmp_path / "fingerbg_compiler.html").read_text()
    for name in ("compile", "load_equations", "Model", "Result", "ModelBuilder", "__version__"):
        assert f'id="{name}"' in package, name
    assert (tmp_path / "fingerbg_compiler" / "builder.html").is_file()
    simulation = (tmp_path / "fingerbg_compiler" / "simulation.html").read_text()
    assert 'id="Simulator.simulate"' in simulation and "max_events_per_interval" in simulation


def _undocumented(namespace: pdoc_doc.Namespace) -> list[str]:
    """Public functions, classes and methods of ours (not inherited from Python) without a docstring."""
    missing = []
    for member in namespace.members.values():
        if (member.name.startswith("_") or isinstance(member, pdoc_doc.Variable)
                or not member.taken_from[0].startswith("fingerbg_compiler")):
            continue
        if not member.docstring.strip():
            missing.append(member.fullname)
        if isinstance(member, pdoc_doc.Class):
            missing += _undocumented(member)
    return missing


@pytest.mark.parametrize("module", API_MODULES)
def test_every_public_name_has_a_docstring(module):
    documented = pdoc_doc.Module(importlib.import_module(module))
    assert documented.docstring.strip()
    assert _undocumented(documented) == []
