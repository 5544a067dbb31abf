"""The one lazy-export helper of the package ``__init__`` modules: a name loads its submodule on first use.

A package exports its cheap names by ordinary imports and its heavy ones (those whose module imports torch,
Warp, pytorch-kinematics or matplotlib) through :func:`lazy_exports`, with a one-line reason, so ``defwam --help``,
the CLI flag tables and the REST schemas import no heavy library::

    # lazy: the Env and the obstacles import Warp and torch
    __getattr__, __dir__ = lazy_exports(__name__, {"Env": "env", "Obstacle": "obstacles"})

Nothing is cached on the package: a submodule named like one of its exports (``defwam.data.generate``) stays
reachable as a module once imported, exactly as ``import`` made it.
"""

from __future__ import annotations

import importlib
import sys
from typing import Callable


def lazy_exports(package: str, where: dict[str, str], *,
                 aliases: dict[str, str] | None = None) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for the package ``package`` (its ``__name__``).

    where: exported name -> submodule (relative to ``package``) that defines it.
    aliases: exported name -> the name it has in its submodule (old private names kept for callers).
    """
    aliases = dict(aliases or {})

    def __getattr__(name: str):
        if name not in where:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(f"{package}.{where[name]}"), aliases.get(name, name))

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(where))

    return __getattr__, __dir__


__all__ = ["lazy_exports"]
