"""Lazy top-level exports for the subpackages (PEP 562): ``from ignota.policies import X``
imports only the submodule that defines ``X``, on first use."""

from __future__ import annotations

from importlib import import_module
from typing import Callable

__all__ = ["lazy_exports"]


def lazy_exports(package: str, exports: dict[str, str], namespace: dict) -> tuple[Callable, Callable]:
    """The module-level ``__getattr__`` and ``__dir__`` of ``package``, whose public names map to
    submodules in ``exports``; a name is cached in ``namespace`` (the package's ``globals()``)
    once loaded."""

    def __getattr__(name: str):
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(import_module(f".{module}", package), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(exports))

    return __getattr__, __dir__
