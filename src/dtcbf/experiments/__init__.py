"""The paper's experiments, each a frozen configuration plus ``run(out, config=, fmt=)``.

``REGISTRY`` maps each experiment's name to its module, in the order ``reproduce all`` runs them.
"""

from __future__ import annotations

import importlib
from types import ModuleType

__all__ = ["REGISTRY", "get"]

REGISTRY: dict[str, str] = {
    "example1": "dtcbf.experiments.example1",
    "hocbf": "dtcbf.experiments.hocbf",
    "adaptive": "dtcbf.experiments.adaptive",
}


def get(name: str) -> ModuleType:
    """The module of experiment ``name`` (imported on demand: Matplotlib is optional)."""
    if name not in REGISTRY:
        raise KeyError(name)
    return importlib.import_module(REGISTRY[name])
