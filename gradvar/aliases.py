"""Import aliases for the module paths of gradvar 0.2 (kept for one version, then removed).

gradvar 0.3 moved the flat modules into the subpackages :mod:`gradvar.measure`,
:mod:`gradvar.sweep` and :mod:`gradvar.report`. ``import gradvar.stats`` and the like still
work: each old path resolves to the module at its new path (the same module object) and warns
once with a :class:`DeprecationWarning` naming the new path.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings
from types import ModuleType

#: old module path -> new module path
MOVED = {
    **{
        f"gradvar.{name}": f"gradvar.measure.{name}"
        for name in (
            "estimators",
            "gradients",
            "oracle",
            "critic_fit",
            "stats",
            "verdict",
            "training_log",
        )
    },
    **{
        f"gradvar.{name}": f"gradvar.report.{name}"
        for name in ("results", "studies", "plots", "table")
    },
    "gradvar.executors": "gradvar.sweep.executors",
}


class _MovedModuleLoader(importlib.abc.Loader):
    def __init__(self, new: str):
        self.new = new

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        warnings.warn(
            f"{spec.name} is now {self.new}; the old path goes in gradvar 0.4",
            DeprecationWarning,
            stacklevel=2,
        )
        return importlib.import_module(self.new)

    def exec_module(self, module: ModuleType) -> None:
        """The module at its new path is already executed."""


class MovedModuleFinder(importlib.abc.MetaPathFinder):
    """Finds the old paths of :data:`MOVED` and loads the modules at their new paths."""

    def find_spec(
        self, fullname: str, path: object, target: object = None
    ) -> importlib.machinery.ModuleSpec | None:
        new = MOVED.get(fullname)
        if new is None:
            return None
        return importlib.util.spec_from_loader(fullname, _MovedModuleLoader(new))


def install() -> None:
    """Put the finder on ``sys.meta_path`` (once)."""
    if not any(isinstance(f, MovedModuleFinder) for f in sys.meta_path):
        sys.meta_path.append(MovedModuleFinder())
