"""Stage after the build: a compiled model -> an FMI 2.0 or FMI 3.0 FMU (a zip file).

The FMU's binary, binaries/<platform>/<modelIdentifier>.so, is the generated C (model.c, with the
sensitivities' derivatives, whose dy/d[x, p] gives the directional derivatives their dy/dx), the
model glue csrc/fbg_fmu.c and the FMI layer of the version (csrc/fbg_fmi2.c or fbg_fmi3.c)
compiled together and linked to the runtime library, which is copied beside it (found through the
$ORIGIN run path) and which links SUNDIALS dynamically, at the prefix it was built against
(docs/fmu.md).  The FMI headers are FMPy's (fmpy/c-code).

Model Exchange and Co-Simulation share the binary; modelDescription.xml (written here) numbers the
variables as fbg_fmu.h does: the states, their derivatives, the parameters, the top-level inputs
(the last of the model library's parameter slots, causality "input"), the outputs, then (FMI 3)
the event indicators and time.
"""
from __future__ import annotations

import hashlib
import re
import shutil
import tempfile
import uuid
import weakref
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass
from pathlib import Path

from . import __version__
from .build import BASE_FLAGS, MODEL_FLAGS, _compiler, _run_compiler, compile_flags
from .codegen import CSource, generate_c
from .errors import BuildError
from .resources import resource_dir
from .sensitivity import SensitivityMatrices, derive_sensitivity_matrices
from .simulation import ArgumentError

KINDS = ("me", "cs", "both")
FMI_VERSIONS = ("2", "3")
FMI_LAYERS = {"2": "fbg_fmi2.c", "3": "fbg_fmi3.c"}
GLUE = ("fbg_fmu.c", "fbg_fmu.h")  # the model glue both layers share
PLATFORMS = {"2": "linux64", "3": "x86_64-linux"}  # the binaries' folder: FMI 2's platform, FMI 3's tuple


@dataclass(frozen=True)
class FmuVariables:
    """What modelDescription.xml lists, in value-reference order within each group, and the
    states each derivative and each output depends on (their Jacobians' patterns)."""

    states: tuple  # (name, initial value at the default parameters)
    parameters: tuple  # (name, default value, unit or None)
    outputs: tuple  # names
    surfaces: tuple  # descriptions of the switching surfaces: the event indicators
    derivative_dependencies: tuple  # for each state's derivative, the value references of the knowns
    output_dependencies: tuple  # for each output, the same (knowns: the states and the inputs)
    inputs: tuple = ()  # (name, default value, unit or None): the top-level inputs, after the parameters
    units: tuple = ()  # (name, unit) of the states and outputs the model file gives a unit (ModelInfo.units)

    # The value references of fbg_fmu.h.
    def derivative_vr(self, j: int) -> int:
        return len(self.states) + j

    def parameter_vr(self, i: int) -> int:
        return 2 * len(self.states) + i

    def input_vr(self, j: int) -> int:  # (fbg_fmu.c: the inputs are the last parameter slots)
        return 2 * len(self.states) + len(self.parameters) + j

    def output_vr(self, i: int) -> int:
        return self.input_vr(len(self.inputs)) + i

    def indicator_vr(self, k: int) -> int:
        return self.output_vr(len(self.outputs)) + k

    @property
    def time_vr(self) -> int:
        return self.indicator_vr(len(self.surfaces))

    def initial_unknowns(self) -> list[int]:
        """What initialization calculates: the derivatives and the outputs (by value reference)."""
        return [self.derivative_vr(j) for j in range(len(self.states))] + [self.output_vr(i) for i in range(len(self.outputs))]


def fmi_headers(fmi: str = "2") -> Path:
    """The folder of FMPy's FMI headers (fmi2Functions.h, fmi3Functions.h & co.)."""
    try:
        import fmpy
    except ImportError:
        raise BuildError(f"FMU export needs FMPy for the FMI {fmi} headers: pip install fmpy") from None
    folder = Path(fmpy.__file__).parent / "c-code"
    if not (folder / f"fmi{fmi}Functions.h").is_file():
        raise BuildError(f"FMPy's FMI {fmi} headers are not in {folder}")
    return folder


def model_identifier(name: str) -> str:
    """A C identifier for the FMU's binary and modelIdentifier."""
    return re.sub(r"\W", "_", name, flags=re.ASCII).lstrip("0123456789_") or "model"


def guid(library_key: str) -> str:
    """The FMU's GUID: a hash of the model library's key (same library, same GUID)."""
    return "{" + str(uuid.UUID(hex=hashlib.sha256(library_key.encode()).hexdigest()[:32])) + "}"


def check_request(path, kind: str, fmi: str) -> Path:
    """The FMU's path, once `kind` and `fmi` are known values (ArgumentError otherwise)."""
    if kind not in KINDS:
        raise ArgumentError(f"unknown FMU kind {kind!r}: expected one of {', '.join(KINDS)}")
    if str(fmi) not in FMI_VERSIONS:
        raise ArgumentError(f"FMI version {fmi!r} is not supported: only FMI "
                            f"{' and '.join(f'{v}.0' for v in FMI_VERSIONS)}")
    path = Path(path)
    if path.suffix != ".fmu":
        raise ArgumentError(f"an FMU file name ends in .fmu: {str(path)!r}")
    if path.is_dir():
        raise ArgumentError(f"{str(path)!r} is a folder; give the FMU file's name")
    if not path.parent.is_dir():
        raise ArgumentError(f"the folder of {str(path)!r} does not exist")
    return path


def _text(text: str) -> str:
    """Text for an XML attribute: no control characters (XML 1.0 has no place for most)."""
    return re.sub(r"[\x00-\x1f\x7f]", " ", str(text))


def _element(parent, tag: str, **attributes) -> ET.Element:
    """A child element; attributes that are None are left out."""
    return ET.SubElement(parent, tag, {k: _text(v) for k, v in attributes.items() if v is not None})


def _dependencies(knowns, fmi: str) -> str:
    """A dependencies attribute: the knowns (value references of states and inputs) as FMI 2's
    ScalarVariable indices (vr + 1) or FMI 3's value references."""
    return " ".join(str(vr + 1 if fmi == "2" else vr) for vr in knowns)


def _root(fmi: str, name: str, identifier: str, key: str, kind: str, v: FmuVariables) -> ET.Element:
    """fmiModelDescription with its interfaces, units and default experiment: the parts that differ
    between FMI 2 and 3 only in their names."""
    fmi3 = fmi == "3"
    root = ET.Element("fmiModelDescription", {
        "fmiVersion": f"{fmi}.0", "modelName": _text(name), ("instantiationToken" if fmi3 else "guid"): guid(key),
        "generationTool": f"fingerbg_compiler {__version__}", "variableNamingConvention": "flat"})
    if not fmi3:
        root.set("numberOfEventIndicators", str(len(v.surfaces)))
    state = "FMUState" if fmi3 else "FMUstate"
    common = {"modelIdentifier": identifier, f"canGetAndSet{state}": "false", f"canSerialize{state}": "false",
              ("providesDirectionalDerivatives" if fmi3 else "providesDirectionalDerivative"): "true"}
    if not fmi3:
        common["canNotUseMemoryManagementFunctions"] = "true"
    if kind in ("me", "both"):
        ET.SubElement(root, "ModelExchange", common)
    if kind in ("cs", "both"):
        cs = dict(common, canHandleVariableCommunicationStepSize="true")
        if fmi3:
            cs["hasEventMode"] = "false"
        ET.SubElement(root, "CoSimulation", cs)
    units = sorted({unit for _, _, unit in v.parameters + v.inputs if unit} | {unit for _, unit in v.units})
    if units:
        definitions = ET.SubElement(root, "UnitDefinitions")
        for unit in units:
            _element(definitions, "Unit", name=unit)
    ET.SubElement(root, "DefaultExperiment", {"startTime": "0.0", "tolerance": "1e-06"})
    return root


def _fmi2_variables(root, v: FmuVariables) -> None:
    """FMI 2 ScalarVariables (each with its Real child) in value-reference order: index = vr + 1."""
    variables = ET.SubElement(root, "ModelVariables")

    def variable(name, vr, description, real=None, **attributes):
        element = _element(variables, "ScalarVariable", name=name, valueReference=str(vr), description=description,
                           **attributes)
        _element(element, "Real", **(real or {}))

    unit_of = dict(v.units)
    for j, (state, start) in enumerate(v.states):
        variable(state, j, "state", {"start": repr(float(start)), "unit": unit_of.get(state)}, causality="local",
                 variability="continuous", initial="exact")
    for j, (state, _) in enumerate(v.states):
        variable(f"der({state})", v.derivative_vr(j), "derivative", {"derivative": str(j + 1)}, causality="local",
                 variability="continuous", initial="calculated")
    for i, (param, value, unit) in enumerate(v.parameters):
        variable(param, v.parameter_vr(i), "parameter", {"start": repr(float(value)), "unit": unit or None},
                 causality="parameter", variability="tunable", initial="exact")
    for j, (name, value, unit) in enumerate(v.inputs):  # held constant between two fmi2SetReal calls
        variable(name, v.input_vr(j), "input", {"start": repr(float(value)), "unit": unit or None},
                 causality="input", variability="continuous")
    for i, output in enumerate(v.outputs):
        variable(output, v.output_vr(i), "output", {"unit": unit_of.get(output)}, causality="output",
                 variability="continuous", initial="calculated")


def _fmi2_structure(root, v: FmuVariables) -> None:
    """Outputs and Derivatives with the states they depend on; InitialUnknowns without (they may
    also depend on the parameters, whose pattern is not known here: so on everything)."""
    structure = ET.SubElement(root, "ModelStructure")
    if v.outputs:
        outputs = ET.SubElement(structure, "Outputs")
        for i, states in enumerate(v.output_dependencies):
            _element(outputs, "Unknown", index=str(v.output_vr(i) + 1), dependencies=_dependencies(states, "2"))
    if v.states:
        derivatives = ET.SubElement(structure, "Derivatives")
        for j, states in enumerate(v.derivative_dependencies):
            _element(derivatives, "Unknown", index=str(v.derivative_vr(j) + 1),
                     dependencies=_dependencies(states, "2"))
    if v.initial_unknowns():
        initial = ET.SubElement(structure, "InitialUnknowns")
        for vr in v.initial_unknowns():
            _element(initial, "Unknown", index=str(vr + 1))


def _fmi3_variables(root, v: FmuVariables) -> None:
    """FMI 3 Float64 variables: time (the independent variable), then as in FMI 2, then the event
    indicators (variables in FMI 3), named as no model variable can be (model names have no
    parentheses)."""
    variables = ET.SubElement(root, "ModelVariables")
    names = {name for name, _ in v.states} | {name for name, _, _ in v.parameters + v.inputs} | set(v.outputs)
    _element(variables, "Float64", name="time" if "time" not in names else "(time)", valueReference=str(v.time_vr),
             description="time", causality="independent", variability="continuous")
    unit_of = dict(v.units)
    for j, (state, start) in enumerate(v.states):
        _element(variables, "Float64", name=state, valueReference=str(j), description="state", causality="local",
                 variability="continuous", initial="exact", unit=unit_of.get(state), start=repr(float(start)))
    for j, (state, _) in enumerate(v.states):
        _element(variables, "Float64", name=f"der({state})", valueReference=str(v.derivative_vr(j)),
                 description="derivative", causality="local", variability="continuous", initial="calculated",
                 derivative=str(j))
    for i, (param, value, unit) in enumerate(v.parameters):
        _element(variables, "Float64", name=param, valueReference=str(v.parameter_vr(i)), description="parameter",
                 causality="parameter", variability="tunable", initial="exact", unit=unit or None,
                 start=repr(float(value)))
    for j, (name, value, unit) in enumerate(v.inputs):  # held constant between two fmi3SetFloat64 calls
        _element(variables, "Float64", name=name, valueReference=str(v.input_vr(j)), description="input",
                 causality="input", variability="continuous", unit=unit or None, start=repr(float(value)))
    for i, output in enumerate(v.outputs):
        _element(variables, "Float64", name=output, valueReference=str(v.output_vr(i)), description="output",
                 causality="output", variability="continuous", initial="calculated", unit=unit_of.get(output))
    for k, surface in enumerate(v.surfaces):
        _element(variables, "Float64", name=f"event_indicator({k})", valueReference=str(v.indicator_vr(k)),
                 description=f"switching surface {k}: {surface}", causality="local", variability="continuous",
                 initial="calculated")


def _fmi3_structure(root, v: FmuVariables) -> None:
    """As FMI 2's (dependencies as value references), and the event indicators."""
    structure = ET.SubElement(root, "ModelStructure")
    for i, states in enumerate(v.output_dependencies):
        _element(structure, "Output", valueReference=str(v.output_vr(i)), dependencies=_dependencies(states, "3"))
    for j, states in enumerate(v.derivative_dependencies):
        _element(structure, "ContinuousStateDerivative", valueReference=str(v.derivative_vr(j)),
                 dependencies=_dependencies(states, "3"))
    for vr in v.initial_unknowns():
        _element(structure, "InitialUnknown", valueReference=str(vr))
    for k in range(len(v.surfaces)):
        _element(structure, "EventIndicator", valueReference=str(v.indicator_vr(k)))


def model_description(name: str, identifier: str, key: str, kind: str, v: FmuVariables, fmi: str = "2") -> str:
    """modelDescription.xml of the FMU, in the form of FMI `fmi` ("2" or "3")."""
    root = _root(fmi, name, identifier, key, kind, v)
    (_fmi3_variables if fmi == "3" else _fmi2_variables)(root, v)
    (_fmi3_structure if fmi == "3" else _fmi2_structure)(root, v)
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def _pattern(matrix, n_rows: int, columns: dict) -> list:
    """For each row of a sparse derivative matrix, the knowns of the columns in `columns` (column ->
    value reference) whose entries are not zero by structure (the state Jacobian stores its
    diagonal even where it is)."""
    knowns = [[] for _ in range(n_rows)]
    for row, col, value in matrix.entries:
        if col in columns and value != 0:
            knowns[row].append(columns[col])
    return knowns


def _dependencies_of(model, matrices: SensitivityMatrices, n_params: int) -> tuple:
    """The knowns (value references of the states and the inputs) each derivative and each output
    depends on: the patterns of df/dx, of df/dp's input columns and of dy/d[x, p]'s state and
    input columns."""
    n, n_inputs = len(model.state_names), len(model.input_names)
    states = {j: j for j in range(n)}
    inputs = {n_params + j: 2 * n + n_params + j for j in range(n_inputs)}  # (columns of p -> vr)
    derivatives = [a + b for a, b in zip(_pattern(model.equations.jacobian, n, states),
                                         _pattern(matrices.parameters, n, inputs))]
    outputs = _pattern(matrices.outputs, len(model.output_names),
                       {**states, **{n + col: vr for col, vr in inputs.items()}})
    return tuple(tuple(sorted(d)) for d in derivatives), tuple(tuple(sorted(o)) for o in outputs)


def fmu_variables(model, matrices: SensitivityMatrices) -> FmuVariables:
    """The variables of a compiled model: the start values are the defaults of the parameters and
    inputs and the initial state they give; the units are those the model file gives (ModelInfo:
    parameters, states and outputs; the bond graph: inputs); the dependencies come from the
    patterns of the derivatives (_dependencies_of)."""
    equations = model.equations
    units = {p.name: p.unit for p in equations.parameters + equations.inputs}
    defaults = model.defaults
    p = model.parameter_vector(None)
    x0 = model.initial_state(p)
    n_params = len(model.parameter_names)
    return FmuVariables(tuple(zip(model.state_names, x0)),
                        tuple((name, defaults[name], units.get(name)) for name in model.parameter_names),
                        tuple(model.output_names), tuple(model.info.surfaces),
                        *_dependencies_of(model, matrices, n_params),
                        tuple((name, value, units.get(name)) for name, value in zip(model.input_names, p[n_params:])),
                        tuple((name, u) for name, u in model.units.items() if name not in units))


_FMU_SOURCES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # model -> (its derivatives, the C with them)


def fmu_source(model) -> tuple[SensitivityMatrices, CSource]:
    """The sensitivities' derivatives of `model` (sensitivity.py: df/dp, dy/d[x, p], ...) and its C
    generated with them (the descriptor's dfdp and dydxp give the directional derivatives their
    df/du, dy/dx and dy/du): derived once per model, for all its FMUs (on the planar finger they
    take a minute)."""
    if model not in _FMU_SOURCES:
        equations = model.equations
        matrices = derive_sensitivity_matrices(equations)
        _FMU_SOURCES[model] = matrices, generate_c(equations, sensitivities=True, matrices=matrices)
    return _FMU_SOURCES[model]


def _compile_binary(source, runtime, fmi: str, identifier: str, key: str, build: Path, fmu: Path) -> None:
    """fmu/binaries/<platform>/<identifier>.so: the generated model `source` (written to `build`,
    with its header), the glue and the FMI layer, linked to the runtime library copied beside it."""
    csrc = resource_dir("csrc")
    (build / "model.c").write_text(source.code)
    (build / "model.h").write_text(source.header)
    # Only the fmi functions are exported: an importer that loads two of these FMUs with
    # RTLD_GLOBAL must not bind one model's fbgm_rhs & co. to the other's.
    (build / "exports.map").write_text(f"{{ global: fmi{fmi}*; local: *; }};\n")
    binaries = fmu / "binaries" / PLATFORMS[fmi]
    binaries.mkdir(parents=True)
    shutil.copyfile(runtime.path, binaries / runtime.path.name)
    cmd = (_compiler() + ["-shared"] + BASE_FLAGS + MODEL_FLAGS + compile_flags(source)  # -O1 for large models
           + ["-Werror=implicit-function-declaration", f"-I{csrc}", f"-I{fmi_headers(fmi)}", f"-I{build}",
              '-DFMU_MODEL_HEADER="model.h"', f'-DFMU_GUID="{guid(key)}"', str(build / "model.c"),
              str(csrc / GLUE[0]), str(csrc / FMI_LAYERS[fmi]), "-o", str(binaries / f"{identifier}.so"),
              f"-L{binaries}", f"-l:{runtime.path.name}", "-Wl,-rpath,$ORIGIN", "-Wl,--no-undefined",
              f"-Wl,--version-script={build / 'exports.map'}", "-lm"])
    _run_compiler(cmd, "the FMU's binary")


def _write_sources(build: Path, fmu: Path, fmi: str) -> None:
    """fmu/sources: the generated model, the glue, the FMI layer and the runtime's headers, for reading."""
    sources = fmu / "sources"
    sources.mkdir()
    for name in ("model.c", "model.h"):
        shutil.copyfile(build / name, sources / name)
    csrc = resource_dir("csrc")
    for name in (*GLUE, FMI_LAYERS[fmi], "fbg_runtime.h", "fbg_model_api.h"):
        shutil.copyfile(csrc / name, sources / name)


def _zip(folder: Path, path: Path) -> None:
    """The files under `folder` as the zip file `path`, which appears whole or not at all."""
    staged = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with zipfile.ZipFile(staged, "w", zipfile.ZIP_DEFLATED) as archive:
            for file in sorted(folder.rglob("*")):
                if file.is_file():
                    archive.write(file, file.relative_to(folder).as_posix())
        staged.replace(path)
    finally:
        staged.unlink(missing_ok=True)


def export_fmu(model, path, kind: str = "both", fmi: str = "2", name: str | None = None) -> Path:
    """Write `model` (a compiled Model) as an FMU at `path` (…/name.fmu): FMI 2.0 (`fmi="2"`) or
    3.0 (`fmi="3"`; an int is taken too), Model Exchange (`kind="me"`), Co-Simulation (`"cs"`) or
    both.  Returns the path."""
    path = check_request(path, kind, fmi)
    fmi = str(fmi)
    name = name or path.stem
    identifier = model_identifier(name)
    key = model.library.key
    matrices, source = fmu_source(model)
    description = model_description(name, identifier, key, kind, fmu_variables(model, matrices), fmi)
    with tempfile.TemporaryDirectory(prefix="fingerbg-fmu-") as tmp:
        build, fmu = Path(tmp) / "build", Path(tmp) / "fmu"
        build.mkdir()
        fmu.mkdir()
        _compile_binary(source, model.library.runtime, fmi, identifier, key, build, fmu)
        (fmu / "modelDescription.xml").write_text(description)
        _write_sources(build, fmu, fmi)
        _zip(fmu, path)
    return path
