"""The paper's experiments, each a frozen configuration plus ``run(out, config=, fmt=)``.

``REGISTRY`` maps each experiment's name to its module, in the order ``reproduce all`` runs them.
"""

from __future__ import annotations

import importlib
from types import ModuleType

__all__ = ["REGISTRY", "EXTRA", "get"]

REGISTRY: dict[str, str] = {
    "example1": "dtcbf.experiments.example1",
    "hocbf": "dtcbf.experiments.hocbf",
    "adaptive": "dtcbf.experiments.adaptive",
}
#: Experiments beyond the paper's, run by name only (not by ``reproduce all``).
EXTRA: dict[str, str] = {
    "maps": "dtcbf.experiments.maps",
    "robustness": "dtcbf.experiments.robustness",
    "panda": "dtcbf.experiments.panda",
    "ur5": "dtcbf.experiments.ur5",
}


def get(name: str) -> ModuleType:
    """The module of experiment ``name`` (imported on demand: Matplotlib is optional)."""
    where = REGISTRY.get(name) or EXTRA.get(name)
    if where is None:
        raise KeyError(name)
    return importlib.import_module(where)
