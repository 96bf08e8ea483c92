"""Dataset importers: KITTI odometry and Argoverse 2 -> standard ROS 2 MCAP logs."""

from workbench.importers.av2 import import_av2
from workbench.importers.cuboid_gt import Cuboids, PointFlow, box_flow
from workbench.importers.kitti import import_kitti
from workbench.importers.summary import LIDAR_TOPIC, ImportSummary

__all__ = ["LIDAR_TOPIC", "Cuboids", "ImportSummary", "PointFlow", "box_flow", "import_av2",
           "import_kitti"]
