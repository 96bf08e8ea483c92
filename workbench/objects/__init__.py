"""Moving objects from the published grids, and their tracks.

- `extract`: DBSCAN over the dynamic cells, a rotated box per cluster, the body test, and the
  published grids (`published_grids`, the ground gate applied);
- `ground`: the ground gate (cells whose points all lie just above the local ground are static);
- `tracking`: Kalman tracks in the world frame with Hungarian association, and the ids and
  velocities they give the boxes.
"""

from typing import TYPE_CHECKING

from workbench import lazy_exports

if TYPE_CHECKING:
    from workbench.objects.extract import (ObjectConfig, extract_objects, min_area_rect,
                                           point_cell_index, points_in_box, published_grids,
                                           published_objects)

__all__ = ["ObjectConfig", "extract_objects", "min_area_rect", "point_cell_index", "points_in_box",
           "published_grids", "published_objects"]
__getattr__ = lazy_exports(__name__, dict.fromkeys(__all__, "extract"))
