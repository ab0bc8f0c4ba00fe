"""Where the templates and the C runtime live.

In a source checkout (and an editable install) they are the top-level
`templates/` and `csrc/` folders; a wheel carries them as the packages
`fingerbg_compiler.templates` and `fingerbg_compiler.csrc`.
"""
from __future__ import annotations

import importlib.resources
from pathlib import Path

from .errors import BuildError


def resource_dir(name: str) -> Path:
    checkout = Path(__file__).resolve().parent.parent / name
    if checkout.is_dir():
        return checkout
    try:
        installed = Path(str(importlib.resources.files(f"fingerbg_compiler.{name}")))
    except ModuleNotFoundError:
        installed = None
    if installed is not None and installed.is_dir():
        return installed
    raise BuildError(f"cannot find the '{name}' folder of fingerbg_compiler (broken installation?)")


def library_dir() -> Path:
    """The model library shipped with the package (`models/lib` in a checkout), where
    `import "spatial/body.bg"` is looked up after the importing file's own folder."""
    checkout = Path(__file__).resolve().parent.parent / "models" / "lib"
    if checkout.is_dir():
        return checkout
    try:
        return Path(str(importlib.resources.files("fingerbg_compiler.lib")))
    except ModuleNotFoundError:
        return checkout  # not installed with its library: nothing is found there
