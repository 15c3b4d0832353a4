"""Modules imported on first use: ``from etc_gym._lazy import sympy as sp`` costs nothing until ``sp.Symbol``.

etc-gym's modules that do symbolic work (sympy) or linear algebra (``scipy.linalg``) import those
libraries from here (:data:`sympy`, :data:`scipy_linalg`, made by :func:`lazy_module`), so that
``import etc_gym`` and making an environment whose plant analysis is cached import neither
(``tests/test_startup.py``).  Nothing is put in :data:`sys.modules` until
the first attribute is read; then the real module is imported as usual and every later read goes
to it.  A bottom-layer utility: it imports nothing of etc-gym.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from types import ModuleType
from typing import TYPE_CHECKING, Any

__all__ = ["lazy_module", "lazy_exports", "sympy", "scipy_linalg"]


class _LazyModule:
    """Stands for the module ``name``; imports it when one of its attributes is first read."""

    __slots__ = ("_name", "_module")

    def __init__(self, name: str) -> None:
        self._name = name
        self._module: ModuleType | None = None

    def __getattr__(self, attribute: str) -> Any:
        module = self._module
        if module is None:
            module = self._module = importlib.import_module(self._name)
        return getattr(module, attribute)

    def __repr__(self) -> str:
        state = "imported" if self._module is not None else "not imported yet"
        return f"<lazy module {self._name!r} ({state})>"


def lazy_module(name: str) -> Any:
    """A stand-in for ``import name`` that imports the module when an attribute is first read.

    :param name: the module's absolute name (``"sympy"``, ``"scipy.linalg"``).
    """
    return _LazyModule(name)


if TYPE_CHECKING:  # type checkers see the modules themselves
    import sympy
    from scipy import linalg as scipy_linalg
else:
    sympy = lazy_module("sympy")
    """sympy, imported at the first symbolic operation."""
    scipy_linalg = lazy_module("scipy.linalg")
    """``scipy.linalg``, imported at the first solve."""


def lazy_exports(
    package: str, exports: Mapping[str, str], namespace: dict[str, Any]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """A package's ``__getattr__`` and ``__dir__`` (PEP 562) that import each exported name on first use.

    :param package: the package's ``__name__`` (for the error message).
    :param exports: exported name -> the module that defines it.
    :param namespace: the package's ``globals()``: a name, once imported, is stored there.
    """

    def __getattr__(name: str) -> Any:
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted({*namespace, *exports})

    return __getattr__, __dir__
