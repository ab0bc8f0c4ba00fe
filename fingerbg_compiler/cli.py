"""The `fingerbg` command: check, equations, compile, simulate."""
from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from .errors import FingerbgError


def _parse_sets(items: list[str]) -> dict[str, float]:
    values = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise FingerbgError(f"--set expects name=value, got {item!r}")
        try:
            values[name.strip()] = float(value)
        except ValueError:
            raise FingerbgError(f"--set {name.strip()}: {value!r} is not a number") from None
    return values


def _parse_defines(items: list[str]) -> dict[str, str]:
    """--define N=16 --define variant3d=true: structural values (read by elaborate.py)."""
    values = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip() or not value.strip():
            raise FingerbgError(f"--define expects name=value, got {item!r}")
        values[name.strip()] = value.strip()
    return values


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


def _compile(args) -> int:
    from .model import compile as compile_model

    model = compile_model(args.model, define=_parse_defines(args.define))
    _print_warnings(model)
    out = Path(args.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "model.c").write_text(model.source.code)
    (out / "model_cdef.h").write_text(model.source.cdef)
    lib = out / model.library.path.name
    shutil.copy2(model.library.path, lib)
    state = "loaded from cache" if model.library.from_cache else f"built in {model.library.build_seconds:.2f} s"
    print(f"{args.model}: {len(model.state_names)} states, {len(model.parameter_names)} parameters, "
          f"{len(model.output_names)} outputs; library {state}")
    print(f"wrote {out / 'model.c'}, {out / 'model_cdef.h'}, {lib}")
    return 0


def _simulate(args) -> int:
    from .model import compile as compile_model, load_equations
    from .reference import ReferenceModel

    if args.reference:
        sim = ReferenceModel(load_equations(args.model, _parse_defines(args.define)), method=args.reference)
    else:
        sim = compile_model(args.model, define=_parse_defines(args.define))
        _print_warnings(sim)
    result = sim.simulate(t_end=args.t_end, dt=args.dt, params=_parse_sets(args.set), rtol=args.rtol,
                          atol=args.atol, max_steps=args.max_steps)
    if args.output and args.output != "-":
        result.write_csv(args.output)
        print(f"wrote {args.output} ({len(result.t)} rows)", file=sys.stderr)
    else:
        result.write_csv(sys.stdout)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fingerbg", description="Compile bond-graph models to C simulators.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("check", help="assign causality and print it as a table")
    p.add_argument("model")
    p.add_argument("--dot", metavar="FILE", help="also write the causal bond graph as Graphviz DOT")
    p.set_defaults(run=_check)

    p = sub.add_parser("equations", help="print the state equations")
    p.add_argument("model")
    p.add_argument("--format", choices=["text", "latex", "both"], default="both")
    p.set_defaults(run=_equations)

    p = sub.add_parser("compile", help="write the generated C and the shared library to a folder")
    p.add_argument("model")
    p.add_argument("-o", "--output-dir", default="build/fingerbg")
    p.set_defaults(run=_compile)

    p = sub.add_parser("simulate", help="simulate and write CSV (t, states, outputs)")
    p.add_argument("model")
    p.add_argument("--t-end", type=float, required=True)
    p.add_argument("--dt", type=float, default=None)
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="set a parameter")
    p.add_argument("--rtol", type=float, default=1e-6)
    p.add_argument("--atol", type=float, default=1e-8)
    p.add_argument("--max-steps", type=int, default=10000)
    p.add_argument("--reference", nargs="?", const="cvode", choices=["cvode", "scipy"],
                   help="use the pure-Python reference instead of the compiled C")
    p.add_argument("-o", "--output", help="CSV file (default: standard output)")
    p.set_defaults(run=_simulate)
    for command in sub.choices.values():
        command.add_argument("--define", action="append", default=[], metavar="NAME=VALUE",
                             help="set a structural parameter (an integer, a real number, true or false)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except FingerbgError as exc:
        message = str(exc)
        if not message.startswith("error:") and ": error:" not in message.split("\n", 1)[0]:
            message = f"error: {message}"
        print(message, file=sys.stderr)
        return 1
    except OSError as exc:  # an output file or folder that cannot be written
        where = f" {exc.filename}" if exc.filename else ""
        print(f"error: cannot write{where}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    except BrokenPipeError:
        return 0
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
