"""motion workbench: AMDNet over MCAP LiDAR logs.

Importing this package is cheap: it does not import torch. Submodules do.
"""

import importlib

__version__ = "0.1.0"

__all__ = ["__version__"]


def lazy_exports(package: str, exports: dict[str, str]):
    """A module `__getattr__` for `package` whose public names (`exports`: name -> submodule)
    are imported on first use: a light submodule (`workbench.annotate.outputs`) does not pay for
    its package's heavy ones."""

    def __getattr__(name: str):
        if name not in exports:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(f"{package}.{exports[name]}"), name)

    return __getattr__
