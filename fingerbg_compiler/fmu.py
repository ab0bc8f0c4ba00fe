"""Stage after the build: a compiled model -> an FMI 2.0 FMU (a zip file).

The FMU's binary, binaries/linux64/<modelIdentifier>.so, is the generated C (model.c) and the
hand-written FMI layer csrc/fbg_fmi2.c compiled together and linked to the runtime library, which
is copied beside it (found through the $ORIGIN run path) and which links SUNDIALS dynamically, at
the prefix it was built against (docs/fmu.md).  The FMI 2 headers are FMPy's (fmpy/c-code).

Model Exchange and Co-Simulation share the binary; modelDescription.xml (written here) numbers the
variables as fbg_fmi2.c does: the states, their derivatives, the parameters, the top-level inputs
(the last of the model library's parameters, causality "input"), the outputs.
"""
from __future__ import annotations

import hashlib
import re
import shutil
import tempfile
import uuid
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass
from pathlib import Path

from . import __version__
from .build import BASE_FLAGS, MODEL_FLAGS, _compiler, _run_compiler, compile_flags
from .errors import BuildError
from .resources import resource_dir
from .simulation import ArgumentError

KINDS = ("me", "cs", "both")
FMI_VERSIONS = ("2",)
FMI_SOURCE = "fbg_fmi2.c"
PLATFORM = "linux64"


@dataclass(frozen=True)
class FmuVariables:
    """What modelDescription.xml lists, in value-reference order within each group."""

    states: tuple  # (name, initial value at the default parameters)
    parameters: tuple  # (name, default value, unit or None)
    outputs: tuple  # names
    n_event_indicators: int
    inputs: tuple = ()  # (name, default value, unit or None): value references after the parameters


def fmi_headers() -> Path:
    """The folder of FMPy's FMI 2 headers (fmi2Functions.h & co.)."""
    try:
        import fmpy
    except ImportError:
        raise BuildError("FMU export needs FMPy for the FMI 2 headers: pip install fmpy") from None
    folder = Path(fmpy.__file__).parent / "c-code"
    if not (folder / "fmi2Functions.h").is_file():
        raise BuildError(f"FMPy's FMI 2 headers are not in {folder}")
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
        raise ArgumentError(f"FMI version {fmi!r} is not supported: only FMI {', '.join(FMI_VERSIONS)}.0")
    path = Path(path)
    if path.suffix != ".fmu":
        raise ArgumentError(f"an FMU file name ends in .fmu: {str(path)!r}")
    if path.is_dir():
        raise ArgumentError(f"{str(path)!r} is a folder; give the FMU file's name")
    if not path.parent.is_dir():
        raise ArgumentError(f"the folder of {str(path)!r} does not exist")
    return path


def _real(parent, **attributes) -> ET.Element:
    return ET.SubElement(parent, "Real", {k: v for k, v in attributes.items() if v is not None})


def _variable(parent, name: str, vr: int, description: str | None = None, **attributes) -> ET.Element:
    attrs = {"name": name, "valueReference": str(vr)}
    if description:
        attrs["description"] = description
    attrs.update(attributes)
    return ET.SubElement(parent, "ScalarVariable", attrs)


def model_description(name: str, identifier: str, key: str, kind: str, v: FmuVariables) -> str:
    """modelDescription.xml of the FMU."""
    n, n_params = len(v.states), len(v.parameters) + len(v.inputs)  # (fbg_fmi2.c: inputs are parameter slots)
    root = ET.Element("fmiModelDescription", {
        "fmiVersion": "2.0", "modelName": name, "guid": guid(key),
        "generationTool": f"fingerbg_compiler {__version__}", "variableNamingConvention": "flat",
        "numberOfEventIndicators": str(v.n_event_indicators)})
    common = {"modelIdentifier": identifier, "canGetAndSetFMUstate": "false", "canSerializeFMUstate": "false",
              "providesDirectionalDerivative": "false", "canNotUseMemoryManagementFunctions": "true"}
    if kind in ("me", "both"):
        ET.SubElement(root, "ModelExchange", common)
    if kind in ("cs", "both"):
        ET.SubElement(root, "CoSimulation", dict(common, canHandleVariableCommunicationStepSize="true"))
    units = sorted({unit for _, _, unit in v.parameters + v.inputs if unit})
    if units:
        definitions = ET.SubElement(root, "UnitDefinitions")
        for unit in units:
            ET.SubElement(definitions, "Unit", {"name": unit})
    ET.SubElement(root, "DefaultExperiment", {"startTime": "0.0", "tolerance": "1e-06"})
    variables = ET.SubElement(root, "ModelVariables")
    for j, (state, start) in enumerate(v.states):
        _real(_variable(variables, state, j, "state", causality="local", variability="continuous",
                        initial="exact"), start=repr(float(start)))
    for j, (state, _) in enumerate(v.states):
        _real(_variable(variables, f"der({state})", n + j, "derivative", causality="local",
                        variability="continuous", initial="calculated"), derivative=str(j + 1))
    for i, (param, value, unit) in enumerate(v.parameters):
        _real(_variable(variables, param, 2 * n + i, "parameter", causality="parameter", variability="tunable",
                        initial="exact"), start=repr(float(value)), unit=unit or None)
    for j, (name, value, unit) in enumerate(v.inputs):  # held constant between two fmi2SetReal calls
        _real(_variable(variables, name, 2 * n + len(v.parameters) + j, "input", causality="input",
                        variability="continuous"), start=repr(float(value)), unit=unit or None)
    for i, output in enumerate(v.outputs):
        _variable(variables, output, 2 * n + n_params + i, "output", causality="output", variability="continuous",
                  initial="calculated")
        ET.SubElement(variables[-1], "Real")
    structure = ET.SubElement(root, "ModelStructure")
    if v.outputs:
        outputs = ET.SubElement(structure, "Outputs")
        for i in range(len(v.outputs)):
            ET.SubElement(outputs, "Unknown", {"index": str(2 * n + n_params + i + 1)})
    if n:
        derivatives = ET.SubElement(structure, "Derivatives")
        for j in range(n):
            ET.SubElement(derivatives, "Unknown", {"index": str(n + j + 1)})
        initial = ET.SubElement(structure, "InitialUnknowns")
        for j in range(n):
            ET.SubElement(initial, "Unknown", {"index": str(n + j + 1)})
        for i in range(len(v.outputs)):
            ET.SubElement(initial, "Unknown", {"index": str(2 * n + n_params + i + 1)})
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def fmu_variables(model) -> FmuVariables:
    """The variables of a compiled model: the start values are the defaults of the parameters and
    the initial state they give; the units are the parameters' of the model file (the states and
    outputs have none in the model language)."""
    units = {p.name: p.unit for p in model.equations.parameters + model.equations.inputs}
    defaults = model.defaults
    p = model.parameter_vector(None)
    x0 = model.initial_state(p)
    inputs = p[len(model.parameter_names):]
    return FmuVariables(tuple(zip(model.state_names, x0)),
                        tuple((name, defaults[name], units.get(name)) for name in model.parameter_names),
                        tuple(model.output_names), len(model.info.surfaces),
                        tuple((name, value, units.get(name)) for name, value in zip(model.input_names, inputs)))


def _compile_binary(model, identifier: str, key: str, build: Path, fmu: Path) -> None:
    """fmu/binaries/linux64/<identifier>.so: the generated model (written to `build`, with its
    header) and fbg_fmi2.c, linked to the runtime library copied beside it."""
    csrc, source, runtime = resource_dir("csrc"), model.source, model.library.runtime
    (build / "model.c").write_text(source.code)
    (build / "model.h").write_text(source.header)
    # Only the fmi2 functions are exported: an importer that loads two of these FMUs with
    # RTLD_GLOBAL must not bind one model's fbgm_rhs & co. to the other's.
    (build / "exports.map").write_text("{ global: fmi2*; local: *; };\n")
    binaries = fmu / "binaries" / PLATFORM
    binaries.mkdir(parents=True)
    shutil.copyfile(runtime.path, binaries / runtime.path.name)
    cmd = (_compiler() + ["-shared"] + BASE_FLAGS + MODEL_FLAGS + compile_flags(source)  # -O1 for large models
           + ["-Werror=implicit-function-declaration", f"-I{csrc}", f"-I{fmi_headers()}", f"-I{build}",
              '-DFMU_MODEL_HEADER="model.h"', f'-DFMU_GUID="{guid(key)}"', str(build / "model.c"),
              str(csrc / FMI_SOURCE), "-o", str(binaries / f"{identifier}.so"), f"-L{binaries}",
              f"-l:{runtime.path.name}", "-Wl,-rpath,$ORIGIN", "-Wl,--no-undefined",
              f"-Wl,--version-script={build / 'exports.map'}", "-lm"])
    _run_compiler(cmd, "the FMU's binary")


def _write_sources(build: Path, fmu: Path) -> None:
    """fmu/sources: the generated model, the FMI layer and the runtime's headers, for reading."""
    sources = fmu / "sources"
    sources.mkdir()
    for name in ("model.c", "model.h"):
        shutil.copyfile(build / name, sources / name)
    csrc = resource_dir("csrc")
    for name in (FMI_SOURCE, "fbg_runtime.h", "fbg_model_api.h"):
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
    """Write `model` (a compiled Model) as an FMI 2.0 FMU at `path` (…/name.fmu): Model Exchange
    (`kind="me"`), Co-Simulation (`"cs"`) or both.  Returns the path."""
    path = check_request(path, kind, fmi)
    name = name or path.stem
    identifier = model_identifier(name)
    key = model.library.key
    description = model_description(name, identifier, key, kind, fmu_variables(model))
    with tempfile.TemporaryDirectory(prefix="fingerbg-fmu-") as tmp:
        build, fmu = Path(tmp) / "build", Path(tmp) / "fmu"
        build.mkdir()
        fmu.mkdir()
        _compile_binary(model, identifier, key, build, fmu)
        (fmu / "modelDescription.xml").write_text(description)
        _write_sources(build, fmu)
        _zip(fmu, path)
    return path
