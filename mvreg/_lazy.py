"""Lazy attributes for the command packages: ``mvreg.train``, ``mvreg.register``, ``mvreg.evaluate`` and
``mvreg.simulate`` hand out their command lines (argparse glue) on first use, so that importing an engine never
imports a command line."""

from __future__ import annotations

import importlib


def lazy_attributes(package: str, where: dict[str, str]):
    """A module ``__getattr__`` for ``package``: the name ``n`` is ``package.<where[n]>.n``, imported when first
    asked for; any other name is an ``AttributeError`` as usual."""

    def __getattr__(name: str):
        module = where.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(f"{package}.{module}"), name)

    return __getattr__
