"""The hand-written C runtime (csrc/fbg_runtime.c), tested by csrc/test_runtime.c.

The build command is taken verbatim from the top comment of test_runtime.c
and run in a temporary copy of csrc/, so the test follows the file.
"""
from __future__ import annotations

import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
TEST_SOURCE = REPO / "csrc" / "test_runtime.c"


def build_command() -> list[str]:
    head = TEST_SOURCE.read_text().split("*/", 1)[0]
    m = re.search(r"Build \(from the repository root\):\s*\n\s*\*\s*(\S.*)", head)
    assert m, "no build command in the top comment of csrc/test_runtime.c"
    return shlex.split(m.group(1).strip())


def test_build_command_is_documented():
    cmd = build_command()
    assert cmd[0] in ("gcc", "cc", "clang")
    assert "csrc/test_runtime.c" in cmd and "csrc/fbg_runtime.c" in cmd
    assert cmd[cmd.index("-o") + 1] == "test_runtime"


@pytest.fixture(scope="module")
def binary(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("runtime")
    shutil.copytree(REPO / "csrc", root / "csrc")
    cmd = build_command()
    if shutil.which(cmd[0]) is None:
        pytest.fail(f"C compiler {cmd[0]!r} not found")
    proc = subprocess.run(cmd, cwd=root, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"{shlex.join(cmd)} failed:\n{proc.stdout}\n{proc.stderr}"
    exe = root / "test_runtime"
    assert exe.is_file()
    (root / "compiler.log").write_text(proc.stderr)
    return exe


def test_runtime_compiles_without_warnings(binary):
    # the documented command uses -Wall -Wextra
    log = (binary.parent / "compiler.log").read_text()
    assert "warning:" not in log, log


def run(exe: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(exe), *args], cwd=exe.parent, capture_output=True, text=True, timeout=300)


def summary(proc) -> tuple[int, int]:
    lines = proc.stdout.strip().splitlines()
    assert lines, proc.stderr
    m = re.fullmatch(r"(\d+) passed, (\d+) failed", lines[-1].strip())
    assert m, f"last line is not the summary: {lines[-1]!r}"
    return int(m.group(1)), int(m.group(2))


def test_runtime_tests_pass(binary):
    proc = run(binary)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr
    assert "0 failed" in proc.stdout
    passed, failed = summary(proc)
    assert failed == 0 and passed > 0
    assert "threads" in proc.stdout  # the pthread test ran


def test_runtime_tests_without_threads(binary):
    proc = run(binary, "--no-threads")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr
    passed, failed = summary(proc)
    assert failed == 0 and passed > 0
