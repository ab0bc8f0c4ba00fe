"""The `fingerbg` command, run as a real process (`python -m fingerbg_compiler.cli`).

Every user error must exit non-zero, say what is wrong on stderr, and never
show a Python traceback.
"""
from __future__ import annotations

import csv
import io
import os
import subprocess
import sys

import pytest

MSD = """\
fingerbg 1
# mass, spring, damper driven by a sine force
param m     = 1.0   [kg]
param k     = 40.0  [N/m]
param b     = 0.8   [N*s/m]
param F0    = 2.0   [N]
param omega = 3.0   [rad/s]
param x0    = 0.05  [m]

Se drive(e = F0*sin(omega*t))
I  mass(mass = m)
C  spring(stiffness = k, q0 = x0)
R  damper(resistance = b)
1  v

drive -> v -> mass, spring, damper

output x = spring.q
output P = damper.e*damper.f
"""

# dq/dt = q^3 from q = 1: the solution leaves every bound at t = 0.5.
BLOW_UP = """\
fingerbg 1
C c(e = -q^3, q0 = 1)
R r(resistance = 1)
r -> c
"""

BAD = {
    "syntax": ("fingerbg 1\nSe drive(e = 1 +)\n", "bad.bg:2:17: error: syntax error", "Se drive(e = 1 +)"),
    "version": ("fingerbg 7\nSe drive(e = 1)\n", "bad.bg:1:10: error: unsupported language version 7",
                "fingerbg 7"),
    "empty": ("# nothing here\n", "bad.bg:1:1: error: empty model file", "# nothing here"),
    "name": ("fingerbg 1\nSe s(e = kk)\nR r(resistance = 1)\ns -> r\n",
             "bad.bg:2:10: error: unknown name 'kk'", "Se s(e = kk)"),
    "kind": ("fingerbg 1\nCx s(e = 1)\n", "bad.bg:2:1: error: unknown element kind 'Cx'", "Cx s(e = 1)"),
    "count": ("fingerbg 1\nSe s(e = 1)\nTF n(ratio = 2)\ns -> n\n", "bad.bg:3:4: error: TF 'n' has 1 bond",
              "TF n(ratio = 2)"),
    "conflict": ("fingerbg 1\nSe a(e = 1)\nSe b(e = 2)\n0 j\nR r(resistance = 1)\na -> j\nb -> j\nj -> r\n",
                 "bad.bg:3:4: error: causal conflict", "Se b(e = 2)"),
    "derivative": ("fingerbg 1\nSe a(e = 1)\nI m1(mass = 1)\nI m2(f = p^3)\n1 j\na -> j -> m1, m2\n",
                   "bad.bg:4:3: error: I 'm2' is in derivative causality, which needs a linear law", "I m2(f = p^3)"),
    "inversion": ("fingerbg 1\nSf s(f = 1)\nR r1(f = e^3)\nR r2(resistance = 2)\n1 j\ns -> j -> r1, r2\n",
                  "bad.bg:3:3: error: R 'r1' is in resistance causality", "R r1(f = e^3)"),
}


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    cache = tmp_path_factory.mktemp("cli_cache")
    e = dict(os.environ, FINGERBG_CACHE=str(cache))
    for var in ("CC", "LDSHARED", "CXX"):
        e.pop(var, None)
    return e


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cli")
    (folder / "msd.bg").write_text(MSD)
    (folder / "blow.bg").write_text(BLOW_UP)
    return folder


def fingerbg(args, env, cwd, timeout=120, **extra_env) -> subprocess.CompletedProcess:
    e = dict(env, **extra_env)
    return subprocess.run([sys.executable, "-m", "fingerbg_compiler.cli", *map(str, args)], cwd=str(cwd),
                          env=e, capture_output=True, text=True, timeout=timeout)


def assert_user_error(proc, *words):
    assert proc.returncode != 0, proc.stdout
    assert "Traceback" not in proc.stderr, proc.stderr
    for w in words:
        assert w in proc.stderr, f"{w!r} not in stderr:\n{proc.stderr}"
    return proc.stderr


def rows(text: str) -> list[list[str]]:
    return list(csv.reader(io.StringIO(text)))


# --------------------------------------------------------------------------- check


def test_check_prints_the_causality_table_and_writes_dot(env, work):
    proc = fingerbg(["check", "msd.bg", "--dot", "graph.dot"], env, work)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].split() == ["bond", "from", "to", "effort", "set", "by", "flow", "set", "by", "why"]
    assert set(lines[1]) <= {"-", " "}
    assert lines[2].split()[:5] == ["b1", "drive", "v", "drive", "v"]
    assert lines[3].split()[:5] == ["b2", "v", "mass", "v", "mass"]
    assert "integral causality of I 'mass'" in lines[3]
    assert "4 bonds, 2 storage elements in integral causality" in proc.stdout
    assert "wrote graph.dot" in proc.stdout
    dot = (work / "graph.dot").read_text()
    assert dot.startswith("digraph")
    assert '"drive" -> "v"' in dot and dot.rstrip().endswith("}")


def test_check_shows_an_unhonoured_preference_as_a_warning(env, work):
    (work / "pref.bg").write_text(MSD.replace("drive -> v -> mass, spring, damper",
                                              "drive -> v -> mass, spring\nv ->| damper"))
    proc = fingerbg(["check", "pref.bg"], env, work)
    assert proc.returncode == 0
    assert "pref.bg:17:3: warning: causal preference on bond b4 not honoured" in proc.stdout


def test_compile_reports_causal_warnings(env, work, tmp_path):
    (work / "pref2.bg").write_text(MSD.replace("drive -> v -> mass, spring, damper",
                                               "drive -> v -> mass, spring\nv ->| damper"))
    proc = fingerbg(["compile", "pref2.bg", "-o", tmp_path / "out"], env, work)
    assert proc.returncode == 0
    assert "warning: causal preference" in proc.stderr


# --------------------------------------------------------------------------- equations


def test_equations_text(env, work):
    proc = fingerbg(["equations", "msd.bg", "--format", "text"], env, work)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "dmass.p/dt = " in out and "dspring.q/dt = " in out
    assert "2 states, 6 parameters, 2 outputs" in out
    assert "k = 40 [N/m]" in out
    assert "spring.q(0) = x0" in out
    assert "\\begin{align*}" not in out


def test_equations_latex(env, work):
    proc = fingerbg(["equations", "msd.bg", "--format", "latex"], env, work)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert out.startswith("\\begin{align*}") and out.rstrip().endswith("\\end{align*}")
    assert "\\dot{p_{\\mathrm{mass}}}" in out and "\\dot{q_{\\mathrm{spring}}}" in out
    assert "dmass.p/dt" not in out


# --------------------------------------------------------------------------- compile


def test_compile_writes_c_and_library(env, work, tmp_path):
    out = tmp_path / "out"
    proc = fingerbg(["compile", "msd.bg", "-o", out], env, work)
    assert proc.returncode == 0, proc.stderr
    assert (out / "model.c").is_file() and (out / "model_cdef.h").is_file()
    assert (out / "msd.h").is_file() and (out / "fbg_model_api.h").is_file() and (out / "fbg_runtime.h").is_file()
    lib, runtime = out / "libmsd.so", list(out.glob("libfbgrt-*.so"))  # the model library and the runtime it links
    assert lib.stat().st_size > 0 and len(runtime) == 1 and runtime[0].stat().st_size > 0
    code = (out / "model.c").read_text()
    assert "Se drive (msd.bg:10)" in code and "fbgm_simulate" in code
    assert "msd.bg: 2 states, 6 parameters, 2 outputs" in proc.stdout
    assert "model.c" in proc.stdout


# --------------------------------------------------------------------------- simulate


@pytest.fixture(scope="module")
def c_run(env, work):
    """One compiled-C simulation shared by the simulate tests (compiles the model into the cache)."""
    proc = fingerbg(["simulate", "msd.bg", "--t-end", "2", "--dt", "0.25"], env, work)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_simulate_csv_header_and_grid(c_run):
    table = rows(c_run)
    assert c_run.splitlines()[0] == "t,mass.p,spring.q,x,P"
    assert [float(r[0]) for r in table[1:]] == [0.25 * i for i in range(9)]
    first = [float(v) for v in table[1]]
    assert first == [0.0, 0.0, 0.05, 0.05, 0.0]
    assert all(float(r[2]) == float(r[3]) for r in table[1:])  # x is spring.q


def test_simulate_default_dt_is_a_hundredth(env, work, c_run):
    proc = fingerbg(["simulate", "msd.bg", "--t-end", "1"], env, work)
    assert proc.returncode == 0, proc.stderr
    table = rows(proc.stdout)
    assert len(table) == 1 + 101
    assert float(table[-1][0]) == 1.0


def test_simulate_set_and_output_file(env, work, tmp_path, c_run):
    base = rows(c_run)
    out = tmp_path / "run.csv"
    proc = fingerbg(["simulate", "msd.bg", "--t-end", "2", "--dt", "0.25", "--set", "k=10", "--set", "x0=0.1",
                     "-o", out], env, work)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""
    assert f"wrote {out} (9 rows)" in proc.stderr
    table = rows(out.read_text())
    assert table[0] == base[0]
    assert float(table[1][2]) == 0.1  # x0 set
    assert table[2] != base[2]        # k changed the motion


@pytest.mark.parametrize("method", [[], ["scipy"]])
def test_simulate_reference_agrees_with_c(env, work, c_run, method):
    c = rows(c_run)
    proc = fingerbg(["simulate", "msd.bg", "--t-end", "2", "--dt", "0.25", "--reference", *method], env, work)
    assert proc.returncode == 0, proc.stderr
    ref = rows(proc.stdout)
    assert ref[0] == c[0] and len(ref) == len(c)
    for a, b in zip(ref[1:], c[1:]):
        assert [float(v) for v in a] == pytest.approx([float(v) for v in b], rel=1e-3, abs=1e-5)


# --------------------------------------------------------------------------- user errors


# Every stage's errors via `check`; `simulate` must report them the same way.
CASES = [("check", case) for case in sorted(BAD)] + [("simulate", "syntax"), ("simulate", "inversion")]


@pytest.mark.parametrize("command, case", CASES)
def test_model_errors(env, command, case, tmp_path):
    text, head, source_line = BAD[case]
    (tmp_path / "bad.bg").write_text(text)
    args = [command, "bad.bg"] + (["--t-end", "1"] if command == "simulate" else [])
    proc = fingerbg(args, env, tmp_path)
    err = assert_user_error(proc)
    assert err.startswith(head), err
    lines = err.splitlines()
    assert lines[1] == "    " + source_line
    col = int(head.split(":")[2])
    assert lines[2].startswith("    " + " " * (col - 1) + "^")
    assert proc.stdout == ""


def test_several_errors_in_one_run(env, tmp_path):
    (tmp_path / "bad.bg").write_text("fingerbg 1\nSe s(e = zz)\nR r(resist = 1)\nQq w\nx -> r\n")
    err = assert_user_error(fingerbg(["check", "bad.bg"], env, tmp_path))
    for where in ("bad.bg:2:10: error:", "bad.bg:3:5: error:", "bad.bg:4:1: error:", "bad.bg:5:1: error:"):
        assert where in err


def test_missing_file(env, tmp_path):
    assert_user_error(fingerbg(["check", "nope.bg"], env, tmp_path), "error: no such model file", "nope.bg")


def test_directory_as_model(env, tmp_path):
    assert_user_error(fingerbg(["check", "."], env, tmp_path), "is a directory")


def test_binary_file(env, tmp_path):
    (tmp_path / "bin.bg").write_bytes(b"fingerbg 1\n\x00\xff\xfe")
    assert_user_error(fingerbg(["check", "bin.bg"], env, tmp_path), "bin.bg:2:1: error: not a text file")


def test_invalid_utf8(env, tmp_path):
    (tmp_path / "l1.bg").write_bytes(b"fingerbg 1\n# \xe9t\xe9\n")
    assert_user_error(fingerbg(["equations", "l1.bg"], env, tmp_path), "l1.bg:2:3: error: not a UTF-8 text file")


def test_nan_parameter(env, work):
    err = assert_user_error(fingerbg(["simulate", "msd.bg", "--t-end", "1", "--set", "k=nan"], env, work))
    assert "parameter 'k' is nan" in err and "finite" in err


@pytest.mark.parametrize("setting, words", [
    ("kk=1", ("unknown parameter 'kk'", "m, k, b, F0, omega, x0")),
    ("k", ("--set expects name=value", "'k'")),
    ("k=abc", ("--set k", "'abc' is not a number")),
])
def test_bad_set(env, work, setting, words):
    assert_user_error(fingerbg(["simulate", "msd.bg", "--t-end", "1", "--set", setting], env, work), *words)


@pytest.mark.parametrize("args, words", [
    (["--t-end", "-1"], ("t_end must be a finite time",)),
    (["--t-end", "1", "--dt", "0"], ("dt must be positive",)),
    (["--t-end", "1", "--max-steps", "0"], ("max_steps must be positive",)),
])
def test_bad_solver_arguments(env, work, args, words):
    assert_user_error(fingerbg(["simulate", "msd.bg", *args], env, work), *words)


def test_solver_failure_max_steps(env, work):
    assert_user_error(fingerbg(["simulate", "msd.bg", "--t-end", "1", "--max-steps", "1"], env, work),
                      "simulation failed at t = ", "CV_TOO_MUCH_WORK", "reached t = ")


def test_solver_failure_blow_up_names_the_time(env, work):
    err = assert_user_error(fingerbg(["simulate", "blow.bg", "--t-end", "10"], env, work),
                            "simulation failed at t = ", "CV_")
    # the solution escapes at t = 0.5; the solver got there and says so
    assert "reached t = 0.49" in err


def test_solver_failure_headline_time(env, work):
    proc = fingerbg(["simulate", "blow.bg", "--t-end", "10"], env, work)
    assert proc.stderr.startswith("error: simulation failed at t = 0.49")


def test_build_error_is_reported_cleanly(env, work, tmp_path):
    proc = fingerbg(["simulate", "msd.bg", "--t-end", "1"], dict(env, FINGERBG_CACHE=str(tmp_path / "empty")),
                    work, CC="/bin/false", LDSHARED="/bin/false")
    assert_user_error(proc, "the C compiler failed on the runtime library")  # (built first, once)


def test_usage_errors_are_argparse_errors(env, work):
    proc = fingerbg(["simulate", "msd.bg"], env, work)
    assert proc.returncode == 2 and "--t-end" in proc.stderr and "Traceback" not in proc.stderr
    proc = fingerbg(["frobnicate"], env, work)
    assert proc.returncode == 2 and "invalid choice" in proc.stderr


# --------------------------------------------------------------------------- documented bugs


def test_runtime_errors_are_labelled(env, work):
    proc = fingerbg(["simulate", "msd.bg", "--t-end", "1", "--set", "k=nan"], env, work)
    assert "error: parameter 'k' is nan" in proc.stderr


def test_dot_into_missing_folder(env, work, tmp_path):
    assert_user_error(fingerbg(["check", "msd.bg", "--dot", tmp_path / "no" / "g.dot"], env, work), "g.dot")


def test_csv_into_missing_folder(env, work, tmp_path):
    assert_user_error(fingerbg(["simulate", "msd.bg", "--t-end", "1", "-o", tmp_path / "no" / "r.csv"],
                               env, work), "r.csv")


def test_compile_output_dir_is_a_file(env, work, tmp_path):
    (tmp_path / "afile").write_text("")
    assert_user_error(fingerbg(["compile", "msd.bg", "-o", tmp_path / "afile"], env, work), "afile")


def test_huge_output_grid(env, work):
    assert_user_error(fingerbg(["simulate", "msd.bg", "--t-end", "1", "--dt", "1e-12"], env, work, timeout=60),
                      "dt")


def test_zero_ratio_points_at_the_transformer(env, tmp_path):
    (tmp_path / "tf0.bg").write_text("fingerbg 1\nSe a(e = 1)\nTF n(ratio = 0)\nGY g(modulus = 3)\n"
                                     "C c(stiffness = 1)\nR r(resistance = 0.5)\n0 j\na -> n -> g -> j -> c, r\n")
    err = assert_user_error(fingerbg(["check", "tf0.bg"], env, tmp_path))
    assert err.startswith("tf0.bg:3:4: error:")
    assert "zoo" not in err


# --------------------------------------------------------------------------- exit status, new options

def test_version(env, work):
    import fingerbg_compiler

    proc = fingerbg(["--version"], env, work)
    assert proc.returncode == 0
    assert proc.stdout.strip() == f"fingerbg {fingerbg_compiler.__version__} (model language version 1)"


def test_exit_status_model_error_2_simulation_failure_1(env, work):
    (work / "bad.bg").write_text(BAD["name"][0])
    proc = fingerbg(["simulate", "bad.bg", "--t-end", "1"], env, work)
    assert proc.returncode == 2 and proc.stderr.startswith(BAD["name"][1]) and "Traceback" not in proc.stderr
    proc = fingerbg(["simulate", "blow.bg", "--t-end", "10"], env, work)
    assert proc.returncode == 1 and proc.stderr.startswith("error: simulation failed at t = 0.49")
    proc = fingerbg(["simulate", "msd.bg", "--t-end", "-1"], env, work)  # an argument of simulate()
    assert proc.returncode == 2 and proc.stderr.startswith("error: t_end must be a finite time after t0 = 0.0")


def test_t_eval_initial_and_linear_solver(env, work):
    """--t-eval as a list and as start:stop:step (stop included) give the same rows as --t-end/--dt;
    --initial sets a state; the rows agree with the Python API's."""
    import fingerbg_compiler as fb

    by_list = fingerbg(["simulate", "msd.bg", "--t-eval", "0,0.25,0.5,0.75,1", "--initial", "spring.q=0.1",
                        "--linear-solver", "dense"], env, work)
    by_range = fingerbg(["simulate", "msd.bg", "--t-eval", "0:1:0.25", "--initial", "spring.q=0.1"], env, work)
    assert by_list.returncode == 0 and by_range.returncode == 0, by_list.stderr + by_range.stderr
    table = rows(by_list.stdout)
    assert [float(r[0]) for r in table[1:]] == [0, 0.25, 0.5, 0.75, 1]
    expected = fb.compile(MSD).simulate(t_eval=[0, 0.25, 0.5, 0.75, 1], initial={"spring.q": 0.1})
    assert float(table[1][2]) == 0.1
    for row, q in zip(table[1:], expected["spring.q"]):
        assert float(row[2]) == pytest.approx(q, rel=1e-9, abs=1e-12)
    for a, b in zip(rows(by_range.stdout)[1:], table[1:]):
        assert [float(v) for v in a] == pytest.approx([float(v) for v in b], rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("args, message", [
    (["--t-eval", "0,a,1"], "error: --t-eval: 'a' is not a number (give times as 0,0.5,1 or start:stop:step)"),
    (["--t-eval", "0:1"], "error: --t-eval: expected start:stop:step, got '0:1'"),
    (["--t-eval", "0:1:-0.1"], "error: --t-eval 0:1:-0.1: the step must be positive and stop at least start"),
    (["--t-eval", "0:1:1e-300"], "error: --t-eval 0:1:1e-300 gives more than 10000000 times"),
    (["--t-eval", "0,1", "--t-end", "1"], "error: give either --t-eval or --t-end (with --dt), not both"),
    (["--t-eval", "0,1", "--dt", "0.1"], "error: --dt goes with --t-end; --t-eval gives the output times itself"),
    (["--t-end", "1", "--initial", "q"], "error: --initial expects name=value, got 'q'"),
    (["--t-end", "1", "--initial", "nope=1"], "error: unknown state 'nope'; the model's states are: mass.p, spring.q"),
    (["--t-end", "1", "--t-eval", "2,1"], "error: give either --t-eval or --t-end (with --dt), not both"),
    (["--t-eval", "2,1"], "error: t_eval must be non-decreasing"),
])
def test_bad_new_options_exit_2(env, work, args, message):
    proc = fingerbg(["simulate", "msd.bg", *args], env, work)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.startswith(message), proc.stderr


def test_an_unexpected_error_is_one_line_not_a_traceback(monkeypatch, capsys):
    from fingerbg_compiler import cli

    def broken(args):
        raise RecursionError("maximum recursion depth exceeded")

    monkeypatch.setattr(cli, "_check", broken)  # (build_parser binds the subcommand by name when called)
    assert cli.main(["check", "whatever.bg"]) == 1
    err = capsys.readouterr().err
    assert err == ("error: internal error (RecursionError: maximum recursion depth exceeded); please report it "
                   "with the model\n")
