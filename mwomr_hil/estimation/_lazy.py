"""The compiled kernels, imported when first used.

:mod:`mwomr_hil.estimation._kernels` imports numba (about 0.4 s) and loads its compiled code;
every node process imports this package (the estimator registry), but only those that build
an EKF or a lidar localiser need it. ``kern = kernels(globals())`` in a module gives a
stand-in that, at its first attribute access, imports the kernels and puts the module itself
in that module's ``kern``: later accesses cost what a module attribute costs.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["kernels"]

_NAME = "mwomr_hil.estimation._kernels"


class _Kernels:
    def __init__(self, namespace: dict[str, Any]) -> None:
        self._namespace = namespace

    def __getattr__(self, attr: str) -> Any:
        mod = importlib.import_module(_NAME)
        self._namespace["kern"] = mod
        return getattr(mod, attr)


def kernels(namespace: dict[str, Any]) -> Any:
    """The stand-in for ``kern`` in the module whose globals are ``namespace``."""
    return _Kernels(namespace)
