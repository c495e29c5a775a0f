"""Import Open3D without paying for Open3D-ML at start-up.

``import open3d`` ends with ``import open3d.ml``, which pulls in scikit-learn and the ML dataset readers:
about 0.75 s of a 2 s import on the 2-core reference machine, in every stage process, for a package gasmap never
uses.  :func:`defer_open3d_ml` (called from ``gasmap/__init__``) registers a finder for exactly ``open3d.ml``
whose module executes the real ``open3d/ml/__init__.py`` the first time any attribute of it is read, so
``open3d.ml.torch``, ``open3d.ml.datasets`` and the rest keep working for code that uses them, just later.
Nothing is deferred when Open3D is already imported, is not installed, or ``OPEN3D_ML_ROOT`` is set (the user
asked for an external Open3D-ML); ``GASMAP_EAGER_OPEN3D_ML=1`` turns the deferral off.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import importlib.util
import os
import sys
import types

NAME = "open3d.ml"


class _DeferredModule(types.ModuleType):
    """``open3d.ml`` before its code ran: the first missing attribute runs it into this module object."""

    def __getattr__(self, attr: str):
        state = self.__dict__
        real = state.get("_gasmap_real_spec")
        # until the import system has finished creating the module it probes dunders (__path__, ...): no load
        if real is None or state.get("_gasmap_loading") or not state.get("_gasmap_ready"):
            raise AttributeError(f"module {self.__name__!r} has no attribute {attr!r}")
        state["_gasmap_loading"] = True
        self.__spec__ = real
        self.__loader__ = real.loader
        self.__package__ = real.name
        self.__path__ = list(real.submodule_search_locations or [])
        real.loader.exec_module(self)
        del state["_gasmap_real_spec"]
        return getattr(self, attr)


class _DeferredLoader(importlib.abc.Loader):
    def __init__(self, real: importlib.machinery.ModuleSpec):
        self.real = real

    def create_module(self, spec):
        module = _DeferredModule(spec.name)
        module.__dict__["_gasmap_real_spec"] = self.real
        return module

    def exec_module(self, module) -> None:   # deferred to the first attribute access
        module.__file__ = self.real.origin
        module.__dict__["_gasmap_ready"] = True


class _DeferredFinder(importlib.abc.MetaPathFinder):
    def __init__(self, search_locations):
        self.search_locations = search_locations

    def find_spec(self, fullname, path=None, target=None):
        if fullname != NAME:
            return None
        sys.meta_path.remove(self)   # one use: later imports of open3d.ml find it in sys.modules
        real = importlib.machinery.PathFinder.find_spec(fullname, self.search_locations)
        if real is None:
            return None
        # not a package yet: no __path__, so a submodule import reads it through __getattr__ and loads first
        return importlib.util.spec_from_loader(fullname, _DeferredLoader(real), origin=real.origin)


def defer_open3d_ml() -> bool:
    """Register the deferral (see the module docstring); True when registered."""
    if ("open3d" in sys.modules or "OPEN3D_ML_ROOT" in os.environ
            or os.environ.get("GASMAP_EAGER_OPEN3D_ML", "") not in ("", "0")
            or any(isinstance(f, _DeferredFinder) for f in sys.meta_path)):
        return False
    try:
        spec = importlib.util.find_spec("open3d")
    except (ImportError, ValueError):
        return False
    if spec is None or not spec.submodule_search_locations:
        return False
    sys.meta_path.insert(0, _DeferredFinder(list(spec.submodule_search_locations)))
    return True
