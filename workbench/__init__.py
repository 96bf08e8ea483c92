"""motion workbench: AMDNet over MCAP LiDAR logs.

Importing this package is cheap: it does not import torch. Submodules do.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
