"""What decides that something moves, behind one interface that annotate, eval and batch share.

- `check`: `Method` (amdnet, rigid, hybrid) and `MotionCheck`, the per-sweep stage after the
  model that returns the step to publish; `StaticStream` stands in for the network in `rigid`;
- `rigid`: the training-free rigid-motion fit of each non-ground cluster of two sweeps.

A new method is a `Method` member and a branch of `MotionCheck.__call__`: annotate, eval and
batch pick it up from there.
"""

from typing import TYPE_CHECKING

from workbench import lazy_exports

if TYPE_CHECKING:
    from workbench.methods.check import (Method, MotionCheck, PublishedStep, StaticStream,
                                         check_method, published_tracker, rasterise,
                                         rasterise_bodies)

__all__ = ["Method", "MotionCheck", "PublishedStep", "StaticStream", "check_method",
           "published_tracker", "rasterise", "rasterise_bodies"]
__getattr__ = lazy_exports(__name__, dict.fromkeys(__all__, "check"))
