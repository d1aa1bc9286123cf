"""Movement primitives: the ProMP (its basis functions and its Gaussian conditioning, Eq. 15).

Modules: ``promp``. The names below
are their faces, loaded on first use: importing the package loads none of its modules, so a
command pays only for what it runs."""

from __future__ import annotations

import importlib
from typing import Any

#: name -> the module of this package that defines it
_FACE = {
    "BasisFunctions": "promp",
    "ProMP": "promp",
    "ViaPoint": "promp",
    "block_basis": "promp",
    "fit_weights": "promp",
}

__all__ = sorted(_FACE)


def __getattr__(name: str) -> Any:
    if name in _FACE:
        return getattr(importlib.import_module(f"{__name__}.{_FACE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_FACE))
