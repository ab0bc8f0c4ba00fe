"""fingerbg_compiler: bond-graph model files -> native C simulators on SUNDIALS CVODE.

The compiler is a pipeline, one module per stage::

    text --syntax.parse_model--> ModelFile (with submodels)
         --flatten.flatten--> ModelFile (flat, hierarchical names)
         --vectors.expand_vectors--> ModelFile (flat, scalar bonds only)
         --bondgraph.build_bond_graph--> BondGraph
         --causality.assign_causality--> CausalBondGraph
         --equations.derive_equations--> StateEquations
         --codegen.generate_c--> CSource
         --build.build_library--> Library
         --model.Model.simulate--> Result

`compile()` runs all of it; `Model.reference()` gives the pure-Python simulator
of the same equations.
"""
# The one place the version is written: pyproject.toml reads it, and so do `fingerbg --version` and
# the generated C (codegen.py, which is why it comes before the imports).
__version__ = "0.1.0"

from .analysis import Linearization, SteadyState, SteadyStateError  # noqa: E402
from .build import CacheWarning  # noqa: E402
from .builder import ModelBuilder  # noqa: E402
from .ensemble import DASK_SETTINGS, Ensemble, grid  # noqa: E402
from .errors import BuildError, FingerbgError, Interrupted, ModelError, SimulationError  # noqa: E402
from .fitting import FitError, FitResult, fit  # noqa: E402
from .inputs import InputSignal  # noqa: E402
from .model import Model, Result, analyse, compile, load, load_equations  # noqa: E402

__all__ = ["compile", "analyse", "load", "load_equations", "Model", "Result", "ModelBuilder", "ModelError",
           "SimulationError", "BuildError", "CacheWarning", "FingerbgError", "__version__"]
__all__ += ["Linearization", "SteadyState", "SteadyStateError"]  # analysis.py
__all__ += ["fit", "FitResult", "FitError"]  # fitting.py
__all__ += ["Ensemble", "grid", "Interrupted", "DASK_SETTINGS"]  # ensemble.py
__all__ += ["InputSignal"]  # inputs.py
