"""The `fingerbg` command: check, equations, compile, simulate, sweep.

Exit status: 0 on success, 2 for a usage error or an error in the model (or in the arguments
of a simulation), 1 when a simulation, a build or writing a file fails.  No error prints a
Python traceback; an unexpected one (a bug) is reported in one line as an internal error.
"""
from __future__ import annotations

import argparse
import math
import re
import sys
from pathlib import Path

from .errors import BuildError, FingerbgError, SimulationError

EXIT_FAILURE = 1  # the simulation, the build or an output file failed
EXIT_USAGE = 2  # bad command line, bad model, bad arguments (as argparse itself exits)


class OutputError(FingerbgError):
    """The results could not be written (exit status 1, as for other output files)."""


class UsageError(FingerbgError):
    """A bad value on the command line."""


def _parse_assignments(option: str, items: list[str]) -> dict[str, float]:
    """`--set k=60 --set m=2` -> {"k": 60.0, "m": 2.0}."""
    values = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise UsageError(f"{option} expects name=value, got {item!r}")
        try:
            values[name.strip()] = float(value)
        except ValueError:
            raise UsageError(f"{option} {name.strip()}: {value!r} is not a number") from None
    return values


def _parse_sets(items: list[str]) -> dict[str, float]:
    return _parse_assignments("--set", items)


def parse_times(text: str) -> list[float]:
    """`--t-eval`: comma-separated times `0,0.5,2`, or `start:stop:step`, the times start,
    start + step, ... up to and including stop."""
    from .simulation import MAX_OUTPUT_TIMES

    def number(item: str) -> float:
        try:
            value = float(item)
        except ValueError:
            raise UsageError(f"--t-eval: {item.strip()!r} is not a number (give times as 0,0.5,1 or "
                             "start:stop:step)") from None
        if not math.isfinite(value):
            raise UsageError(f"--t-eval: {item.strip()!r} is not a finite time")
        return value

    if ":" not in text:
        return [number(item) for item in text.split(",")]
    parts = text.split(":")
    if len(parts) != 3:
        raise UsageError(f"--t-eval: expected start:stop:step, got {text!r}")
    start, stop, step = (number(item) for item in parts)
    if step <= 0 or stop < start:
        raise UsageError(f"--t-eval {text}: the step must be positive and stop at least start")
    count = (stop - start) / step
    if not count < MAX_OUTPUT_TIMES:
        raise UsageError(f"--t-eval {text} gives more than {MAX_OUTPUT_TIMES} times")
    return [start + step * k for k in range(int(math.floor(count + 1e-9)) + 1)]


def _parse_defines(items: list[str]) -> dict[str, str]:
    """--define N=16 --define variant3d=true: structural values (read by elaborate.py)."""
    values = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip() or not value.strip():
            raise UsageError(f"--define expects name=value, got {item!r}")
        values[name.strip()] = value.strip()
    return values


def _compiled(args):
    """The model of the command line, compiled; `--progress` shows its stages from the start,
    and by default a slow compile shows them on a terminal (progress.CompileProgress)."""
    from .model import compile as compile_model

    progress = args.progress if args.progress is not None else None if sys.stderr.isatty() else False
    return compile_model(args.model, define=_parse_defines(args.define), progress=progress)


def _print_warnings(model) -> None:
    for warning in model.warnings:
        print(warning.format(), file=sys.stderr)


def _check(args) -> int:
    from .model import analyse
    from .report import causal_dot, causality_table

    front = analyse(args.model, _parse_defines(args.define))
    print(causality_table(front.causal), end="")
    if args.dot:
        Path(args.dot).write_text(causal_dot(front.causal))
        print(f"wrote {args.dot}")
    return 0


def _equations(args) -> int:
    from .model import load_equations
    from .report import equations_latex, equations_text

    eqs = load_equations(args.model, _parse_defines(args.define))
    if args.format in ("text", "both"):
        print(equations_text(eqs), end="")
    if args.format in ("latex", "both"):
        if args.format == "both":
            print()
        print(equations_latex(eqs), end="")
    return 0


def _export_fmu(args) -> int:

    model = _compiled(args)
    _print_warnings(model)
    path = model.export_fmu(args.output or f"{Path(args.model).stem}.fmu", kind=args.kind, fmi=args.fmi)
    print(f"{args.model}: wrote {path} (FMI {args.fmi}.0, {args.kind}; {len(model.state_names)} states, "
          f"{len(model.parameter_names)} parameters, {len(model.output_names)} outputs, "
          f"{len(model.info.surfaces)} event indicators)")
    return 0


def _compile(args) -> int:
    from .build import export_library

    model = _compiled(args)
    _print_warnings(model)
    out = Path(args.output_dir)
    name = re.sub(r"\W", "_", Path(args.model).stem, flags=re.ASCII).lstrip("0123456789") or "model"
    library, source = model.library, model.source
    if args.sensitivities:  # the library with the derivatives forward sensitivities need
        from .build import build_library
        from .codegen import generate_c

        source = generate_c(model.equations, sensitivities=True)
        library = build_library(source, model.cache_dir)
    written = export_library(library, source, out, name)
    state = "loaded from cache" if library.from_cache else f"built in {library.build_seconds:.2f} s"
    print(f"{args.model}: {len(model.state_names)} states, {len(model.parameter_names)} parameters, "
          f"{len(model.output_names)} outputs; library {state}")
    print(f"wrote {', '.join(str(p) for p in written)}")
    print(f"link a C program with: cc prog.c -I{out} -L{out} -l{name} -Wl,-rpath,{out.resolve()} -lm")
    return 0


def _simulate(args) -> int:
    from .model import load_equations
    from .reference import ReferenceModel

    # The command line is checked before the model is compiled.
    if (args.t_end is None) == (args.t_eval is None):
        raise UsageError("give --t-end (with --dt) or --t-eval" if args.t_end is None else
                         "give either --t-eval or --t-end (with --dt), not both")
    if args.t_eval is not None and args.dt is not None:
        raise UsageError("--dt goes with --t-end; --t-eval gives the output times itself")
    t_eval = parse_times(args.t_eval) if args.t_eval is not None else None
    params, initial = _parse_sets(args.set), _parse_assignments("--initial", args.initial)
    if args.reference:
        sim = ReferenceModel(load_equations(args.model, _parse_defines(args.define)), method=args.reference)
    else:
        sim = _compiled(args)
        _print_warnings(sim)
    result = sim.simulate(t_end=args.t_end, dt=args.dt, t_eval=t_eval, params=params, initial=initial,
                          rtol=args.rtol, atol=args.atol, max_steps=args.max_steps,
                          linear_solver=args.linear_solver)
    if args.output and args.output != "-":
        result.write_csv(args.output)
        print(f"wrote {args.output} ({len(result.t)} rows)", file=sys.stderr)
    else:
        result.write_csv(sys.stdout)
    return 0


def parse_grid(item: str) -> tuple[str, list[float]]:
    """`--grid F_EDC=1:8:64` (64 values from 1 to 8, both included, as numpy.linspace) or
    `--grid mu_hook=0,0.1` (the values listed)."""
    name, sep, text = item.partition("=")
    if not sep or not name.strip() or not text.strip():
        raise UsageError(f"--grid expects name=start:stop:count or name=v1,v2,..., got {item!r}")
    name = name.strip()

    def number(part: str) -> float:
        try:
            value = float(part)
        except ValueError:
            raise UsageError(f"--grid {name}: {part.strip()!r} is not a number") from None
        if not math.isfinite(value):
            raise UsageError(f"--grid {name}: {part.strip()!r} is not a finite number")
        return value

    if ":" not in text:
        return name, [number(part) for part in text.split(",")]
    parts = text.split(":")
    if len(parts) != 3:
        raise UsageError(f"--grid {name}: expected start:stop:count, got {text!r}")
    start, stop = number(parts[0]), number(parts[1])
    try:
        count = int(parts[2])
    except ValueError:
        raise UsageError(f"--grid {name}: the count {parts[2].strip()!r} is not a whole number") from None
    if not 1 <= count <= MAX_GRID_VALUES:
        raise UsageError(f"--grid {name}: the count must be from 1 to {MAX_GRID_VALUES}, got {count}")
    import numpy as np

    return name, np.linspace(start, stop, count).tolist()


MAX_GRID_VALUES = 10_000_000
SWEEP_FORMATS = {".nc": "xarray", ".csv": "pandas", ".parquet": "pyarrow", ".zarr": "zarr"}


def _sweep(args) -> int:
    from .ensemble import grid, require
    from .errors import Interrupted

    # The command line (and what writing the output needs) is checked before the model is compiled.
    suffix = Path(args.output).suffix.lower()
    if suffix not in SWEEP_FORMATS:
        raise UsageError(f"-o {args.output}: the format is chosen by the suffix: {', '.join(SWEEP_FORMATS)}")
    if args.workers is not None and args.scheduler is not None:
        raise UsageError("give --workers (threads here) or --scheduler (a Dask scheduler), not both")
    require("xarray", f"fingerbg sweep -o {args.output}")
    require(SWEEP_FORMATS[suffix], f"fingerbg sweep -o {args.output}")
    axes = dict(parse_grid(item) for item in args.grid)
    constants = _parse_sets(args.set)
    both = sorted(set(axes) & set(constants))
    if both:
        raise UsageError(f"{both[0]} is given both with --grid and with --set")
    param_sets = grid(axes) | {name: value for name, value in constants.items()}
    client = None
    if args.scheduler is not None:
        client = require("dask.distributed", "fingerbg sweep --scheduler").Client(args.scheduler)
    model = _compiled(args)
    _print_warnings(model)
    try:
        ensemble = model.simulate_many(param_sets, t_end=args.t_end, dt=args.dt, rtol=args.rtol, atol=args.atol,
                                       max_steps=args.max_steps, workers=args.workers, client=client,
                                       progress=sys.stderr.isatty(), reduce="final" if args.final else None,
                                       store=args.output if suffix == ".zarr" else None)
        interrupted = False
    except Interrupted as stop:
        ensemble, interrupted = stop.result, True
        print(f"error: {stop}", file=sys.stderr)
    finally:
        if client is not None:
            client.close()
    _write_sweep(ensemble, args.output, suffix)
    failed = len(ensemble.errors)
    print(f"wrote {args.output} ({len(ensemble)} runs, {failed} failed)", file=sys.stderr)
    for error in ensemble.errors[:3]:
        print(f"  run {error.run}: {error.error}", file=sys.stderr)
    return 130 if interrupted else EXIT_FAILURE if failed else 0


def _write_sweep(ensemble, output: str, suffix: str) -> None:
    if suffix == ".zarr":
        return  # (written run by run)
    try:
        if suffix == ".nc":
            ensemble.to_xarray().to_netcdf(output)
        elif suffix == ".csv":
            ensemble.to_pandas().to_csv(output, index=False)
        else:
            ensemble.to_pandas().to_parquet(output)
    except (ImportError, ValueError) as exc:  # a writer's backend missing or broken (h5netcdf without h5py)
        raise OutputError(f"cannot write {output}: {exc} (pip install 'fingerbg_compiler[dask]' installs "
                          "the writers)") from None


def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    from .syntax import LANGUAGE_VERSION

    parser = argparse.ArgumentParser(prog="fingerbg", description="Compile bond-graph models to C simulators.",
                                     epilog="Exit status: 0 success, 1 the simulation or build failed, 2 a usage "
                                            "error or an error in the model.")
    parser.add_argument("--version", action="version",
                        version=f"fingerbg {__version__} (model language version {LANGUAGE_VERSION})")
    sub = parser.add_subparsers(dest="command", required=True)
    from .simulation import LINEAR_SOLVERS

    p = sub.add_parser("check", help="assign causality and print it as a table")
    p.add_argument("model")
    p.add_argument("--dot", metavar="FILE", help="also write the causal bond graph as Graphviz DOT")
    p.set_defaults(run=_check)

    p = sub.add_parser("equations", help="print the state equations")
    p.add_argument("model")
    p.add_argument("--format", choices=["text", "latex", "both"], default="both")
    p.set_defaults(run=_equations)

    p = sub.add_parser("compile", help="write the model as a C shared library (with its runtime library and the "
                                       "headers of its C API, fbg_model_api.h) and the generated C to a folder")
    p.add_argument("model")
    p.add_argument("-o", "--output-dir", default="build/fingerbg")
    p.add_argument("--sensitivities", action="store_true",
                   help="also generate the derivatives forward sensitivities need (fbg_settings.n_sens; "
                        "docs/c_api.md)")
    p.set_defaults(run=_compile)

    p = sub.add_parser("export-fmu", help="write the model as an FMI 2.0 or 3.0 FMU (Model Exchange and/or "
                                          "Co-Simulation; docs/fmu.md)")
    p.add_argument("model")
    p.add_argument("-o", "--output", help="the FMU file (default: the model's name.fmu)")
    p.add_argument("--fmi", choices=["2", "3"], default="2", help="FMI version (default 2)")
    p.add_argument("--kind", choices=["me", "cs", "both"], default="both")
    p.set_defaults(run=_export_fmu)

    p = sub.add_parser("simulate", help="simulate and write CSV (t, states, outputs)")
    p.add_argument("model")
    p.add_argument("--t-end", type=float, default=None, help="simulate from 0 to this time (or give --t-eval)")
    p.add_argument("--dt", type=float, default=None, help="output interval (default: t_end / 100)")
    p.add_argument("--t-eval", metavar="TIMES", default=None,
                   help="the output times instead of --t-end/--dt: comma-separated (0,0.5,2) or start:stop:step "
                        "(0:10:0.1, stop included)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="set a parameter")
    p.add_argument("--initial", action="append", default=[], metavar="NAME=VALUE",
                   help="set the initial value of a state (e.g. spring.q=0.1)")
    p.add_argument("--rtol", type=float, default=1e-6)
    p.add_argument("--atol", type=float, default=1e-8)
    p.add_argument("--max-steps", type=int, default=10000)
    p.add_argument("--linear-solver", choices=LINEAR_SOLVERS, default="auto",
                   help="CVODE's linear solver (default auto: chosen by size and sparsity)")
    p.add_argument("--reference", nargs="?", const="cvode", choices=["cvode", "scipy"],
                   help="use the pure-Python reference instead of the compiled C")
    p.add_argument("-o", "--output", help="CSV file (default: standard output)")
    p.set_defaults(run=_simulate)

    p = sub.add_parser("sweep", help="simulate every combination of parameter values (an ensemble)")
    p.add_argument("model")
    p.add_argument("--grid", action="append", default=[], required=True, metavar="NAME=START:STOP:COUNT",
                   help="a swept parameter: start:stop:count (count values, stop included) or a list v1,v2,...; "
                        "several --grid give every combination")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="a parameter of every run")
    p.add_argument("--t-end", type=float, required=True, help="simulate each run from 0 to this time")
    p.add_argument("--dt", type=float, default=None, help="output interval (default: t_end / 100)")
    p.add_argument("--final", action="store_true", help="keep only the final values of each run")
    p.add_argument("--rtol", type=float, default=1e-6)
    p.add_argument("--atol", type=float, default=1e-8)
    p.add_argument("--max-steps", type=int, default=10000)
    p.add_argument("--workers", type=int, default=None, help="threads (default: one per core)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="run on a Dask cluster (the address of its scheduler, e.g. tcp://host:8786)")
    p.add_argument("-o", "--output", required=True,
                   help="out.nc (netCDF), out.csv or out.parquet (long format: one row per run and time), "
                        "or out.zarr (written run by run)")
    p.set_defaults(run=_sweep)
    for command in sub.choices.values():
        command.add_argument("--define", action="append", default=[], metavar="NAME=VALUE",
                             help="set a structural parameter (an integer, a real number, true or false)")
    for name in ("compile", "export-fmu", "simulate", "sweep"):
        sub.choices[name].add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                                       help="show the compile's stages (default: on a terminal, once it takes "
                                            "over 2 s)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)  # (exits with status 2 on a usage error, as argparse does)
    try:
        return args.run(args)
    except FingerbgError as exc:
        message = str(exc)
        if not message.startswith("error:") and ": error:" not in message.split("\n", 1)[0]:
            message = f"error: {message}"
        print(message, file=sys.stderr)
        return EXIT_FAILURE if isinstance(exc, (SimulationError, BuildError, OutputError)) else EXIT_USAGE
    except BrokenPipeError:  # (before OSError: the reader of standard output went away)
        return 0
    except OSError as exc:  # an output file or folder that cannot be written
        where = f" {exc.filename}" if exc.filename else ""
        print(f"error: cannot write{where}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # a bug: one line, not a traceback, and how to report it
        print(f"error: internal error ({type(exc).__name__}: {str(exc)[:500]}); please report it with the model",
              file=sys.stderr)
        return EXIT_FAILURE


if __name__ == "__main__":
    sys.exit(main())
