"""A package's names that load their module on first use (PEP 562), so that importing one light module of the
package (its config) does not import what the others need (torch, MuJoCo)."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any


def lazy_names(package: str, homes: dict[str, str]) -> Callable[[str], Any]:
    """The package's module ``__getattr__``: name -> the attribute of that name in the module ``homes`` gives."""

    def __getattr__(name: str) -> Any:
        if name not in homes:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(homes[name]), name)

    return __getattr__
