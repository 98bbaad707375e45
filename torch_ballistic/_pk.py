"""pytorch-kinematics without the cost of its package ``__init__`` until something asks for it.

pytorch-kinematics' ``__init__`` imports all of its modules: its inverse kinematics (which imports
``matplotlib.pyplot``), its MJCF reader (``mujoco`` and its GL renderer) and its SDF reader,
about 0.6 s of a 1 s import on a 2-core machine (our measurement). The arm needs two of them:
the URDF parser (``pytorch_kinematics.urdf_parser_py``) and the serial chain
(``pytorch_kinematics.urdf``, ``.chain``), imported as plain submodules.

:func:`install`, run as this module is imported (first of all by ``torch_ballistic/__init__.py``),
puts the package's module object into ``sys.modules`` with its ``__path__`` (so that its
submodules import as usual) and runs its ``__init__`` in that same object at the first name
asked of it that no submodule is (``pytorch_kinematics.SerialChain``, ``from pytorch_kinematics
import build_chain_from_urdf``): from then on it is the package as ``import pytorch_kinematics``
makes it, the same classes throughout. Where pytorch-kinematics is imported already (before
this package), nothing changes.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
import threading
from types import ModuleType

PACKAGE = "pytorch_kinematics"

_lock = threading.RLock()


def install() -> ModuleType:
    """The package's module, imported already or installed here to run its ``__init__`` on first use."""
    with _lock:
        module = sys.modules.get(PACKAGE)
        if module is not None:
            return module
        spec = importlib.util.find_spec(PACKAGE)
        if spec is None or spec.loader is None or spec.submodule_search_locations is None:
            return importlib.import_module(PACKAGE)  # not a package here: its own error, or module
        module = importlib.util.module_from_spec(spec)

        def __getattr__(name: str):  # the module's hook (PEP 562): names no import set yet
            if not name.startswith("__") and importlib.util.find_spec(f"{PACKAGE}.{name}") is not None:
                return importlib.import_module(f"{PACKAGE}.{name}")  # a submodule (``from . import frame``)
            return getattr(_complete(module), name)

        module.__getattr__ = __getattr__
        sys.modules[PACKAGE] = module
        return module


def _complete(module: ModuleType) -> ModuleType:
    """Run the package's ``__init__`` in ``module`` (once); the module, now the whole package."""
    with _lock:
        hook = module.__dict__.pop("__getattr__", None)
        if hook is not None:
            try:
                module.__spec__.loader.exec_module(module)
            except BaseException:
                module.__getattr__ = hook  # as a failed import: the next name asked tries again
                raise
    return module


install()
