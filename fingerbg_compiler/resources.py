"""Where the templates and the C runtime live.

In a source checkout (and an editable install) they are the top-level
`templates/` and `csrc/` folders; a wheel carries them as the packages
`fingerbg_compiler.templates` and `fingerbg_compiler.csrc`.
"""
from __future__ import annotations

from pathlib import Path

from .errors import BuildError


def resource_dir(name: str) -> Path:
    checkout = Path(__file__).resolve().parent.parent / name
    if checkout.is_dir():
        return checkout
    installed = _installed(name)
    if installed.is_dir():
        return installed
    raise BuildError(f"cannot find the '{name}' folder of fingerbg_compiler (broken installation?)")


def library_dir() -> Path:
    """The model library shipped with the package (`models/lib` in a checkout), where
    `import "spatial/body.bg"` is looked up after the importing file's own folder."""
    checkout = Path(__file__).resolve().parent.parent / "models" / "lib"
    if checkout.is_dir():
        return checkout
    installed = _installed("lib")
    return installed if installed.is_dir() else checkout  # (neither: nothing is found there)


def _installed(name: str) -> Path:
    """The wheel's copy, the folder fingerbg_compiler/<name> beside this module.  (Not through
    importlib.resources: these folders are namespace packages, for which it gives a
    MultiplexedPath whose str() is no path: the installed package never found them.)"""
    return Path(__file__).resolve().parent / name
