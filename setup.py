"""Only the optional C extension lives here; everything else is in pyproject.toml.

`readers._cdecode` decodes point clouds in one pass (see readers/_cdecode.c). It is optional:
without a C compiler the install still succeeds and the readers use their numpy path.
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension(
    "readers._cdecode", ["readers/_cdecode.c"], optional=True,
    # the same float32 arithmetic as numpy's: no fused multiply-adds
    extra_compile_args=["-O2", "-ffp-contract=off"],
)])
