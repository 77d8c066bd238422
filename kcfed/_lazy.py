"""Lazy package exports (PEP 562): a package names its public objects, each module imported on
first use, so importing a package costs only what is used from it (``import kcfed.protocol``
loads no zenoh until a zenoh class is asked for).

In a package's ``__init__.py``::

    if TYPE_CHECKING:  # what type checkers and readers see
        from kcfed.protocol.codec import decode, encode

    __all__ = ["decode", "encode"]
    __getattr__, __dir__ = lazy_exports(__name__, {"kcfed.protocol.codec": ("decode", "encode")})

``tests/test_layers.py`` checks that the three lists agree.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import Any

__all__ = ["lazy_exports"]


def lazy_exports(
    package: str, exports: Mapping[str, Sequence[str]]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """The ``__getattr__`` and ``__dir__`` of ``package`` exporting ``exports`` (module -> names).

    A name is imported from its module when first asked for and then kept in the package, so
    ``__getattr__`` runs once per name."""
    where = {name: module for module, names in exports.items() for name in names}

    def getattr_(name: str) -> Any:
        module = where.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        setattr(sys.modules[package], name, value)
        return value

    def dir_() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(where))

    return getattr_, dir_
