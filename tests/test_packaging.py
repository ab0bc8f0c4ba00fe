"""The package as released: metadata, one version, and a wheel that works outside the checkout.

`test_the_wheel_installs_and_compiles_outside_the_checkout` builds the wheel with `python -m build`
(an isolated build: it fetches setuptools from the package index), installs it into a fresh venv and
compiles and simulates two models from a folder outside the repository, one importing from the
model library the wheel ships.  It takes about a minute: CI profile only (FINGERBG_FUZZ=ci, set by
.ci/run), or FINGERBG_PACKAGING=1.
"""
from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

import fingerbg_compiler as fb

tomllib = pytest.importorskip("tomllib")  # (Python 3.11 on)

ROOT = Path(__file__).resolve().parent.parent
CI = os.environ.get("FINGERBG_FUZZ") == "ci" or os.environ.get("FINGERBG_PACKAGING") == "1"


def test_the_version_has_one_source():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "version" not in project["project"] and "version" in project["project"]["dynamic"]
    assert project["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "fingerbg_compiler.__version__"}
    out = subprocess.run([sys.executable, "-m", "fingerbg_compiler.cli", "--version"], capture_output=True,
                         text=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, check=True)
    assert out.stdout.split()[:2] == ["fingerbg", fb.__version__]


def test_ruff_finds_nothing():
    """The repository passes its own lint configuration ([tool.ruff] in pyproject.toml)."""
    ruff = Path(sys.executable).parent / "ruff"
    if not ruff.exists():
        pytest.skip("ruff is not installed (it comes with the dev extra)")
    out = subprocess.run([str(ruff), "check", "--output-format", "concise", "."], capture_output=True, text=True,
                         cwd=ROOT)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-1000:]


def test_the_metadata_of_a_released_library():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["license"] == "BSD-3-Clause" and project["license-files"] == ["LICENSE"]
    assert "Redistribution and use in source and binary forms" in (ROOT / "LICENSE").read_text()
    assert project["authors"] == [{"name": "fingerbg_compiler developers"}]
    assert project["readme"] == "README.md" and {"Homepage", "Source", "Issues"} <= set(project["urls"])
    assert "Typing :: Typed" in project["classifiers"]
    assert (ROOT / "fingerbg_compiler" / "py.typed").is_file()


def test_every_library_folder_is_packaged():
    """models/lib ships as fingerbg_compiler.lib: each of its folders is a package of pyproject.toml."""
    packages = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    folders = {p.parent for p in (ROOT / "models" / "lib").rglob("*.bg")}
    wanted = {".".join(("fingerbg_compiler", "lib") + f.relative_to(ROOT / "models" / "lib").parts) for f in folders}
    assert wanted <= packages


MSD = """fingerbg 1
param m = 2.0
param k = 8.0
Se free(e = 0)
I mass(mass = m)
C spring(stiffness = k, q0 = 0.1)
1 v
free -> v -> mass, spring
output x = spring.q
"""

# A planar body from the shipped library, nothing attached: it falls as a projectile.
THROWN = """fingerbg 1
import "planar/body.bg"
Body b(m = 0.5, x0 = 0, y0 = 1, vx0 = 2, vy0 = 3)
Free fx
Free fy
Free fw
fx.a -> b.vx
fy.a -> b.vy
fw.a -> b.w
"""

CHECK = """
import math, os, sys
import fingerbg_compiler as fb
from fingerbg_compiler.resources import library_dir
assert fb.__file__.startswith(sys.prefix), fb.__file__  # the installed copy, not the checkout
assert sys.prefix in str(library_dir()), library_dir()
r = fb.compile("msd.bg").simulate(t_end=1.0, dt=0.5, rtol=1e-10, atol=1e-12)
assert abs(r["x"][-1] - 0.1 * math.cos(2.0)) < 1e-7, r["x"]
r = fb.compile("thrown.bg").simulate(t_end=1.0, dt=0.5, rtol=1e-10, atol=1e-12)
assert abs(r["b.r_y"][-1] - (1 + 3 - 9.81 / 2)) < 1e-7, r["b.r_y"]
print("ok", fb.__version__)
"""


@pytest.mark.slow
@pytest.mark.skipif(not CI, reason="builds and installs a wheel: CI profile only (FINGERBG_FUZZ=ci), "
                                   "or FINGERBG_PACKAGING=1")
def test_the_wheel_installs_and_compiles_outside_the_checkout(tmp_path):
    dist = tmp_path / "dist"
    subprocess.run([sys.executable, "-m", "build", "--wheel", "--outdir", str(dist), str(ROOT)], check=True,
                   capture_output=True, text=True)
    (wheel,) = dist.glob("fingerbg_compiler-*.whl")
    shipped = set(zipfile.ZipFile(wheel).namelist())
    library = {"fingerbg_compiler/lib/" + p.relative_to(ROOT / "models" / "lib").as_posix()
               for p in (ROOT / "models" / "lib").rglob("*.bg")}
    assert library <= shipped and "fingerbg_compiler/py.typed" in shipped

    # Nothing of the checkout on the path: neither the pip below nor the model runs may see it.
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "FINGERBG_PATH")}
    env["FINGERBG_CACHE"] = str(tmp_path / "cache")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--no-index",
                    "--quiet", str(wheel)], check=True, env=env)
    # The dependencies are those of this interpreter's environment (a venv itself, whose
    # --system-site-packages would not reach them): its site-packages as a plain path, so that
    # the checkout's editable install (a .pth hook there) is not run.
    site = Path(sysconfig.get_paths(vars={"base": str(venv), "platbase": str(venv)})["purelib"])
    (site / "outer_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")

    work = tmp_path / "elsewhere"
    work.mkdir()
    (work / "msd.bg").write_text(MSD)
    (work / "thrown.bg").write_text(THROWN)
    out = subprocess.run([str(python), "-c", CHECK], cwd=work, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.split() == ["ok", fb.__version__]
    version = subprocess.run([str(venv / "bin" / "fingerbg"), "--version"], cwd=work, env=env,
                             capture_output=True, text=True, check=True)
    assert version.stdout.split()[:2] == ["fingerbg", fb.__version__]
