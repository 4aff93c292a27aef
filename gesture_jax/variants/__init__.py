"""The built-in config variants, one module each: a module imports its parent as ``parent`` and
changes a few fields; :func:`gesture_jax.config.get_config` looks them up by module name.

The root, :mod:`.paper`, is the paper's configuration; its variants are the feature kinds
(``mfcc``, ``pros``, …: ``paper.get_config(model, kind)``). Every other module here is a variant
named after its file, so the list of variants is the list of files (:data:`NAMES`).
"""

from __future__ import annotations

import importlib
import pkgutil
from types import ModuleType

ROOT = "paper"
NAMES = tuple(m.name for m in pkgutil.iter_modules(__path__) if m.name != ROOT)


def module(name: str) -> ModuleType:
    """The variant module ``name`` (one of :data:`NAMES`, or :data:`ROOT`)."""
    return importlib.import_module(f"{__name__}.{name}")


def parent(name: str) -> str:
    """The variant that ``name`` changes (:data:`ROOT` for the top ones)."""
    return module(name).parent.__name__.rpartition(".")[2]
